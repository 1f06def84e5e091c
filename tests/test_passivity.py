"""The run-time passivity monitor: energy tanks in the safety layer, driven tick by tick with an
injected dt (no daemon, no clock): what a wearer would notice is the torque, the fade and the
fault, and that the command never delivers more than the tanks hold."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from movexd.config import LimitsConfig, PassivityConfig, RampsConfig, parse_config
from movexd.controller import ControllerSpec, load_controller
from movexd.passivity import EnergyTank
from movexd.safety import NO_OUTPUT, FaultKind, Mode, SafetyLayer
from movexd.tools.fit import passivity as P

DT = 0.002
LIMITS = LimitsConfig(torque_limit_nm=10.0, slew_nm_per_s=200.0, loa_max=0.6)
RAMPS = RampsConfig(loa_rate_per_s=0.2, mode_crossfade_s=0.2, stop_fade_s=0.25)
TANK = PassivityConfig(tank_capacity_j=5.0, fade_start=0.5, reserve=0.1)
SHIPPED = Path(__file__).resolve().parents[1] / "config" / "controllers"


def _layer(mode: Mode, loa: float = 0.4, mass: float = 75.0, tank: PassivityConfig = TANK,
           limits: LimitsConfig = LIMITS) -> SafetyLayer:
    layer = SafetyLayer(limits, RAMPS, mass, passivity=tank)
    layer.loa = layer.loa_target = loa
    layer.arm()
    layer.request_mode(mode)
    return layer


def _fade_in(layer, mode, out, ticks=200):
    for _ in range(ticks):
        layer.step(DT, *((out, NO_OUTPUT) if mode is Mode.WOP else (NO_OUTPUT, out)), 0.0, 0.0)


# a loop that encloses area: the right hip smaller and a sixth of a period behind
SKEW = {"amp": 0.8, "amp_r": 0.3, "lag": math.pi / 3}


def _swing(t: float, f: float = 1.0, amp: float = 0.5, amp_r: float | None = None,
           lag: float = math.pi) -> tuple[float, float, float, float]:
    """Hips swinging, the right `lag` behind the left: theta_l, theta_r, dtheta_l, dtheta_r."""
    w = 2 * math.pi * f
    b = amp if amp_r is None else amp_r
    return (amp * math.sin(w * t), b * math.sin(w * t - lag), amp * w * math.cos(w * t),
            b * w * math.cos(w * t - lag))


def _run(layer, mode, ev, seconds, t0=0.0, phi_of=lambda tl, tr: tr, **swing):
    """Step `seconds` of the swing; per tick (tau_l, tau_r, delivered power)."""
    out = []
    for i in range(round(seconds / DT)):
        tl, tr, dl, dr = _swing(t0 + i * DT, **swing)
        o = ev(tl, tr, dl, dr, phi_of(tl, tr), dr)
        args = (o, NO_OUTPUT) if mode is Mode.WOP else (NO_OUTPUT, o)
        tau = layer.step(DT, *args, dl, dr)
        out.append((tau[0], tau[1], tau[0] * dl + tau[1] * dr))
    return np.array(out)


def test_leak_injection_is_drawn_from_the_tank_and_fades_smoothly():
    # u = alpha * dtheta_own as a leak (negative damping, alpha > 0): injects every stride
    spec = ControllerSpec("phi", {"p_dg": 0.05})
    ev = spec.compile()
    layer = _layer(Mode.PHI)
    _fade_in(layer, Mode.PHI, ev(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    tank = layer.tank
    assert tank.level_j == TANK.tank_capacity_j
    rec = _run(layer, Mode.PHI, ev, 8.0)
    assert layer.fault is None  # the leak alone cannot empty a tank: its share fades first
    delivered = float(rec[:, 2].sum() * DT)
    drawn = TANK.tank_capacity_j - tank.level_j
    assert delivered == pytest.approx(drawn, rel=1e-9, abs=1e-9)  # every joule was booked
    assert delivered <= TANK.tank_capacity_j
    # per hip: the non-passive energy each hip received (symmetric swing: half each)
    assert tank.np_l_j + tank.np_r_j == pytest.approx(drawn, rel=1e-9)
    assert tank.np_l_j == pytest.approx(tank.np_r_j, rel=1e-3)
    # faded: the leak share is nearly gone, the level is at the reserve
    assert layer.fade < 0.05 and tank.level_j < 1.05 * TANK.reserve * TANK.tank_capacity_j
    # never a step: the command moves at most the slew limit per tick
    assert np.abs(np.diff(rec[:, 0])).max() <= LIMITS.slew_nm_per_s * DT + 1e-9
    # and the fade itself is continuous: torque amplitude decays over many strides
    peaks = [np.abs(rec[i:i + 500, 0]).max() for i in range(0, len(rec), 500)]
    assert peaks[0] > 1.0 and peaks[-1] < 0.1 * peaks[0]
    assert all(b <= a * 1.0001 for a, b in zip(peaks[1:], peaks[2:], strict=False))


def test_conservative_controller_draws_nothing_unsaturated_and_is_booked_when_saturated():
    spec = ControllerSpec("wop", {"c_lin": -1.0, "c_cross": 0.4})  # a spring: lossless
    ev = spec.compile()
    layer = _layer(Mode.WOP, loa=0.2, mass=50.0)  # gain 10 kg: unsaturated
    _fade_in(layer, Mode.WOP, ev(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    tank = layer.tank
    _run(layer, Mode.WOP, ev, 1.0)
    r1 = tank.residual_j
    rec = _run(layer, Mode.WOP, ev, 2.0, t0=1.0)  # two more whole periods
    assert layer.saturation == 1.0
    assert abs(rec[:, 2].sum() * DT) < 1e-9  # a spring gives back what it took
    assert tank.level_j == pytest.approx(TANK.tank_capacity_j, abs=1e-12)
    assert tank.drawn_j == tank.refilled_j == 0.0  # a spring: nothing for the tank
    assert abs(tank.residual_j - r1) < 1e-9  # and its ledger closes over whole periods
    # the same spring saturated on a loop that encloses area (right hip a quarter behind):
    # the safety layer's scaling does work the spring does not, and the tanks book it; what
    # they do not book is the spring's part (zero per period)
    sat = LimitsConfig(torque_limit_nm=2.0, slew_nm_per_s=5000.0, loa_max=0.6)
    layer = _layer(Mode.WOP, loa=0.6, mass=100.0, limits=sat,
                   tank=PassivityConfig(tank_capacity_j=1000.0, fade_start=0.5, reserve=0.1))
    _fade_in(layer, Mode.WOP, ev(0.0, _swing(0.0, **SKEW)[1], 0.0, 0.0, 0.0, 0.0))
    t = layer.tank
    before = t.drawn_j - t.refilled_j + t.residual_j + t.stored_j
    rec = _run(layer, Mode.WOP, ev, 3.0, **SKEW)
    booked = t.drawn_j - t.refilled_j + t.residual_j + t.stored_j - before
    delivered = rec[:, 2].sum() * DT
    assert np.mean(np.abs(rec[:, 0]) >= 2.0 - 1e-9) > 0.3  # saturated a third of the time
    assert delivered == pytest.approx(booked, abs=1e-9)  # every joule is in the books
    assert t.drawn_j - t.refilled_j > 0.5  # and the saturation's part is in the tank's


def test_empty_tank_with_persisting_injection_latches_a_passivity_fault():
    # a lossless spring saturated so hard that the scaling injects (about 0.4 J a period on
    # this loop): once the tanks are empty the command would deliver more than they held ->
    # fault, zero torque
    spec = ControllerSpec("wop", {"c_lin": -1.0, "c_cross": 0.4})
    ev = spec.compile()
    sat = LimitsConfig(torque_limit_nm=2.0, slew_nm_per_s=5000.0, loa_max=0.6)
    small = PassivityConfig(tank_capacity_j=20.0, fade_start=0.5, reserve=0.1)
    layer = _layer(Mode.WOP, loa=0.6, mass=100.0, limits=sat, tank=small)
    _fade_in(layer, Mode.WOP, ev(0.0, _swing(0.0, **SKEW)[1], 0.0, 0.0, 0.0, 0.0))
    rec = _run(layer, Mode.WOP, ev, 60.0, **SKEW)
    assert layer.fault is not None and layer.fault.kind is FaultKind.PASSIVITY
    assert "empty" in layer.fault.detail
    k = int(np.flatnonzero(np.abs(rec[:, :2]).max(axis=1) > 0)[-1]) + 1
    assert 1000 < k < len(rec) - 1000  # it ran, then stopped for good: latched at zero
    assert rec[:k, 2].sum() * DT <= small.tank_capacity_j + 1e-12  # never more than held
    assert layer.mode is Mode.OFF
    with pytest.raises(Exception, match="clear first"):
        layer.request_mode(Mode.WOP)
    layer.clear()
    layer.arm()  # a new session: full tanks
    assert layer.tank.level_j == small.tank_capacity_j


def test_damping_refills_the_tank_up_to_its_capacity():
    # a leak that injects plus damping that absorbs more: the tank ends full, never above
    spec = ControllerSpec("phi", {"p_dg": 0.02, "d_visc": -0.05})
    ev = spec.compile()
    layer = _layer(Mode.PHI)
    _fade_in(layer, Mode.PHI, ev(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    layer.tank.level_j = 1.0  # start low
    _run(layer, Mode.PHI, ev, 4.0)
    t = layer.tank
    assert t.level_j == t.capacity_j
    assert t.refilled_j > 0.0 and t.drawn_j == 0.0  # each tick books net: damping won


def test_gain_changes_are_booked_with_the_stored_energy():
    """Ramping LOA while a spring is deflected changes the energy it holds: the tanks book
    -dg * Phi, so delivered = change of g * Phi + drawn from the tanks, exactly."""
    spec = ControllerSpec("wop", {"c_lin": -1.0})
    ev = spec.compile()
    layer = _layer(Mode.WOP, loa=0.1)
    _fade_in(layer, Mode.WOP, ev(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    layer.request_loa(0.5)
    t = layer.tank
    start = t.drawn_j - t.refilled_j + t.residual_j + t.stored_j
    res0 = t.residual_j
    delivered = 0.0
    n = round(2.0 / DT)  # LOA ramps 0.1 -> 0.5 in 2 s while swinging
    for i in range(n):
        tl, tr, dl, dr = _swing(i * DT)
        tau = layer.step(DT, ev(tl, tr, dl, dr, 0.0, 0.0), NO_OUTPUT, dl, dr)
        delivered += (tau[0] * dl + tau[1] * dr) * DT
    booked = t.drawn_j - t.refilled_j + t.residual_j + t.stored_j - start
    # exact, tick by tick: what the command delivered is the change of what the spring holds
    # plus what the books hold
    assert delivered == pytest.approx(booked, abs=1e-9)
    # the ramp is booked in the lossless ledger: -integral(dg * Phi), here a debit (the gain
    # rose while the spring was deflected: it now holds more it could give back)
    g = [0.1 * 75 + 0.2 * 75 * DT * k for k in range(n)]
    phi = [-0.5 * (_swing(k * DT)[0] ** 2 + _swing(k * DT)[1] ** 2) for k in range(n)]
    expect = -sum((g[k] - g[k - 1]) * phi[k] for k in range(1, n))
    assert t.residual_j - res0 == pytest.approx(expect, rel=0.02) and expect > 0.5


def test_tank_arithmetic():
    t = EnergyTank(10.0, 0.5, 0.1)
    assert (t.fade_at(10.0), t.fade_at(5.0), t.fade_at(3.0), t.fade_at(1.0), t.fade_at(0.0)) == (
        1.0, 1.0, 0.5, 0.0, 0.0)
    # account(dt, P_np left, P_np right, damping power, lossless power, S)
    assert t.account(0.01, 100.0, 0.0, 0.0, 0.0, 0.0) is None  # 1 J through the left hip
    assert t.level_j == pytest.approx(9.0) and t.np_l_j == pytest.approx(1.0) and t.np_r_j == 0
    # the lossless part delivering 4 J that its potential did not hold (a gain change): the
    # lossless ledger, not the tank, and the budget shrinks by as much
    assert t.account(0.01, 0.0, 0.0, 0.0, 400.0, 0.0) is None
    assert t.level_j == pytest.approx(9.0) and t.available_j == pytest.approx(5.0)
    assert t.fade == 1.0
    assert t.account(0.01, 0.0, 0.0, 0.0, -400.0, 0.0) is None  # and 4 J back
    assert t.available_j == pytest.approx(9.0)
    assert t.account(0.01, 0.0, 0.0, 200.0, 0.0, 0.0) is None  # damping absorbed 2 J: refill
    assert t.level_j == pytest.approx(10.0) and t.refilled_j == pytest.approx(2.0)
    assert t.account(0.01, 0.0, -1000.0, 0.0, 0.0, 0.0) is None  # refill, up to the cap
    assert t.level_j == 10.0
    assert t.account(1.0, 7.5, 3.0, 0.0, 0.0, 0.0) == "empty"  # would go below zero
    assert t.level_j == 10.0  # left as it was
    assert t.account(0.01, math.nan, 0.0, 0.0, 0.0, 0.0) == "not finite"
    assert t.account(0.01, 350.0, 350.0, 0.0, 0.0, 0.0) is None  # 7 J: down to 3 J
    assert t.fade == pytest.approx(0.5)
    # the conservative part moving up its potential by 2 J (it gives what S says): no draw,
    # but 2 J are held back from the budget
    assert t.account(0.01, 0.0, 0.0, 0.0, 200.0, 2.0) is None
    assert t.level_j == pytest.approx(3.0) and t.available_j == pytest.approx(1.0)
    assert t.fade == 0.0 and t.residual_j == pytest.approx(0.0)
    assert t.account(0.01, 0.0, 0.0, 0.0, 150.0, 3.5) == "empty"  # more than is left
    assert t.account(0.01, 0.0, 0.0, 0.0, -700.0, -5.0) is None  # back below standing
    assert t.level_j == pytest.approx(3.0) and t.available_j == pytest.approx(3.0)
    with pytest.raises(ValueError, match="reserve"):
        EnergyTank(10.0, 0.1, 0.5)


def test_non_finite_rate_is_a_nan_fault_not_a_silent_tank():
    spec = ControllerSpec("wop", {"c_lin": -1.0})
    ev = spec.compile()
    layer = _layer(Mode.WOP)
    _fade_in(layer, Mode.WOP, ev(0.1, 0.0, 0.0, 0.0, 0.0, 0.0))
    assert layer.step(DT, ev(0.1, 0.0, 0.0, 0.0, 0.0, 0.0), NO_OUTPUT, math.nan, 0.0) == (
        0.0, 0.0)
    assert layer.fault is not None and layer.fault.kind is FaultKind.NAN


def test_passivity_config_keys():
    cfg = parse_config({"passivity": {"tank_capacity_j": 12.5, "fade_start_percent": 40,
                                      "reserve_percent": 5}})
    assert cfg.passivity == PassivityConfig(12.5, 0.4, 0.05)
    from movexd.config import ConfigError

    with pytest.raises(ConfigError, match="passivity.reserve_percent"):
        parse_config({"passivity": {"fade_start_percent": 20, "reserve_percent": 30}})
    with pytest.raises(ConfigError, match="passivity.tank_capacity_j"):
        parse_config({"passivity": {"tank_capacity_j": -1}})


# ------------------------------------------------------------------ shipped controllers


def test_shipped_wop_is_lossless_on_random_closed_loops():
    spec = load_controller(SHIPPED / "wop.yaml")
    loops = P.adversarial_loops(1000, 2023)
    r = P.loop_energies(spec, loops)
    assert r["n"] == 1000 and r["max_abs_j_per_kg"] <= 1e-6
    assert set(r["by_class"]) == set(P.CLASSES)
    assert all(basis_cls in ("cons", "gyro") for basis_cls in
               {__import__("movexd.controller.basis", fromlist=["get"]).get(k).cls
                for k in spec.nonzero})


def test_shipped_wop_through_the_safety_layer_saturated():
    """With saturation active, what the command delivers beyond the lossless part is in the
    tanks' books (to 1e-6 J/kg), and no loop ever gets more than the tanks held."""
    spec = load_controller(SHIPPED / "wop.yaml")
    cfg = parse_config({})
    r = P.through_safety(spec, P.adversarial_loops(1000, 2023)[:60], cfg, 60.0)
    assert r["saturated_fraction"] > 0.2
    # the lossless part: no net energy over a whole period through the safety layer
    assert r["worst_lossless_j_per_kg"] <= 1e-6
    # every joule the command delivered is in the books, and never more than the capacity
    assert r["worst_unaccounted_j_per_kg"] <= 1e-6
    assert r["worst_j"] <= r["tank_capacity_j"]


def test_shipped_phi_adversarial_loops_never_exceed_the_tanks():
    spec = load_controller(SHIPPED / "phi.yaml")
    cfg = parse_config({})
    loops = P.adversarial_loops(1000, 2023)
    r = P.loop_energies(spec, loops)
    assert r["worst_j_per_kg"] > 0.1  # PHI's leak terms do inject: that is what the tank is for
    ts = P.through_safety(spec, loops[:60], cfg, 26.25)
    assert ts["worst_j"] <= ts["tank_capacity_j"] and ts["worst_unaccounted_j_per_kg"] <= 1e-6
