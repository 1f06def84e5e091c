"""UART backend: the same CAN-layout frames in P1's UART framing, over a serial port or a pty.

``UartTransport.open(port, baudrate)`` opens a serial device with pyserial (a pty slave works
too); ``UartTransport(fd)`` wraps a raw file descriptor, e.g. the master end of a pty pair made by
``open_pty_pair()``. I/O is select + os.read/os.write on the descriptor (pyserial keeps no user
space buffer on POSIX), non-blocking: a write that cannot complete within ``send_timeout_s`` is
dropped and counted rather than stalling the caller (the stream is "latest wins").

Two ways to receive: ``receive(timeout_s)`` (blocking, a Received per frame) or, for a caller
that owns the fd in its own selector, ``read_available(sink)``: one non-blocking read, every
complete frame handed to ``sink`` in place (see ``framing.FrameParser.scan``); the parser has
checked each frame's CRC-16 and CAN crc8 (``crc8_verified``).
"""

from __future__ import annotations

import errno
import os
import select
import threading
import time
import tty
from collections import deque
from collections.abc import Iterable
from typing import Any

from .. import framing
from .base import FdReceiver, Received, TransportClosed, TransportError, read_nonblocking


def open_pty_pair() -> tuple[int, int, str]:
    """A pty pair in raw mode: (master_fd, slave_fd, slave_path). Master is non-blocking.

    Raw mode at once matters: a fresh pty echoes, so without it our own output would come back
    to us as input before the peer has opened (and configured) the slave.
    """
    master, slave = os.openpty()
    tty.setraw(slave)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


class UartTransport(FdReceiver):
    """Frames over a byte stream (serial port or pty), with CRC-16 framing and resync."""

    crc8_verified = True  # the frame parser rejects 8-byte frames with a wrong CAN crc8
    READ_SIZE = 4096

    def __init__(self, fd: int, *, name: str = "uart", owner: Any = None,
                 send_timeout_s: float = 0.002) -> None:
        self.fd = fd
        self.name = name
        self._owner = owner  # keeps a pyserial object (or extra fds) alive with us
        self._send_timeout = send_timeout_s
        self._parser = framing.FrameParser()
        self._pending: deque[Received] = deque()
        self._seq = 0
        self._lock = threading.Lock()
        self._closed = False
        self._stats = {"frames_tx": 0, "tx_dropped": 0}
        self._bytes_rx = 0
        os.set_blocking(fd, False)

    @classmethod
    def open(cls, port: str, baudrate: int = 1_000_000, **kw: Any) -> UartTransport:
        import serial  # pyserial; imported here so CAN-only users do not need it

        try:
            ser = serial.Serial(port, baudrate=baudrate, timeout=0, exclusive=True)
        except (serial.SerialException, ValueError, OSError) as e:
            raise TransportError(f"cannot open UART {port!r} at {baudrate} baud: {e}") from e
        ser.reset_input_buffer()  # frames queued before we opened are stale
        return cls(ser.fileno(), name=f"uart:{port}@{baudrate}", owner=ser, **kw)

    def send(self, can_id: int, data: bytes) -> None:
        self.send_many(((can_id, data),))

    def send_many(self, frames: Iterable[tuple[int, bytes]]) -> None:
        """Frames in one write (a board sending the two halves of a pair back to back: the
        reader then finds both in one read)."""
        if self._closed:
            raise TransportClosed(f"{self.name}: closed")
        with self._lock:
            parts = []
            for can_id, data in frames:
                parts.append(framing.encode_frame(self._seq, can_id, data))
                self._seq = (self._seq + 1) & 0xFF
            frame = parts[0] if len(parts) == 1 else b"".join(parts)
            count = len(parts)
            view = memoryview(frame)
            while view:
                try:
                    view = view[os.write(self.fd, view):]
                except BlockingIOError:
                    # Nothing written: drop the frame, the next one supersedes it. Partly
                    # written: wait a little to finish it (else the peer resyncs, losing it).
                    if len(view) == len(frame) or not select.select(
                            [], [self.fd], [], self._send_timeout)[1]:
                        self._stats["tx_dropped"] += count
                        return
                except OSError as e:
                    raise TransportClosed(f"{self.name}: write failed: {e}") from e
        self._stats["frames_tx"] += count

    def read_available(self, sink: framing.FrameSink) -> int:
        """Non-blocking: read what the fd holds and hand every complete frame to
        ``sink(can_id, buf, off, length, rx_ns)`` (rx_ns: monotonic ns after the read that
        completed it). Returns the frames delivered; raises TransportClosed."""
        n = 0
        while self._pending:  # frames a receive() call already took off the line
            can_id, data, rx_ns = self._pending.popleft()
            sink(can_id, data, 0, len(data), rx_ns)  # type: ignore[arg-type]
            n += 1
        while True:
            chunk = self._read_chunk()
            if chunk is None:
                return n
            n += self._parser.scan(chunk, sink, time.monotonic_ns())
            if len(chunk) < self.READ_SIZE:
                return n

    def _read_chunk(self) -> bytes | None:
        try:
            chunk = read_nonblocking(self.fd, self.READ_SIZE)
        except EOFError:
            raise TransportClosed(f"{self.name}: end of stream") from None
        except (OSError, ValueError) as e:
            if isinstance(e, OSError) and e.errno == errno.EIO:  # pty: the other side closed
                raise TransportClosed(f"{self.name}: peer hung up") from e
            raise TransportClosed(f"{self.name}: read failed: {e}") from e
        if chunk is not None:
            self._bytes_rx += len(chunk)
        return chunk

    def _read_available(self) -> None:
        chunk = self._read_chunk()
        if chunk is not None:
            self._parser.scan(chunk, self._queue, time.monotonic_ns())

    def _queue(self, can_id: int, buf: bytearray, off: int, n: int, rx_ns: int) -> None:
        self._pending.append(Received(can_id, bytes(buf[off:off + n]), rx_ns))

    def fileno(self) -> int | None:
        return self.fd

    @property
    def stats(self) -> dict[str, int]:
        s = dict(self._stats)
        s["frames_rx"] = self._parser.frames
        s["bytes_rx"] = self._bytes_rx
        for k, v in self._parser.stats.items():
            s["parser_" + k] = v
        s["bad_frames"] = (self._parser.crc_errors + self._parser.crc8_errors
                           + self._parser.bad_lengths + self._parser.bad_ids)
        return s

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._owner is not None and hasattr(self._owner, "close"):
            self._owner.close()
        else:
            try:
                os.close(self.fd)
            except OSError:
                pass
