"""Sensor cross-checks on synthetic streams: what a stuck or contradicting sensor looks like, and
what normal movement (walking, bending, standing) must never be mistaken for.

Streams are generated sample by sample at 500 Hz on an injected time axis, quantised as the
wire quantises them (1e-4 rad positions, 1e-3 rad/s velocities), with IMU noise of a real
sensor, so the detectors see what the daemon sees.
"""

from __future__ import annotations

import math
import random

import pytest

from firmware_protocol.sim.gait import FourierGait, GaitSample
from movexd.config import PlausibilityConfig
from movexd.plausibility import SensorPlausibility
from movexd.safety import FaultKind

PERIOD_NS = 2_000_000
LIM = PlausibilityConfig()


def q(x: float, step: float) -> float:
    return round(x / step) * step


class Stream:
    """Feeds a gait-like source into a SensorPlausibility, one 2 ms sample at a time."""

    def __init__(self, source, *, imu: bool = True, seed: int = 3) -> None:
        self.src = source
        self.mon = SensorPlausibility(LIM, PERIOD_NS, PERIOD_NS)
        self.imu = imu
        self.rng = random.Random(seed)
        self.k = 0
        # fault injections, set by tests
        self.freeze: dict[str, float | None] = {"l": None, "r": None}
        self.vel_sign = {"l": 1.0, "r": 1.0}
        self.imu_frozen_key = None
        self.imu_freeze = False
        self.phi_map = lambda g: (g.phi, g.dphi)

    def step(self) -> list[tuple[FaultKind, str]]:
        t_ns = self.k * PERIOD_NS
        g: GaitSample = self.src(t_ns / 1e9)
        self.k += 1
        pos = {}
        for side, th in (("l", g.theta_l), ("r", g.theta_r)):
            if self.freeze[side] is None:
                pos[side] = q(th, 1e-4)
            else:
                pos[side] = self.freeze[side]
        vel = {"l": q(self.vel_sign["l"] * g.dtheta_l, 1e-3) if self.freeze["l"] is None else 0.0,
               "r": q(self.vel_sign["r"] * g.dtheta_r, 1e-3) if self.freeze["r"] is None else 0.0}
        out = []
        f = self.mon.joint(pos["l"], pos["r"], vel["l"], vel["r"], t_ns, pos["r"])
        if f:
            out.append(f)
        if self.imu:
            phi, dphi = self.phi_map(g)
            phi += self.rng.gauss(0, 1e-4)
            dphi += self.rng.gauss(0, 1.4e-3)
            key = (phi, dphi)
            if self.imu_freeze:
                if self.imu_frozen_key is None:
                    self.imu_frozen_key = (key, phi, dphi)
                key, phi, dphi = self.imu_frozen_key
            f = self.mon.imu(key, phi, dphi, t_ns + 300_000)
            if f:
                out.append(f)
            if not self.mon.imu_frozen:
                f = self.mon.pelvis(phi, dphi)
                if f:
                    out.append(f)
        return out

    def run(self, seconds: float) -> list[tuple[int, tuple[FaultKind, str]]]:
        found = []
        for _ in range(round(seconds * 500)):
            k = self.k
            found += [(k, f) for f in self.step()]
        return found


def walking(stride_s: float = 1.0, scale: float = 1.0):
    gait = FourierGait(stride_s=stride_s, amplitude_scale=scale)
    return gait.sample


def bending(t: float) -> GaitSample:
    """Bow forward from upright to 1.5 rad of hip flexion and back, thighs vertical, 2 s a bow:
    the trunk turns, the thighs do not (phi stays 0: a sit-to-stand or a pick-up)."""
    x = 0.75 * (1 - math.cos(math.pi * t))
    dx = 0.75 * math.pi * math.sin(math.pi * t)
    return GaitSample(x, x, 0.0, dx, dx, 0.0)


