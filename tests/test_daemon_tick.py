"""Decisions of the real Daemon tick, driven deterministically (tests/tickrig.py): sensor
cross-checks per mode, and requests judged where they take effect."""

from __future__ import annotations

import asyncio
import json

import pytest

from firmware_protocol.sim.gait import StillStance
from movexd.safety import Mode, Refused
from tests.tickrig import TickRig, config

LOA = {"subject": {"loa": 0.35}}


@pytest.fixture
def rig():
    r = TickRig(config(**LOA))
    yield r
    r.close()


def ticks_to_fault(r: TickRig, limit: int) -> int:
    """Ticks run until a fault latched (limit if none did)."""
    for n in range(1, limit + 1):
        r.step()
        if r.fault():
            return n
    return limit


def assisting(r: TickRig, mode: str) -> None:
    r.step(5)
    r.request(r.d.set_mode(mode))
    r.step(1200)  # cross-fade and LOA ramp done
    assert r.fault() is None and max(abs(t) for t in r.torque) > 0.5


@pytest.mark.parametrize("side", ["l", "r"])
def test_a_frozen_hip_encoder_zeroes_the_torque_in_wop(rig, side):
    assisting(rig, "wop")
    g = rig.gait.sample(rig.k * rig.period_ns / 1e9)
    rig.frozen[side] = round((g.theta_l if side == "l" else g.theta_r) * 1e4) / 1e4
    n = ticks_to_fault(rig, 200)
    assert rig.fault() == "frozen_encoder"
    assert f"theta_{side}" in rig.d.safety.fault.detail
    # the 150 ms window (counted from the last sample that moved), plus the wait for enough
    # motion elsewhere
    assert 74 <= n <= 75 + 40
    assert rig.torque == (0.0, 0.0) and rig.client.sent[-1][:2] == (0.0, 0.0)
    assert "DISARM" in rig.client.requests


def test_a_frozen_encoder_while_disarmed_is_not_a_fault_and_arming_starts_afresh(rig):
    rig.step(5)
    rig.frozen["l"] = round(rig.gait.sample(rig.k * rig.period_ns / 1e9).theta_l * 1e4) / 1e4
    rig.step(300)
    assert rig.fault() is None  # on a bench nobody wears it: nothing to judge
    rig.request(rig.d.set_mode("wop"))
    arm_k = rig.k
    ticks_to_fault(rig, 200)
    assert rig.fault() == "frozen_encoder"
    assert rig.k - arm_k >= 70  # the run counts from the arming (~75), not from the bench (0)


def test_a_frozen_imu_stops_phi_but_not_wop(rig):
    assisting(rig, "wop")
    model = rig._imu_model
    model.freeze()
    rig.step(300)
    assert rig.fault() is None  # WOP does not use the IMU
    model.freeze(False)
    rig.step(10)
    rig.request(rig.d.set_mode("phi"))
    rig.step(600)
    assert rig.fault() is None
    model.freeze()
    n = ticks_to_fault(rig, 50)
    assert rig.fault() == "frozen_imu" and n <= rig.cfg.plausibility.imu_repeat_samples + 2
    assert rig.torque == (0.0, 0.0)


def test_a_reversed_imu_is_a_disagreement_even_in_wop(rig):
    assisting(rig, "wop")
    rig._imu_model.flip()
    rig.step(600)
    assert rig.fault() == "hip_imu_disagree"


def until_apply_posted(r: TickRig) -> None:
    """Tick until the calibration's sampling is over and its apply waits in the inbox."""
    started = False
    for _ in range(500):
        r.loop.run_until_complete(asyncio.sleep(0))
        started = started or r.d._cal_window is not None
        if started and r.d._cal_window is None and r.d.cycle.inbox:
            return
        r.step()
    raise AssertionError("the calibration never posted its apply")


