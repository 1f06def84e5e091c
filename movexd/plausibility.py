"""Sensor plausibility: a stuck, frozen or contradicting sensor, found without the wearer's help.

The staleness and range checks (movexd.safety) catch a sensor that stops talking or says
something impossible. This module catches one that keeps talking but no longer measures:

* **frozen encoder** (either hip): its position is repeated bit-for-bit for ``freeze_ms`` while
  the other hip or the thigh IMU moved at least ``motion_rad``. A worn hip never holds still to
  the wire's 1e-4 rad while the rest of the body moves that much, so no gait or posture trips it;
  a device at rest (nothing moves) cannot show it, and does not need to. The left hip, which no
  IMU watches, is judged by the right hip and by φ.
* **rate mismatch** (either hip, and φ): the board's velocity (the IMU's gyro rate for φ),
  integrated over ``rate_window_ms``, must agree with the position change over that window
  within ``rate_tolerance_rad`` plus a quarter of the change, in two windows running. A
  velocity channel that is stuck, of the wrong sign or from another joint fails it; the
  controller's damping and gyroscopic terms trust that channel.
* **frozen IMU**: ``imu_repeat_samples`` consecutive IMU samples with bit-identical attitude and
  rate. A live MEMS gyro is never that quiet in float32 (noise ~1e-3 rad/s), so a repeat is a
  frozen filter or a replayed buffer.
* **hip/IMU disagreement**: ψ = φ − θr is the pelvis angle. It stays within
  [``psi_min_rad``, ``psi_max_rad``] (0 at the standing calibration) and moves slowly: its rate
  φ̇ − θ̇r (both measured rates, so a calibration step does not look like motion) beyond
  ``psi_rate_max_rad_s`` for ``psi_rate_samples`` IMU samples running means the thigh IMU and the
  right encoder no longer describe the same leg (IMU slipped, mounted reversed or on the wrong
  thigh; right encoder frozen or of the wrong sign).

Values in, findings out: :class:`SensorPlausibility` keeps only small counters and is fed by the
daemon's tick with each new joint pair and IMU sample (times in monotonic ns). It never trips
anything itself; the tick decides which findings matter in the current mode.
"""

from __future__ import annotations

import math

from .config import PlausibilityConfig
from .safety import FaultKind

_isfinite = math.isfinite

Finding = tuple[FaultKind, str]


class _Freeze:
    """One hip's run of bit-identical positions and the motion seen elsewhere meanwhile."""

    __slots__ = ("value", "t0_ns", "n", "o_lo", "o_hi", "p_lo", "p_hi")

    def __init__(self) -> None:
        self.value = math.nan
        self.t0_ns = 0
        self.n = 0
        self.o_lo = self.o_hi = 0.0
        self.p_lo = self.p_hi = math.nan

    def update(self, value: float, other: float, phi: float, t_ns: int) -> None:
        if value == self.value:
            self.n += 1
            if other < self.o_lo:
                self.o_lo = other
            elif other > self.o_hi:
                self.o_hi = other
            if _isfinite(phi):
                if not phi >= self.p_lo:  # also replaces a NaN start
                    self.p_lo = phi
                if not phi <= self.p_hi:
                    self.p_hi = phi
        else:
            self.value = value
            self.t0_ns = t_ns
            self.n = 1
            self.o_lo = self.o_hi = other
            self.p_lo = self.p_hi = phi

    def evidence(self) -> tuple[float, float]:
        """(other hip's excursion, φ's excursion) during the run, rad (NaN: no φ seen)."""
        return self.o_hi - self.o_lo, self.p_hi - self.p_lo


class _RateCheck:
    """∫rate dt over a window against the position change over the same window."""

    __slots__ = ("name", "window_ns", "gap_ns", "tol", "x0", "t0", "x", "t", "w", "integral",
                 "bad")

    def __init__(self, name: str, window_ns: int, gap_ns: int, tol_rad: float) -> None:
        self.name = name
        self.window_ns = window_ns
        self.gap_ns = gap_ns
        self.tol = tol_rad
        self.reset()

    def reset(self) -> None:
        self.t = 0
        self.bad = 0

    def update(self, x: float, rate: float, t_ns: int) -> str | None:
        """Feed one sample; a description once two windows running disagree, else None."""
        if not (_isfinite(x) and _isfinite(rate)):
            self.t = 0  # NaN is judged elsewhere; start a new window after it
            return None
        t_prev = self.t
        if t_prev == 0 or t_ns <= t_prev or t_ns - t_prev > self.gap_ns:
            # first sample, a repeated time, or a gap (a stall of ours or of the link):
            # integration across it would be a guess
            self.x0 = self.x = x
            self.t0 = self.t = t_ns
            self.w = rate
            self.integral = 0.0
            return None
        self.integral += 0.5 * (rate + self.w) * (t_ns - t_prev) * 1e-9
        self.x, self.t, self.w = x, t_ns, rate
        if t_ns - self.t0 < self.window_ns:
            return None
        moved = x - self.x0
        integral = self.integral
        err = abs(moved - integral)
        limit = self.tol + 0.25 * max(abs(moved), abs(integral))
        span_ms = (t_ns - self.t0) / 1e6
        self.x0, self.t0, self.integral = x, t_ns, 0.0
        if err <= limit:
            self.bad = 0
            return None
        self.bad += 1
        if self.bad < 2:
            return None
        self.bad = 0
        return (f"{self.name} moved {moved:+.3f} rad in {span_ms:.0f} ms but its rate "
                f"integrates to {integral:+.3f} rad (difference {err:.3f}, allowed {limit:.3f})")