def still(t: float) -> GaitSample:
    return GaitSample(0.02, -0.01, 0.01, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("source", [walking(), walking(0.8, 1.3), walking(1.4, 0.6), bending,
                                    still], ids=["walk", "fast-walk", "slow-walk", "bend",
                                                 "stand"])
def test_normal_movement_is_never_flagged(source):
    assert Stream(source).run(20.0) == []


@pytest.mark.parametrize("side,other", [("l", "theta_l"), ("r", "theta_r")])
def test_a_frozen_hip_is_found_within_the_freeze_window_while_walking(side, other):
    s = Stream(walking())
    assert s.run(2.0) == []
    k0 = s.k
    s.freeze[side] = q(s.src(k0 * PERIOD_NS / 1e9).theta_l if side == "l" else
                       s.src(k0 * PERIOD_NS / 1e9).theta_r, 1e-4)
    found = s.run(1.0)
    assert found, "frozen encoder not found"
    k, (kind, detail) = found[0]
    assert kind is FaultKind.FROZEN_ENCODER and detail.startswith(other)
    # the window (75 samples) plus however long the rest of the body takes to move 0.08 rad
    assert 75 <= k - k0 <= 75 + 40


def test_both_hips_frozen_are_found_by_the_imu_and_not_without_it():
    for imu, expect in ((True, True), (False, False)):
        s = Stream(walking(), imu=imu)
        s.run(1.5)
        g = s.src(s.k * PERIOD_NS / 1e9)
        s.freeze = {"l": q(g.theta_l, 1e-4), "r": q(g.theta_r, 1e-4)}
        found = [f for _, f in s.run(1.0)]
        assert bool(found) is expect
        if expect:
            assert found[0][0] is FaultKind.FROZEN_ENCODER and "phi" in found[0][1]


def test_a_still_wearer_with_a_frozen_encoder_is_not_flagged_until_something_moves():
    s = Stream(still)
    s.freeze["l"] = 0.02
    assert s.run(5.0) == []


@pytest.mark.parametrize("side", ["l", "r"])
def test_a_velocity_of_the_wrong_sign_is_a_rate_mismatch(side):
    s = Stream(walking())
    s.run(1.0)
    s.vel_sign[side] = -1.0
    found = s.run(1.0)
    assert found and found[0][1][0] is FaultKind.RATE_MISMATCH
    assert f"theta_{side}" in found[0][1][1]
    # two windows of 40 ms running in which the hip moves enough to judge (it turns round
    # twice a stride, where a window cannot tell the signs apart)
    assert found[0][0] - 500 <= 4 * 21


def test_imu_samples_repeating_bit_for_bit_are_a_frozen_imu():
    s = Stream(walking())
    s.run(1.0)
    s.imu_freeze = True
    found = s.run(0.1)
    kinds = [f[0] for _, f in found]
    assert kinds and kinds[0] is FaultKind.FROZEN_IMU
    assert found[0][0] - 500 == LIM.imu_repeat_samples
    assert s.mon.imu_frozen


def test_a_reversed_imu_disagrees_with_the_right_hip():
    s = Stream(walking())
    s.run(1.0)
    s.phi_map = lambda g: (-g.phi, -g.dphi)
    found = s.run(1.0)
    assert found and found[0][1][0] is FaultKind.HIP_IMU_DISAGREE


def test_an_imu_slipped_on_the_thigh_puts_the_pelvis_out_of_bounds():
    s = Stream(walking())
    s.run(1.0)
    s.phi_map = lambda g: (g.phi + 1.2, g.dphi)
    found = s.run(0.1)
    assert found and found[0][1][0] is FaultKind.HIP_IMU_DISAGREE and "outside" in found[0][1][1]
    assert found[0][0] == 500


def test_an_imu_on_the_wrong_thigh_disagrees():
    s = Stream(walking())
    s.run(1.0)
    s.phi_map = lambda g: (g.phi - g.theta_r + g.theta_l, g.dphi - g.dtheta_r + g.dtheta_l)
    found = s.run(1.0)
    assert found and found[0][1][0] is FaultKind.HIP_IMU_DISAGREE


def test_reset_forgets_a_run_that_began_before_arming():
    s = Stream(walking())
    s.freeze["l"] = 0.1
    s.run(0.1)  # the run is 50 samples old, evidence accumulating
    s.mon.reset()
    s.run(0.1)
    assert s.mon._fl.n <= 51  # counted from the reset, not from the start of the run
