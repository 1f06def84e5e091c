"""The telemetry writer: a bounded buffer the tick appends to, drained by a writer thread.

Tick side: :meth:`TelemetryWriter.record` is one length check and one ``deque.append`` (no
encoding, no I/O, no lock); measured well under a microsecond (bench/telemetry_bench.py).

Writer side: a thread wakes every ``flush_interval_s``, encodes what is buffered in chunks of
at most ``chunk_records`` (each chunk is one short C call under the GIL; ``time.sleep(0)``
between chunks hands the GIL back at once, so the tick thread waits at most one chunk, not the
interpreter's 5 ms switch interval) and writes with ``os.write`` (which releases the GIL).

Other threads add map records through :meth:`event` (operator commands, from the asyncio
thread), :meth:`fault` (the tick, on a trip) and :meth:`sync_edge` (the sync pulse): each is a
bounded ``deque.append`` that never blocks; a record that finds the queue full is dropped and
counted (``dropped_side``). Queued map records survive a failed write and go out with the next
one that succeeds.

Time: the header holds a (monotonic, UTC) pair as int64 ns; the writer thread reads a pair on
every wake and writes one at least every ``clock_interval_s`` and at once when the UTC offset
moved by more than ``clock_step_ns`` (a clock step: the previous reading is written first, so
the step lies between two pairs one wake apart). See :mod:`movexd.telemetry.timebase`.

Nothing is lost silently. A full buffer drops the new record and counts it
(``dropped_buffer_full``); a failed write (ENOSPC, EIO, ...) truncates the file back to its last
whole record, drops that batch and counts it (``dropped_write_error``), and backs off
``retry_s`` before trying again. The counts are in :meth:`stats` (for status), logged (at most
once a second) and written into the file as ``{"type": "dropped", ...}`` marker records as soon
as a write succeeds again; ``last_error`` clears then (the counts stay).

Taps (e.g. the LSL outlet) see every chunk of tick records and every map record on the writer
thread, before encoding; a tap that raises is logged and detached, recording goes on.

File layout: see :mod:`movexd.telemetry.record`. Files rotate once they pass
``max_file_bytes``; with ``max_total_bytes`` the oldest files of the directory are removed
(never the one being written) at start and after each rotation.
"""

from __future__ import annotations

import collections
import errno as errno_mod
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol

import msgpack

from movexd.logging import get_logger
from movexd.telemetry.record import (
    FIELDS,
    FORMAT,
    FORMAT_VERSION,
    REC_CLOCK,
    REC_EVENT,
    REC_FAULT,
    REC_INPUT,
    REC_SYNC,
    RESULTS,
)

__all__ = ["TelemetryWriter", "TelemetryTap", "read_clock_pair"]


class TelemetryTap(Protocol):
    """Something fed from the writer thread (an LSL outlet, ...). Must not block."""

    def records(self, chunk: Sequence[tuple[Any, ...]]) -> None: ...

    def side(self, item: Mapping[str, Any]) -> None: ...


