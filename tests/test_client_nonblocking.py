"""The caller-driven receive path a cycle thread uses: fileno() + read_available(), decoding in
place into the preallocated JointPair, on every link; board-clocked streaming end to end; the
host's clock sync."""

from __future__ import annotations

import os
import random
import select
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import pytest

from firmware_protocol import codec, framing
from firmware_protocol.client import Stm32Client
from firmware_protocol.clocksync import ClockSync
from firmware_protocol.codec import MSG, Op, Param, Result, State
from firmware_protocol.sim.stm32 import Stm32Model
from firmware_protocol.sim.stm32_runner import Stm32SimRunner
from firmware_protocol.transport.can import CanTransport
from firmware_protocol.transport.uart import UartTransport, open_pty_pair
from tests.test_client import FakeLink


def _stream() -> tuple[bytes, int]:
    """UART bytes: garbage, a STATUS, the L half, a TIME_SYNC, the R half; and where the pair's
    last byte is."""
    frames = [
        codec.encode("STATUS", {"state": 1, "first_fault": 0, "active_faults": 0,
                                "limit_flags": 0, "rx_errors": 0, "counter": 4}),
        codec.encode_joint_state("L", 0.25, -1.5, 2.0, 77),
        codec.encode("TIME_SYNC", {"mcu_time_us": 1234, "sample_counter": 0, "counter": 1}),
        codec.encode_joint_state("R", -0.5, 3.0, -4.0, 77),
    ]
    stream = b"\x7e\x09\x00garbage\x7e"
    for seq, (can_id, data) in enumerate(frames):
        stream += framing.encode_frame(seq, can_id, data)
    return stream, len(stream)


@contextmanager
def _pipe() -> Iterator[tuple[int, int]]:
    r, w = os.pipe()
    try:
        yield r, w
    finally:
        os.close(w)
        os.close(r)


def _assert_pair(pair) -> None:
    assert (pair.position_l_rad, pair.velocity_l_rad_s, pair.torque_l_nm) == \
        pytest.approx((0.25, -1.5, 2.0))
    assert (pair.position_r_rad, pair.velocity_r_rad_s, pair.torque_r_nm) == \
        pytest.approx((-0.5, 3.0, -4.0))
    assert pair.counter == 77 and pair.seq == 1


def test_uart_stream_split_at_every_position_completes_the_pair_exactly_once():
    stream, end = _stream()
    for cut in range(len(stream) + 1):
        with _pipe() as (r, w):
            client = Stm32Client(UartTransport(r, name="pipe"), snapshots=False)
            completed = []
            stamps = []
            for chunk in (stream[:cut], stream[cut:]):
                if chunk:
                    os.write(w, chunk)
                before = time.monotonic_ns()
                completed.append(client.read_available())
                stamps.append((before, time.monotonic_ns()))
            # the pair completes in the call that read its last byte, and only then
            assert completed == ([0, 1] if cut < end else [1, 0]), cut
            i = completed.index(1)
            _assert_pair(client.pair)
            assert stamps[i][0] <= client.pair.rx_ns <= stamps[i][1]
            assert client.status is not None and client.status.counter == 4
            assert client.mcu_time is not None and client.mcu_time[0] == 1234
            assert client.joint_states is None  # snapshots off: nothing allocated per pair
            h = client.health
            assert h.decode_errors == 0 and h.frames_rx == 4 and h.joint_states_rx == 1


def test_uart_byte_by_byte_and_snapshots_still_published():
    stream, _ = _stream()
    with _pipe() as (r, w):
        seen = []
        client = Stm32Client(UartTransport(r, name="pipe"), on_joint_states=seen.append)
        counts = []
        for b in stream:
            os.write(w, bytes((b,)))
            counts.append(client.read_available())
        assert sum(counts) == 1 and counts[-1] == 1
        _assert_pair(client.pair)
        js = client.joint_states
        assert js is not None and seen == [js] and js.echo_counter == 77
        assert js.left.position_rad == client.pair.position_l_rad
        assert js.rx_ns == client.pair.rx_ns


def test_receive_and_read_available_share_one_parser():
    """Frames a blocking receive() already took off the line still reach read_available()."""
    stream, _ = _stream()
    with _pipe() as (r, w):
        t = UartTransport(r, name="pipe")
        os.write(w, stream)
        first = t.receive(1.0)
        assert first is not None and first.can_id == MSG.STATUS
        client = Stm32Client(t, snapshots=False)
        assert client.read_available() == 1
        _assert_pair(client.pair)
        assert client.mcu_time is not None


