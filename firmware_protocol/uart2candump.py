"""Unwrap a raw UART capture into candump log lines, so DBC tools (cantools, SavvyCAN) read it.

A raw capture has no timestamps: line i is stamped ``start_s + i * period_s``.
"""

from __future__ import annotations

from typing import Any

from .framing import FrameParser


def uart_to_candump(raw: bytes, *, channel: str = "uart0", start_s: float = 0.0,
                    period_s: float = 0.002,
                    verify_can_crc8: bool = True) -> tuple[list[str], dict[str, Any]]:
    """Return (candump -l lines "(ts) channel ID#DATA", parser stats)."""
    if not channel.isalnum():
        raise ValueError(f"channel {channel!r} must be alphanumeric (candump log syntax)")
    parser = FrameParser(verify_can_crc8=verify_can_crc8)
    frames = parser.feed(raw) + parser.idle()
    lines = [f"({start_s + i * period_s:.6f}) {channel} {can_id:03X}#{data.hex().upper()}"
             for i, (_seq, can_id, data) in enumerate(frames)]
    return lines, parser.stats
