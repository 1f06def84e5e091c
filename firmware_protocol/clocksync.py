"""The board's clock seen from the host: TIME_SYNC (mcu_time_us, receive time) -> a line.

Klipper's host keeps a regression of MCU clock against host time and trusts the samples that
travelled fastest; this does the same with what our protocol has, unsolicited TIME_SYNC frames
(10 Hz). A frame's receive time is its send time plus a delay that is never below the link's
minimum and is often far above it (a busy host, a VM stall), so the fit follows the *lower
envelope* of the points, not their mean:

- per block of ``block`` syncs, keep the point with the smallest residual against the nominal
  rate (1000 host ns per board us);
- the slope is the least-squares line through the last ``blocks`` block minima (so a drift of
  tens of ppm is measured within seconds and a delayed frame never pulls it);
- the offset is the smallest residual against that slope over the same minima.

``host_ns(mcu_us)`` is then the host time at which a frame sent at board time mcu_us arrives
with the minimum delay: the event's host time plus a constant (about one frame's transmission
time). Board-clocked, TIME_SYNC dates a sample (its ``sample_counter``), so every later sample
k has board time ``mcu_us + ((k - counter) mod 256) * period_us`` (``sample_host_ns``).

Pure: values in, values out, no clock of its own.
"""

from __future__ import annotations

from collections import deque

_U32 = 1 << 32
_NOMINAL = 1000  # host ns per board us


class ClockSync:
    def __init__(self, block: int = 8, blocks: int = 8) -> None:
        if block < 1 or blocks < 2:
            raise ValueError("ClockSync needs block >= 1 and blocks >= 2")
        self._block = block
        self._minima: deque[tuple[int, int]] = deque(maxlen=blocks)  # (mcu_us, residual ns)
        self.reset()

    def reset(self) -> None:
        """Forget everything (the board rebooted: its clock restarted)."""
        self._minima.clear()
        self._wraps = 0
        self._last_us: int | None = None
        self._cur: tuple[int, int] | None = None  # best point of the block being filled
        self._in_block = 0
        self._slope = float(_NOMINAL)  # host ns per board us
        self._offset: float | None = None
        self._sync: tuple[int, int] | None = None  # (unwrapped mcu_us, sample counter)
        self.updates = 0

    def update(self, mcu_us: int, rx_ns: int, sample_counter: int | None = None) -> None:
        """One TIME_SYNC: its mcu_time_us (u32), its receive time, and (board-clocked) the
        sample it dates."""
        last = self._last_us
        if last is not None and mcu_us < last and last - mcu_us > _U32 // 2:
            self._wraps += 1
        self._last_us = mcu_us
        x = self._wraps * _U32 + mcu_us
        r = rx_ns - _NOMINAL * x
        cur = self._cur
        if cur is None or r < cur[1]:
            self._cur = cur = (x, r)
        self._in_block += 1
        if self._in_block >= self._block:
            self._minima.append(cur)
            self._cur = None
            self._in_block = 0
            self._fit()
        if self._offset is None or rx_ns - self._slope * x < self._offset:
            # until the next fit, a faster frame than any seen tightens the envelope at once
            self._offset = rx_ns - self._slope * x
        if sample_counter is not None:
            self._sync = (x, sample_counter)
        self.updates += 1

    def _fit(self) -> None:
        pts = self._minima
        n = len(pts)
        if n >= 2:
            mx = sum(p[0] for p in pts) / n
            mr = sum(p[1] for p in pts) / n
            sxx = sum((p[0] - mx) ** 2 for p in pts)
            if sxx > 0:
                self._slope = _NOMINAL + sum((p[0] - mx) * (p[1] - mr) for p in pts) / sxx
        slope = self._slope
        self._offset = min(p[1] + _NOMINAL * p[0] - slope * p[0] for p in pts)

    @property
    def synced(self) -> bool:
        return self._offset is not None

    @property
    def drift_ppm(self) -> float | None:
        """Board clock rate against the host's, in ppm (+ = board fast); None before two
        blocks of syncs."""
        if len(self._minima) < 2:
            return None
        return (_NOMINAL / self._slope - 1.0) * 1e6

    def host_ns(self, mcu_us: int) -> int | None:
        """Host monotonic ns for an unwrapped board time (see the module docstring)."""
        if self._offset is None:
            return None
        return round(self._offset + self._slope * mcu_us)

    def sample_host_ns(self, counter: int, period_us: int) -> int | None:
        """Host ns of board-clocked sample ``counter`` (at most 255 samples after the last
        TIME_SYNC that dated one); None before such a sync."""
        sync = self._sync
        if sync is None or self._offset is None:
            return None
        x = sync[0] + ((counter - sync[1]) & 0xFF) * period_us
        return round(self._offset + self._slope * x)
