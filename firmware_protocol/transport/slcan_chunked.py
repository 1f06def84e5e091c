"""python-can's slcan driver with chunked reads (opt-in: ``CanTransport(..., slcan_chunked=True)``).

python-can 4.x's ``slcanBus._read`` takes one byte per pyserial ``read(1)`` call (a select and a
read system call per byte): on this VM that is ~270 us of CPU per 22-byte frame, so it cannot
keep up with the ~1050 frames/s the board sends at 500 Hz and a backlog builds (hundreds of ms).
This subclass overrides only ``_read``: it takes every waiting byte at once and hands complete
lines one at a time, keeping the rest for the next call. Opening, bit rate, send and the frame
parsing are python-can's own. The unmodified driver stays the default.
"""

from __future__ import annotations

import select
import time

from can.interfaces.slcan import slcanBus


def _first_terminator(buf: bytearray) -> int:
    """Index of the first CR (OK / end of frame) or BEL (error), or -1."""
    i = buf.find(b"\r")
    j = buf.find(b"\a")
    if i < 0:
        return j
    return i if j < 0 or i < j else j


class ChunkedSlcanBus(slcanBus):  # type: ignore[misc]
    def _read(self, timeout: float | None) -> str | None:
        buf = self._buffer
        deadline = None if timeout is None else time.monotonic() + timeout
        port = self.serialPortOrig
        while True:
            i = _first_terminator(buf)
            if i >= 0:
                line = bytes(buf[:i + 1]).decode(errors="replace")
                del buf[:i + 1]
                return line
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            try:
                fd = port.fileno()
            except Exception:  # noqa: BLE001 - not a file descriptor port: poll pyserial
                fd = None
            if fd is not None:
                ready, _, _ = select.select([fd], [], [], wait)
                if ready:
                    buf += port.read(max(1, port.in_waiting))
            else:
                chunk = port.read(max(1, port.in_waiting))
                buf += chunk
            if deadline is not None and time.monotonic() >= deadline:
                if _first_terminator(buf) < 0:
                    return None
