"""Telemetry time base and map records: UTC in headers, clock pairs, steps, events, faults,
old files and appended fields, retention by size, last_error after a recovered disk."""

from __future__ import annotations

import os
import threading
import time

import msgpack
import numpy as np
import pytest
import structlog
from structlog.testing import capture_logs

from movexd.telemetry.reader import read_log, read_logs
from movexd.telemetry.record import FIELDS, INDEX
from movexd.telemetry.writer import TelemetryWriter

from .test_telemetry import FlakyDisk, files, rec


class FakeClocks:
    """Monotonic and UTC clocks a test moves by hand."""

    def __init__(self, mono_ns: int = 5_000_000_000, utc_ns: int = 1_780_000_000_000_000_000):
        self.mono = mono_ns
        self.offset = utc_ns - mono_ns

    def mono_ns(self) -> int:
        return self.mono

    def utc_ns(self) -> int:
        return self.mono + self.offset


def driven_writer(tmp_path, clocks: FakeClocks, **kw) -> TelemetryWriter:
    """A writer with no thread: the test calls _drain() as the thread's wakes would."""
    w = TelemetryWriter(tmp_path, {"test": True}, clock_mono=clocks.mono_ns,
                        clock_utc=clocks.utc_ns, **kw)
    os.makedirs(tmp_path, exist_ok=True)
    w._ensure_file()
    return w


def run_ticks(w: TelemetryWriter, clocks: FakeClocks, seconds: float, on_wake=None) -> None:
    """500 Hz ticks stamped by the fake monotonic clock, a writer wake every 20 ms."""
    for k in range(int(seconds * 50)):
        if on_wake is not None:
            on_wake(k)
        for _ in range(10):
            clocks.mono += 2_000_000
            r = list(rec(0))
            r[0] = clocks.mono
            w.record(tuple(r))
        w._drain()


def test_header_utc_is_int64_ns_within_1_ms_of_the_system_clock(tmp_path):
    from movexd.telemetry.writer import read_clock_pair
    before = time.time_ns()
    w = TelemetryWriter(tmp_path, {}).start()
    after = time.time_ns()
    w.close()
    log = read_log(files(tmp_path)[0])
    h = log.header
    assert isinstance(h["created_utc_ns"], int) and isinstance(h["created_monotonic_ns"], int)
    assert h["format_version"] == 2 and "created_unix_s" not in h
    assert before <= h["created_utc_ns"] <= after
    # what alignment needs: the header's pair maps monotonic time to the system's UTC
    mono, utc, _ = read_clock_pair()
    err_ns = abs((h["created_utc_ns"] - h["created_monotonic_ns"]) - (utc - mono))
    print(f"\nheader UTC vs system clock: {err_ns / 1e3:.1f} µs (pair spread "
          f"{h['clock_spread_ns'] / 1e3:.1f} µs)")
    assert err_ns < 1_000_000


def test_a_clock_pair_at_least_once_a_second(tmp_path):
    clocks = FakeClocks()
    w = driven_writer(tmp_path, clocks)
    run_ticks(w, clocks, 10.0)
    w.close()
    log = read_log(files(tmp_path)[0])
    monos = [log.header["created_monotonic_ns"]] + [c["mono_ns"] for c in log.clocks]
    gaps = np.diff(monos)
    assert len(log.clocks) >= 9 and gaps.max() <= 1_000_000_000 + 20_000_000
    assert not any(c.get("step") for c in log.clocks)
    # with no step, every tick's UTC is its time plus the constant offset, to the ns
    utc = log.utc_ns()
    assert (utc - log.columns()["time_ns"] == clocks.offset).all()


def test_a_clock_step_shows_as_a_step_bracketed_within_one_wake(tmp_path):
    clocks = FakeClocks()
    w = driven_writer(tmp_path, clocks)
    step_at: list[int] = []

    def wake(k: int) -> None:
        if k == 123:  # chrony's makestep: +3600 s, between two writer wakes
            step_at.append(clocks.mono)
            clocks.offset += 3600 * 10**9

    run_ticks(w, clocks, 4.0, wake)
    w.close()
    assert w.stats()["clock_steps"] == 1
    log = read_log(files(tmp_path)[0])
    steps = [i for i, c in enumerate(log.clocks) if c.get("step")]
    assert len(steps) == 1
    before, after = log.clocks[steps[0] - 1], log.clocks[steps[0]]
    assert after["mono_ns"] - before["mono_ns"] == 20_000_000  # one wake apart
    t = log.columns()["time_ns"]
    utc = log.utc_ns()
    off = utc - t
    old = clocks.offset - 3600 * 10**9
    # every tick up to the step pair keeps the old offset, every tick after it the new one:
    # a step (at most one wake late), never a stretch
    assert set(np.unique(off)) == {old, clocks.offset}
    assert (off[t < after["mono_ns"]] == old).all() and (off[t >= after["mono_ns"]]
                                                          == clocks.offset).all()
    assert 0 <= after["mono_ns"] - step_at[0] <= 20_000_000


