"""Joint velocity from encoder angles (θ̇); φ̇ comes from the IMU gyro, not from here.

:class:`LowPassDifferentiator`: the finite difference Δθ/Δt, then a first-order low-pass
whose coefficient is recomputed from each Δt (``1 − exp(−2π·f_c·Δt)``), so loop jitter and a
missed sample do not change the filter's bandwidth. Group delay ≈ 1/(2π·f_c) (4 ms at 40 Hz).

Measured on the shared gait (500 Hz ± 20 % jitter, 1e-4 rad quantisation, peak rate 2.8 rad/s;
tests/test_estimation.py): RMS error 0.047 rad/s at 40 Hz, 0.073 at 25 Hz, 0.18 at 10 Hz,
dominated by the filter's lag; the raw difference gives 0.024 on a clean encoder but 0.15 with
2e-4 rad of noise, where 40 Hz gives 0.064. A critically damped second-order tracking observer
of the same bandwidth was tried and was worse (0.11 at 25 Hz: its rate output is a
second-order low-pass of the derivative, so more lag).

It starts cleanly: the first sample gives 0 (not ready), the second seeds the estimate with
the plain difference so there is no start-up ramp from zero. A repeated timestamp is ignored,
and a gap longer than ``max_gap_s`` re-seeds (the old estimate says nothing about now).
"""

from __future__ import annotations

import math


class LowPassDifferentiator:
    """θ̇ = low-pass(Δθ/Δt), cut-off ``cutoff_hz``."""

    __slots__ = ("cutoff_hz", "max_gap_s", "_w", "_theta", "_t_ns", "value", "ready")

    def __init__(self, cutoff_hz: float = 40.0, max_gap_s: float = 0.05) -> None:
        if not (math.isfinite(cutoff_hz) and cutoff_hz > 0):
            raise ValueError(f"cutoff_hz must be a positive number, got {cutoff_hz!r}")
        self.cutoff_hz = cutoff_hz
        self.max_gap_s = max_gap_s
        self._w = 2.0 * math.pi * cutoff_hz
        self.reset()

    def reset(self) -> None:
        self._theta = 0.0
        self._t_ns: int | None = None
        self.value = 0.0
        self.ready = False

    def update(self, theta: float, t_ns: int) -> float:
        """Feed one encoder sample (rad, monotonic ns); returns the rate estimate (rad/s)."""
        last = self._t_ns
        if last is None or not math.isfinite(self._theta):
            self._theta, self._t_ns = theta, t_ns
            return self.value
        dt = (t_ns - last) * 1e-9
        if dt <= 0.0:
            return self.value
        raw = (theta - self._theta) / dt
        self._theta, self._t_ns = theta, t_ns
        if not self.ready or dt > self.max_gap_s:
            self.value = raw
            self.ready = True
        else:
            self.value += (1.0 - math.exp(-self._w * dt)) * (raw - self.value)
        return self.value
