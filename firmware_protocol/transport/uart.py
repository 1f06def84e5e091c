"""UART backend: the same CAN-layout frames in P1's UART framing, over a serial port or a pty.

``UartTransport.open(port, baudrate)`` opens a serial device with pyserial (a pty slave works
too); ``UartTransport(fd)`` wraps a raw file descriptor, e.g. the master end of a pty pair made by
``open_pty_pair()``. I/O is select + os.read/os.write on the descriptor (pyserial keeps no user
space buffer on POSIX), non-blocking: a write that cannot complete within ``send_timeout_s`` is
dropped and counted rather than stalling the caller (the stream is "latest wins").
"""

from __future__ import annotations

import errno
import os
import select
import threading
import time
import tty
from collections import deque
from typing import Any

from .. import framing
from .base import FdReceiver, Received, TransportClosed, TransportError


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
        self._stats = {"frames_rx": 0, "frames_tx": 0, "tx_dropped": 0, "bytes_rx": 0}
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
        if self._closed:
            raise TransportClosed(f"{self.name}: closed")
        with self._lock:
            frame = framing.encode_frame(self._seq, can_id, data)
            self._seq = (self._seq + 1) & 0xFF
            view = memoryview(frame)
            while view:
                try:
                    view = view[os.write(self.fd, view):]
                except BlockingIOError:
                    # Nothing written: drop the frame, the next one supersedes it. Partly
                    # written: wait a little to finish it (else the peer resyncs, losing it).
                    if len(view) == len(frame) or not select.select(
                            [], [self.fd], [], self._send_timeout)[1]:
                        self._stats["tx_dropped"] += 1
                        return
                except OSError as e:
                    raise TransportClosed(f"{self.name}: write failed: {e}") from e
        self._stats["frames_tx"] += 1

    def _read_available(self) -> None:
        try:
            chunk = os.read(self.fd, 4096)
        except BlockingIOError:
            return
        except OSError as e:
            if e.errno == errno.EIO:  # pty: the other side closed
                raise TransportClosed(f"{self.name}: peer hung up") from e
            raise TransportClosed(f"{self.name}: read failed: {e}") from e
        if not chunk:
            raise TransportClosed(f"{self.name}: end of stream")
        rx_ns = time.monotonic_ns()
        self._stats["bytes_rx"] += len(chunk)
        for _seq, can_id, data in self._parser.feed(chunk):
            self._pending.append(Received(can_id, data, rx_ns))
            self._stats["frames_rx"] += 1

    def fileno(self) -> int | None:
        return self.fd

    @property
    def stats(self) -> dict[str, int]:
        s = dict(self._stats)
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