def test_a_slewed_clock_is_interpolated_between_pairs(tmp_path):
    clocks = FakeClocks()
    w = driven_writer(tmp_path, clocks)
    truth: dict[int, int] = {}
    rate = 200e-6  # NTP slewing 200 µs per second

    def wake(k: int) -> None:
        clocks.offset += int(rate * 20_000_000)

    for k in range(300):
        wake(k)
        for _ in range(10):
            clocks.mono += 2_000_000
            truth[clocks.mono] = clocks.utc_ns()
            r = list(rec(0))
            r[0] = clocks.mono
            w.record(tuple(r))
        w._drain()
    w.close()
    log = read_log(files(tmp_path)[0])
    assert not any(c.get("step") for c in log.clocks)
    utc = log.utc_ns()
    err = np.abs(utc - np.array([truth[int(x)] for x in log.columns()["time_ns"]]))
    # offset moves in 4 µs steps per wake; linear interpolation between pairs stays within one
    assert err.max() <= 4_000


def test_format_1_files_still_read(tmp_path):
    """A file from the previous version: float32 created_unix_s, no clock pairs."""
    p = tmp_path / "movexd-20260115T093000-0000.msgpack"
    pk = msgpack.Packer(use_bin_type=True, use_single_float=True)
    header = {"type": "header", "format": "movexd-telemetry", "format_version": 1,
              "fields": list(FIELDS), "file_index": 0, "created_unix_s": 1768469400.4,
              "created_monotonic_ns": 7_000_000_000, "meta": {"daemon_version": "0.1.0"}}
    data = pk.pack(header) + b"".join(pk.pack(rec(i)) for i in range(100)) + \
        pk.pack({"type": "end"})
    p.write_bytes(data)
    log = read_log(p)
    assert len(log.records) == 100 and log.clean_end and not log.errors
    pairs = log.clock_pairs()
    assert pairs.source.startswith("file name")
    utc0 = log.utc_ns([7_000_000_000])[0]
    assert abs(utc0 - 1768469400_500_000_000) < 1  # the middle of the second in the name


def test_fields_appended_by_a_newer_daemon_and_a_mixed_series(tmp_path):
    old = tmp_path / "a"
    new = tmp_path / "b"
    w = TelemetryWriter(old, {}).start()
    for i in range(10):
        w.record(rec(i))
    w.close()
    import movexd.telemetry.writer as wmod
    more = FIELDS + ("future_mass_kg", "future_text")
    orig = wmod.FIELDS
    wmod.FIELDS = more  # what a newer daemon writes
    try:
        w = TelemetryWriter(new, {}).start()
        for i in range(10, 20):
            w.record(rec(i) + (72.5, "x"))
        w.close()
    finally:
        wmod.FIELDS = orig
    log = read_logs(files(old) + files(new))
    assert log.fields == more and len(log.records) == 20
    c = log.columns()
    assert np.isnan(c["future_mass_kg"][:10]).all() and (c["future_mass_kg"][10:] == 72.5).all()
    assert list(c["future_text"][10:]) == ["x"] * 10  # not a number: kept as it is
    # and a reader of the new file alone
    assert read_log(files(new)[0]).records[0][len(FIELDS)] == 72.5


