"""The simulated STM32 firmware as a pure state machine, driven with an injected clock."""

from __future__ import annotations

import pytest

from firmware_protocol import codec
from firmware_protocol.codec import MSG, Fault, Op, Param, ResetCause, Result, State
from firmware_protocol.sim.gait import GaitSample, ScriptedTrajectory, StillStance
from firmware_protocol.sim.stm32 import (
    ENCODER_RESOLUTION_RAD,
    TICK_NS,
    TORQUE_CEILING_NM,
    Stm32Model,
)

MS = 1_000_000


class Host:
    """A scripted host: encodes frames, feeds them at explicit times, decodes the answers."""

    def __init__(self, model: Stm32Model | None = None, t_ns: int = 0) -> None:
        self.t = t_ns
        self.m = model if model is not None else Stm32Model(now_ns=t_ns, trajectory=StillStance())
        self.counter = 0
        self.token = 0
        self.frames: list[tuple[int, str, dict]] = []  # (t_ns, name, signals)
        self.bad: list[tuple[int, bytes]] = []
        self.advance(10 * MS)  # past BOOT

    def _collect(self, out):
        for can_id, data in out:
            try:
                name, sig = codec.decode(can_id, data)
            except codec.DecodeError:
                self.bad.append((can_id, data))
                continue
            self.frames.append((self.t, name, sig))
        return out

    def advance(self, dt_ns: int, step_ns: int = TICK_NS) -> None:
        end = self.t + dt_ns
        while self.t < end:
            self.t = min(end, self.t + step_ns)
            self._collect(self.m.tick(self.t))

    def send(self, can_id: int, data: bytes):
        return self._collect(self.m.receive(self.t, can_id, data))

    def request(self, op: int, param: int = 0, value: int = 0) -> dict:
        self.token = (self.token + 1) & 0xFF
        out = self.send(*codec.encode("REQUEST", {"op": op, "token": self.token, "param": param,
                                                  "value": value}))
        replies = [codec.decode(i, d)[1] for i, d in out if i == MSG.REPLY]
        assert len(replies) == 1, out
        assert replies[0]["op"] == op and replies[0]["token"] == self.token
        return replies[0]

    def hello(self, version=codec.PROTOCOL_VERSION) -> dict:
        return self.request(Op.HELLO, value=version[0] << 8 | version[1])

    def arm(self, schema=codec.SCHEMA_CRC32) -> dict:
        return self.request(Op.ARM, value=codec.u32_to_i32(schema))

    def torque(self, tau_l: float, tau_r: float, mode: int = 1, counter: int | None = None):
        if counter is None:
            self.counter = (self.counter + 1) & 0xFF
            counter = self.counter
        return self.send(MSG.TORQUE_CMD, codec.encode_torque_cmd(tau_l, tau_r, mode, counter))

    def named(self, name: str) -> list[dict]:
        return [s for _, n, s in self.frames if n == name]


def armed_host(**kw) -> Host:
    h = Host(**kw)
    assert h.hello()["result"] == Result.OK
    assert h.arm()["result"] == Result.OK
    assert h.m.state == State.ARMED
    return h


def test_boot_to_idle_and_periodic_frames():
    h = Host()
    assert h.m.state == State.IDLE
    h.advance(1000 * MS)
    status = h.named("STATUS")
    assert 49 <= len(status) <= 52  # 50 Hz
    assert 9 <= len(h.named("TIME_SYNC")) <= 11  # 10 Hz
    assert 1 <= len(h.named("VERSION_INFO")) <= 2  # 1 Hz
    assert status[-1]["state"] == State.IDLE
    assert [s["counter"] for s in status[:3]] == [0, 1, 2]
    assert h.named("VERSION_INFO")[0]["reset_cause"] == ResetCause.POWER_ON


def test_hello_reports_identity_and_version_mismatch_refuses_arm():
    h = Host()
    n_ver = len(h.named("VERSION_INFO"))
    r = h.hello(version=(codec.PROTOCOL_VERSION[0] + 1, 0))
    assert r["result"] == Result.VERSION_MISMATCH
    assert r["value"] == codec.PROTOCOL_VERSION[0] << 8 | codec.PROTOCOL_VERSION[1]
    assert len(h.named("VERSION_INFO")) == n_ver + 1  # identity sent after HELLO
    assert h.named("SCHEMA_ID")[-1]["schema_crc32"] == codec.SCHEMA_CRC32
    assert h.arm()["result"] == Result.REFUSED_STATE
    assert h.m.state == State.IDLE


