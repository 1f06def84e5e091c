"""Telemetry: round trip, rotation, truncation, drops counted on a full buffer and a full disk."""

from __future__ import annotations

import errno
import math
import os
import shutil
import subprocess
import tempfile
import time

import msgpack
import pytest

from movexd.telemetry.reader import read_log, read_logs
from movexd.telemetry.record import FIELDS, INDEX
from movexd.telemetry.writer import TelemetryWriter

META = {"daemon_version": "0.1.0", "config": {"rate_hz": 500, "loa_max_percent": 60},
        "controller": {"file": "phi.yaml", "sha256": "ab" * 32}, "protocol_version": 3,
        "firmware_version": "1.2.0"}


def rec(i: int, mode: str = "wop") -> tuple:
    """A tick record with every field of FIELDS (the ones a test does not care about: 0.0)."""
    t = i * 0.002
    first = (1_000_000_000 + i * 2_000_000, 0.5 * math.sin(t), -0.5 * math.sin(t), 0.1, -0.1,
             0.3, 0.01, 0.2, -0.2, 5.0, -5.0, None, None, mode, 0.35, 0, i // 1000, 75.0)
    return first + (0.0,) * (len(FIELDS) - len(first))


def files(d) -> list[str]:
    return sorted(os.path.join(d, n) for n in os.listdir(d) if n.endswith(".msgpack"))


def test_round_trip_header_and_values(tmp_path):
    w = TelemetryWriter(tmp_path, META, flush_interval_s=0.01).start()
    for i in range(2000):
        w.record(rec(i))
    w.close()
    [path] = files(tmp_path)
    log = read_log(path)
    assert log.header["meta"] == META
    assert tuple(log.header["fields"]) == FIELDS
    assert len(log.records) == 2000 and log.dropped == 0 and log.clean_end
    r = log.records[1234]
    assert r[INDEX["time_ns"]] == rec(1234)[0]
    assert r[INDEX["theta_l"]] == pytest.approx(rec(1234)[1], abs=1e-6)  # float32 on disk
    assert r[INDEX["mode"]] == "wop" and r[INDEX["tau_meas_l"]] is None
    cols = log.columns()
    assert cols["tau_cmd_l"].shape == (2000,) and cols["time_ns"].dtype.kind == "i"
    assert w.stats()["records_written"] == 2000 and w.stats()["dropped_total"] == 0


def test_rotation_each_file_has_header(tmp_path):
    w = TelemetryWriter(tmp_path, META, max_file_bytes=20_000, flush_interval_s=0.01).start()
    for i in range(3000):
        w.record(rec(i))
        if i % 200 == 0:
            time.sleep(0.005)
    w.close()
    paths = files(tmp_path)
    assert len(paths) >= 5
    for p in paths:
        first = next(iter(msgpack.Unpacker(open(p, "rb"), raw=False)))
        assert first["type"] == "header" and first["meta"] == META
    log = read_logs(paths)
    assert [r[0] for r in log.records] == [rec(i)[0] for i in range(3000)]


def test_retention_bounds_total_bytes(tmp_path):
    w = TelemetryWriter(tmp_path, META, max_file_bytes=8_000, max_total_bytes=30_000,
                        flush_interval_s=0.005).start()
    for i in range(4000):
        w.record(rec(i))
        if i % 100 == 0:
            time.sleep(0.002)
    w.close()
    assert sum(os.path.getsize(p) for p in files(tmp_path)) <= 30_000 + 8_000 + 2_000


def test_truncated_mid_record_decodes_to_the_cut(tmp_path):
    w = TelemetryWriter(tmp_path, META).start()
    for i in range(500):
        w.record(rec(i))
    w.close()
    [path] = files(tmp_path)
    data = open(path, "rb").read()
    cut = tmp_path / "cut.msgpack"
    # Cut 37 bytes into record #300: records 0..299 must survive, the rest is reported.
    offsets = []
    u = msgpack.Unpacker(raw=False)
    u.feed(data)
    for _ in u:
        offsets.append(u.tell())
    cut.write_bytes(data[: offsets[300] + 37])  # offsets[0] ends the header
    log = read_log(cut)
    assert len(log.records) == 300
    assert log.records[-1][0] == rec(299)[0]
    assert log.truncated_bytes == 37 and not log.clean_end and not log.errors
    # Garbage in the middle stops decoding there, reported, not raised.
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(data[: offsets[100]] + b"\xc1" * 10 + data[offsets[100]:])
    log = read_log(bad)
    assert len(log.records) == 100 and log.errors and "undecodable" in log.errors[0]


def test_buffer_full_drops_are_counted_and_marked(tmp_path):
    w = TelemetryWriter(tmp_path, META, buffer_records=100, flush_interval_s=10.0)
    os.makedirs(tmp_path, exist_ok=True)
    w._ensure_file()  # no thread yet: the buffer cannot drain
    for i in range(250):
        w.record(rec(i))
    assert w.stats()["dropped_buffer_full"] == 150 and w.dropped == 150
    w.start()
    w.close()
    log = read_log(files(tmp_path)[0])
    assert len(log.records) == 100
    assert log.dropped == 150
    assert [m["reason"] for m in log.markers] == ["buffer_full"]
    assert len(log.records) + log.dropped == 250  # every tick accounted for


class FlakyDisk:
    """os.write that fails with ENOSPC (after a partial write) while ``full`` is set."""

    def __init__(self) -> None:
        self.full = False
        self.calls = 0

    def __call__(self, fd: int, data) -> int:
        self.calls += 1
        if self.full:
            if len(data) > 10 and self.calls % 2:
                os.write(fd, bytes(data[:7]))  # a short write first, as a nearly full disk does
                raise OSError(errno.ENOSPC, "No space left on device")
            raise OSError(errno.ENOSPC, "No space left on device")
        return os.write(fd, data)


def test_enospc_injected_counts_marks_and_recovers(tmp_path):
    disk = FlakyDisk()
    w = TelemetryWriter(tmp_path, META, write=disk, flush_interval_s=0.005, retry_s=0.02).start()
    total = 0
    for phase_full, n in ((False, 300), (True, 400), (False, 300)):
        disk.full = phase_full
        for _ in range(n):
            t0 = time.perf_counter()
            w.record(rec(total))
            assert time.perf_counter() - t0 < 0.05  # the tick side never stalls
            total += 1
            if total % 25 == 0:
                time.sleep(0.003)
        time.sleep(0.05)
    w.close()
    st = w.stats()
    # the disk recovered: the error clears, the count of what was lost stays (issue 10)
    assert st["dropped_write_error"] > 0 and st["last_error"] is None
    log = read_log(files(tmp_path)[0])
    assert not log.errors and log.truncated_bytes == 0  # partial writes were cut back
    assert any(m["reason"] == "write_error" and m["error"] == "ENOSPC" for m in log.markers)
    assert len(log.records) + log.dropped == total == st["records_written"] + st["dropped_total"]
    times = [r[0] for r in log.records]
    assert times == sorted(times) and times[-1] == rec(total - 1)[0]  # recovered after


@pytest.fixture
def tiny_tmpfs():
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    d = tempfile.mkdtemp(prefix="movexd-tmpfs-")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", d],
                       capture_output=True, text=True)
    if r.returncode != 0:
        os.rmdir(d)
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    yield d
    subprocess.run(["umount", d], check=False)
    shutil.rmtree(d, ignore_errors=True)


def test_real_disk_full_tmpfs(tiny_tmpfs):
    """A 64 KiB tmpfs fills up: drops are counted, the file stays decodable, ticks go on."""
    w = TelemetryWriter(tiny_tmpfs, META, flush_interval_s=0.005, retry_s=0.05).start()
    worst = 0.0
    n = 3000
    for i in range(n):
        t0 = time.perf_counter()
        w.record(rec(i))
        worst = max(worst, time.perf_counter() - t0)
        if i % 50 == 0:
            time.sleep(0.002)
    w.close()
    st = w.stats()
    # last_error is None whenever the latest write fitted (a nearly full disk flaps)
    assert st["dropped_write_error"] > 0 and st["write_errors"] > 0
    assert st["records_written"] + st["dropped_total"] == n
    log = read_log(files(tiny_tmpfs)[0])
    assert not log.errors and log.truncated_bytes == 0
    assert len(log.records) == st["records_written"]
    assert worst < 0.05