def test_events_from_another_thread_faults_and_edges_are_recorded(tmp_path):
    w = TelemetryWriter(tmp_path, {}, flush_interval_s=0.005).start()
    done = threading.Event()

    def operator() -> None:
        for k in range(50):
            w.event("loa", uid=1000, args={"percent": float(k)}, result="ok",
                    message=f"LOA target {k} %")
        w.event("mode", uid=1001, args={"mode": "phi"}, result="refused",
                message="mode phi needs the IMU")
        w.event("mark", uid=1000, args={"text": "trial 3"})
        w.event("subject", uid=1000, args={"id": "S07", "mass_kg": 72.5})
        done.set()

    th = threading.Thread(target=operator)
    th.start()
    for i in range(1000):
        w.record(rec(i))
        if i == 500:
            w.fault("stale_joint", "no joint state for 6 ticks", time_ns=rec(i)[0],
                    values={"theta_l": 0.1})
        if i % 100 == 0:
            w.sync_edge(i // 100 % 2, time_ns=time.monotonic_ns(), utc_ns=time.time_ns(),
                        seq=i // 100)
            time.sleep(0.002)
    th.join()
    w.close()
    log = read_log(files(tmp_path)[0])
    assert len(log.events) == 53 and len(log.records) == 1000
    assert [e["args"]["percent"] for e in log.events[:50]] == [float(k) for k in range(50)]
    refused = log.events[50]
    assert refused["result"] == "refused" and refused["uid"] == 1001
    assert isinstance(refused["utc_ns"], int) and abs(refused["utc_ns"] - time.time_ns()) < 60e9
    assert log.events[52]["args"] == {"id": "S07", "mass_kg": 72.5}  # full precision
    [f] = log.faults
    assert f["kind"] == "stale_joint" and f["time_ns"] == rec(500)[0]
    assert [e["seq"] for e in log.sync_edges] == list(range(10))
    with pytest.raises(ValueError, match="one of ok, refused, error"):
        w.event("mode", result="maybe")


def test_a_full_event_queue_drops_and_counts_never_blocks(tmp_path):
    w = TelemetryWriter(tmp_path, {}, side_records=5)
    os.makedirs(tmp_path, exist_ok=True)
    w._ensure_file()
    assert [w.event("mark", args={"text": str(k)}) for k in range(8)] == [True] * 5 + [False] * 3
    assert w.stats()["dropped_side"] == 3
    w._drain()
    w.close()
    log = read_log(files(tmp_path)[0])
    assert len(log.events) == 5
    assert [m for m in log.markers if m.get("reason") == "side_queue_full"][0]["count"] == 3
    assert log.dropped == 0  # tick records: none lost


def test_events_survive_a_failed_write_and_last_error_clears_on_recovery(tmp_path):
    """issue 10: last_error kept ENOSPC after the disk recovered."""
    disk = FlakyDisk()
    w = TelemetryWriter(tmp_path, {}, write=disk, retry_s=0.0)
    os.makedirs(tmp_path, exist_ok=True)
    w._ensure_file()
    disk.full = True
    for i in range(20):
        w.record(rec(i))
    w.event("mark", args={"text": "during the outage"})
    w._drain()
    st = w.stats()
    assert st["last_error"].startswith("ENOSPC") and st["dropped_write_error"] == 16 + 4
    disk.full = False
    for i in range(20, 30):
        w.record(rec(i))
    w._drain()
    st = w.stats()
    assert st["last_error"] is None  # writes succeed again: no stale error in status
    assert st["dropped_write_error"] == 20 and st["write_errors"] >= 1  # the count stays
    w.close()
    log = read_log(files(tmp_path)[0])
    assert [e["args"]["text"] for e in log.events] == ["during the outage"]
    assert [r[INDEX["time_ns"]] for r in log.records] == [rec(i)[0] for i in range(20, 30)]
    assert log.dropped == 20 and log.clean_end


def test_retention_removes_oldest_first_never_the_current_file_and_logs(tmp_path):
    for k, stamp in enumerate(("20260101T000000", "20260102T000000", "20260103T000000")):
        (tmp_path / f"movexd-{stamp}-{k:04d}.msgpack").write_bytes(b"\0" * 40_000)
    (tmp_path / "notes.txt").write_bytes(b"\0" * 100_000)  # not ours: never touched
    structlog.reset_defaults()  # an earlier test may have left the level at warning
    with capture_logs() as logs:
        w = TelemetryWriter(tmp_path, {}, max_total_bytes=90_000).start()
        w.close()
    left = sorted(os.listdir(tmp_path))
    assert "movexd-20260101T000000-0000.msgpack" not in left
    assert "movexd-20260102T000000-0001.msgpack" in left and "notes.txt" in left
    assert os.path.basename(w.current_file) in left
    removed = [e for e in logs if e["event"] == "telemetry_file_removed"]
    assert [os.path.basename(e["path"]) for e in removed] == [
        "movexd-20260101T000000-0000.msgpack"]
    assert removed[0]["reason"] == "telemetry.max_total_mb"
    # a cap smaller than the file being written: everything else goes, that one stays
    w = TelemetryWriter(tmp_path, {}, max_total_bytes=1).start()
    for i in range(100):
        w.record(rec(i))
    w.close()
    assert [n for n in os.listdir(tmp_path) if n.endswith(".msgpack")] == [
        os.path.basename(w.current_file)]
    assert len(read_log(w.current_file).records) == 100


def test_a_restart_within_the_same_second_gets_a_new_file_name(tmp_path):
    names = set()
    for _ in range(3):
        w = TelemetryWriter(tmp_path, {}).start()
        w.record(rec(0))
        w.close()
        names.add(w.current_file)
        assert w.stats()["dropped_total"] == 0
    assert len(names) == 3 and all(len(read_log(p).records) == 1 for p in names)
