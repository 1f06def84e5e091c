"""Decisions of the real Daemon tick, driven deterministically (tests/tickrig.py): sensor
cross-checks per mode, and requests judged where they take effect."""

from __future__ import annotations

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
    for i in range(200):
        rig.step()
        if rig.fault():
            break
    assert rig.fault() == "frozen_encoder"
    assert f"theta_{side}" in rig.d.safety.fault.detail
    # the 150 ms window (counted from the last sample that moved), plus the wait for enough
    # motion elsewhere
    assert 74 <= i + 1 <= 75 + 40
    assert rig.torque == (0.0, 0.0) and rig.client.sent[-1][:2] == (0.0, 0.0)
    assert "DISARM" in rig.client.requests


def test_a_frozen_encoder_while_disarmed_is_not_a_fault_and_arming_starts_afresh(rig):
    rig.step(5)
    rig.frozen["l"] = round(rig.gait.sample(rig.k * rig.period_ns / 1e9).theta_l * 1e4) / 1e4
    rig.step(300)
    assert rig.fault() is None  # on a bench nobody wears it: nothing to judge
    rig.request(rig.d.set_mode("wop"))
    arm_k = rig.k
    for _ in range(200):
        rig.step()
        if rig.fault():
            break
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
    for i in range(50):
        rig.step()
        if rig.fault():
            break
    assert rig.fault() == "frozen_imu" and i <= rig.cfg.plausibility.imu_repeat_samples + 1
    assert rig.torque == (0.0, 0.0)


def test_a_reversed_imu_is_a_disagreement_even_in_wop(rig):
    assisting(rig, "wop")
    rig._imu_model.flip()
    rig.step(600)
    assert rig.fault() == "hip_imu_disagree"


def test_calibrate_then_arm_at_once_is_not_applied(tmp_path):
    cal_file = tmp_path / "calibration.json"
    r = TickRig(config(calibration={"file": cal_file}, **LOA), StillStance(0.05, 0.04, 0.02))
    r.step(5)
    cal = r.start(r.d.calibrate(seconds=0.2))
    r.until(r.start(r.d.set_mode("wop")), pace_s=0.002)  # 0.2 s later: armed mid-calibration
    with pytest.raises(Refused, match="calibration not applied"):
        r.until(cal, pace_s=0.002)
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
    for _ in range(2000):
        r.loop.run_until_complete(__import__("asyncio").sleep(0.002))
        if r.d.inbox:  # the apply is posted: put the arm ahead of it in this tick
            break
        r.step()
    apply = r.d.inbox.popleft()
    r.d.post(r.d.safety.arm)
    r.d.inbox.append(apply)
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
    for _ in range(2000):
        r.loop.run_until_complete(__import__("asyncio").sleep(0.002))
        if r.d.inbox:
            break
        r.step()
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
    r.request(r.d.calibrate(seconds=0.1), pace_s=0.002)
    r.step(20)
    assert r.fault() is None
    assert abs(r.d.theta_l) < 1e-3 and abs(r.d.theta_r) < 1e-3
    r.close()