def test_calibrate_then_arm_at_once_is_not_applied(tmp_path):
    cal_file = tmp_path / "calibration.json"
    r = TickRig(config(calibration={"file": cal_file}, **LOA), StillStance(0.05, 0.04, 0.02))
    r.step(5)
    cal = r.start(r.d.calibrate(seconds=0.2))
    r.step(100)  # 0.2 s later: armed mid-calibration
    r.until(r.start(r.d.set_mode("wop")))
    with pytest.raises(Refused, match="calibration not applied"):
        r.until(cal)
    assert r.d.cal.theta_zero_l == 0.0 and r.d.cal.theta_zero_r == 0.0
    assert not cal_file.exists()
    assert r.d.safety.target_mode is Mode.WOP and r.fault() is None
    r.close()


def test_calibration_judged_at_the_tick_that_applies_it(tmp_path):
    """The arm lands in the same tick as the calibration's apply (after its sampling ended):
    refused there, not when sampling began."""
    cal_file = tmp_path / "calibration.json"
    r = TickRig(config(calibration={"file": cal_file}, **LOA), StillStance(0.05, 0.04, 0.02))
    r.step(5)
    cal = r.start(r.d.calibrate(seconds=0.1))
    until_apply_posted(r)
    apply = r.d.cycle.inbox.pop()  # put an arm ahead of it, in this same tick
    r.d.cycle.post_request("arm")
    r.d.cycle.inbox.append(apply)
    r.step()
    with pytest.raises(Refused, match="calibration not applied"):
        r.until(cal)
    assert r.d.cal.theta_zero_l == 0.0 and not cal_file.exists()
    r.close()


def test_the_encoder_jump_check_stays_armed_across_an_applied_calibration(tmp_path):
    cal_file = tmp_path / "calibration.json"
    r = TickRig(config(calibration={"file": cal_file}, **LOA), StillStance(0.05, 0.04, 0.02))
    r.step(5)
    cal = r.start(r.d.calibrate(seconds=0.1))
    until_apply_posted(r)
    r.offset["r"] = 0.5  # the encoder slips in the very sample the new zeros first apply to
    r.step()
    result = r.until(cal)
    assert result["theta_zero_r_rad"] == pytest.approx(0.04, abs=1e-4)
    assert json.loads(cal_file.read_text())["theta_zero_r_rad"] == pytest.approx(0.04, abs=1e-4)
    assert r.fault() == "velocity" and "theta_r jumped" in r.d.safety.fault.detail
    r.close()


def test_an_applied_calibration_moves_theta_without_a_jump_fault(tmp_path):
    r = TickRig(config(calibration={"file": tmp_path / "c.json"}, **LOA),
                StillStance(0.30, -0.25, 0.1))
    r.step(5)
    r.request(r.d.calibrate(seconds=0.1))
    r.step(20)
    assert r.fault() is None
    assert abs(r.d.stepper.theta_l) < 1e-3 and abs(r.d.stepper.theta_r) < 1e-3
    r.close()


def test_clear_with_the_board_unreachable_is_refused_with_the_reason(rig):
    from concurrent.futures import Future

    from firmware_protocol.client import RequestTimeout, Status
    from firmware_protocol.codec import Fault, Op, State

    assisting(rig, "wop")
    rig.client.status = Status(State.FAULT, Fault.OVERTEMP, (Fault.OVERTEMP,), 0, 0, 1, rig.t_ns)
    rig.step(2)
    assert rig.fault() == "mcu_fault"

    def unreachable(op, param=0, value=0):
        fut: Future = Future()
        fut.set_exception(RequestTimeout(f"{Op(op).name}: no reply after 8 attempts", Op(op)))
        return fut
    rig.client.submit = unreachable
    with pytest.raises(Refused, match="did not answer CLEAR .*no reply.*fault stays latched"):
        rig.request(rig.d.clear())
    assert rig.fault() == "mcu_fault"
    rig.client.status = None
    with pytest.raises(Refused, match="faulted"):
        rig.request(rig.d.arm())
