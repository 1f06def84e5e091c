"""The LSL outlet: records arrive at an inlet with their tick times, on UTC within 2 ms."""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np
import pytest

from movexd.telemetry.reader import read_log
from movexd.telemetry.record import FIELDS
from movexd.telemetry.writer import TelemetryWriter, read_clock_pair

pylsl = pytest.importorskip("pylsl", reason="pylsl (the lsl extra) is not installed")

from movexd.telemetry.lsl import LslOutlet, LslUnavailable, channel_names  # noqa: E402


def _inlet(name: str):
    found = pylsl.resolve_byprop("name", name, 1, 10.0)
    assert found, f"no LSL stream {name!r} resolved on this host"
    inlet = pylsl.StreamInlet(found[0], max_buflen=60, processing_flags=0)
    inlet.open_stream(10.0)
    return inlet


def test_inlet_receives_records_on_their_utc_within_2_ms(tmp_path):
    name = f"movexd-test-{os.getpid()}"
    outlet = LslOutlet(name, rate_hz=500, markers=True)
    w = TelemetryWriter(tmp_path, {}, taps=[outlet], flush_interval_s=0.01).start()
    inlet = _inlet(name)
    markers = _inlet(name + "-markers")
    assert inlet.info().channel_count() == len(FIELDS) - 1 == len(channel_names())
    n = 0
    end = time.monotonic() + 2.2  # past two clock pairs
    while time.monotonic() < end:
        s = np.sin(n * 0.01)
        w.record((time.monotonic_ns(), s, -s, 0.1, -0.1, 0.3, 0.01, 0.2, -0.2, 5 * s, -5 * s,
                  None, None, "phi", 0.35, 8, 0, 75.0) + (0.0,) * (len(FIELDS) - 18))
        if n == 100:
            w.event("mark", uid=1000, args={"text": "trial 1"})
        n += 1
        time.sleep(0.002)
    time.sleep(0.1)
    w.close()
    samples, stamps = [], []
    deadline = time.monotonic() + 5
    while len(samples) < n and time.monotonic() < deadline:
        chunk, ts = inlet.pull_chunk(timeout=0.5, max_samples=4096)
        samples += chunk
        stamps += ts
    correction = inlet.time_correction(timeout=5.0)
    log = read_log(w.current_file)
    assert len(samples) == n == len(log.records)
    # the inlet's clock to UTC, as a recording computer would map it
    mono, utc, _ = read_clock_pair()
    inlet_utc = (np.array(stamps) + correction) * 1e9 + (utc - mono)
    rec_utc = log.utc_ns()
    err = np.abs(inlet_utc - rec_utc)
    print(f"\nLSL: {n} samples; timestamp vs record UTC: median {np.median(err) / 1e3:.1f} µs, "
          f"max {err.max() / 1e3:.1f} µs; time_correction {correction * 1e6:.1f} µs")
    assert err.max() < 2e6
    # record for record: the values and the tick time as the timestamp
    cols = log.columns()
    assert np.array(stamps) * 1e9 == pytest.approx(cols["time_ns"].astype(float), abs=1e3)
    got = np.array(samples)
    assert got[:, 0] == pytest.approx(cols["theta_l"], abs=1e-6)  # float32 on disk
    assert set(got[:, channel_names().index("mode_code")]) == {3.0}  # phi
    m, mts = markers.pull_sample(timeout=5.0)
    assert json.loads(m[0])["args"] == {"text": "trial 1"}
    assert abs(mts * 1e9 - log.events[0]["time_ns"]) < 1e3


def test_without_pylsl_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "pylsl", None)
    with pytest.raises(LslUnavailable, match=r"pip install 'movexd\[lsl\]'"):
        LslOutlet("x", rate_hz=500)


def test_a_failing_outlet_is_detached_and_recording_goes_on(tmp_path):
    class Broken:
        def records(self, chunk):
            raise RuntimeError("liblsl gone")

        def side(self, item):
            pass

    w = TelemetryWriter(tmp_path, {}, taps=[Broken()], flush_interval_s=0.005).start()
    for i in range(100):
        w.record((i, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, 0, None, None, "off", 0.0, 0, 0))
    w.close()
    assert w._taps == [] and len(read_log(w.current_file).records) == 100


def test_pylsl_without_liblsl_a_clear_error(monkeypatch):

    import builtins
    real = builtins.__import__

    def fake(name, *a, **k):
        if name == "pylsl":
            raise RuntimeError("LSL binary library file was not found.\nmore text")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(LslUnavailable, match="cannot load liblsl.*PYLSL_LIB"):
        LslOutlet("x", rate_hz=500)


def test_the_daemon_streams_its_ticks_to_an_lsl_inlet(tmp_path):
    """`lsl.enabled: true` on the real daemon: every tick reaches the inlet, on its UTC."""
    from tests.realdaemon import RealDaemon, write_config

    name = f"movexd-daemon-{os.getpid()}"
    work = tmp_path / "d"
    work.mkdir()
    cfg = write_config(work / "movexd.yaml", work, lsl={"enabled": True, "stream_name": name,
                                                        "markers": True})
    d = RealDaemon(work, "--sim-still", "--telemetry-dir", str(tmp_path / "tel"), config=cfg)
    try:
        d.start()
        d.wait_ready()
        inlet = _inlet(name)
        samples, stamps = [], []
        end = time.monotonic() + 2.5
        while time.monotonic() < end:
            chunk, ts = inlet.pull_chunk(timeout=0.2, max_samples=4096)
            samples += chunk
            stamps += ts
        correction = inlet.time_correction(timeout=5.0)
        assert d.stop() == 0
    finally:
        d.cleanup()
    from movexd.telemetry.reader import read_logs

    log = read_logs(sorted((tmp_path / "tel").glob("*.msgpack")))
    cols = log.columns()
    t = np.array(stamps) * 1e9
    # the inlet's samples are ticks of the file, stamped with their tick times
    assert len(samples) > 500
    assert np.isin(t.round().astype(np.int64), cols["time_ns"].astype(np.int64)).all()
    mono, utc, _ = read_clock_pair()
    inlet_utc = (np.array(stamps) + correction) * 1e9 + (utc - mono)
    err = np.abs(inlet_utc - log.utc_ns(t))
    print(f"\nLSL from the daemon: {len(samples)} samples, UTC error max {err.max() / 1e3:.1f} µs")
    assert err.max() < 2e6
