"""phi and dphi from synthetic rotations: any mounting, both signs, across pitch +-90 deg."""

import itertools
import math

import pytest

from movexd.imu.attitude import (
    CalibrationError,
    MountingCalibration,
    euler_to_matrix,
    matmul,
    matrix_to_quat,
    matvec,
    phi_and_rate,
    transpose,
)
from movexd.imu.sample import ImuSample

AXES = ["+x", "-x", "+y", "-y", "+z", "-z"]


def all_mountings():
    out = []
    for f, r, d in itertools.permutations(AXES, 3):
        try:
            out.append(((f, r, d), MountingCalibration.from_axes(f, r, d)))
        except CalibrationError:
            pass
    return out


def sample_for(phi, dphi, mounting, heading=0.0, abduction=0.0, euler=False, q_sign=1.0):
    """The sensor's attitude when the thigh is at phi (flexion about its y axis)."""
    r_wt = matmul(euler_to_matrix(0.0, phi, heading), euler_to_matrix(abduction, 0.0, 0.0))
    r_st = transpose(mounting.r_thigh_from_sensor)
    r_ws = matmul(r_wt, mounting.r_thigh_from_sensor)
    omega_s = matvec(r_st, (0.0, dphi, 0.0))
    q = tuple(q_sign * v for v in matrix_to_quat(r_ws))
    rpy = None
    if euler:
        pitch = math.asin(max(-1.0, min(1.0, -r_ws[2][0])))
        rpy = (math.atan2(r_ws[2][1], r_ws[2][2]), pitch, math.atan2(r_ws[1][0], r_ws[0][0]))
    return ImuSample(0x82, 0, None if euler else q, rpy, omega_s, True, True, 2, 0, None, {})


def test_there_are_24_right_handed_axis_mountings():
    assert len(all_mountings()) == 24


@pytest.mark.parametrize(
    "axes,mount", all_mountings(), ids=lambda v: str(v) if isinstance(v, tuple) else ""
)
def test_phi_and_rate_for_every_mounting_both_signs_full_range(axes, mount):
    for phi in (-2.0, -1.6, -math.pi / 2, -0.3, 0.0, 0.4, math.pi / 2, 1.58, 2.5):
        for dphi in (-3.0, 0.7):
            for heading in (0.0, 2.1):
                s = sample_for(phi, dphi, mount, heading=heading)
                got_phi, got_dphi = phi_and_rate(s, mount)
                assert got_phi == pytest.approx(phi, abs=1e-9)
                assert got_dphi == pytest.approx(dphi, abs=1e-9)


def test_quaternion_sign_does_not_matter():
    m = MountingCalibration.from_axes("+x", "-z", "+y")
    for q_sign in (1.0, -1.0):
        assert phi_and_rate(sample_for(0.7, 1.0, m, q_sign=q_sign), m)[0] == pytest.approx(0.7)


def test_flexion_is_positive_knee_ahead_of_hip():
    # Identity mounting: sensor x forward, y right, z down the thigh. Knee ahead of the hip
    # means the distal axis points forward-down, so gravity in thigh axes has g_x < 0.
    m = MountingCalibration()
    s = sample_for(0.5, 0.0, m)
    r = euler_to_matrix(0.0, 0.5, 0.0)
    distal_world = (r[0][2], r[1][2], r[2][2])
    assert distal_world[0] > 0  # forward (north) component, walking north
    assert phi_and_rate(s, m)[0] == pytest.approx(0.5)


def test_euler_input_agrees_with_quaternion_including_through_pitch_90():
    # A sensor mounted with its x axis along the thigh reaches pitch -90 deg at phi = 0 and
    # crosses it as the hip flexes: Euler angles are singular there, phi must not be.
    m = MountingCalibration.from_axes("+z", "+y", "-x")
    phis = [i * 0.01 for i in range(-30, 31)]
    for phi in phis:
        pq = phi_and_rate(sample_for(phi, 0.3, m), m)[0]
        pe = phi_and_rate(sample_for(phi, 0.3, m, euler=True), m)[0]
        assert pq == pytest.approx(phi, abs=1e-9)
        assert pe == pytest.approx(phi, abs=1e-6)