def test_arm_refused_before_hello_and_on_schema_mismatch():
    h = Host()
    assert h.arm()["result"] == Result.REFUSED_STATE
    assert h.hello()["result"] == Result.OK
    r = h.arm(schema=codec.SCHEMA_CRC32 ^ 0x1)
    assert r["result"] == Result.SCHEMA_MISMATCH
    assert codec.i32_to_u32(r["value"]) == codec.SCHEMA_CRC32
    assert h.m.state == State.IDLE
    assert h.arm()["result"] == Result.OK


def test_mcu_with_other_schema_refuses_host_schema():
    m = Stm32Model(now_ns=0, trajectory=StillStance(), schema_crc32=0xDEADBEEF)
    h = Host(model=m)
    assert h.hello()["result"] == Result.OK
    assert h.named("SCHEMA_ID")[-1]["schema_crc32"] == 0xDEADBEEF
    assert h.arm()["result"] == Result.SCHEMA_MISMATCH
    assert m.state == State.IDLE


def test_command_timeout_zero_torque_within_one_tick_and_latched():
    h = armed_host()
    for _ in range(20):
        h.torque(5.0, -5.0)
        h.advance(2 * MS)
    assert h.m.applied_torque_nm == pytest.approx((5.0, -5.0))
    last_cmd_t = h.t
    h.torque(5.0, -5.0)
    timeout_ns = codec.CMD_TIMEOUT_MS_DEFAULT * MS
    # step in 50 us so we see exactly when the output goes to zero
    while h.m.state == State.ARMED:
        assert h.m.applied_torque_nm != (0.0, 0.0)
        h.advance(50_000, step_ns=50_000)
    zero_at = h.t - last_cmd_t
    assert timeout_ns <= zero_at <= timeout_ns + TICK_NS
    assert h.m.applied_torque_nm == (0.0, 0.0)
    assert h.m.first_fault == Fault.CMD_TIMEOUT
    ev = h.named("FAULT_EVENT")
    assert [e["code"] for e in ev] == [Fault.CMD_TIMEOUT]
    assert ev[0]["value"] == pytest.approx(timeout_ns * 1e-9, abs=1e-3)
    # latched: new torque commands do nothing, status says FAULT, ARM refused
    h.torque(5.0, 5.0)
    h.advance(100 * MS)
    assert h.m.applied_torque_nm == (0.0, 0.0)
    assert h.named("STATUS")[-1]["state"] == State.FAULT
    assert h.named("STATUS")[-1]["first_fault"] == Fault.CMD_TIMEOUT
    assert h.named("STATUS")[-1]["active_faults"] == codec.fault_mask([Fault.CMD_TIMEOUT])
    assert h.arm()["result"] == Result.FAULT_ACTIVE
    # CLEAR goes to IDLE, never ARMED; then a fresh ARM is needed
    assert h.request(Op.CLEAR)["result"] == Result.OK
    assert h.m.state == State.IDLE
    h.torque(5.0, 5.0)
    assert h.m.applied_torque_nm == (0.0, 0.0)
    assert h.arm()["result"] == Result.OK


def test_polls_and_other_frames_do_not_feed_the_timeout():
    h = armed_host()
    h.torque(1.0, 1.0)
    t_cmd = h.t
    c = h.counter
    while h.m.state == State.ARMED:
        h.request(Op.GET_CONFIG, param=Param.CMD_TIMEOUT_MS)  # status poll
        h.request(Op.HELLO, value=1 << 8)
        h.request(Op.ARM, value=codec.u32_to_i32(codec.SCHEMA_CRC32))  # already armed: OK
        h.torque(1.0, 1.0, counter=c)  # repeated counter: stale buffer
        bad = bytearray(codec.encode_torque_cmd(1.0, 1.0, 1, (c + 7) & 0xFF))
        bad[7] ^= 0xFF
        h.send(MSG.TORQUE_CMD, bytes(bad))  # bad CRC
        h.advance(TICK_NS)
        assert h.t - t_cmd <= codec.CMD_TIMEOUT_MS_DEFAULT * MS + TICK_NS
    assert h.m.first_fault in (Fault.CMD_TIMEOUT, Fault.RX_ERRORS)
    assert h.m.applied_torque_nm == (0.0, 0.0)


def test_polls_alone_reach_cmd_timeout():
    h = armed_host()
    h.torque(1.0, 1.0)
    t_cmd = h.t
    while h.m.state == State.ARMED:
        h.request(Op.GET_CONFIG, param=Param.TORQUE_LIMIT_MNM)
        h.advance(TICK_NS)
    assert h.m.first_fault == Fault.CMD_TIMEOUT
    assert h.t - t_cmd <= codec.CMD_TIMEOUT_MS_DEFAULT * MS + TICK_NS


