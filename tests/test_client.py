"""Stm32Client bookkeeping against a scripted in-memory link (no threads, no sleeps)."""

from __future__ import annotations

from collections import deque

import pytest

from firmware_protocol import codec
from firmware_protocol.client import HandshakeError, RequestTimeout, Stm32Client
from firmware_protocol.codec import MSG, Fault, Op, Result, State
from firmware_protocol.crc import can_crc8
from firmware_protocol.transport import Received


class FakeLink:
    name = "fake"

    def __init__(self) -> None:
        self.sent: list[tuple[int, bytes]] = []
        self.inbox: deque[Received] = deque()
        self.t = 1_000_000_000

    def send(self, can_id: int, data: bytes) -> None:
        self.sent.append((can_id, data))

    def receive(self, timeout_s: float | None = None) -> Received | None:
        return self.inbox.popleft() if self.inbox else None

    def fileno(self) -> int | None:
        return None

    @property
    def stats(self) -> dict[str, int]:
        return {"bad_frames": 0, "tx_dropped": 0}

    def close(self) -> None:
        pass

    def push(self, can_id: int, data: bytes) -> None:
        self.t += 100_000
        self.inbox.append(Received(can_id, data, self.t))

    def push_msg(self, name: str, **signals: float | int) -> None:
        self.push(*codec.encode(name, signals))

    def push_states(self, echo: int, pos: float = 0.1) -> None:
        self.push(*codec.encode_joint_state("L", pos, 0.0, 0.0, echo))
        self.push(*codec.encode_joint_state("R", -pos, 0.0, 0.0, echo))


def make() -> tuple[Stm32Client, FakeLink]:
    link = FakeLink()
    return Stm32Client(link, clock_ns=lambda: link.t), link


def test_pairs_joint_states_and_counts_missed_and_awaiting():
    c, link = make()
    counters = [c.send_torque(0.1, 0.2) for _ in range(5)]
    assert c.health.awaiting_states == 5
    assert codec.decode_torque_cmd(link.sent[0][1]) == (0.1, 0.2, 1, counters[0])
    link.push_states(counters[0])
    link.push_states(counters[3])  # 1 and 2 never answered
    c.poll()
    js = c.joint_states
    assert js is not None and js.echo_counter == counters[3]
    assert js.left.position_rad == pytest.approx(0.1)
    assert js.right.position_rad == pytest.approx(-0.1)
    h = c.health
    assert h.joint_states_rx == 2 and h.missed_joint_states == 2 and h.awaiting_states == 1


def test_awaiting_does_not_wrap_on_a_dead_link():
    c, link = make()
    first = c.send_torque(0.0, 0.0)
    link.push_states(first)
    c.poll()
    for _ in range(600):
        c.send_torque(0.0, 0.0)
    assert c.health.awaiting_states == 600


def test_lone_or_mismatched_halves_are_not_published():
    c, link = make()
    k = c.send_torque(0.0, 0.0)
    link.push(*codec.encode_joint_state("L", 0.1, 0.0, 0.0, k))
    link.push(*codec.encode_joint_state("R", 0.1, 0.0, 0.0, (k + 1) & 0xFF))
    c.poll()
    assert c.joint_states is None


def test_bad_frames_counted_never_published():
    c, link = make()
    k = c.send_torque(0.0, 0.0)
    _, good = codec.encode_joint_state("L", 0.1, 0.0, 0.0, k)
    link.push(MSG.JOINT_STATE_L, good[:7] + bytes((good[7] ^ 1,)))
    link.push(0x7FF, bytes(8))
    body = bytes((9, 0, 0, 0, 0, 0, 0))  # STATUS with state 9: valid CRC, not a state
    link.push(MSG.STATUS, body + bytes((can_crc8(MSG.STATUS, body),)))
    c.poll()
    assert c.health.decode_errors == 3
    assert c.joint_states is None and c.status is None


def test_status_fault_events_and_reboot_detection():
    c, link = make()
    link.push_msg("STATUS", state=State.FAULT, first_fault=Fault.ESTOP,
                  active_faults=codec.fault_mask([Fault.ESTOP, Fault.CMD_TIMEOUT]),
                  limit_flags=3, rx_errors=2, counter=5)
    link.push_msg("FAULT_EVENT", code=Fault.ESTOP, joint=0, value=1.0, mcu_time_ms=9, counter=0)
    link.push_msg("TIME_SYNC", mcu_time_us=5_000_000, sample_counter=0, counter=0)
    c.poll()
    assert c.status.state == State.FAULT and c.status.active_faults == (Fault.CMD_TIMEOUT,
                                                                          Fault.ESTOP)
    assert [e.code for e in c.drain_fault_events()] == [Fault.ESTOP]
    link.t += 100_000_000
    link.push_msg("TIME_SYNC", mcu_time_us=5_100_000, sample_counter=0, counter=1)
    c.poll()
    assert c.health.reboots_detected == 0
    link.t += 100_000_000
    # clock restarted
    link.push_msg("TIME_SYNC", mcu_time_us=6_000, sample_counter=0, counter=0)
    c.poll()
    assert c.health.reboots_detected == 1 and not c.handshake_ok


def _answer_hello(link: FakeLink, version: tuple[int, int], schema: int) -> None:
    op_token = codec.decode(*link.sent[-1])[1]
    link.push_msg("REPLY", op=Op.HELLO, token=op_token["token"],
                  result=Result.OK if version == codec.PROTOCOL_VERSION else
                  Result.VERSION_MISMATCH, value=version[0] << 8 | version[1])
    link.push_msg("VERSION_INFO", proto_major=version[0], proto_minor=version[1], fw_major=0,
                  fw_minor=1, fw_patch=0, board_rev=2, reset_cause=0)
    link.push_msg("SCHEMA_ID", schema_crc32=schema, build_id=1, counter=0)


def test_handshake_checks_schema_and_arm_refuses():
    c, link = make()
    fut = c.submit(Op.HELLO, value=0x0100)
    _answer_hello(link, codec.PROTOCOL_VERSION, codec.SCHEMA_CRC32 ^ 0xFF)
    c.poll()
    assert fut.result(0).result == Result.OK
    # the blocking handshake: answer as soon as HELLO goes out
    orig_send = link.send

    def send(can_id: int, data: bytes) -> None:
        orig_send(can_id, data)
        if can_id == MSG.REQUEST:
            _answer_hello(link, codec.PROTOCOL_VERSION, codec.SCHEMA_CRC32 ^ 0xFF)

    link.send = send  # type: ignore[method-assign]
    with pytest.raises(HandshakeError, match=r"schema CRC-32: host 0x[0-9A-F]{8}, firmware"):
        c.handshake(timeout_s=0.2)
    with pytest.raises(HandshakeError, match="refusing to arm"):
        c.arm()
    assert not any(codec.decode(i, d)[1].get("op") == Op.ARM for i, d in link.sent
                   if i == MSG.REQUEST)


def test_request_retry_schedule_and_timeout():
    c, link = make()
    c2 = Stm32Client(link, clock_ns=lambda: link.t, max_attempts=3)
    fut = c2.submit(Op.GET_CONFIG, param=1)
    assert len(link.sent) == 1
    for _ in range(3):
        link.t += 25_000_000
        c2.poll()
    assert len(link.sent) == 3  # first try + 2 retries, same token each time
    assert len({codec.decode(i, d)[1]["token"] for i, d in link.sent}) == 1
    with pytest.raises(RequestTimeout, match="no reply after 3 attempts"):
        fut.result(0)
    del c