def test_virtual_can_wakeup_fd_and_crc8_checked_by_the_client():
    ch = "nb-" + uuid.uuid4().hex[:8]
    board = CanTransport(interface="virtual", channel=ch)
    client = Stm32Client(CanTransport(interface="virtual", channel=ch), snapshots=False)
    try:
        fd = client.fileno()
        assert fd is not None
        client.read_available()  # clears the wake-up armed when the fd was made
        assert select.select([fd], [], [], 0)[0] == []
        _, left = codec.encode_joint_state("L", 0.25, -1.5, 2.0, 77)
        board.send(MSG.JOINT_STATE_L, left[:7] + bytes((left[7] ^ 0x40,)))  # bad crc8
        board.send(*codec.encode_joint_state("L", 0.25, -1.5, 2.0, 77))
        assert select.select([fd], [], [], 1.0)[0] == [fd]
        assert client.read_available() == 0 and client.health.decode_errors == 1
        assert select.select([fd], [], [], 0)[0] == []
        board.send(*codec.encode_joint_state("R", -0.5, 3.0, -4.0, 77))
        assert select.select([fd], [], [], 1.0)[0] == [fd]
        assert client.read_available() == 1
        _assert_pair(client.pair)
    finally:
        client.close()
        board.close()


def test_without_read_available_the_client_falls_back_to_receive():
    link = FakeLink()
    c = Stm32Client(link, clock_ns=lambda: link.t, snapshots=False)
    assert c.fileno() is None
    link.push_states(5, pos=0.3)
    assert c.read_available() == 1
    assert c.pair.counter == 5 and c.pair.position_l_rad == pytest.approx(0.3)


