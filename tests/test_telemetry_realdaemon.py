"""A recording of the real `movexd --sim` (as it is assembled today): the v2 header's UTC,
the clock pairs, and every export reading it back (CSV, MCAP) with a UTC column."""

from __future__ import annotations

import csv
import json
import time

import numpy as np
import pytest

from movexd.telemetry.reader import read_logs
from movexd.telemetry.writer import read_clock_pair
from movexd.tools.log import main as movex_log
from tests.realdaemon import RealDaemon


@pytest.fixture(scope="module")
def recording():
    d = RealDaemon(None, "--sim-mode", "wop").start()
    try:
        d.wait_ready()
        time.sleep(3.5)
        assert d.stop() == 0
        files = sorted(str(p) for p in (d.workdir / "telemetry").glob("*.msgpack"))
        yield files, d.workdir
    finally:
        d.cleanup()


def test_header_and_export_utc_agree_with_the_system_clock(recording, tmp_path):
    files, _ = recording
    log = read_logs(files)
    h = log.header
    mono, utc, _ = read_clock_pair()
    system_offset = utc - mono
    header_err = abs(h["created_utc_ns"] - h["created_monotonic_ns"] - system_offset)
    assert len(log.records) > 1000 and len(log.clocks) >= 3
    out = tmp_path / "x.csv"
    assert movex_log(["export", *files, "--csv", str(out)]) == 0
    rows = list(csv.DictReader(open(out)))
    off = np.array([int(r["utc_ns"]) - int(r["time_ns"]) for r in rows])
    export_err = np.abs(off - system_offset)
    print(f"\nreal daemon: header UTC vs system clock {header_err / 1e3:.1f} µs; export "
          f"utc_ns vs system clock max {export_err.max() / 1e3:.1f} µs over {len(rows)} ticks, "
          f"{len(log.clocks)} clock pairs")
    assert header_err < 1_000_000 and export_err.max() < 1_000_000


def test_mcap_of_a_real_recording_matches_the_msgpack(recording, tmp_path):
    reader = pytest.importorskip("mcap.reader")
    files, _ = recording
    log = read_logs(files)
    out = tmp_path / "x.mcap"
    assert movex_log(["export", *files, "--format", "mcap", "--out", str(out)]) == 0
    counts: dict[str, int] = {}
    with open(out, "rb") as f:
        for _, channel, message in reader.make_reader(f).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic == "/movexd/state":
                assert json.loads(message.data)["mode"] in ("off", "zero", "wop", "phi")
    for topic in ("/movexd/joints", "/movexd/thigh", "/movexd/torque", "/movexd/state"):
        assert counts[topic] == len(log.records)
    assert counts["/movexd/clock"] == len(log.clocks)
