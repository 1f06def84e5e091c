"""`movexctl test-torque`: the daemon's side, driven deterministically (tests/tickrig.py).

A small, short torque on one hip of a device nobody wears: from off, through the limits, back
to off; refused unless the configuration says nobody wears it, and stopped by any stop."""

from __future__ import annotations

import pytest

from firmware_protocol.sim.gait import StillStance
from movexd.safety import FaultKind, Mode, Refused
from movexd.telemetry.record import FIELDS, FLAG_TEST_TORQUE
from tests.tickrig import TickRig, config

UNWORN = {"subject": {"unworn": True}}
FLAGS = FIELDS.index("flags")


def make(unworn: bool = True) -> TickRig:
    r = TickRig(config(**(UNWORN if unworn else {})), gait=StillStance())
    r.step(5)
    return r


@pytest.fixture
def rig():
    r = make()
    yield r
    r.close()


def test_refused_unless_the_configuration_says_nobody_wears_it():
    r = make(unworn=False)
    try:
        with pytest.raises(Refused, match=r"test_torque needs subject.unworn: true"):
            r.request(r.d.test_torque("left", 1.0, 0.5))
        r.step(50)
        assert {t for s in r.client.sent for t in s[:2]} == {0.0}
        assert r.d.safety.target_mode is Mode.OFF and "ARM" not in r.client.requests
    finally:
        r.close()


def test_one_hip_slews_in_holds_slews_out_and_the_daemon_returns_to_off(rig):
    n0 = len(rig.client.sent)
    out = rig.request(rig.d.test_torque("right", -1.5, 0.3))
    sent = rig.client.sent[n0:]
    right = [s[1] for s in sent]
    assert all(s[0] == 0.0 for s in sent)  # only the named side
    assert min(right) == -1.5 and max(right) == 0.0  # never beyond the asked torque
    slew = rig.cfg.limits.slew_nm_per_s * rig.period_ns / 1e9
    assert max(abs(b - a) for a, b in zip([0.0, *right], right, strict=False)) <= slew + 1e-12
    held = sum(1 for t in right if t == -1.5)
    period_s = rig.period_ns / 1e9
    # 0.3 s of request, less the ticks the slew took to get there
    assert abs((held + 1.5 / slew) * period_s - 0.3) <= 2 * period_s
    assert right[-1] == 0.0
    assert out["peak_command_nm"] == -1.5 and out["joint"] == "right"
    assert rig.d.safety.target_mode is Mode.OFF and not rig.d.safety.armed
    rig.step(3)
    assert not rig.d.mcu_armed  # the board is disarmed again
    assert "ARM" in rig.client.requests and "DISARM" in rig.client.requests


def test_the_record_flags_the_ticks_that_carry_a_test_torque(rig):
    recs: list = []
    rig.d.cycle.telemetry = type("T", (), {"record": lambda self, r: recs.append(r),
                                           "step_input": lambda self, *a, **k: None})()
    rig.request(rig.d.test_torque("left", 1.0, 0.2))
    flagged = [r for r in recs if r[FLAGS] & FLAG_TEST_TORQUE]
    assert 0.18 <= len(flagged) * rig.period_ns / 1e9 <= 0.22
    assert not recs[-1][FLAGS] & FLAG_TEST_TORQUE


@pytest.mark.parametrize("mode", ["zero", "wop"])
def test_refused_unless_from_off(rig, mode):
    rig.request(rig.d.set_mode(mode))
    rig.step(5)
    with pytest.raises(Refused, match=rf"only from mode off .* mode {mode}"):
        rig.request(rig.d.test_torque("left", 1.0, 0.5))


def test_no_mode_but_off_while_it_runs_and_a_disarm_stops_it(rig):
    task = rig.start(rig.d.test_torque("left", 2.0, 1.0))
    rig.step(40)
    assert rig.torque[0] == 2.0
    with pytest.raises(Refused, match=r"a test torque is running"):
        rig.request(rig.d.set_mode("wop"))
    rig.request(rig.d.set_mode("off"))
    with pytest.raises(Refused, match=r"test torque interrupted \(disarmed\)"):
        rig.until(task)
    assert rig.torque == (0.0, 0.0) and rig.d.safety.target_mode is Mode.OFF


def test_a_fault_during_the_test_zeroes_it_and_latches(rig):
    task = rig.start(rig.d.test_torque("left", 1.0, 1.0))
    rig.step(30)
    rig.joints_silent = True  # the board stops answering
    with pytest.raises(Refused, match=r"test torque interrupted \(fault stale_joint"):
        rig.until(task)
    assert rig.torque == (0.0, 0.0)
    assert rig.d.safety.fault is not None and rig.d.safety.fault.kind is FaultKind.STALE_JOINT


@pytest.mark.parametrize(("joint", "nm", "s", "why"), [
    ("middle", 1.0, 0.5, "joint 'middle' is unknown"),
    ("left", 0.0, 0.5, "out of range"),
    ("left", 2.5, 0.5, "out of range"),
    ("left", float("nan"), 0.5, "out of range"),
    ("left", 1.0, 0.0, "duration"),
    ("left", 1.0, 1.5, "duration"),
])
def test_bounds_are_judged_by_the_safety_layer_too(rig, joint, nm, s, why):
    with pytest.raises(Refused, match=why):
        rig.d.safety.start_test_torque(joint, nm, s)
    assert rig.d.safety.target_mode is Mode.OFF
