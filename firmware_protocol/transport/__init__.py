"""Links to the motor board: one small interface over CAN (python-can) and UART (pyserial).

A transport moves (can_id, 8 data bytes) frames; what they mean is the codec's business.

    t.send(can_id, data)                 # never blocks the caller for long; drops are counted
    t.receive(timeout_s) -> Received | None   # rx_ns = time.monotonic_ns() at receipt
    t.fileno() -> int | None             # for select/add_reader, None when the link has none
    t.stats -> dict[str, int]            # counters: frames_rx, frames_tx, tx_dropped, bad_frames...
    t.close()

``msg.timestamp`` from python-can is wall-clock time, so every transport stamps receipt with
``time.monotonic_ns()`` itself.
"""

from __future__ import annotations

from .base import Received, Transport, TransportClosed, TransportError

__all__ = ["Received", "Transport", "TransportClosed", "TransportError"]
