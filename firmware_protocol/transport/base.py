"""The transport interface shared by the CAN and UART backends."""

from __future__ import annotations

import os
import select
import time
from collections import deque
from typing import NamedTuple, Protocol


class Received(NamedTuple):
    can_id: int
    data: bytes
    rx_ns: int  # time.monotonic_ns() when the frame was taken off the link


class TransportError(RuntimeError):
    """A link could not be opened or used (the message names the link and the cause)."""


class TransportClosed(TransportError):
    """The link is gone (closed locally, or the peer hung up)."""


class Transport(Protocol):
    name: str

    def send(self, can_id: int, data: bytes) -> None: ...

    def receive(self, timeout_s: float | None = None) -> Received | None: ...

    def fileno(self) -> int | None: ...

    @property
    def stats(self) -> dict[str, int]: ...

    def close(self) -> None: ...


def read_nonblocking(fd: int, size: int) -> bytes | None:
    """What fd holds now, or None when it has nothing; never waits.

    A tty set up with VMIN=0 (pyserial's timeout=0) reads b"" when it has nothing, non-blocking
    or not, so b"" alone is not the end: "readable, yet nothing to read" is (EOFError). Other
    failures raise OSError (EIO: a pty's other side closed; ValueError: fd closed here).
    """
    try:
        chunk = os.read(fd, size)
    except BlockingIOError:
        return None
    if chunk:
        return chunk
    if not select.select([fd], [], [], 0)[0]:
        return None
    try:
        chunk = os.read(fd, size)
    except BlockingIOError:
        return None
    if not chunk:
        raise EOFError("end of stream")
    return chunk


class FdReceiver:
    """receive() for transports over a byte-stream file descriptor.

    Subclasses set ``fd``, ``name``, ``_pending`` (a deque of Received), ``_closed`` and
    implement ``_read_available()``: read what the fd has and append complete frames.
    """

    fd: int
    name: str
    _pending: deque[Received]
    _closed: bool

    def _read_available(self) -> None:
        raise NotImplementedError

    def receive(self, timeout_s: float | None = None) -> Received | None:
        if self._pending:
            return self._pending.popleft()
        if self._closed:
            raise TransportClosed(f"{self.name}: closed")
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                ready, _, _ = select.select([self.fd], [], [], wait)
            except (OSError, ValueError) as e:
                raise TransportClosed(f"{self.name}: {e}") from e
            if ready:
                self._read_available()
                if self._pending:
                    return self._pending.popleft()
            if deadline is not None and time.monotonic() >= deadline:
                return None
