import math

import pytest

from firmware_protocol.sim.gait import FourierGait, StillStance


def test_left_hip_is_right_hip_half_a_stride_later():
    g = FourierGait(stride_s=1.2)
    for t in (0.0, 0.13, 0.77, 3.4):
        assert g.sample(t).theta_l == pytest.approx(g.sample(t + 0.6).theta_r, abs=1e-12)


def test_rates_are_time_derivatives_of_angles():
    g = FourierGait(stride_s=0.9)
    h = 1e-6
    for t in (0.05, 0.4, 1.7):
        a, b = g.sample(t - h), g.sample(t + h)
        s = g.sample(t)
        assert s.dtheta_r == pytest.approx((b.theta_r - a.theta_r) / (2 * h), rel=1e-6, abs=1e-6)
        assert s.dtheta_l == pytest.approx((b.theta_l - a.theta_l) / (2 * h), rel=1e-6, abs=1e-6)
        assert s.dphi == pytest.approx((b.phi - a.phi) / (2 * h), rel=1e-6, abs=1e-6)


def test_walking_range_is_plausible_and_periodic():
    g = FourierGait()
    thetas = [g.sample(i / 200).theta_r for i in range(200)]
    assert 0.4 < max(thetas) < 0.8 and -0.35 < min(thetas) < 0.0
    assert g.sample(0.3).phi == pytest.approx(g.sample(1.3).phi, abs=1e-12)


def test_bad_stride_is_refused_with_its_value():
    with pytest.raises(ValueError, match="stride_s"):
        FourierGait(stride_s=0.0)
    with pytest.raises(ValueError, match="nan"):
        FourierGait(stride_s=math.nan)


def test_still_stance_has_zero_rates():
    s = StillStance(phi=0.1).sample(5.0)
    assert (s.dtheta_l, s.dtheta_r, s.dphi) == (0.0, 0.0, 0.0) and s.phi == 0.1
