"""movex-log on recordings made by the real writer from the shared gait source."""

from __future__ import annotations

import csv
import json
import os
import statistics
import time
from datetime import UTC, datetime

import pytest

from firmware_protocol.sim.gait import FourierGait, StillStance
from movexd.telemetry.reader import read_log
from movexd.telemetry.writer import TelemetryWriter
from movexd.tools.log import detect_cycles, main


def _record(d, source, seconds=6.0, truncate=0):
    w = TelemetryWriter(d, {"daemon_version": "0.1.0", "controller": {"file": "phi.yaml"}},
                        flush_interval_s=0.01).start()
    n = int(seconds * 500)
    for i in range(n):
        t = i / 500
        g = source.sample(t)
        mode = "zero" if t < 1 else "phi"
        loa = 0.0 if t < 1 else min(0.35, 0.35 * (t - 1))
        tau_l, tau_r = 60 * loa * 0.1 * g.dtheta_l, 60 * loa * 0.1 * g.dtheta_r
        w.record((1_000_000_000 + i * 2_000_000, g.theta_l, g.theta_r, g.dtheta_l, g.dtheta_r,
                  g.phi, g.dphi, 0.1 * g.dtheta_l, 0.1 * g.dtheta_r, tau_l, tau_r, None, None,
                  mode, loa, 0, 0))
    w.close()
    [name] = [n for n in os.listdir(d) if n.endswith(".msgpack")]
    path = os.path.join(d, name)
    if truncate:
        with open(path, "r+b") as f:
            f.truncate(os.path.getsize(path) - truncate)
    return path


def _gait():
    return FourierGait(stride_s=1.1)


def test_summary_and_cycles(tmp_path, capsys):
    path = _record(tmp_path, _gait())
    assert main(["summary", path]) == 0
    out = capsys.readouterr().out
    assert "records: 3000" in out and "rate_hz: 500.0" in out
    assert "mode_share: {'phi': 0.8333, 'zero': 0.1667}" in out
    cycles = int(next(line for line in out.splitlines() if line.startswith("gait_cycles"))
                 .split(": ")[1])
    assert cycles >= 3
    assert "daemon_version: 0.1.0" in out


def test_truncated_file_summary(tmp_path, capsys):
    path = _record(tmp_path, _gait(), seconds=2, truncate=50)
    assert main(["summary", path]) == 0
    out = capsys.readouterr().out
    assert "ends mid-record" in out and "clean_end: False" in out


def test_export_csv(tmp_path, capsys):
    path = _record(tmp_path, _gait(), seconds=1)
    out = tmp_path / "x.csv"
    assert main(["export", path, "--csv", str(out)]) == 0
    rows = list(csv.reader(open(out)))
    assert rows[0][:4] == ["time_ns", "utc_ns", "theta_l", "theta_r"] and len(rows) == 501
    assert rows[1][rows[0].index("mode")] == "zero" and rows[1][rows[0].index("tau_meas_l")] == ""
    assert int(rows[1][1]) > 1.7e18  # UTC ns
    # the same with --format/--out
    out2 = tmp_path / "y.csv"
    assert main(["export", path, "--format", "csv", "--out", str(out2)]) == 0
    assert out2.read_text() == out.read_text()


def test_export_utc_within_1_ms_of_the_system_clock(tmp_path):
    """Ticks stamped as the daemon stamps them; the UTC read beside each is the truth."""
    w = TelemetryWriter(tmp_path, {}, flush_interval_s=0.01).start()
    truth = []
    end = time.monotonic() + 2.5
    i = 0
    while time.monotonic() < end:
        t = time.monotonic_ns()
        truth.append(time.time_ns())
        w.record((t, 0.1, 0.1, 0, 0, 0, 0, 0, 0, 0, 0, None, None, "off", 0.0, 0, 0))
        i += 1
        time.sleep(0.002)
    w.close()
    [path] = [os.path.join(tmp_path, n) for n in os.listdir(tmp_path)]
    out = tmp_path / "x.csv"
    assert main(["export", path, "--csv", str(out)]) == 0
    rows = list(csv.DictReader(open(out)))
    err = [abs(int(r["utc_ns"]) - u) for r, u in zip(rows, truth, strict=True)]
    print(f"\nexport UTC vs system clock over {len(err)} ticks: median "
          f"{statistics.median(err) / 1e3:.1f} µs, max {max(err) / 1e3:.1f} µs")
    assert len(read_log(path).clocks) >= 2
    assert max(err) < 1_000_000


def test_export_needs_a_target_and_pairs_format_with_out(tmp_path, capsys):
    path = _record(tmp_path, _gait(), seconds=0.2)
    assert main(["export", path]) == 2
    assert "needs --csv OUT" in capsys.readouterr().err
    assert main(["export", path, "--format", "mcap"]) == 2
    assert "--format and --out go together" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["export", path, "--format", "xls", "--out", "x"])
    assert "invalid choice" in capsys.readouterr().err