def test_fresh_commands_keep_it_armed():
    h = armed_host()
    for _ in range(500):
        h.torque(0.5, 0.5)
        h.advance(2 * MS)
    assert h.m.state == State.ARMED
    assert h.m.first_fault == Fault.NONE


@pytest.mark.parametrize("timeout_ms", [5, 50])
def test_configurable_timeout(timeout_ms):
    h = Host()
    assert h.request(Op.SET_CONFIG, Param.CMD_TIMEOUT_MS, timeout_ms)["result"] == Result.OK
    assert h.request(Op.GET_CONFIG, Param.CMD_TIMEOUT_MS)["value"] == timeout_ms
    h.hello()
    h.arm()
    h.torque(1.0, 1.0)
    t = h.t
    while h.m.state == State.ARMED:
        h.advance(TICK_NS)
    assert timeout_ms * MS <= h.t - t <= timeout_ms * MS + TICK_NS


@pytest.mark.parametrize("value", [0, 4, 51, -1, 1 << 30])
def test_timeout_cannot_be_disabled_or_out_of_range(value):
    h = Host()
    r = h.request(Op.SET_CONFIG, Param.CMD_TIMEOUT_MS, value)
    assert r["result"] == Result.BAD_PARAM
    assert r["value"] == codec.CMD_TIMEOUT_MS_DEFAULT
    assert h.m.config(Param.CMD_TIMEOUT_MS) == codec.CMD_TIMEOUT_MS_DEFAULT


def test_set_config_refused_while_armed_and_unknown_op():
    h = armed_host()
    assert h.request(Op.SET_CONFIG, Param.TORQUE_LIMIT_MNM, 1000)["result"] == Result.REFUSED_STATE
    assert h.request(99)["result"] == Result.UNKNOWN_OP


def test_clamp_to_ceiling_and_configured_limit():
    h = Host()
    assert h.request(Op.SET_CONFIG, Param.SLEW_LIMIT_MNM_PER_MS, 12_800)["result"] == Result.OK
    assert h.request(Op.SET_CONFIG, Param.TORQUE_LIMIT_MNM, 13_000)["result"] == Result.BAD_PARAM
    h.hello()
    h.arm()
    for _ in range(10):
        h.torque(30.0, -30.0)
        h.advance(2 * MS)
    assert h.m.applied_torque_nm == pytest.approx((TORQUE_CEILING_NM, -TORQUE_CEILING_NM))
    flags = h.named("STATUS")[-1]["limit_flags"]
    assert flags & (codec.LimitFlag.CLAMP_L | codec.LimitFlag.CLAMP_R) == 3
    # measured torque follows the applied torque (1 ms lag)
    js = [s for _, n, s in h.frames if n == "JOINT_STATE_L"]
    assert js[-1]["torque"] == pytest.approx(TORQUE_CEILING_NM, abs=0.01)
    h.request(Op.DISARM)
    assert h.request(Op.SET_CONFIG, Param.TORQUE_LIMIT_MNM, 5000)["result"] == Result.OK
    h.arm()
    for _ in range(10):
        h.torque(6.0, -2.0)
        h.advance(2 * MS)
    assert h.m.applied_torque_nm == pytest.approx((5.0, -2.0))
    n_status = len(h.named("STATUS"))
    while len(h.named("STATUS")) < n_status + 2:  # a full status period of clamped commands
        h.torque(6.0, -2.0)
        h.advance(2 * MS)
    status = h.named("STATUS")[-1]
    assert status["limit_flags"] & codec.LimitFlag.CLAMP_L
    assert not status["limit_flags"] & codec.LimitFlag.CLAMP_R


def test_slew_limit_ramps_the_output():
    h = armed_host()
    slew = h.m.config(Param.SLEW_LIMIT_MNM_PER_MS) * 1e-3  # N·m per ms
    h.torque(10.0, -10.0)
    h.advance(4 * MS, step_ns=100_000)
    assert h.m.applied_torque_nm == pytest.approx((4 * slew, -4 * slew))
    for _ in range(10):  # into the next status period, kept fed
        h.torque(10.0, -10.0)
        h.advance(2 * MS)
    st = h.named("STATUS")
    assert any(s["limit_flags"] & (codec.LimitFlag.SLEW_L | codec.LimitFlag.SLEW_R) == 12
               for s in st)
    # a fault drops to zero at once, without a ramp
    h.send(*codec.encode("ESTOP", {"reason": 1, "counter": 0}))
    assert h.m.applied_torque_nm == (0.0, 0.0)
    assert h.m.first_fault == Fault.ESTOP


