"""The telemetry writer: a bounded buffer the tick appends to, drained by a writer thread.

Tick side: :meth:`TelemetryWriter.record` is one length check and one ``deque.append`` (no
encoding, no I/O, no lock); measured well under a microsecond (bench/telemetry_bench.py).

Writer side: a thread wakes every ``flush_interval_s``, encodes what is buffered in chunks of
at most ``chunk_records`` (each chunk is one short C call under the GIL; ``time.sleep(0)``
between chunks hands the GIL back at once, so the tick thread waits at most one chunk, not the
interpreter's 5 ms switch interval) and writes with ``os.write`` (which releases the GIL).

Nothing is lost silently. A full buffer drops the new record and counts it
(``dropped_buffer_full``); a failed write (ENOSPC, EIO, ...) truncates the file back to its last
whole record, drops that batch and counts it (``dropped_write_error``), and backs off
``retry_s`` before trying again. The counts are in :meth:`stats` (for status), logged (at most
once a second) and written into the file as ``{"type": "dropped", ...}`` marker records as soon
as a write succeeds again.

File layout (msgpack stream): a header map ``{"type": "header", "format", "format_version",
"fields", "file_index", "created_unix_s", "created_monotonic_ns", "meta": {...}}``, then one
array per tick in ``FIELDS`` order, interleaved with marker maps, and ``{"type": "end", ...}``
on a clean close. Files rotate once they pass ``max_file_bytes``.
"""

from __future__ import annotations

import collections
import errno as errno_mod
import os
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import msgpack

from movexd.logging import get_logger
from movexd.telemetry.record import FIELDS, FORMAT, FORMAT_VERSION

__all__ = ["TelemetryWriter"]


