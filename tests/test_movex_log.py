"""movex-log on recordings made by the real writer from the shared gait source."""

from __future__ import annotations

import csv
import os

import pytest

from firmware_protocol.sim.gait import FourierGait, StillStance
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
    assert rows[0][:3] == ["time_ns", "theta_l", "theta_r"] and len(rows) == 501
    assert rows[1][rows[0].index("mode")] == "zero" and rows[1][rows[0].index("tau_meas_l")] == ""


def test_export_parquet_message_or_file(tmp_path, capsys):
    path = _record(tmp_path, _gait(), seconds=0.5)
    out = tmp_path / "x.parquet"
    code = main(["export", path, "--parquet", str(out)])
    try:
        import pyarrow  # noqa: F401
        assert code == 0 and out.exists()
    except ImportError:
        assert code == 1 and "needs pyarrow" in capsys.readouterr().err


def test_plot_with_cycle_overlay(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    path = _record(tmp_path, _gait())
    png = tmp_path / "p.png"
    assert main(["plot", path, "--out", str(png)]) == 0
    assert "gait cycles overlaid" in capsys.readouterr().out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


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