def test_joint_state_per_command_echo_and_quantisation():
    angle = 0.123456789
    traj = ScriptedTrajectory(lambda t: GaitSample(angle, -angle, 0.0, 0.0, 0.0, 0.0))
    h = Host(model=Stm32Model(now_ns=0, trajectory=traj))
    out = h.torque(0.0, 0.0, mode=0, counter=42)  # IDLE heartbeat still gets joint states
    names = [codec.decode(i, d)[0] for i, d in out]
    assert names == ["JOINT_STATE_L", "JOINT_STATE_R"]
    left = codec.decode_joint_state(*out[0])
    assert left[3] == 42
    assert abs(left[0] - angle) <= ENCODER_RESOLUTION_RAD / 2 + 0.5e-4
    assert h.m.true_angles_rad(h.t)[0] != angle  # quantised by the encoder
    assert abs(h.m.true_angles_rad(h.t)[0] - angle) <= ENCODER_RESOLUTION_RAD / 2
    assert h.torque(0.0, 0.0, mode=0, counter=42) == []  # repeated counter: no answer


def test_velocity_from_encoder_counts():
    traj = ScriptedTrajectory(lambda t: GaitSample(0.5 * t, 0.0, 0.0, 0.5, 0.0, 0.0))
    h = Host(model=Stm32Model(now_ns=0, trajectory=traj))
    h.advance(100 * MS)
    out = h.torque(0.0, 0.0, mode=0)
    pos, vel, _, _ = codec.decode_joint_state(*out[0])
    assert vel == pytest.approx(0.5, abs=0.05)
    assert pos == pytest.approx(0.5 * h.t * 1e-9, abs=2e-4)


def test_clear_refused_while_cause_persists_then_idle():
    h = armed_host()
    h._collect(h.m.inject_estop_button(h.t, pressed=True))
    assert h.m.state == State.FAULT
    assert h.named("FAULT_EVENT")[-1]["code"] == Fault.ESTOP
    r = h.request(Op.CLEAR)
    assert r["result"] == Result.FAULT_ACTIVE
    assert r["value"] == codec.fault_mask([Fault.ESTOP])
    h._collect(h.m.inject_estop_button(h.t, pressed=False))
    assert h.request(Op.CLEAR)["result"] == Result.OK
    assert h.m.state == State.IDLE
    assert h.m.first_fault == Fault.NONE


def test_retried_request_has_one_effect():
    h = Host()
    h.hello()
    req = codec.encode("REQUEST", {"op": Op.ARM, "token": 77, "param": 0,
                                   "value": codec.u32_to_i32(codec.SCHEMA_CRC32)})
    h.send(*req)
    h.torque(1.0, 1.0)
    h.advance(30 * MS)  # times out
    assert h.m.state == State.FAULT
    out = h.send(*req)  # a late retry of the same ARM must not re-arm anything
    assert h.m.state == State.FAULT
    assert codec.decode(*out[0])[1]["result"] == Result.OK  # the cached first answer


def test_reboot_reports_cause_and_forgets_handshake():
    h = armed_host()
    h.torque(2.0, 2.0)
    h._collect(h.m.inject_reboot(h.t, ResetCause.IWDG))
    assert h.m.state == State.BOOT
    assert h.m.applied_torque_nm == (0.0, 0.0)
    h.advance(10 * MS)
    assert h.m.state == State.IDLE
    assert h.named("VERSION_INFO")[-1]["reset_cause"] == ResetCause.IWDG
    assert h.arm()["result"] == Result.REFUSED_STATE  # HELLO again first
    assert h.named("TIME_SYNC")[-1]["mcu_time_us"] < 10_000


def test_encoder_freeze_jump_and_wire_faults():
    traj = ScriptedTrajectory(lambda t: GaitSample(0.2 + 0.5 * t, 0.3, 0.0, 0.5, 0.0, 0.0))
    h = Host(model=Stm32Model(now_ns=0, trajectory=traj))
    h.m.inject_encoder_freeze(h.t, joint="L")
    frozen = codec.decode_joint_state(*h.torque(0, 0, mode=0)[0])[0]
    h.advance(50 * MS)
    pos, vel, _, _ = codec.decode_joint_state(*h.torque(0, 0, mode=0)[0])
    assert pos == frozen and vel == 0.0
    h.m.inject_encoder_jump(h.t, 0.5, joint="R")
    pos_r, vel_r, _, _ = codec.decode_joint_state(*h.torque(0, 0, mode=0)[1])
    assert pos_r == pytest.approx(0.8, abs=1e-3)
    assert vel_r == pytest.approx(32.767)  # 0.5 rad in a 2 ms window, saturated on the wire
    h.m.inject_wire_angle(3.0, joint="R")
    assert codec.decode_joint_state(*h.torque(0, 0, mode=0)[1])[0] == pytest.approx(3.0)
    h.m.inject_wire_garbage(joint="R")
    assert codec.decode_joint_state(*h.torque(0, 0, mode=0)[1])[0] == pytest.approx(-3.2768)
    h.m.inject_joint_states_stop()
    assert h.torque(0, 0, mode=0) == []


