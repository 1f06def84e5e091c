"""The pure step, cycle by cycle on an injected clock: every fault kind zeroes the torque on the
cycle that finds it and latches; ramps, cross-fades and reloads move at their configured rates;
the MCU session turns the board's news into the right findings. No threads, no processes."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from firmware_protocol.client import FirmwareIdentity, JointPair, LinkHealth, Status
from firmware_protocol.codec import Fault, ResetCause, State
from firmware_protocol.sim.gait import FourierGait
from movexd.config import Config
from movexd.controller import load_controller
from movexd.imu.attitude import MountingCalibration, phi_and_rate
from movexd.imu.sample import ImuSample
from movexd.imu.sim import SimulatedImu
from movexd.mcu import STATUS_GRACE_NS, McuSession
from movexd.safety import FaultKind, Mode
from movexd.step import StepInputs, Stepper
from tests.daemon_proc import REPO

PERIOD = 2_000_000
SPECS = {m: load_controller(REPO / "config" / "controllers" / f"{m}.yaml") for m in ("wop", "phi")}


def cfg(**limits) -> Config:
    c = Config()
    c = replace(c, subject=replace(c.subject, loa=0.35))
    if limits:
        c = replace(c, limits=replace(c.limits, **limits))
    return c


class Feed:
    """A walking wearer's inputs, one cycle at a time."""

    def __init__(self, c: Config | None = None) -> None:
        self.c = c or cfg()
        self.st = Stepper(self.c, SPECS)
        self.inp = StepInputs()
        self.gait = FourierGait()
        self.imu = SimulatedImu(self.gait, seed=2, gyro_noise_rad_s=1.4e-3,
                                attitude_noise_rad=1e-4)
        self.t = 1_000_000_000
        self.k = 0
        self.joints = True
        self.imu_on = True
        self.imu_nan = False
        self.offset_r = 0.0

    def cycle(self, n: int = 1) -> tuple:
        rec = None
        for _ in range(n):
            self.t += PERIOD
            self.k += 1
            g = self.gait.sample(self.k * PERIOD / 1e9)
            inp = self.inp
            inp.now_ns = self.t
            inp.joint_new = self.joints
            if self.joints:
                inp.raw_l = round(g.theta_l * 1e4) / 1e4
                inp.raw_r = round((g.theta_r + self.offset_r) * 1e4) / 1e4
                inp.vel_l, inp.vel_r = g.dtheta_l, g.dtheta_r
                inp.sample_ns = inp.rx_ns = self.t - 200_000
            inp.imu_new = self.imu_on
            if self.imu_on:
                q, w = self.imu._noisy(self.k * PERIOD / 1e9)
                smp = ImuSample(0x82, self.t, q, None, w, True, True, 2, 0, None, {})
                inp.imu_invalid = "IMU quaternion is not finite" if self.imu_nan else None
                inp.phi, inp.dphi = phi_and_rate(smp, MountingCalibration())
            rec = self.st.step(inp)
            inp.faults.clear()
        return rec

    def request(self, op: str, **args) -> object:
        return self.st.apply(op, args)

    def assist(self, mode: str) -> None:
        self.cycle(5)
        self.request("arm")
        self.request("mode", mode=mode)
        self.cycle(1200)  # LOA ramp (35 % at 20 %/s) and the 1 s cross-fade done
        s = self.st.safety
        assert s.fault is None and s.loa == pytest.approx(0.35)
        assert max(abs(self.st.tau_l), abs(self.st.tau_r)) > 0.0

    def until_fault(self, limit: int) -> int:
        for n in range(1, limit + 1):
            self.cycle()
            if self.st.safety.fault is not None:
                return n
        raise AssertionError(f"no fault within {limit} cycles")


def latched(f: Feed, kind: FaultKind, undo=None) -> None:
    s = f.st.safety
    assert s.fault is not None and s.fault.kind is kind, s.fault
    assert (f.st.tau_l, f.st.tau_r) == (0.0, 0.0)  # on the very cycle
    f.cycle(20)
    if undo is not None:
        undo()
        f.cycle(5)
    assert (f.st.tau_l, f.st.tau_r) == (0.0, 0.0) and s.target_mode is Mode.OFF
    with pytest.raises(Exception, match="faulted"):
        f.request("mode", mode="zero")
    assert f.request("clear")["kind"] == kind.value
    assert s.target_mode is Mode.OFF and s.fault is None


def test_pairs_that_stop_are_stale_after_exactly_the_limit_in_cycles():
    f = Feed()
    f.assist("wop")
    f.joints = False
    n = f.until_fault(100)
    # older than the limit: 10 ms at 500 Hz is 5 cycles, so the 6th cycle without a pair
    assert n == f.st.joint_stale_cycles + 1
    f.joints = True
    latched(f, FaultKind.STALE_JOINT)


def test_imu_that_stops_is_stale_in_phi_and_harmless_in_wop():
    f = Feed()
    f.assist("wop")
    f.imu_on = False
    f.cycle(200)
    assert f.st.safety.fault is None
    f.imu_on = True
    f.request("mode", mode="phi")
    f.cycle(600)
    f.imu_on = False
    assert f.until_fault(100) == f.st.imu_stale_cycles + 1
    f.imu_on = True
    latched(f, FaultKind.STALE_IMU)


def test_an_invalid_imu_sample_is_a_nan_fault_on_its_cycle():
    f = Feed()
    f.assist("phi")
    f.imu_nan = True
    assert f.until_fault(5) == 1
    f.imu_nan = False
    latched(f, FaultKind.NAN)