def test_export_parquet_message_or_file(tmp_path, capsys):
    path = _record(tmp_path, _gait(), seconds=0.5)
    out = tmp_path / "x.parquet"
    code = main(["export", path, "--parquet", str(out)])
    try:
        import pyarrow  # noqa: F401
        assert code == 0 and out.exists()
    except ImportError:
        assert code == 1 and "needs pyarrow" in capsys.readouterr().err


def _session(d, stride_s=1.1):
    """zero 4 s, phi at 20 % to 12 s, phi at 35 % to 20 s (a fault at 18 s), with events."""
    from movexd.telemetry.record import FLAG_FAULT
    w = TelemetryWriter(d, {"daemon_version": "0.1.0",
                            "config": {"subject": {"body_mass_kg": 75.0}}},
                        buffer_records=20_000, flush_interval_s=0.01).start()
    g = FourierGait(stride_s=stride_s)
    t0 = time.monotonic_ns()
    masses = []
    for i in range(20 * 500):
        t = i / 500
        ns = t0 + i * 2_000_000
        s = g.sample(t)
        if i == 250:
            w.event("mass", uid=1000, args={"kg": 70.0}, time_ns=ns)
        if i == 2000:
            w.event("mode", uid=1000, args={"mode": "phi"}, time_ns=ns, message="mode phi")
        if i == 2500:
            w.event("mark", uid=1000, args={"text": "trial 1"}, time_ns=ns)
        if i == 6000:
            w.event("subject", uid=1001, args={"id": "S07", "mass_kg": 80.0}, time_ns=ns)
            w.event("loa", uid=1001, args={"percent": 35.0}, time_ns=ns)
        if i == 9000:
            w.fault("stale_joint", "no joint state", time_ns=ns)
        mass = 75.0 if i < 250 else 70.0 if i < 6000 else 80.0
        masses.append(mass)
        mode = "zero" if t < 4 else "phi"
        loa = 0.0 if t < 4 else 0.20 if t < 12 else min(0.35, 0.20 + 0.2 * (t - 12))
        u_l, u_r = 0.1 * s.dtheta_l, 0.1 * s.dtheta_r
        tau_l, tau_r = loa * mass * u_l, loa * mass * u_r
        flags = FLAG_FAULT if 18 <= t < 18.5 else 0
        w.record((ns, s.theta_l, s.theta_r, s.dtheta_l, s.dtheta_r, s.phi, s.dphi, u_l, u_r,
                  tau_l, tau_r, None, None, mode, loa, flags, 0))
    w.close()
    [name] = [n for n in os.listdir(d) if n.endswith(".msgpack")]
    return os.path.join(d, name), masses