def _pump(client: Stm32Client, fd: int, until, timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not until() and time.monotonic() < end:
        if select.select([fd], [], [], 0.05)[0]:
            client.read_available()
    assert until(), "condition not reached"


def test_board_clocked_end_to_end_over_a_pty_with_a_drifting_board():
    """The cycle thread's shape: one selector on the link fd, answer each pair at once."""
    master, slave, path = open_pty_pair()
    model = Stm32Model(now_ns=time.monotonic_ns(), clock_drift_ppm=100.0)
    runner = Stm32SimRunner(UartTransport(master, name="board"), model).start()
    client = Stm32Client(UartTransport.open(path), snapshots=False)
    try:
        client.handshake()
        assert client.set_config(Param.STREAM_PERIOD_US, 2000) == 2000
        assert client.stream_period_us == 2000
        client.set_external_reader()
        fd = client.fileno()
        assert fd is not None
        answered = []
        armed = client.submit(Op.ARM, value=codec.u32_to_i32(codec.SCHEMA_CRC32))
        end = time.monotonic() + 3.0
        while time.monotonic() < end and (len(answered) < 500 or not armed.done()):
            if select.select([fd], [], [], 0.05)[0] and client.read_available():
                answered.append(client.send_torque(0.0, 0.0, 1 if armed.done() else 0))
        assert armed.result(0).result == Result.OK
        assert len(answered) >= 500
        # consecutive answers name consecutive samples, bar the odd pair lost to load
        steps = [(b - a) & 0xFF for a, b in zip(answered, answered[1:], strict=False)]
        assert steps.count(1) >= 0.9 * len(steps)
        stats = runner.board_stats()
        print(stats)
        assert stats["clock"] == "board" and stats["stream_period_us"] == 2000
        assert stats["clock_drift_ppm"] == 100.0
        assert stats["commands"] >= len(answered) - stats["stale_commands"] - 1
        assert stats["board_latency_us"]["n"] == stats["commands"]
        assert stats["max_gap_ms"] is not None and stats["max_gap_ms"] >= 1.9
        assert client.clock.synced and client.status is not None
        p = client.pair
        assert p.cmd_sent_ns == 0 and abs(p.sample_ns - p.rx_ns) < 50_000_000
        # the board never answers a command with a pair: every pair came from its timer
        assert client.health.joint_states_rx <= stats["samples"] + 1
        assert model.state == State.ARMED or model.first_fault == codec.Fault.CMD_TIMEOUT
    finally:
        client.close()
        runner.stop()
        os.close(slave)


def test_external_reader_blocking_request_is_answered_by_the_other_thread():
    ch = "nb-" + uuid.uuid4().hex[:8]
    runner = Stm32SimRunner(CanTransport(interface="virtual", channel=ch)).start()
    client = Stm32Client(CanTransport(interface="virtual", channel=ch), snapshots=False)
    stop = threading.Event()
    fd = client.fileno()
    assert fd is not None

    def cycle() -> None:
        while not stop.is_set():
            if select.select([fd], [], [], 0.01)[0]:
                client.read_available()

    client.set_external_reader()
    th = threading.Thread(target=cycle, daemon=True)
    th.start()
    try:
        ident = client.handshake(timeout_s=2.0)
        assert ident.schema_crc32 == codec.SCHEMA_CRC32
        assert client.get_config(Param.STREAM_PERIOD_US) == 0
    finally:
        stop.set()
        th.join(1.0)
        client.close()
        runner.stop()


def test_board_clocked_send_torque_answers_the_latest_pair_and_counts_gaps():
    link = FakeLink()
    c = Stm32Client(link, clock_ns=lambda: link.t, snapshots=False)
    c.stream_period_us = 2000  # as set_config would after the board's OK
    for k in (10, 11, 14):  # 12 and 13 never came
        link.push_states(k)
        assert c.read_available() == 1
        assert c.send_torque(1.0, 1.0) == k
        assert codec.decode_torque_cmd(link.sent[-1][1])[3] == k
    h = c.health
    assert h.missed_joint_states == 2 and h.awaiting_states == 1
    assert c.pair.cmd_sent_ns == 0 and c.pair.sample_ns == c.pair.rx_ns  # not synced yet


def test_clock_sync_follows_the_lower_envelope_and_measures_drift():
    rng = random.Random(5)
    ppm = 80.0
    cs = ClockSync()
    host0 = 7_000_000_000
    mcu0 = 0xFFFFFFFF - 2_000_000  # wraps 2 s in
    min_delay = 150_000
    for i in range(200):  # 20 s of 10 Hz syncs
        board_us = mcu0 + 100_000 * i
        host_event = host0 + round(100_000 * i * 1000 / (1 + ppm * 1e-6))
        delay = min_delay + (rng.randrange(0, 40_000) if rng.random() < 0.8
                             else rng.randrange(1_000_000, 30_000_000))  # stalls
        cs.update(board_us & 0xFFFFFFFF, host_event + delay, sample_counter=i & 0xFF)
    assert cs.drift_ppm == pytest.approx(ppm, abs=5.0)
    x = mcu0 + 100_000 * 199
    t_true = host0 + round(100_000 * 199 * 1000 / (1 + ppm * 1e-6))
    est = cs.host_ns(x)
    assert est is not None and min_delay - 20_000 <= est - t_true <= min_delay + 40_000
    # a sample 10 periods (of 1 ms) after the one the last sync dated
    s = cs.sample_host_ns((199 + 10) & 0xFF, 1000)
    assert s is not None and s - est == pytest.approx(10_000_000, abs=2_000)
    cs.reset()
    assert not cs.synced and cs.drift_ppm is None and cs.sample_host_ns(3, 1000) is None


def test_the_clocking_follows_the_boards_reply_whoever_asked():
    link = FakeLink()
    c = Stm32Client(link, clock_ns=lambda: link.t, snapshots=False)

    def reply_to_last(result: int, value: int) -> None:
        req = codec.decode(*link.sent[-1])[1]
        link.push_msg("REPLY", op=req["op"], token=req["token"], result=result, value=value)

    fut = c.submit(Op.SET_CONFIG, Param.STREAM_PERIOD_US, 1000)  # as an asyncio caller would
    reply_to_last(Result.REFUSED_STATE, 0)
    c.read_available()
    assert fut.result(0).result == Result.REFUSED_STATE and c.stream_period_us == 0
    fut = c.submit(Op.SET_CONFIG, Param.STREAM_PERIOD_US, 1000)
    reply_to_last(Result.OK, 1000)
    c.read_available()
    assert fut.result(0).value == 1000 and c.stream_period_us == 1000
    fut = c.submit(Op.SET_CONFIG, Param.CMD_TIMEOUT_MS, 1000)  # another key: no change
    reply_to_last(Result.OK, 0)
    c.read_available()
    assert c.stream_period_us == 1000
    fut = c.submit(Op.GET_CONFIG, Param.STREAM_PERIOD_US)
    reply_to_last(Result.OK, 0)
    c.read_available()
    assert c.stream_period_us == 0