def test_rom_limit_latches_while_armed():
    traj = ScriptedTrajectory(lambda t: GaitSample(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    h = armed_host(model=Stm32Model(now_ns=0, trajectory=traj))
    h.m.inject_encoder_jump(h.t, 3.0, joint="L")
    h.torque(1.0, 1.0)
    assert h.m.state == State.FAULT
    ev = h.named("FAULT_EVENT")[-1]
    assert ev["code"] == Fault.ROM_LIMIT and ev["joint"] == 1
    assert h.m.applied_torque_nm == (0.0, 0.0)


def test_tx_crc_corruption_burst_and_rx_error_fault():
    h = Host()
    h.m.inject_tx_crc_corruption(3)
    h.advance(100 * MS)
    assert len(h.bad) == 3
    h.hello()
    h.arm()
    bad = bytearray(codec.encode_torque_cmd(1.0, 1.0, 1, 9))
    bad[0] ^= 1
    for _ in range(8):
        h.send(MSG.TORQUE_CMD, bytes(bad))
    assert h.m.state == State.FAULT and h.m.first_fault == Fault.RX_ERRORS
    assert h.m.rx_errors == 8
    assert h.named("STATUS")[-1]["rx_errors"] == 0
    h.advance(21 * MS)
    assert h.named("STATUS")[-1]["rx_errors"] == 8


def test_drop_and_delay_outgoing_frames():
    h = Host()
    h.m.inject_tx_delay(3 * MS)
    out = h.torque(0, 0, mode=0)
    assert out == []
    assert h.m.next_deadline_ns() <= h.t + 3 * MS
    h.advance(3 * MS)
    assert [n for _, n, _ in h.frames[-2:]] == ["JOINT_STATE_L", "JOINT_STATE_R"]
    h.m.inject_tx_delay(0)
    h.m.inject_tx_drop(frames=2)
    assert h.torque(0, 0, mode=0) == []
    assert len(h.torque(0, 0, mode=0)) == 2


def test_rx_drop_starves_the_timeout():
    h = armed_host()
    h.m.inject_rx_drop(probability=1.0)
    t = h.t
    while h.m.state == State.ARMED:
        h.torque(1.0, 1.0)
        h.advance(2 * MS)
    assert h.m.first_fault == Fault.CMD_TIMEOUT
    assert h.t - t <= codec.CMD_TIMEOUT_MS_DEFAULT * MS + 2 * MS


def test_next_deadline_is_the_timeout_tick_when_armed():
    h = armed_host()
    h.torque(1.0, 1.0)
    d = h.m.next_deadline_ns()
    assert d <= h.t + codec.CMD_TIMEOUT_MS_DEFAULT * MS + TICK_NS
    h.t = h.m.next_deadline_ns()
    h._collect(h.m.tick(h.t))
    # jump straight to the timeout tick: the model still zeroes at the right tick
    while h.m.state == State.ARMED:
        h.t = h.m.next_deadline_ns()
        h._collect(h.m.tick(h.t))
    assert h.m.first_fault == Fault.CMD_TIMEOUT


def test_clock_must_not_go_backwards():
    m = Stm32Model(now_ns=1000)
    m.tick(5000)
    with pytest.raises(ValueError, match="backwards"):
        m.tick(4000)


def test_shared_gait_origin():
    """Two simulators given one trajectory origin report one gait (e.g. STM32 and IMU)."""
    traj = ScriptedTrajectory(lambda t: GaitSample(0.1 * t, 0.0, 0.0, 0.1, 0.0, 0.0))
    a = Stm32Model(now_ns=0, trajectory=traj, trajectory_t0_ns=0)
    b = Stm32Model(now_ns=3_000 * MS, trajectory=traj, trajectory_t0_ns=0)
    assert a.true_angles_rad(5_000 * MS) == b.true_angles_rad(5_000 * MS)
    assert a.true_angles_rad(5_000 * MS)[0] == pytest.approx(0.5, abs=ENCODER_RESOLUTION_RAD)
