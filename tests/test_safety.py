"""The safety layer: limits, slew, ramps, cross-fades and the fault latch.

Property tests run about 10^5 examples in total by default; MOVEX_FUZZ_SCALE=10 runs ten times
as many (e.g. before a release).
"""

from __future__ import annotations

import math
import os
import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from movexd.config import LimitsConfig, RampsConfig
from movexd.safety import (
    MAX_STEP_DT_S,
    FaultKind,
    Mode,
    Refused,
    SafetyLayer,
    check_encoder_jump,
    check_imu,
    check_joint_state,
    saturate_vector,
    slew_vector,
)

SCALE = float(os.environ.get("MOVEX_FUZZ_SCALE", "1"))

# Hypothesis costs ~1 ms per drawn example on a shared 2-vCPU machine, too slow for 10^5 in a
# unit-test budget. So each hypothesis example draws a seed and a few values of its own choice
# (NaN, inf, subnormals, huge...) and expands them into a batch of inputs, mixed with fixed edge
# values and random magnitudes. COUNT records how many inputs each property checked.
COUNT: dict[str, int] = {}
BATCH = 250


def examples(n: int) -> settings:
    return settings(max_examples=max(1, int(n * SCALE)), deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


LIMITS = LimitsConfig(torque_limit_nm=10.0, slew_nm_per_s=200.0, loa_max=0.6)
RAMPS = RampsConfig(loa_rate_per_s=0.2, mode_crossfade_s=1.0, stop_fade_s=0.25)
DT = 0.002

# Any float including NaN, ±inf, subnormals and ±1.8e308.
any_float = st.floats(allow_nan=True, allow_infinity=True)
EDGES = (math.nan, math.inf, -math.inf, 0.0, -0.0, 5e-324, -5e-324, 1.7976931348623157e308,
         -1.7976931348623157e308, 1e154, 10.0, -10.0, 10.000000001, 12.8, 1e-9)
seeds = st.integers(0, 2**63)
picks = st.lists(any_float, max_size=6)


class Gen:
    """Fast input source: hypothesis' own picks, edge values and log-uniform magnitudes."""

    def __init__(self, seed: int, picked: list[float]) -> None:
        self.r = random.Random(seed)
        self.pool = tuple(picked) + EDGES

    def f(self, typical: float = 1.0) -> float:
        r = self.r
        x = r.random()
        if x < 0.15:
            return r.choice(self.pool)
        if x < 0.6:
            return r.uniform(-2.0 * typical, 2.0 * typical)
        return r.choice((-1.0, 1.0)) * 10.0 ** r.uniform(-6, 12)

    def dt(self) -> float:
        x = self.r.random()
        return DT if x < 0.6 else (self.r.uniform(0, 0.1) if x < 0.9 else self.f(0.01))


def outputs(u):
    """(wop, phi) evaluator outputs for the commands (u_wop_l, u_wop_r, u_phi_l, u_phi_r), all
    lossless (no leak, no damping, zero storage)."""
    return (u[0], u[1], 0.0, 0.0, 0.0, 0.0, 0.0), (u[2], u[3], 0.0, 0.0, 0.0, 0.0, 0.0)


def within(x: float, lim: float) -> bool:
    return abs(x) <= lim


def _count(name: str, n: int) -> None:
    COUNT[name] = COUNT.get(name, 0) + n


# --- pure functions ------------------------------------------------------------------------


def _check_saturation(tl: float, tr: float, lim: float) -> None:
    ol, orr, k = saturate_vector(tl, tr, lim)
    assert within(ol, lim) and within(orr, lim)
    if math.isfinite(tl) and math.isfinite(tr):
        assert 0.0 < k <= 1.0
        # same direction: each output is the input times one factor, signs kept
        assert math.isclose(ol, tl * k, rel_tol=1e-12, abs_tol=1e-300)
        assert math.isclose(orr, tr * k, rel_tol=1e-12, abs_tol=1e-300)
        assert ol == 0.0 or (ol > 0) == (tl > 0)
        assert orr == 0.0 or (orr > 0) == (tr > 0)
        if max(abs(tl), abs(tr)) <= lim:
            assert (ol, orr) == (tl, tr)
    else:
        assert (ol, orr) == (0.0, 0.0)


@examples(160)
@given(seed=seeds, picked=picks, lim=st.floats(0.1, 12.8))
def _saturation_property(seed, picked, lim):
    g = Gen(seed, picked)
    for _ in range(BATCH):
        _check_saturation(g.f(lim), g.f(lim), lim)
    _count("saturation", BATCH)


def test_saturation_bounds_and_keeps_direction():
    _saturation_property()
    assert COUNT["saturation"] >= 40_000 * SCALE
    print(f"saturation: {COUNT['saturation']} inputs")


def _check_slew(pl: float, pr: float, rl: float, rr: float, step: float) -> None:
    ol, orr = slew_vector(pl, pr, rl, rr, step)
    assert math.isfinite(ol) and math.isfinite(orr)
    tol = 1e-9 * (1 + abs(pl) + abs(pr))
    assert abs(ol - pl) <= step + tol and abs(orr - pr) <= step + tol
    if all(math.isfinite(x) for x in (rl, rr, rl - pl, rr - pr)):
        dl, dr = rl - pl, rr - pr
        peak = max(abs(dl), abs(dr))
        if peak <= step:
            assert (ol, orr) == (rl, rr)
        elif step > 0:
            # on the straight line prev -> req: the change is one factor times the asked change
            al, ar = (ol - pl) / step, (orr - pr) / step
            assert abs(al * (dr / peak) - ar * (dl / peak)) <= 1e-9


@examples(160)
@given(seed=seeds, picked=picks)
def _slew_property(seed, picked):
    g = Gen(seed, picked)
    r = g.r
    for _ in range(BATCH):
        _check_slew(r.uniform(-12.8, 12.8), r.uniform(-12.8, 12.8), g.f(10), g.f(10),
                    r.choice((0.0, 0.4, r.uniform(0, 5))))
    _count("slew", BATCH)


def test_slew_bounds_change_and_stays_on_segment():
    _slew_property()
    assert COUNT["slew"] >= 40_000 * SCALE
    print(f"slew: {COUNT['slew']} inputs")


# --- the stateful layer under arbitrary sequences ------------------------------------------


def _layer() -> SafetyLayer:
    layer = SafetyLayer(LIMITS, RAMPS, body_mass_kg=150.0, loa=0.6)
    layer.arm()
    layer.request_mode(Mode.WOP)
    return layer


MODES = list(Mode)
KINDS = list(FaultKind)


def _random_op(layer: SafetyLayer, g: Gen) -> None:
    r = g.r
    x = r.random()
    try:
        if layer.fault is None and layer.mode in (Mode.OFF, Mode.ZERO) and x < 0.05:
            layer.arm()  # get back to assisting soon, where the limits matter
            layer.request_mode(r.choice((Mode.WOP, Mode.PHI)))
        elif x < 0.04:
            layer.request_mode(r.choice(MODES))
        elif x < 0.06:
            layer.request_loa(r.choice((r.uniform(0, 0.6), g.f(0.6))))
        elif x < 0.07:
            layer.set_body_mass(r.choice((r.uniform(20, 150), g.f(100))))
        elif x < 0.075:
            layer.trip(r.choice(KINDS), "injected")
        elif x < 0.085:
            layer.clear()
        elif x < 0.09:
            layer.disarm()
    except Refused:
        pass


@examples(120)
@given(seed=seeds, picked=picks)
def _layer_property(seed, picked):
    g = Gen(seed, picked)
    r = g.r
    layer = _layer()
    lim = LIMITS.torque_limit_nm
    for _ in range(BATCH):
        _random_op(layer, g)
        dt = g.dt()
        if r.random() < 0.97:  # mostly plausible controller outputs, sometimes anything
            u = (g.f(0.5), g.f(0.5), g.f(0.5), g.f(0.5)) if r.random() < 0.02 else (
                r.uniform(-1, 1), r.uniform(-1, 1), r.uniform(-1, 1), r.uniform(-1, 1))
        else:
            u = (g.f(), g.f(), g.f(), g.f())
        prev = (layer.tau_l, layer.tau_r)
        was_faulted = layer.fault is not None
        tl, tr = layer.step(dt, *outputs(u))
        assert math.isfinite(tl) and math.isfinite(tr)
        assert within(tl, lim) and within(tr, lim)
        assert 0.0 <= layer.loa <= LIMITS.loa_max
        assert layer.w_wop + layer.w_phi <= 1.0 + 1e-12
        if layer.fault is not None:
            assert (tl, tr) == (0.0, 0.0)
            assert layer.mode is Mode.OFF
        elif not was_faulted:
            eff = dt if (math.isfinite(dt) and dt > 0) else 0.0
            step = LIMITS.slew_nm_per_s * min(eff, MAX_STEP_DT_S)
            assert abs(tl - prev[0]) <= step + 1e-9 and abs(tr - prev[1]) <= step + 1e-9
        if layer.mode is Mode.OFF and not layer.armed:
            assert (tl, tr) == (0.0, 0.0)
    _count("layer", BATCH)


def test_layer_never_exceeds_limit_slew_holds_fault_zeroes():
    _layer_property()
    assert COUNT["layer"] >= 30_000 * SCALE
    print(f"layer: {COUNT['layer']} ticks")


@examples(400)
@given(a=any_float, b=any_float, c=any_float, d=any_float,
       age=st.one_of(st.none(), st.integers(-10**9, 10**9)))
def test_sensor_checks_total_and_nan_first(a, b, c, d, age):
    res = check_joint_state(a, b, c, d, age, LIMITS)
    if not all(math.isfinite(x) for x in (a, b, c, d)):
        assert res is not None and res[0] is FaultKind.NAN
    elif age is None or age > LIMITS.stale_joint_ms * 1e6:
        assert res is not None and res[0] is FaultKind.STALE_JOINT
    elif not all(LIMITS.theta_min_rad <= x <= LIMITS.theta_max_rad for x in (a, b)):
        assert res is not None and res[0] is FaultKind.ROM
    elif max(abs(c), abs(d)) > LIMITS.max_velocity_rad_s:
        assert res is not None and res[0] is FaultKind.VELOCITY
    else:
        assert res is None
    imu = check_imu(a, c, age, 10.0, LIMITS)
    if not (math.isfinite(a) and math.isfinite(c)):
        assert imu is not None and imu[0] is FaultKind.NAN


# --- behaviour a wearer notices ------------------------------------------------------------


def _run(layer: SafetyLayer, seconds: float, u: tuple[float, float, float, float]):
    out = []
    for _ in range(round(seconds / DT)):
        out.append(layer.step(DT, *outputs(u)))
    return out


def test_starts_off_and_assistance_needs_arming():
    layer = SafetyLayer(LIMITS, RAMPS, 75.0, loa=0.4)
    assert layer.mode is Mode.OFF and not layer.armed
    with pytest.raises(Refused, match="not armed"):
        layer.request_mode(Mode.WOP)
    assert layer.step(DT, *outputs((1, 1, 1, 1))) == (0.0, 0.0)


def test_mode_change_fades_in_without_a_step():
    layer = SafetyLayer(LIMITS, RAMPS, 75.0, loa=0.4)
    layer.loa = 0.4  # LOA already ramped: isolate the cross-fade
    layer.arm()
    layer.request_mode(Mode.WOP)
    out = _run(layer, 1.2, (0.1, -0.05, 0.0, 0.0))
    full = 0.4 * 75 * 0.1
    steps = [abs(b[0] - a[0]) for a, b in zip(out, out[1:], strict=False)]
    assert max(steps) <= full * DT / RAMPS.mode_crossfade_s * 1.01  # linear over 1 s
    assert out[249][0] == pytest.approx(full * 0.5, rel=0.01)  # half way after 0.5 s
    assert out[-1] == pytest.approx((full, -full / 2))


def test_wop_to_phi_cross_fades_linearly():
    layer = SafetyLayer(LIMITS, RAMPS, 75.0, loa=0.4)
    layer.loa = 0.4
    layer.arm()
    layer.request_mode(Mode.WOP)
    _run(layer, 1.1, (0.1, 0.1, 0.0, 0.0))
    layer.request_mode(Mode.PHI)
    out = _run(layer, 1.2, (0.1, 0.1, -0.1, -0.1))
    # half way the two controllers cancel; at the end PHI alone
    assert abs(out[249][0]) < 0.05
    assert out[-1][0] == pytest.approx(-3.0)
    assert not layer.needs(Mode.WOP) and layer.needs(Mode.PHI)


def test_loa_ramps_at_configured_rate():
    layer = SafetyLayer(LIMITS, RAMPS, 75.0)
    layer.arm()
    layer.request_mode(Mode.WOP)
    _run(layer, 1.1, (0.1, 0.1, 0, 0))  # fully faded in at LOA 0
    layer.request_loa(0.4)
    out = _run(layer, 2.5, (0.1, 0.1, 0, 0))
    assert out[499][0] == pytest.approx(0.2 * 75 * 0.1, rel=0.01)  # 20 %/s for 1 s
    assert out[-1][0] == pytest.approx(0.4 * 75 * 0.1)


def test_vector_saturation_keeps_ratio():
    layer = SafetyLayer(LIMITS, RAMPS, 150.0, loa=0.6)
    layer.loa = 0.6
    layer.arm()
    layer.request_mode(Mode.WOP)
    out = _run(layer, 1.5, (0.5, -0.25, 0, 0))  # asks 45 / -22.5 N·m
    assert out[-1] == pytest.approx((10.0, -5.0))
    assert layer.saturation == pytest.approx(10 / 45)


def test_fault_zeroes_at_once_latches_and_clear_returns_to_off():
    layer = SafetyLayer(LIMITS, RAMPS, 75.0, loa=0.4)
    layer.loa = 0.4
    layer.arm()
    layer.request_mode(Mode.WOP)
    assert _run(layer, 1.1, (0.2, 0.2, 0, 0))[-1][0] > 5.0
    layer.trip(FaultKind.STALE_JOINT, "encoder stream stopped", t_ns=123)
    assert layer.step(DT, *outputs((0.2, 0.2, 0, 0))) == (0.0, 0.0)
    assert _run(layer, 0.5, (0.2, 0.2, 0, 0))[-1] == (0.0, 0.0)
    with pytest.raises(Refused, match="clear first"):
        layer.request_mode(Mode.ZERO)
    layer.trip(FaultKind.NAN, "second cause")  # the first cause is kept
    assert layer.fault is not None and layer.fault.kind is FaultKind.STALE_JOINT
    cleared = layer.clear()
    assert cleared is not None and cleared.detail == "encoder stream stopped"
    assert layer.mode is Mode.OFF and not layer.armed
    assert layer.step(DT, *outputs((0.2, 0.2, 0, 0))) == (0.0, 0.0)
    assert [f.kind for f in layer.history] == [FaultKind.STALE_JOINT]


def test_nan_controller_output_is_a_fault_only_when_used():
    layer = SafetyLayer(LIMITS, RAMPS, 75.0, loa=0.4)
    layer.arm()
    layer.request_mode(Mode.WOP)
    layer.step(DT, *outputs((0.1, 0.1, math.nan, math.nan)))  # PHI not in use: ignored
    assert layer.fault is None
    layer.step(DT, *outputs((0.1, math.inf, 0, 0)))
    assert layer.fault is not None and layer.fault.kind is FaultKind.NAN


def test_disarm_fades_within_stop_fade():
    layer = SafetyLayer(LIMITS, RAMPS, 75.0, loa=0.4)
    layer.loa = 0.4
    layer.arm()
    layer.request_mode(Mode.PHI)
    _run(layer, 1.1, (0, 0, 0.3, 0.3))
    layer.disarm()
    out = _run(layer, RAMPS.stop_fade_s + 2 * DT, (0, 0, 0.3, 0.3))
    assert out[0][0] > 8.0 and out[-1] == (0.0, 0.0)
    assert not layer.armed and layer.mode is Mode.OFF


def test_refusals_say_why():
    layer = SafetyLayer(LIMITS, RAMPS, 75.0, imu_available=False)
    layer.arm()
    with pytest.raises(Refused, match="IMU"):
        layer.request_mode(Mode.PHI)
    with pytest.raises(Refused, match="60"):
        layer.request_loa(0.61)
    with pytest.raises(Refused, match="unknown mode"):
        layer.request_mode("fast")
    layer.request_mode(Mode.WOP)
    with pytest.raises(Refused, match="not assisting"):
        layer.set_body_mass(80)


def test_encoder_jump_detected():
    assert check_encoder_jump(0.10, 0.11, DT, "theta_l", LIMITS) is None  # 5 rad/s
    res = check_encoder_jump(0.10, 0.20, DT, "theta_l", LIMITS)  # 50 rad/s
    assert res is not None and res[0] is FaultKind.VELOCITY and "theta_l" in res[1]
    assert check_encoder_jump(0.1, 0.5, 0.0, "theta_l", LIMITS) is None


def test_imu_staleness_and_range():
    assert check_imu(0.2, 1.0, 1_000_000, 10.0, LIMITS) is None
    assert check_imu(0.2, 1.0, 11_000_000, 10.0, LIMITS)[0] is FaultKind.STALE_IMU
    assert check_imu(0.2, 1.0, None, 10.0, LIMITS)[0] is FaultKind.STALE_IMU
    assert check_imu(3.0, 1.0, 0, 10.0, LIMITS)[0] is FaultKind.ROM


def test_limit_above_rating_is_capped_at_rating():
    layer = SafetyLayer(LimitsConfig(torque_limit_nm=100.0), RAMPS, 150.0, loa=0.6)
    layer.loa = 0.6
    layer.arm()
    layer.request_mode(Mode.WOP)
    out = _run(layer, 1.5, (5.0, 5.0, 0, 0))
    assert max(abs(x) for pair in out for x in pair) == pytest.approx(12.8)


def test_bad_construction_rejected():
    with pytest.raises(ValueError, match="torque_limit_nm"):
        SafetyLayer(LimitsConfig(torque_limit_nm=math.nan), RAMPS, 75.0)
    with pytest.raises(ValueError, match="body_mass_kg"):
        SafetyLayer(LIMITS, RAMPS, 5.0)
