"""phi and dphi of the right thigh from the IMU's attitude (pure functions).

Frames. World: NED (x north, y east, z down), as the device reports. Sensor: the device's body
frame; ``R_ws`` maps sensor vectors to world, from the quaternion (w, x, y, z) or Euler 3-2-1.
Thigh: x anterior, y to the subject's right (the medio-lateral axis), z distal along the thigh
(hip to knee), so standing upright the thigh frame is a level NED-like body frame. The mounting
calibration is ``R_ts``: sensor vectors to thigh vectors.

phi is the sagittal-plane angle of the thigh to the downward vertical, positive when the knee is
ahead of the hip (flexion; controller.md section 2). With ``g`` the down direction in thigh
axes, ``phi = atan2(-g_x, g_z)``: independent of heading and free of the pitch singularity at
±90° (only a thigh lying on its side, its medio-lateral axis vertical, is undefined). dphi is
the angular rate about the thigh's medio-lateral axis: ``(R_ts @ omega_sensor)_y``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from .sample import AttitudeSample, ImuSample

Mat3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
IDENTITY: Mat3 = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

_AXES = {
    "+x": (1.0, 0.0, 0.0),
    "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0),
    "-y": (0.0, -1.0, 0.0),
    "+z": (0.0, 0.0, 1.0),
    "-z": (0.0, 0.0, -1.0),
}


class CalibrationError(ValueError):
    """A mounting orientation or a standing calibration cannot be used."""


# A standing calibration may turn the configured mounting by at most this much: more means a
# wrong mounting setting, not a strap. A stored calibration is held to the same limit.
MAX_MOUNTING_CORRECTION_RAD = math.radians(30.0)


# --- small rotation helpers (plain floats: cheaper than numpy for 3x3) ---------------------


def quat_to_matrix(q: Sequence[float]) -> Mat3:
    """Rotation matrix (sensor to world) of a quaternion (w, x, y, z), normalised first."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0:
        raise ValueError(f"quaternion {tuple(q)} has no direction")
    w, x, y, z = w / n, x / n, y / n, z / n
    return (
        (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def euler_to_matrix(roll: float, pitch: float, yaw: float) -> Mat3:
    """R = Rz(yaw) Ry(pitch) Rx(roll), sensor to world (MIP's 3-2-1 Euler angles)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (
        (cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr),
        (sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr),
        (-sp, cp * sr, cp * cr),
    )


def matrix_to_quat(m: Mat3) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) with w >= 0 of a rotation matrix."""
    tr = m[0][0] + m[1][1] + m[2][2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s)
    elif m[0][0] > m[1][1] and m[0][0] > m[2][2]:
        s = math.sqrt(1.0 + m[0][0] - m[1][1] - m[2][2]) * 2
        q = ((m[2][1] - m[1][2]) / s, 0.25 * s, (m[0][1] + m[1][0]) / s, (m[0][2] + m[2][0]) / s)
    elif m[1][1] > m[2][2]:
        s = math.sqrt(1.0 + m[1][1] - m[0][0] - m[2][2]) * 2
        q = ((m[0][2] - m[2][0]) / s, (m[0][1] + m[1][0]) / s, 0.25 * s, (m[1][2] + m[2][1]) / s)
    else:
        s = math.sqrt(1.0 + m[2][2] - m[0][0] - m[1][1]) * 2
        q = ((m[1][0] - m[0][1]) / s, (m[0][2] + m[2][0]) / s, (m[1][2] + m[2][1]) / s, 0.25 * s)
    return q if q[0] >= 0 else (-q[0], -q[1], -q[2], -q[3])


def matmul(a: Mat3, b: Mat3) -> Mat3:
    return tuple(  # type: ignore[return-value]
        tuple(sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)) for i in range(3)
    )


def transpose(a: Mat3) -> Mat3:
    return tuple(tuple(a[j][i] for j in range(3)) for i in range(3))  # type: ignore[return-value]


def matvec(a: Mat3, v: Sequence[float]) -> tuple[float, float, float]:
    return (
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    )


def axis_angle_matrix(axis: Sequence[float], angle: float) -> Mat3:
    x, y, z = axis
    n = math.sqrt(x * x + y * y + z * z)
    x, y, z = x / n, y / n, z / n
    c, s = math.cos(angle), math.sin(angle)
    t = 1 - c
    return (
        (c + x * x * t, x * y * t - z * s, x * z * t + y * s),
        (y * x * t + z * s, c + y * y * t, y * z * t - x * s),
        (z * x * t - y * s, z * y * t + x * s, c + z * z * t),
    )


def rotation_angle(m: Mat3) -> float:
    return math.acos(max(-1.0, min(1.0, (m[0][0] + m[1][1] + m[2][2] - 1.0) / 2.0)))


# --- mounting calibration --------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class MountingCalibration:
    """Sensor-to-thigh rotation ``r_thigh_from_sensor`` (rows: thigh x, y, z in sensor axes)."""

    r_thigh_from_sensor: Mat3 = IDENTITY

    def __post_init__(self) -> None:
        m = self.r_thigh_from_sensor
        if len(m) != 3 or any(len(r) != 3 for r in m):
            raise CalibrationError("r_thigh_from_sensor must be a 3x3 matrix")
        if not all(math.isfinite(v) for r in m for v in r):
            raise CalibrationError(f"r_thigh_from_sensor has a non-finite entry: {m}")
        mt = matmul(m, transpose(m))
        err = max(abs(mt[i][j] - (1.0 if i == j else 0.0)) for i in range(3) for j in range(3))
        det = (
            m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
        )
        if err > 1e-6 or det < 0:
            raise CalibrationError(
                f"r_thigh_from_sensor is not a rotation (orthogonality error {err:.2g}, "
                f"determinant {det:.3g}); axes must be orthonormal and right-handed"
            )

    @classmethod
    def from_axes(cls, forward: str, right: str, distal: str) -> MountingCalibration:
        """Mounting from which sensor axis points anterior, to the subject's right, and distally.

        Each is one of "+x", "-x", "+y", "-y", "+z", "-z"; e.g. a sensor on the lateral face
        of the right thigh, its x axis forward and z axis inward: forward="+x", right="-z",
        distal="+y".
        """
        rows = []
        for label, a in (("forward", forward), ("right", right), ("distal", distal)):
            if a not in _AXES:
                raise CalibrationError(
                    f"mounting {label}={a!r}: expected one of {', '.join(_AXES)}"
                )
            rows.append(_AXES[a])
        m: Mat3 = (rows[0], rows[1], rows[2])  # type: ignore[assignment]
        try:
            return cls(m)
        except CalibrationError:
            raise CalibrationError(
                f"mounting forward={forward}, right={right}, distal={distal} is not a "
                "right-handed set of three different axes (forward x right must equal distal)"
            ) from None

    @classmethod
    def from_euler(cls, roll: float, pitch: float, yaw: float) -> MountingCalibration:
        """Mounting as the 3-2-1 Euler angles (rad) of the sensor frame in the thigh frame."""
        return cls(euler_to_matrix(roll, pitch, yaw))

    def refined_by_standing(
        self,
        samples: Iterable[ImuSample],
        max_correction_rad: float = MAX_MOUNTING_CORRECTION_RAD,
        max_spread_rad: float = math.radians(2.0),
        max_rate_rad_s: float = 0.2,
    ) -> MountingCalibration:
        """Refine with samples of the subject standing still and upright (phi = 0 there).

        The mean down direction seen by the sensor is rotated, by the smallest rotation, onto
        the thigh's distal axis. That zeroes phi and levels the medio-lateral axis; the rotation
        about the vertical is not observable standing, so it stays as configured. Raises
        CalibrationError if the samples are invalid, moving, or disagree with the configured
        mounting by more than ``max_correction_rad`` (a wrong mounting setting, not a strap).
        """
        downs = []
        max_rate = 0.0
        for s in samples:
            reason = s.invalid_reason()
            if reason is not None:
                raise CalibrationError(f"standing calibration: {reason}")
            downs.append(_down_in_sensor(s))
            assert s.angular_rate is not None
            max_rate = max(max_rate, math.sqrt(sum(v * v for v in s.angular_rate)))
        if len(downs) < 10:
            raise CalibrationError(
                f"standing calibration needs at least 10 valid samples, got {len(downs)}"
            )
        if max_rate > max_rate_rad_s:
            raise CalibrationError(
                f"standing calibration: the subject moved (angular rate up to {max_rate:.2f} "
                f"rad/s, allowed {max_rate_rad_s:.2f}); stand still and repeat"
            )
        mean = [sum(d[i] for d in downs) / len(downs) for i in range(3)]
        norm = math.sqrt(sum(v * v for v in mean))
        mean = [v / norm for v in mean]
        spread = max(
            math.acos(max(-1.0, min(1.0, sum(d[i] * mean[i] for i in range(3))))) for d in downs
        )
        if spread > max_spread_rad:
            raise CalibrationError(
                f"standing calibration: attitude varied by {math.degrees(spread):.1f} deg "
                f"(allowed {math.degrees(max_spread_rad):.1f}); stand still and repeat"
            )
        g_t = matvec(self.r_thigh_from_sensor, mean)  # down, in thigh axes per the config
        # Smallest rotation C with C g_t = +z (distal).
        axis = (g_t[1], -g_t[0], 0.0)  # g_t x z
        sin_angle = math.sqrt(axis[0] ** 2 + axis[1] ** 2)
        angle = math.atan2(sin_angle, g_t[2])
        if angle > max_correction_rad:
            raise CalibrationError(
                f"standing calibration needs a {math.degrees(angle):.0f} deg correction of the "
                f"configured mounting (allowed {math.degrees(max_correction_rad):.0f}); check "
                "the mounting orientation setting and that the subject stood upright"
            )
        corr = IDENTITY if sin_angle < 1e-12 else axis_angle_matrix(axis, angle)
        return MountingCalibration(_orthonormalise(matmul(corr, self.r_thigh_from_sensor)))


def _orthonormalise(m: Mat3) -> Mat3:
    nx = math.sqrt(sum(v * v for v in m[0]))
    x = [v / nx for v in m[0]]
    d = sum(a * b for a, b in zip(x, m[1], strict=True))
    y0 = [b - d * a for a, b in zip(x, m[1], strict=True)]
    ny = math.sqrt(sum(v * v for v in y0))
    y = [v / ny for v in y0]
    z = (x[1] * y[2] - x[2] * y[1], x[2] * y[0] - x[0] * y[2], x[0] * y[1] - x[1] * y[0])
    return ((x[0], x[1], x[2]), (y[0], y[1], y[2]), z)


def _down_in_sensor(sample: AttitudeSample) -> tuple[float, float, float]:
    """World down (0, 0, 1) in sensor axes: the third row of R_ws."""
    if sample.quaternion is not None:
        w, x, y, z = sample.quaternion
        n2 = w * w + x * x + y * y + z * z
        return (2 * (x * z - w * y) / n2, 2 * (y * z + w * x) / n2, 1 - 2 * (x * x + y * y) / n2)
    if sample.euler_rpy is not None:
        r, p, _ = sample.euler_rpy
        cp = math.cos(p)
        return (-math.sin(p), cp * math.sin(r), cp * math.cos(r))
    raise ValueError("sample has no attitude (quaternion or Euler)")


def phi_and_rate(sample: AttitudeSample,
                 calibration: MountingCalibration) -> tuple[float, float]:
    """(phi rad, dphi rad/s) of the right thigh. NaN if the sample lacks attitude or rate.

    Does not judge validity: check ``sample.invalid_reason()`` (valid flags, NaN, filter state)
    before using the result.
    """
    m = calibration.r_thigh_from_sensor
    try:
        g = _down_in_sensor(sample)
    except (ValueError, ZeroDivisionError):
        return math.nan, math.nan
    gx = m[0][0] * g[0] + m[0][1] * g[1] + m[0][2] * g[2]
    gz = m[2][0] * g[0] + m[2][1] * g[1] + m[2][2] * g[2]
    phi = math.atan2(-gx, gz)
    w = sample.angular_rate
    if w is None:
        return phi, math.nan
    return phi, m[1][0] * w[0] + m[1][1] * w[1] + m[1][2] * w[2]