def test_range_of_motion():
    f = Feed()
    f.assist("wop")
    f.offset_r = 2.5
    assert f.until_fault(5) == 1
    latched(f, FaultKind.ROM)


def test_an_encoder_jump():
    f = Feed()
    f.assist("wop")
    f.offset_r = 0.2  # 0.2 rad in one 2 ms sample: 100 rad/s
    assert f.until_fault(5) == 1
    latched(f, FaultKind.VELOCITY)


@pytest.mark.parametrize("kind", [FaultKind.MCU_FAULT, FaultKind.MCU_RESET, FaultKind.OVERRUN,
                                  FaultKind.LINK])
def test_faults_found_outside_the_step_zero_it_on_that_cycle(kind):
    f = Feed()
    f.assist("phi")
    f.inp.faults.append((kind, "injected"))
    f.cycle()
    latched(f, kind)


def test_ramps_and_cross_fades_move_at_their_configured_rates():
    f = Feed()
    s = f.st.safety
    f.cycle(5)
    f.request("arm")
    f.request("mode", mode="wop")
    loa = []
    for _ in range(300):
        f.cycle()
        loa.append(s.loa)
    steps = [b - a for a, b in zip(loa, loa[1:], strict=False) if b > a]
    assert max(steps) == pytest.approx(f.c.ramps.loa_rate_per_s * PERIOD / 1e9)
    f.cycle(1500)
    assert s.w_wop == 1.0
    f.request("mode", mode="phi")
    f.cycle(250)  # half-way through the 1 s cross-fade
    assert s.w_phi == pytest.approx(0.5, abs=0.01) and s.w_wop + s.w_phi <= 1.0
    f.cycle(300)
    assert s.w_phi == 1.0 and s.w_wop == 0.0
    f.request("disarm")
    ticks = 0
    while s.armed:
        f.cycle()
        ticks += 1
    assert ticks * PERIOD / 1e9 <= f.c.ramps.stop_fade_s + 0.02  # the fade, then the slew


def test_a_reload_cross_fades_within_the_slew_limit():
    f = Feed()
    f.assist("phi")
    other = {m: load_controller(REPO / "config" / "controllers" / f"{m}.yaml")
             for m in ("wop", "phi")}
    # a different PHI: the same file with its coefficients halved
    half = replace(other["phi"], coefficients={k: v / 2 for k, v in
                                               other["phi"].coefficients.items()})
    taus = []
    f.request("reload", controllers={"wop": other["wop"], "phi": half})
    for _ in range(int(f.c.ramps.mode_crossfade_s * 500) + 20):
        f.cycle()
        taus.append((f.st.tau_l, f.st.tau_r))
    slew = f.c.limits.slew_nm_per_s * PERIOD / 1e9
    worst = max(max(abs(a[0] - b[0]), abs(a[1] - b[1])) for a, b in zip(taus, taus[1:],
                                                                        strict=False))
    assert worst <= slew + 1e-9
    assert f.st._old is None  # the old controllers are gone after the cross-fade
    # and what runs now is the new one: half the command of the old at the same state
    u_new = f.st.phi_ctrl(0.3, -0.1, 1.0, -1.0, 0.2, 1.0)[0]
    u_old = other["phi"].compile()(0.3, -0.1, 1.0, -1.0, 0.2, 1.0)[0]
    assert u_new == pytest.approx(u_old / 2)


# ------------------------------------------------------------------------------ MCU session


class _Client:
    def __init__(self) -> None:
        self.handshake_ok = True
        self.handshake_error = None
        self.identity = None
        self.mcu_time = None
        self.status = None
        self.pair = JointPair()
        self.errors = 0

    @property
    def health(self) -> LinkHealth:
        return LinkHealth(0, self.errors, 0, 0, 0, 0, 0, 0, 0, 0)


def test_the_mcu_session_names_a_reboot_with_its_cause():
    c = _Client()
    m = McuSession(c, Config())
    assert m.cycle(1) == []
    m.mark_armed(1)
    c.handshake_ok = False  # the client saw the board's clock go back
    c.mcu_time = (100, 5_000)
    assert m.cycle(2) == [] and not m.armed  # waits for the VERSION that names the cause
    c.identity = FirmwareIdentity((2, 0), (0, 1, 0), 1, ResetCause.IWDG, 1, 1, 6_000)
    found = m.cycle(3)
    assert found == [(FaultKind.MCU_RESET, "MCU reset detected (reset cause IWDG); "
                                           "handshake lost")]


def test_the_mcu_session_judges_status_and_link_health():
    c = _Client()
    m = McuSession(c, Config())
    m.mark_armed(0)
    c.status = Status(State.IDLE, Fault.NONE, (), 0, 0, 7, STATUS_GRACE_NS // 2)
    assert m.cycle(1) == [] and m.armed  # within the grace after ARM
    c.status = Status(State.IDLE, Fault.NONE, (), 0, 0, 8, STATUS_GRACE_NS * 2)
    assert m.cycle(2) == [(FaultKind.MCU_FAULT, "MCU left ARMED unexpectedly (state IDLE)")]
    c.status = Status(State.FAULT, Fault.OVERTEMP, (Fault.OVERTEMP,), 0, 0, 9, 10**10)
    kinds = [k for k, _ in m.cycle(3)]
    assert kinds == [FaultKind.MCU_FAULT]
    # corrupted frames: 8 within 100 ms (judged every 10 cycles)
    for t in range(4, 40):
        c.errors += 1
        found = m.cycle(t * 1_000_000)
        if found:
            assert found[0][0] is FaultKind.LINK
            break
    else:
        raise AssertionError("no link fault")
    assert math.isfinite(t)