class SensorPlausibility:
    """Cross-checks of the joint and IMU streams (see the module docstring)."""

    def __init__(self, limits: PlausibilityConfig, joint_period_ns: int, imu_period_ns: int, *,
                 check_joint_rates: bool = True) -> None:
        """``joint_period_ns`` / ``imu_period_ns``: the nominal sample intervals (a gap of
        three of them restarts a rate window). ``check_joint_rates`` is off when the joint
        velocity is the host's own derivative of the positions (nothing to cross-check)."""
        self.limits = limits
        self.freeze_ns = int(limits.freeze_ms * 1e6)
        win = int(limits.rate_window_ms * 1e6)
        tol = limits.rate_tolerance_rad
        self.check_joint_rates = check_joint_rates
        self._rate_l = _RateCheck("theta_l", win, 3 * joint_period_ns, tol)
        self._rate_r = _RateCheck("theta_r", win, 3 * joint_period_ns, tol)
        self._rate_phi = _RateCheck("phi", win, 3 * imu_period_ns, tol)
        self.reset()

    def reset(self) -> None:
        """Forget every run and window (at arming: a new context)."""
        self._fl = _Freeze()
        self._fr = _Freeze()
        self._rate_l.reset()
        self._rate_r.reset()
        self._rate_phi.reset()
        self._phi = math.nan
        self._theta_r = math.nan
        self._dtheta_r = math.nan
        self._imu_key: object = None
        self._imu_repeats = 0
        self._psi_fast = 0
        self.imu_frozen = False

    # --------------------------------------------------------------------- joints
    def joint(self, raw_l: float, raw_r: float, vel_l: float, vel_r: float, t_ns: int,
              theta_r: float) -> Finding | None:
        """A new joint pair: raw wire positions (rad), board velocities (rad/s), the sample's
        time, and θr after the encoder zero (for the pelvis angle)."""
        self._theta_r = theta_r
        self._dtheta_r = vel_r
        phi = self._phi if not self.imu_frozen else math.nan
        fl, fr = self._fl, self._fr
        fl.update(raw_l, raw_r, phi, t_ns)
        fr.update(raw_r, raw_l, phi, t_ns)
        for name, f in (("theta_l", fl), ("theta_r", fr)):
            held_ns = t_ns - f.t0_ns
            if f.n > 1 and held_ns >= self.freeze_ns:
                other, dphi = f.evidence()
                m = self.limits.motion_rad
                if other >= m or dphi >= m:
                    seen = f"the other hip moved {other:.3f} rad"
                    if _isfinite(dphi):
                        seen += f" and phi {dphi:.3f} rad"
                    return FaultKind.FROZEN_ENCODER, (
                        f"{name} repeated {f.value:+.4f} rad bit-for-bit for "
                        f"{held_ns / 1e6:.0f} ms ({f.n} samples) while {seen} (limits: "
                        f"{self.limits.freeze_ms:g} ms, {m:g} rad)")
        if self.check_joint_rates:
            bad = self._rate_l.update(raw_l, vel_l, t_ns) or self._rate_r.update(raw_r, vel_r,
                                                                                 t_ns)
            if bad is not None:
                return FaultKind.RATE_MISMATCH, "board velocity disagrees with position: " + bad
        return None

    # --------------------------------------------------------------------- IMU
    def imu(self, key: object, phi: float, dphi: float, t_ns: int) -> Finding | None:
        """A new valid IMU sample: ``key`` is what must change between live samples (attitude
        and rate as decoded), φ and φ̇ after the mounting calibration."""
        lim = self.limits
        if key == self._imu_key:
            self._imu_repeats += 1
            if self._imu_repeats >= lim.imu_repeat_samples:
                self.imu_frozen = True
                return FaultKind.FROZEN_IMU, (
                    f"{self._imu_repeats + 1} IMU samples in a row with bit-identical attitude "
                    f"and rate (limit {lim.imu_repeat_samples}); phi={phi:+.4f} rad")
            return None
        self._imu_key = key
        self._imu_repeats = 0
        self.imu_frozen = False
        self._phi = phi
        bad = self._rate_phi.update(phi, dphi, t_ns)
        if bad is not None:
            return FaultKind.RATE_MISMATCH, "IMU gyro rate disagrees with its attitude: " + bad
        return None

    def pelvis(self, phi: float, dphi: float) -> Finding | None:
        """ψ = φ − θr against its bounds and its rate limit (call with a fresh IMU sample and a
        fresh joint pair; φ and θr after their calibrations)."""
        lim = self.limits
        tr, wr = self._theta_r, self._dtheta_r
        if not (_isfinite(phi) and _isfinite(dphi) and _isfinite(tr) and _isfinite(wr)):
            return None
        psi = phi - tr
        if not lim.psi_min_rad <= psi <= lim.psi_max_rad:
            return FaultKind.HIP_IMU_DISAGREE, (
                f"pelvis angle phi - theta_r = {psi:+.3f} rad (phi {phi:+.3f}, theta_r "
                f"{tr:+.3f}) outside [{lim.psi_min_rad:g}, {lim.psi_max_rad:g}]: the thigh "
                "IMU and the right hip disagree")
        rate = dphi - wr
        if abs(rate) > lim.psi_rate_max_rad_s:
            self._psi_fast += 1
            if self._psi_fast >= lim.psi_rate_samples:
                self._psi_fast = 0
                return FaultKind.HIP_IMU_DISAGREE, (
                    f"pelvis rate dphi - dtheta_r = {rate:+.2f} rad/s (dphi {dphi:+.2f}, "
                    f"dtheta_r {wr:+.2f}) beyond ±{lim.psi_rate_max_rad_s:g} for "
                    f"{lim.psi_rate_samples} samples: the thigh IMU and the right hip disagree")
        else:
            self._psi_fast = 0
        return None