class TelemetryWriter:
    def __init__(self, directory: str | os.PathLike[str], header: Mapping[str, Any] | None = None,
                 *, max_file_bytes: int = 64 * 1024 * 1024,
                 max_total_bytes: int | None = None,
                 buffer_records: int = 5000,
                 flush_interval_s: float = 0.02,
                 chunk_records: int = 16,
                 fsync_interval_s: float = 2.0,
                 retry_s: float = 1.0,
                 single_float: bool = True,
                 prefix: str = "movexd",
                 write: Callable[[int, bytes], int] = os.write,
                 log_interval_s: float = 1.0) -> None:
        if buffer_records < 1 or max_file_bytes < 1024 or chunk_records < 1:
            raise ValueError("buffer_records >= 1, max_file_bytes >= 1024, chunk_records >= 1")
        self.directory = os.fspath(directory)
        self.meta = dict(header or {})
        self.max_file_bytes = max_file_bytes
        self.max_total_bytes = max_total_bytes
        self.flush_interval_s = flush_interval_s
        self.chunk_records = chunk_records
        self.fsync_interval_s = fsync_interval_s
        self.retry_s = retry_s
        self.prefix = prefix
        self.log_interval_s = log_interval_s
        self._write = write
        self._packer = msgpack.Packer(use_bin_type=True, use_single_float=single_float,
                                      autoreset=True)
        self._buf: collections.deque[tuple[Any, ...]] = collections.deque()
        self._cap = buffer_records
        self._append = self._buf.append
        # Tick-side counter: only record() writes it; the writer thread only reads it.
        self._dropped_full = 0
        self._full_marked = 0          # buffer-full drops already written as a marker
        self._write_dropped = 0
        self._write_unmarked = 0       # write-error drops not yet written as a marker
        self._last_errno: str | None = None
        self.last_error: str | None = None
        self.records_written = 0
        self.bytes_written = 0
        self.files_opened = 0
        self.current_file: str | None = None
        self._fd: int | None = None
        self._file_bytes = 0
        self._header_ok = False
        self._backoff_until = 0.0
        self._last_fsync = time.monotonic()
        self._last_log = 0.0
        self._logged_dropped = 0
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

    # -- lifecycle ---------------------------------------------------------------------
    def start(self) -> TelemetryWriter:
        os.makedirs(self.directory, exist_ok=True)
        self._ensure_file()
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
                "files_opened": self.files_opened, "records_written": self.records_written,
                "bytes_written": self.bytes_written, "buffered": len(self._buf),
                "buffer_capacity": self._cap, "dropped_total": self.dropped,
                "dropped_buffer_full": self._dropped_full,
                "dropped_write_error": self._write_dropped, "last_error": self.last_error}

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
        buf, pack, n_chunk = self._buf, self._packer.pack, self.chunk_records
        while buf:
            n = min(len(buf), n_chunk)
            if time.monotonic() < self._backoff_until:
                # Disk known to be failing: count without encoding, retry later.
                for _ in range(n):
                    buf.popleft()
                self._count_write_drop(n)
                continue
            parts = [pack(buf.popleft()) for _ in range(n)]
            self._write_batch(parts, n)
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

    def _markers(self) -> tuple[list[bytes], int, int]:
        """Pending marker records, and the counts they cover."""
        out = []
        full_now = self._dropped_full
        full_new = full_now - self._full_marked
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
        return out, full_now, write_new

    def _write_markers_only(self) -> None:
        if self._dropped_full != self._full_marked or self._write_unmarked:
            if time.monotonic() >= self._backoff_until:
                self._write_batch([], 0)

    def _write_batch(self, parts: list[bytes], n: int) -> None:
        if not self._ensure_file():
            self._count_write_drop(n)
            return
        markers, full_now, write_new = self._markers()
        data = b"".join(markers + parts)
        if not data:
            return
        if not self._write_all(data):
            self._count_write_drop(n)
            return
        self._full_marked = full_now
        self._write_unmarked -= write_new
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
        return True

    def _fail(self, exc: OSError) -> None:
        name = errno_mod.errorcode.get(exc.errno or 0, str(exc.errno))
        self._last_errno = name
        self.last_error = f"{name}: {exc.strerror or exc}"
        self._backoff_until = time.monotonic() + self.retry_s

    # -- files -------------------------------------------------------------------------
    def _ensure_file(self) -> bool:
        if self._fd is None:
            if time.monotonic() < self._backoff_until:
                return False
            name = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
            path = os.path.join(self.directory,
                                f"{self.prefix}-{name}-{self.files_opened:04d}.msgpack")
            try:
                # a new file only: never one planted there, never through a symbolic link
                self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW
                                   | os.O_CLOEXEC, 0o640)
            except OSError as exc:
                self._fail(exc)
                return False
            self.current_file = path
            self.files_opened += 1
            self._file_bytes = 0
            self._header_ok = False
        if not self._header_ok:
            header = {"type": "header", "format": FORMAT, "format_version": FORMAT_VERSION,
                      "fields": list(FIELDS), "file_index": self.files_opened - 1,
                      "created_unix_s": time.time(), "created_monotonic_ns": time.monotonic_ns(),
                      "meta": self.meta}
            try:
                data = self._packer.pack(header)
            except Exception as exc:  # an unencodable meta must not stop recording
                data = self._packer.pack({**header, "meta": {"unencodable": repr(exc)}})
            if not self._write_all(data):
                return False
            self._header_ok = True
        return True

    def _rotate(self) -> None:
        self._close_file(final=False)
        self._enforce_retention()

    def _close_file(self, final: bool) -> None:
        if self._fd is None:
            return
        if self._header_ok:
            markers, full_now, write_new = self._markers()
            end = self._packer.pack({"type": "end", "records_written": self.records_written,
                                     "dropped_total": self.dropped, "final": final,
                                     "time_ns": time.monotonic_ns()})
            if self._write_all(b"".join(markers) + end):
                self._full_marked = full_now
                self._write_unmarked -= write_new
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
        if self.max_total_bytes is None:
            return
        try:
            names = sorted(n for n in os.listdir(self.directory)
                           if n.startswith(self.prefix + "-") and n.endswith(".msgpack"))
            sizes = {n: os.path.getsize(os.path.join(self.directory, n)) for n in names}
        except OSError:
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
                total -= sizes[n]
                self._log.info("telemetry_file_removed", path=path, reason="max_total_bytes")
            except OSError:
                pass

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