def test_phi_ignores_abduction_to_first_order_and_heading_entirely():
    m = MountingCalibration()
    for heading in (0.0, 1.0, -3.0):
        assert phi_and_rate(sample_for(0.4, 0.0, m, heading=heading), m)[0] == pytest.approx(0.4)
    # 5 deg of abduction moves the sagittal projection by far less than a degree.
    assert phi_and_rate(sample_for(0.4, 0.0, m, abduction=math.radians(5)), m)[0] == pytest.approx(
        0.4, abs=math.radians(0.5)
    )


def test_missing_attitude_or_rate_gives_nan_for_the_caller_to_catch():
    m = MountingCalibration()
    empty = ImuSample(0x82, 0, None, None, None, False, False, None, None, None, {})
    assert all(math.isnan(v) for v in phi_and_rate(empty, m))
    assert "no attitude" in empty.invalid_reason()


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(forward="+x", right="+x", distal="+z"), "right-handed"),
        (dict(forward="+x", right="+y", distal="-z"), "right-handed"),
        (dict(forward="x", right="+y", distal="+z"), "expected one of"),
    ],
)
def test_bad_mounting_is_refused_clearly(kwargs, match):
    with pytest.raises(CalibrationError, match=match):
        MountingCalibration.from_axes(**kwargs)


def _standing(mount_true, n=50, phi=0.0, dphi=0.0):
    return [sample_for(phi, dphi, mount_true) for _ in range(n)]


def test_standing_calibration_removes_a_strap_misalignment():
    configured = MountingCalibration.from_axes("+x", "-z", "+y")
    # The real sensor sits 8 deg pitched and 4 deg rolled from the configured orientation.
    tilt = euler_to_matrix(math.radians(4), math.radians(8), 0.0)
    true = MountingCalibration(matmul(tilt, configured.r_thigh_from_sensor))
    before = phi_and_rate(_standing(true, 1)[0], configured)[0]
    assert abs(before) > math.radians(5)
    refined = configured.refined_by_standing(_standing(true))
    for phi in (-0.5, 0.0, 0.3, 1.2):
        s = sample_for(phi, 1.5, true)
        p, dp = phi_and_rate(s, refined)
        assert p == pytest.approx(phi, abs=2e-3)
        assert dp == pytest.approx(1.5, abs=2e-2)


def test_standing_calibration_refuses_motion_and_wrong_configuration():
    m = MountingCalibration()
    with pytest.raises(CalibrationError, match="moved"):
        m.refined_by_standing(_standing(m, dphi=1.0))
    wrong = MountingCalibration.from_axes("+z", "+y", "-x")  # 90 deg off
    with pytest.raises(CalibrationError, match="mounting orientation"):
        wrong.refined_by_standing(_standing(m))
    with pytest.raises(CalibrationError, match="at least 10"):
        m.refined_by_standing(_standing(m, n=3))
    nan = ImuSample(0x82, 0, (math.nan,) * 4, None, (0.0, 0.0, 0.0), True, True, 2, 0, None, {})
    with pytest.raises(CalibrationError, match="not finite"):
        m.refined_by_standing([nan] * 20)


def test_invalid_samples_say_why():
    base = dict(descriptor_set=0x82, recv_ns=0, euler_rpy=None, device_time_s=None, fields={})
    ok = ImuSample(
        quaternion=(1.0, 0, 0, 0),
        angular_rate=(0, 0, 0),
        attitude_valid=True,
        rate_valid=True,
        filter_state=2,
        filter_flags=0,
        **base,
    )
    assert ok.valid
    cases = {
        "valid flag is 0": dict(attitude_valid=False),
        "angular-rate valid flag": dict(rate_valid=False),
        "not finite": dict(angular_rate=(0.0, math.inf, 0.0)),
        "NaN in solution": dict(filter_state=3, filter_flags=0x0080),
        "startup": dict(filter_state=0),
        "norm": dict(quaternion=(0.1, 0.0, 0.0, 0.0)),
    }
    import dataclasses

    for text, change in cases.items():
        bad = dataclasses.replace(ok, **change)
        assert not bad.valid and text in bad.invalid_reason()
