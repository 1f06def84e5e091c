"""The simulated board's own clock, and what the board measures on it (pure, no I/O).

A real STM32 runs from its own crystal: against the host's CLOCK_MONOTONIC it gains or loses a
few tens of ppm. ``BoardClock`` maps host nanoseconds to board nanoseconds with a fixed drift,
so the board's sample timer slips against the host's clock as it would on the bench, and the
host's clock sync (TIME_SYNC) has something real to estimate.

``BoardStats`` is the bench's view from the board's side of the link, in board time: how long
after each sample the command for it arrived, how many samples got no command before the next
one, and the largest gap between consecutive fresh commands.
"""

from __future__ import annotations

import copy
import math
from array import array
from bisect import bisect_left
from itertools import accumulate
from typing import Any

DRIFT_PPM_LIMIT = 1000.0  # a crystal off by more than 0.1 % is broken, not drifting
_NS_PER_S = 1_000_000_000


class BoardClock:
    """board_ns = host_ns + (host_ns - ref_ns) * drift; drift given in ppm (+ = board fast)."""

    def __init__(self, ref_ns: int, drift_ppm: float = 0.0) -> None:
        if not (isinstance(drift_ppm, (int, float)) and math.isfinite(drift_ppm)
                and abs(drift_ppm) <= DRIFT_PPM_LIMIT):
            raise ValueError(f"clock drift {drift_ppm!r} ppm: allowed -{DRIFT_PPM_LIMIT:g}.."
                             f"+{DRIFT_PPM_LIMIT:g} ppm")
        self.ref_ns = ref_ns
        self.drift_ppb = round(drift_ppm * 1000)

    @property
    def drift_ppm(self) -> float:
        return self.drift_ppb / 1000

    def board_ns(self, host_ns: int) -> int:
        ppb = self.drift_ppb
        if not ppb:
            return host_ns
        return host_ns + (host_ns - self.ref_ns) * ppb // _NS_PER_S

    def host_ns(self, board_ns: int) -> int:
        """The first host time at which the board clock reads board_ns or later."""
        ppb = self.drift_ppb
        if not ppb:
            return board_ns
        d = board_ns - self.ref_ns
        h = self.ref_ns + -(-d * _NS_PER_S // (_NS_PER_S + ppb))
        while self.board_ns(h) < board_ns:  # integer rounding: at most a step or two
            h += 1
        while self.board_ns(h - 1) >= board_ns:
            h -= 1
        return h


class Histogram:
    """Non-negative durations in 1 us bins up to max_us (beyond: one overflow bin); constant
    memory however long the run."""

    def __init__(self, max_us: int = 100_000) -> None:
        self._bins = array("I", bytes(4 * (max_us + 1)))
        self._max_us = max_us
        self.n = 0
        self.max_ns = 0

    def add(self, ns: int) -> None:
        us = ns // 1000
        self._bins[us if 0 <= us < self._max_us else (self._max_us if us > 0 else 0)] += 1
        self.n += 1
        if ns > self.max_ns:
            self.max_ns = ns

    def percentile_us(self, q: float) -> float | None:
        """Nearest-rank q-quantile in whole us (its bin's lower edge; the exact maximum for the
        overflow bin), None when empty."""
        if not self.n:
            return None
        rank = max(1, math.ceil(q * self.n))
        us = bisect_left(list(accumulate(self._bins)), rank)
        return self.max_ns / 1000 if us >= self._max_us else float(us)

    def copy(self) -> Histogram:
        h = Histogram.__new__(Histogram)
        h._bins, h._max_us = array("I", self._bins), self._max_us
        h.n, h.max_ns = self.n, self.max_ns
        return h

    def summary(self) -> dict[str, float | int | None]:
        return {"p50": self.percentile_us(0.5), "p99": self.percentile_us(0.99),
                "max": self.max_ns / 1000 if self.n else None, "n": self.n}


class BoardStats:
    """Counters and distributions measured on the board clock since ``since_board_ns``."""

    def __init__(self, since_board_ns: int = 0) -> None:
        self.since_board_ns = since_board_ns
        self.samples = 0  # timer samples taken (board-clocked)
        self.samples_skipped = 0  # timer slots the simulator reached too late to take
        self.cycles_without_command = 0  # samples with no command for them before the next
        self.commands = 0  # fresh TORQUE_CMDs (either mode)
        self.stale_commands = 0  # valid TORQUE_CMDs for an older / answered / no sample
        self.latency = Histogram()  # sample -> its command received (board-clocked)
        self.emit_late = Histogram()  # timer slot -> the simulator took the sample
        self.max_gap_ns = 0
        self._last_cmd_b: int | None = None

    def on_sample(self, late_ns: int, skipped: int, previous_unanswered: bool) -> None:
        self.samples += 1
        self.samples_skipped += skipped
        if previous_unanswered:
            self.cycles_without_command += 1
        self.emit_late.add(late_ns)

    def on_command(self, board_ns: int, latency_ns: int | None) -> None:
        self.commands += 1
        last = self._last_cmd_b
        if last is not None and board_ns - last > self.max_gap_ns:
            self.max_gap_ns = board_ns - last
        self._last_cmd_b = board_ns
        if latency_ns is not None:
            self.latency.add(latency_ns)

    def copy(self) -> BoardStats:
        """A snapshot to summarise outside the simulator's lock (summaries take milliseconds)."""
        c = copy.copy(self)
        c.latency, c.emit_late = self.latency.copy(), self.emit_late.copy()
        return c

    def as_dict(self, now_board_ns: int) -> dict[str, Any]:
        return {
            "window_s": round((now_board_ns - self.since_board_ns) / 1e9, 6),
            "samples": self.samples, "samples_skipped": self.samples_skipped,
            "cycles_without_command": self.cycles_without_command,
            "commands": self.commands, "stale_commands": self.stale_commands,
            "board_latency_us": self.latency.summary(),
            "max_gap_ms": self.max_gap_ns / 1e6 if self.commands > 1 else None,
            "sample_emit_late_us": self.emit_late.summary(),
        }
