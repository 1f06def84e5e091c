"""Trajectory sources for the simulators.

A source maps time (s) to the joint angles the simulated hardware reports: hip angles
theta_l, theta_r (thigh to pelvis) and the global right-thigh angle phi, with their rates.
Flexion is positive, angles in rad, rates in rad/s. The STM32 and IMU simulators take the same
source object and the same clock, so theta_r and phi always agree (phi = theta_r + pelvis tilt).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol


@dataclass(frozen=True, slots=True)
class GaitSample:
    theta_l: float
    theta_r: float
    phi: float
    dtheta_l: float
    dtheta_r: float
    dphi: float

    @property
    def psi(self) -> float:
        """Pelvis (trunk) angle to the upward vertical, backward lean positive: phi - theta_r."""
        return self.phi - self.theta_r


class TrajectorySource(Protocol):
    def sample(self, t_s: float) -> GaitSample: ...


# Fourier series (cos, sin pairs per harmonic, rad) of a level-walking hip flexion curve over one
# stride starting at right heel strike: about +0.55 rad at heel strike, -0.15 rad near 55 %.
# Shape only: a round-number approximation of published normative curves, not fitted data.
HIP_FLEXION_MEAN_RAD = 0.20
HIP_FLEXION_HARMONICS_RAD: tuple[tuple[float, float], ...] = (
    (0.33, 0.10),
    (0.02, -0.04),
    (-0.01, 0.01),
)
# Pelvis tilt in the thigh-angle convention (anterior tilt negative): a small offset and a
# twice-per-stride oscillation.
PELVIS_TILT_MEAN_RAD = -0.15
PELVIS_TILT_HARMONICS_RAD: tuple[tuple[float, float], ...] = (
    (0.0, 0.0),
    (0.02, 0.01),
)


def _series(mean: float, harmonics: Sequence[tuple[float, float]], x: float) -> tuple[float, float]:
    """Value and derivative (per unit x, x in cycles) of a Fourier series."""
    value = mean
    deriv = 0.0
    for k, (a, b) in enumerate(harmonics, start=1):
        w = 2.0 * math.pi * k
        c = math.cos(w * x)
        s = math.sin(w * x)
        value += a * c + b * s
        deriv += w * (-a * s + b * c)
    return value, deriv


@dataclass(frozen=True)
class FourierGait:
    """Smooth periodic walking: the left hip is the right hip half a stride later."""

    stride_s: float = 1.0
    amplitude_scale: float = 1.0
    hip_mean_rad: float = HIP_FLEXION_MEAN_RAD
    hip_harmonics_rad: tuple[tuple[float, float], ...] = HIP_FLEXION_HARMONICS_RAD
    pelvis_mean_rad: float = PELVIS_TILT_MEAN_RAD
    pelvis_harmonics_rad: tuple[tuple[float, float], ...] = PELVIS_TILT_HARMONICS_RAD

    def __post_init__(self) -> None:
        if not (math.isfinite(self.stride_s) and self.stride_s > 0):
            raise ValueError(
                f"stride_s must be a positive number of seconds, got {self.stride_s!r}"
            )

    def sample(self, t_s: float) -> GaitSample:
        x = t_s / self.stride_s
        k = self.amplitude_scale
        hr, dhr = _series(self.hip_mean_rad, self.hip_harmonics_rad, x)
        hl, dhl = _series(self.hip_mean_rad, self.hip_harmonics_rad, x + 0.5)
        pv, dpv = _series(self.pelvis_mean_rad, self.pelvis_harmonics_rad, x)
        per_s = 1.0 / self.stride_s
        theta_r, dtheta_r = k * hr, k * dhr * per_s
        theta_l, dtheta_l = k * hl, k * dhl * per_s
        return GaitSample(
            theta_l=theta_l,
            theta_r=theta_r,
            phi=theta_r + pv,
            dtheta_l=dtheta_l,
            dtheta_r=dtheta_r,
            dphi=dtheta_r + dpv * per_s,
        )


@dataclass(frozen=True)
class StillStance:
    """A subject standing still (for calibration): constant angles, zero rates."""

    theta_l: float = 0.0
    theta_r: float = 0.0
    phi: float = 0.0

    def sample(self, t_s: float) -> GaitSample:
        return GaitSample(self.theta_l, self.theta_r, self.phi, 0.0, 0.0, 0.0)


class ScriptedTrajectory:
    """Wraps a function of time so tests can script any motion."""

    def __init__(self, fn: Callable[[float], GaitSample]) -> None:
        self._fn = fn

    def sample(self, t_s: float) -> GaitSample:
        return self._fn(t_s)