def test_plot_split_by_mode_and_loa_from_heel_strike(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    path, _ = _session(tmp_path)
    png = tmp_path / "p.png"
    assert main(["plot", path, "--out", str(png)]) == 0
    out = capsys.readouterr().out
    assert "zero 0 %" in out and "phi 20 %" in out and "phi 35 %" in out
    assert "fault" in out and "transition" in out  # strides left out, and why
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
    from movexd.tools.logplot import Selection, plot
    info = plot(read_log(path), str(tmp_path / "q.png"), Selection(modes=("phi",)))
    by = {(g["mode"], g["loa_percent"]): g for g in info["groups"]}
    assert set(by) == {("phi", 20), ("phi", 35)}
    # N·m/kg divides by the mass of the time (70 kg, then the subject's 80 kg): the same
    # controller output at the two masses gives LOA × peak |u| in both
    from movexd.tools.log import detect_cycles  # noqa: F401 (kept API)
    peak_u = 0.1 * max(abs(FourierGait(stride_s=1.1).sample(x / 500).dtheta_l)
                       for x in range(550))
    for (_, pct), g in by.items():
        assert g["peak_abs_mean_l_nm_per_kg"] == pytest.approx(pct / 100 * peak_u, rel=0.03)
        assert g["cycles_l"] >= 4 and g["cycles_r"] >= 4
    assert by[("phi", 35)]["peak_abs_mean_r_nm"] == pytest.approx(0.35 * 80 * peak_u, rel=0.03)


def test_plot_filters_and_bad_input(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    path, _ = _session(tmp_path)
    png = str(tmp_path / "p.png")
    assert main(["plot", path, "--out", png, "--mode", "phi", "--loa", "30-40"]) == 0
    out = capsys.readouterr().out
    assert "phi 35 %" in out and "phi 20 %" not in out and "zero" not in out.split("out:")[0]
    assert main(["plot", path, "--out", png, "--start", "4.5", "--end", "11.5"]) == 0
    out = capsys.readouterr().out
    assert "phi 20 %" in out and "35 %" not in out and "zero 0" not in out
    # a UTC time works as well: the 4.5 s point, in UTC, from the file's clock pairs
    log = read_log(path)
    utc = int(log.utc_ns([log.columns()["time_ns"][0] + 4_500_000_000])[0])
    iso = datetime.fromtimestamp(utc / 1e9, UTC).isoformat().replace("+00:00", "Z")
    assert main(["plot", path, "--out", png, "--start", iso, "--end", "11.5"]) == 0
    assert "phi 20 %" in capsys.readouterr().out
    for bad, msg in ((["--mode", "walk"], "allowed: one or more of off, zero, wop, phi"),
                     (["--loa", "lots"], "expected a percentage"),
                     (["--start", "yesterday"], "expected seconds from the start")):
        assert main(["plot", path, "--out", png, *bad]) == 2
        assert msg in capsys.readouterr().err


def test_body_mass_from_column_events_or_config(tmp_path):
    from movexd.tools.logplot import body_mass_kg
    path, masses = _session(tmp_path)
    log = read_log(path)
    got = body_mass_kg(log, log.columns()["time_ns"])
    assert list(got) == masses


def test_events_text_and_json(tmp_path, capsys):
    path, _ = _session(tmp_path)
    assert main(["events", path, "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["op"] for r in rows] == ["mass", "mode", "mark", "subject", "loa", "fault"]
    for r in rows:
        assert {"utc_ns", "uid", "op", "args", "result"} <= set(r) and isinstance(r["utc_ns"],
                                                                                  int)
    assert rows[0]["uid"] == 1000 and rows[0]["args"] == {"kg": 70.0}
    assert rows[-1]["args"]["kind"] == "stale_joint" and rows[-1]["uid"] is None
    assert main(["events", path]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 6 and "uid 1000" in lines[2] and "text=trial 1" in lines[2]
    assert lines[0][:2] == "20" and lines[0][19] == "."  # ISO UTC with fractions


def test_export_mcap_reads_back_record_for_record(tmp_path, capsys):
    reader_mod = pytest.importorskip("mcap.reader")
    path, _ = _session(tmp_path)
    out = tmp_path / "s.mcap"
    assert main(["export", path, "--format", "mcap", "--out", str(out)]) == 0
    log = read_log(path)
    utc = log.utc_ns()
    by_topic: dict[str, list] = {}
    schemas = {}
    with open(out, "rb") as f:
        for schema, channel, message in reader_mod.make_reader(f).iter_messages(
                log_time_order=False):
            by_topic.setdefault(channel.topic, []).append((message, json.loads(message.data)))
            schemas[channel.topic] = (schema.encoding, json.loads(schema.data))
            assert channel.message_encoding == "json"
    n = len(log.records)
    counts = {t: len(v) for t, v in by_topic.items()}
    print(f"\nmcap read back: {counts}; msgpack: {n} records, {len(log.events)} events, "
          f"{len(log.faults)} faults, {len(log.clocks)} clock pairs")
    for topic in ("/movexd/joints", "/movexd/thigh", "/movexd/torque", "/movexd/state"):
        assert counts[topic] == n
    assert counts["/movexd/events"] == len(log.events) == 5
    assert counts["/movexd/faults"] == len(log.faults) == 1
    assert counts.get("/movexd/clock", 0) == len(log.clocks)
    for enc, sch in schemas.values():
        assert enc == "jsonschema" and sch["type"] == "object" and "utc_ns" in sch["properties"]
    cols = log.columns()
    joints = by_topic["/movexd/joints"]
    state = by_topic["/movexd/state"]
    torque = by_topic["/movexd/torque"]
    for i in range(n):  # record for record, in order
        m, body = joints[i]
        assert m.publish_time == cols["time_ns"][i] == body["time_ns"]
        assert m.log_time == utc[i] == body["utc_ns"]
        assert body["theta_r"] == cols["theta_r"][i] and body["dtheta_l"] == cols["dtheta_l"][i]
        assert torque[i][1]["tau_cmd_l"] == cols["tau_cmd_l"][i]
        assert torque[i][1]["tau_meas_l"] is None
        sb = state[i][1]
        assert sb["mode"] == cols["mode"][i] and sb["flags"] == cols["flags"][i]
        assert sb["loa_percent"] == pytest.approx(cols["loa"][i] * 100)
    assert by_topic["/movexd/faults"][0][1]["kind"] == "stale_joint"
    assert [b["op"] for _, b in by_topic["/movexd/events"]] == [e["op"] for e in log.events]
    assert "fault" in by_topic["/movexd/state"][9100][1]["flag_names"]


def test_still_stance_is_not_periodic(tmp_path):
    import numpy as np
    s = StillStance(theta_r=0.1)
    t = np.arange(0, 5, 0.002)
    th = [s.sample(x).theta_r for x in t]
    assert detect_cycles(t, th) == []


def test_missing_file(tmp_path, capsys):
    assert main(["summary", str(tmp_path / "nope.msgpack")]) == 1
    assert "no such file" in capsys.readouterr().err


def test_summary_gives_loa_in_percent(tmp_path, capsys):
    import json
    path = _record(tmp_path, _gait(), seconds=3)
    assert main(["summary", "--json", path]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["loa_range_percent"] == [0.0, 35.0] and "loa_range" not in s