def read_clock_pair(mono: Callable[[], int] = time.monotonic_ns,
                    utc: Callable[[], int] = time.time_ns, tries: int = 3
                    ) -> tuple[int, int, int]:
    """(monotonic ns, UTC ns, spread ns): UTC read between two monotonic reads, whose
    midpoint is taken; the tightest of ``tries`` readings (a preemption widens one)."""
    best: tuple[int, int, int] | None = None
    for _ in range(tries):
        m0 = mono()
        u = utc()
        m1 = mono()
        if best is None or m1 - m0 < best[2]:
            best = ((m0 + m1) // 2, u, m1 - m0)
    assert best is not None
    return best


class TelemetryWriter:
    def __init__(self, directory: str | os.PathLike[str], header: Mapping[str, Any] | None = None,
                 *, max_file_bytes: int = 64 * 1024 * 1024,
                 max_total_bytes: int | None = None,
                 buffer_records: int = 5000,
                 side_records: int = 1000,
                 flush_interval_s: float = 0.02,
                 chunk_records: int = 16,
                 fsync_interval_s: float = 2.0,
                 retry_s: float = 1.0,
                 clock_interval_s: float = 1.0,
                 clock_step_ns: int = 1_000_000,
                 single_float: bool = True,
                 prefix: str = "movexd",
                 write: Callable[[int, bytes], int] = os.write,
                 clock_mono: Callable[[], int] = time.monotonic_ns,
                 clock_utc: Callable[[], int] = time.time_ns,
                 taps: Sequence[TelemetryTap] = (),
                 log_interval_s: float = 1.0) -> None:
        if buffer_records < 1 or max_file_bytes < 1024 or chunk_records < 1 or side_records < 1:
            raise ValueError("buffer_records >= 1, side_records >= 1, max_file_bytes >= 1024, "
                             "chunk_records >= 1")
        if not 0 < clock_interval_s <= 1.0:
            raise ValueError("clock_interval_s must be in (0, 1] s: a pair at least once a second")
        self.directory = os.fspath(directory)
        self.meta = dict(header or {})
        self.max_file_bytes = max_file_bytes
        self.max_total_bytes = max_total_bytes
        self.flush_interval_s = flush_interval_s
        self.chunk_records = chunk_records
        self.fsync_interval_s = fsync_interval_s
        self.retry_s = retry_s
        self.clock_interval_ns = int(clock_interval_s * 1e9)
        self.clock_step_ns = clock_step_ns
        self.prefix = prefix
        self.log_interval_s = log_interval_s
        self._write = write
        self._mono = clock_mono
        self._utc = clock_utc
        self._taps: list[TelemetryTap] = list(taps)
        self._packer = msgpack.Packer(use_bin_type=True, use_single_float=single_float,
                                      autoreset=True)
        # map records: double precision, and anything unencodable in args becomes its str()
        self._side_packer = msgpack.Packer(use_bin_type=True, autoreset=True, default=str)
        self._buf: collections.deque[tuple[Any, ...]] = collections.deque()
        self._cap = buffer_records
        self._append = self._buf.append
        self._side: collections.deque[dict[str, Any]] = collections.deque()
        self._side_cap = side_records
        self._side_lock = threading.Lock()  # only the (rare) drop path takes it
        self._side_dropped = 0
        self._side_marked = 0
        self._pending: list[bytes] = []  # encoded map records waiting for a good write
        # Tick-side counter: only record() writes it; the writer thread only reads it.
        self._dropped_full = 0
        self._full_marked = 0          # buffer-full drops already written as a marker
        self._write_dropped = 0
        self._write_unmarked = 0       # write-error drops not yet written as a marker
        self._last_errno: str | None = None
        self.last_error: str | None = None  # None again once a write succeeds
        self.write_errors = 0
        self.records_written = 0
        self.bytes_written = 0
        self.files_opened = 0
        self.files_removed = 0
        self.clock_pairs = 0
        self.clock_steps = 0
        self.current_file: str | None = None
        self._fd: int | None = None
        self._file_bytes = 0
        self._header_ok = False
        self._backoff_until = 0.0
        self._last_fsync = time.monotonic()
        self._last_log = 0.0
        self._logged_dropped = 0
        self._pair_written: tuple[int, int, int] | None = None  # last pair in the stream
        self._pair_seen: tuple[int, int, int] | None = None     # last pair read
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._log = get_logger("telemetry")

    # -- tick side ---------------------------------------------------------------------
    def record(self, rec: tuple[Any, ...]) -> None:
        """Append one tick's record (a tuple in FIELDS order). Never blocks, never raises."""
        if len(self._buf) >= self._cap:
            self._dropped_full += 1
            return
        self._append(rec)

    @property
    def dropped(self) -> int:
        return self._dropped_full + self._write_dropped

    # -- map records from any thread -----------------------------------------------------
    def _put_side(self, item: dict[str, Any]) -> bool:
        if len(self._side) >= self._side_cap:
            with self._side_lock:
                self._side_dropped += 1
            return False
        self._side.append(item)
        return True

    def _stamp(self, time_ns: int | None, utc_ns: int | None) -> tuple[int, int]:
        if time_ns is None:
            time_ns = self._mono()
            if utc_ns is None:
                utc_ns = self._utc()
        if utc_ns is None:  # a past monotonic time: map it with the current offset
            utc_ns = time_ns + (self._utc() - self._mono())
        return int(time_ns), int(utc_ns)

    def event(self, op: str, *, uid: int | None = None, args: Mapping[str, Any] | None = None,
              result: str = "ok", message: str | None = None, time_ns: int | None = None,
              utc_ns: int | None = None) -> bool:
        """Record an operator command (accepted or refused). Thread-safe, never blocks;
        False if the queue was full (counted in ``dropped_side``)."""
        if result not in RESULTS:
            raise ValueError(f"result {result!r} is not one of {', '.join(RESULTS)}")
        t, u = self._stamp(time_ns, utc_ns)
        return self._put_side({"type": REC_EVENT, "time_ns": t, "utc_ns": u,
                               "uid": None if uid is None else int(uid), "op": str(op),
                               "args": dict(args or {}), "result": result,
                               "message": message})

    def fault(self, kind: str, detail: str, *, time_ns: int | None = None,
              values: Mapping[str, Any] | None = None) -> bool:
        """Record a latched fault (from the tick thread: one append, no I/O)."""
        t, u = self._stamp(time_ns, None)
        return self._put_side({"type": REC_FAULT, "time_ns": t, "utc_ns": u, "kind": str(kind),
                               "detail": str(detail), "values": dict(values or {})})

    def step_input(self, what: str, *, time_ns: int, **data: Any) -> bool:
        """Record something the control cycle applied beside the sensors (a request, a fault
        found outside the step), stamped with that cycle's time: what ``movex-log replay``
        needs to decide as the daemon did."""
        t, u = self._stamp(time_ns, None)
        return self._put_side({"type": REC_INPUT, "time_ns": t, "utc_ns": u, "what": str(what),
                               **data})

    def sync_edge(self, level: int, *, time_ns: int, utc_ns: int, seq: int,
                  line: str | None = None) -> bool:
        """Record one edge of the sync pulse, with the times read around setting the line."""
        return self._put_side({"type": REC_SYNC, "time_ns": int(time_ns), "utc_ns": int(utc_ns),
                               "level": int(level), "seq": int(seq), "line": line})

    def add_tap(self, tap: TelemetryTap) -> None:
        """Feed ``tap`` from the writer thread from now on (set up before start())."""
        self._taps.append(tap)

    # -- lifecycle ---------------------------------------------------------------------
    def start(self) -> TelemetryWriter:
        os.makedirs(self.directory, exist_ok=True)
        self._ensure_file()
        self._enforce_retention()
        self._thread = threading.Thread(target=self._run, name="movexd-telemetry", daemon=True)
        self._thread.start()
        return self

    def close(self, timeout_s: float = 5.0) -> None:
        """Drain what is buffered, write the end record, close the file."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        else:
            self._drain()
        self._close_file(final=True)

    def __enter__(self) -> TelemetryWriter:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def flush(self) -> None:
        """Ask the writer thread to drain now (tests, shutdown)."""
        self._wake.set()

    def stats(self) -> dict[str, Any]:
        return {"directory": self.directory, "file": self.current_file,
                "files_opened": self.files_opened, "files_removed": self.files_removed,
                "records_written": self.records_written,
                "bytes_written": self.bytes_written, "buffered": len(self._buf),
                "buffer_capacity": self._cap, "dropped_total": self.dropped,
                "dropped_buffer_full": self._dropped_full,
                "dropped_write_error": self._write_dropped,
                "dropped_side": self._side_dropped, "clock_pairs": self.clock_pairs,
                "clock_steps": self.clock_steps, "write_errors": self.write_errors,
                "last_error": self.last_error}

    # -- writer thread -----------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.flush_interval_s)
            self._wake.clear()
            try:
                self._drain()
            except Exception as exc:  # keep recording whatever happens
                self.last_error = repr(exc)
                self._log.error("telemetry_writer_error", error=repr(exc))
        self._drain()

    def _drain(self) -> None:
        self._clock()
        self._take_side()
        buf, pack, n_chunk = self._buf, self._packer.pack, self.chunk_records
        while buf:
            n = min(len(buf), n_chunk)
            chunk = [buf.popleft() for _ in range(n)]
            if self._taps:
                self._feed_taps(chunk)
            if time.monotonic() < self._backoff_until:
                # Disk known to be failing: count without encoding, retry later.
                self._count_write_drop(n)
                continue
            self._write_batch([pack(r) for r in chunk], n)
            time.sleep(0)  # release the GIL between chunks
        self._maybe_log()
        self._write_markers_only()
        now = time.monotonic()
        if self._fd is not None and now - self._last_fsync >= self.fsync_interval_s:
            self._last_fsync = now
            try:
                os.fsync(self._fd)
            except OSError:
                pass

    def _clock(self) -> None:
        """Read a clock pair; queue it when one is due or the UTC offset stepped."""
        pair = read_clock_pair(self._mono, self._utc)
        last = self._pair_written
        step = last is not None and abs((pair[1] - pair[0]) - (last[1] - last[0])) \
            > self.clock_step_ns
        if last is None or step or pair[0] - last[0] >= self.clock_interval_ns:
            prev = self._pair_seen
            if step and prev is not None and prev is not last:
                self._queue_pair(prev, False)  # the last reading before the step
            self._queue_pair(pair, step)
            if step:
                self.clock_steps += 1
                self._log.warning("utc_clock_step", offset_change_ms=round(
                    ((pair[1] - pair[0]) - (last[1] - last[0])) / 1e6, 3))  # type: ignore[index]
        self._pair_seen = pair

    def _queue_pair(self, pair: tuple[int, int, int], step: bool) -> None:
        item = {"type": REC_CLOCK, "mono_ns": pair[0], "utc_ns": pair[1], "spread_ns": pair[2]}
        if step:
            item["step"] = True
        self._pending.append(self._side_packer.pack(item))
        self._pair_written = pair
        self.clock_pairs += 1

    def _take_side(self) -> None:
        side = self._side
        while side:
            item = side.popleft()
            if self._taps:
                for tap in list(self._taps):
                    self._call_tap(tap, tap.side, item)
            try:
                data = self._side_packer.pack(item)
            except Exception as exc:  # e.g. a key that is not a string: keep the record's gist
                data = self._side_packer.pack({k: item[k] for k in ("type", "time_ns", "utc_ns")}
                                              | {"unencodable": repr(exc)})
            self._pending.append(data)
        # a disk that stays failing must not grow this without bound
        excess = len(self._pending) - self._side_cap
        if excess > 0:
            del self._pending[:excess]
            with self._side_lock:
                self._side_dropped += excess

    def _feed_taps(self, chunk: list[tuple[Any, ...]]) -> None:
        for tap in list(self._taps):
            self._call_tap(tap, tap.records, chunk)

    def _call_tap(self, tap: TelemetryTap, fn: Callable[[Any], None], arg: Any) -> None:
        try:
            fn(arg)
        except Exception as exc:  # a broken tap must not stop recording
            self._taps.remove(tap)
            self._log.error("telemetry_tap_failed", tap=type(tap).__name__, error=repr(exc),
                            effect="tap detached; recording goes on")

    def _markers(self) -> tuple[list[bytes], int, int, int]:
        """Pending marker records, and the counts they cover."""
        out = []
        full_now = self._dropped_full
        full_new = full_now - self._full_marked
        side_now = self._side_dropped
        side_new = side_now - self._side_marked
        t = time.monotonic_ns()
        if full_new:
            out.append(self._packer.pack({"type": "dropped", "reason": "buffer_full",
                                          "count": full_new, "time_ns": t,
                                          "dropped_total": self.dropped}))
        write_new = self._write_unmarked
        if write_new:
            out.append(self._packer.pack({"type": "dropped", "reason": "write_error",
                                          "error": self._last_errno or "unknown",
                                          "count": write_new, "time_ns": t,
                                          "dropped_total": self.dropped}))
        if side_new:
            out.append(self._packer.pack({"type": "dropped", "reason": "side_queue_full",
                                          "what": "map records", "count": side_new,
                                          "time_ns": t}))
        return out, full_now, write_new, side_now

    def _write_markers_only(self) -> None:
        if self._dropped_full != self._full_marked or self._write_unmarked or self._pending \
                or self._side_dropped != self._side_marked:
            if time.monotonic() >= self._backoff_until:
                self._write_batch([], 0)

    def _write_batch(self, parts: list[bytes], n: int) -> None:
        if not self._ensure_file():
            self._count_write_drop(n)
            return
        markers, full_now, write_new, side_now = self._markers()
        pending = self._pending
        data = b"".join(markers + pending + parts)
        if not data:
            return
        if not self._write_all(data):
            self._count_write_drop(n)
            return
        self._full_marked = full_now
        self._side_marked = side_now
        self._write_unmarked -= write_new
        del pending[:]
        self.records_written += n
        if self._file_bytes >= self.max_file_bytes:
            self._rotate()

    def _count_write_drop(self, n: int) -> None:
        self._write_dropped += n
        self._write_unmarked += n

    def _write_all(self, data: bytes) -> bool:
        """Write all of ``data`` or nothing: a short or failed write is truncated away."""
        assert self._fd is not None
        start = self._file_bytes
        view = memoryview(data)
        done = 0
        try:
            while done < len(data):
                written = self._write(self._fd, view[done:])
                if written <= 0:
                    raise OSError(errno_mod.EIO, "write returned 0")
                done += written
        except OSError as exc:
            self._fail(exc)
            try:
                os.ftruncate(self._fd, start)
                os.lseek(self._fd, start, os.SEEK_SET)
            except OSError as exc2:  # cannot restore: start a fresh file next time
                self.last_error = f"{self.last_error}; truncate failed: {exc2!r}"
                self._abandon_file()
            return False
        self._file_bytes += done
        self.bytes_written += done
        if self.last_error is not None:
            # the disk recovered: the error is history (the drop counts and markers stay)
            self._log.info("telemetry_write_recovered", previous_error=self.last_error,
                           dropped_total=self.dropped)
            self.last_error = None
        return True

    def _fail(self, exc: OSError) -> None:
        name = errno_mod.errorcode.get(exc.errno or 0, str(exc.errno))
        self._last_errno = name
        self.write_errors += 1
        self.last_error = f"{name}: {exc.strerror or exc}"
        self._backoff_until = time.monotonic() + self.retry_s

    # -- files -------------------------------------------------------------------------
    def _ensure_file(self) -> bool:
        if self._fd is None:
            if time.monotonic() < self._backoff_until:
                return False
            name = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
            # a daemon restarted within the same second finds its first name taken: next index.
            # A new file only: never one planted there, never through a symbolic link.
            for k in range(self.files_opened, self.files_opened + 100):
                path = os.path.join(self.directory, f"{self.prefix}-{name}-{k:04d}.msgpack")
                try:
                    self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL
                                       | os.O_NOFOLLOW | os.O_CLOEXEC, 0o640)
                    break
                except FileExistsError:
                    continue
                except OSError as exc:
                    self._fail(exc)
                    return False
            else:
                self._fail(OSError(errno_mod.EEXIST, f"{path} and 99 names after it exist"))
                return False
            self.current_file = path
            self.files_opened += 1
            self._file_bytes = 0
            self._header_ok = False
        if not self._header_ok:
            mono, utc, spread = pair = read_clock_pair(self._mono, self._utc)
            header = {"type": "header", "format": FORMAT, "format_version": FORMAT_VERSION,
                      "fields": list(FIELDS), "file_index": self.files_opened - 1,
                      "created_monotonic_ns": mono, "created_utc_ns": utc,
                      "clock_spread_ns": spread, "meta": self.meta}
            try:
                data = self._side_packer.pack(header)
            except Exception as exc:  # an unencodable meta must not stop recording
                data = self._side_packer.pack({**header, "meta": {"unencodable": repr(exc)}})
            if not self._write_all(data):
                return False
            self._header_ok = True
            self._pair_written = self._pair_seen = pair  # the header is this file's first pair
        return True

    def _rotate(self) -> None:
        self._close_file(final=False)
        self._ensure_file()
        self._enforce_retention()

    def _close_file(self, final: bool) -> None:
        if self._fd is None:
            return
        if self._header_ok:
            markers, full_now, write_new, side_now = self._markers()
            end = self._packer.pack({"type": "end", "records_written": self.records_written,
                                     "dropped_total": self.dropped, "final": final,
                                     "time_ns": time.monotonic_ns()})
            if self._write_all(b"".join(markers + self._pending) + end):
                self._full_marked = full_now
                self._side_marked = side_now
                self._write_unmarked -= write_new
                del self._pending[:]
        try:
            os.fsync(self._fd)
        except OSError:
            pass
        self._abandon_file()

    def _abandon_file(self) -> None:
        if self._fd is not None:
            try:
                os.close(self._fd)
            except OSError:
                pass
        self._fd = None
        self._header_ok = False

    def _enforce_retention(self) -> None:
        """Remove the oldest files (by name: the UTC time they were opened) until the
        directory's telemetry fits ``max_total_bytes``; never the file being written."""
        if self.max_total_bytes is None:
            return
        try:
            names = sorted(n for n in os.listdir(self.directory)
                           if n.startswith(self.prefix + "-") and n.endswith(".msgpack"))
            sizes = {n: os.path.getsize(os.path.join(self.directory, n)) for n in names}
        except OSError as exc:
            self._log.warning("telemetry_retention_failed", error=str(exc))
            return
        total = sum(sizes.values())
        for n in names:
            if total <= self.max_total_bytes:
                break
            path = os.path.join(self.directory, n)
            if path == self.current_file and self._fd is not None:
                continue
            try:
                os.unlink(path)
            except OSError as exc:
                self._log.warning("telemetry_file_not_removed", path=path, error=str(exc))
                continue
            total -= sizes[n]
            self.files_removed += 1
            self._log.info("telemetry_file_removed", path=path, bytes=sizes[n],
                           reason="telemetry.max_total_mb", total_bytes=total,
                           max_total_bytes=self.max_total_bytes)

    def _maybe_log(self) -> None:
        dropped = self.dropped
        if dropped == self._logged_dropped:
            return
        now = time.monotonic()
        if now - self._last_log < self.log_interval_s:
            return
        self._last_log = now
        self._log.warning("telemetry_records_dropped", new=dropped - self._logged_dropped,
                          dropped_total=dropped, buffer_full=self._dropped_full,
                          write_error=self._write_dropped, last_error=self.last_error)
        self._logged_dropped = dropped
