"""Client <-> simulated STM32 end to end over every link this machine has.

Links: python-can virtual bus (in-process sim thread), UART over a pty with the sim in its own
process, python-can's real slcan driver against the sim's slcan adapter on a pty (another
process), and socketcan vcan0 (skipped when the kernel has none).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest

from firmware_protocol import codec
from firmware_protocol.client import HandshakeError, RequestRefused, Stm32Client
from firmware_protocol.codec import Fault, Param, ResetCause, State
from firmware_protocol.sim.stm32 import Stm32Model
from firmware_protocol.sim.stm32_runner import Stm32SimRunner
from firmware_protocol.transport.can import CanTransport
from firmware_protocol.transport.uart import UartTransport

REPO = Path(__file__).resolve().parents[1]
N_COMMANDS = 1000
PERIOD_NS = 2_000_000  # 500 Hz
SIM_TIMEOUT_MS = 50  # the longest allowed: this shared VM stalls for tens of ms under load


def spawn_sim(*args: str) -> tuple[subprocess.Popen[str], str]:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "movexd.simcli", "stm32", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    if not line:
        proc.kill()
        raise AssertionError(f"simulator printed no device path: {proc.stderr.read()}")
    return proc, line


def stop_sim(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        assert proc.wait(5) == 0, proc.stderr.read() if proc.stderr else ""
    finally:
        if proc.poll() is None:
            proc.kill()


def stream(client: Stm32Client, echoes: list[int]) -> tuple[list[int], int]:
    """Send N_COMMANDS torque commands at 500 Hz on absolute deadlines; wait for the answers.
    Returns the counters sent and the longest gap between two sends (ns)."""
    sent = []
    t0 = time.monotonic_ns()
    last = t0
    max_gap = 0
    for i in range(N_COMMANDS):
        tau = 0.5 * ((i % 50) / 50.0)
        sent.append(client.send_torque(tau, -tau))
        now = time.monotonic_ns()
        max_gap = max(max_gap, now - last)
        last = now
        deadline = t0 + (i + 1) * PERIOD_NS
        while (remaining := deadline - time.monotonic_ns()) > 0:
            time.sleep(min(remaining, 1_000_000) * 1e-9)
    end = time.monotonic() + 1.0
    while (not echoes or echoes[-1] != sent[-1]) and time.monotonic() < end:
        time.sleep(0.002)
    return sent, max_gap


def check_session(client: Stm32Client, echoes: list[int]) -> None:
    ident = client.handshake()
    assert ident.proto_version == codec.PROTOCOL_VERSION
    assert ident.schema_crc32 == codec.SCHEMA_CRC32
    assert client.set_config(Param.CMD_TIMEOUT_MS, SIM_TIMEOUT_MS) == SIM_TIMEOUT_MS
    client.arm()
    deadline = time.monotonic() + 1.0
    while (client.status is None or client.status.state != State.ARMED) and \
            time.monotonic() < deadline:
        time.sleep(0.005)
    assert client.status is not None and client.status.state == State.ARMED
    sent, max_gap = stream(client, echoes)
    # every command answered by a matched L/R pair carrying its counter, in order
    assert echoes == sent, (len(echoes), client.health)
    h = client.health
    assert h.joint_states_rx >= N_COMMANDS and h.missed_joint_states == 0
    assert h.decode_errors == 0 and h.awaiting_states == 0
    js = client.joint_states
    assert js is not None and js.rx_ns >= js.cmd_sent_ns > 0
    assert -1.0 < js.left.position_rad < 1.5 and -1.0 < js.right.position_rad < 1.5
    status = client.status
    if status.state == State.FAULT:
        # Acceptable only as a genuine timeout: this shared VM can starve the host or the
        # simulator process for longer than 50 ms, and then the firmware must trip. The event
        # says how long the MCU saw no fresh command: never less than the configured timeout.
        events = client.drain_fault_events()
        assert status.first_fault == Fault.CMD_TIMEOUT, events
        assert events and events[0].code == Fault.CMD_TIMEOUT
        assert events[0].value >= SIM_TIMEOUT_MS * 1e-3, (events, max_gap)
        print(f"note: starved for {events[0].value * 1e3:.0f} ms (host max gap "
              f"{max_gap / 1e6:.1f} ms): CMD_TIMEOUT tripped as it must")
    else:
        assert status.state == State.ARMED
        client.disarm()


@pytest.fixture
def virtual_pair():
    ch = "movex-test-" + uuid.uuid4().hex[:8]
    runner = Stm32SimRunner(CanTransport(interface="virtual", channel=ch)).start()
    echoes: list[int] = []
    client = Stm32Client(CanTransport(interface="virtual", channel=ch),
                         on_joint_states=lambda js: echoes.append(js.echo_counter)).start()
    yield runner, client, echoes
    client.close()
    runner.stop()
    assert runner.error is None


def test_virtual_bus_end_to_end(virtual_pair):
    _, client, echoes = virtual_pair
    check_session(client, echoes)


def test_uart_pty_separate_process_end_to_end():
    proc, path = spawn_sim("--uart", "pty")
    try:
        assert path.startswith("/dev/")
        echoes: list[int] = []
        with Stm32Client(UartTransport.open(path),
                         on_joint_states=lambda js: echoes.append(js.echo_counter)) as client:
            check_session(client, echoes)
    finally:
        stop_sim(proc)


@pytest.mark.parametrize("chunked", [False, True], ids=["python-can-slcan", "chunked-reads"])
def test_slcan_pty_separate_process_end_to_end(chunked):
    proc, path = spawn_sim("--slcan", "pty")
    try:
        echoes: list[int] = []
        transport = CanTransport(interface="slcan", channel=path, bitrate=1_000_000,
                                 slcan_chunked=chunked)
        with Stm32Client(transport,
                         on_joint_states=lambda js: echoes.append(js.echo_counter)) as client:
            check_session(client, echoes)
    finally:
        stop_sim(proc)


def test_vcan0_end_to_end():
    if not Path("/sys/class/net/vcan0").exists():
        pytest.skip("no vcan0 interface (needs SocketCAN: ip link add vcan0 type vcan)")
    runner = Stm32SimRunner(CanTransport(interface="socketcan", channel="vcan0")).start()
    echoes: list[int] = []
    try:
        with Stm32Client(CanTransport(interface="socketcan", channel="vcan0"),
                         on_joint_states=lambda js: echoes.append(js.echo_counter)) as client:
            check_session(client, echoes)
    finally:
        runner.stop()


def test_handshake_mismatch_refused_by_host_and_firmware(virtual_pair):
    runner, client, _ = virtual_pair
    runner.call(lambda m, now: m.inject_identity(schema_crc32=0x12345678))
    with pytest.raises(HandshakeError) as e:
        client.handshake()
    msg = str(e.value)
    assert "0x12345678" in msg and f"0x{codec.SCHEMA_CRC32:08X}" in msg
    with pytest.raises(HandshakeError, match="refusing to arm"):
        client.arm()
    # the firmware refuses too, even when a careless host skips its own check
    client.handshake_ok = True
    with pytest.raises(RequestRefused, match="SCHEMA_MISMATCH"):
        client.arm()
    assert runner.model.state == State.IDLE


def test_version_mismatch_names_both_versions(virtual_pair):
    runner, client, _ = virtual_pair
    runner.call(lambda m, now: m.inject_identity(proto_version=(7, 3)))
    host = r"\.".join(map(str, codec.PROTOCOL_VERSION))
    with pytest.raises(HandshakeError, match=rf"host speaks {host}, firmware speaks 7\.3"):
        client.handshake()
    assert not client.handshake_ok


def test_timeout_fault_clear_and_reboot_seen_by_client(virtual_pair):
    runner, client, _ = virtual_pair
    client.handshake()
    client.arm()
    client.send_torque(1.0, 1.0)
    end = time.monotonic() + 1.0  # stop sending: the firmware timeout takes over
    while (client.status is None or client.status.state != State.FAULT) and \
            time.monotonic() < end:
        time.sleep(0.005)
    assert client.status.state == State.FAULT
    assert client.status.first_fault == Fault.CMD_TIMEOUT
    assert runner.model.applied_torque_nm == (0.0, 0.0)
    assert [e.code for e in client.drain_fault_events()] == [Fault.CMD_TIMEOUT]
    with pytest.raises(RequestRefused, match="FAULT_ACTIVE"):
        client.arm()
    client.clear()
    assert runner.model.state == State.IDLE
    time.sleep(0.4)  # the MCU has been up a while: a reboot puts its clock far behind ours
    runner.call(lambda m, now: m.inject_reboot(now, ResetCause.IWDG))
    end = time.monotonic() + 1.5
    while client.health.reboots_detected == 0 and time.monotonic() < end:
        time.sleep(0.01)
    assert client.health.reboots_detected == 1
    assert not client.handshake_ok
    ident = client.handshake()
    assert ident.reset_cause == ResetCause.IWDG


def test_request_retries_then_times_out():
    ch = "movex-test-" + uuid.uuid4().hex[:8]
    model = Stm32Model(now_ns=time.monotonic_ns())
    model.inject_rx_drop(frames=2)  # the first two REQUEST copies are lost on the way
    runner = Stm32SimRunner(CanTransport(interface="virtual", channel=ch), model).start()
    client = Stm32Client(CanTransport(interface="virtual", channel=ch), max_attempts=4).start()
    try:
        time.sleep(0.01)
        t0 = time.monotonic()
        client.handshake()  # answered on the third attempt, ~50 ms later
        assert time.monotonic() - t0 >= 0.045
        runner.call(lambda m, now: m.inject_rx_drop(probability=1.0))
        t0 = time.monotonic()
        with pytest.raises(Exception, match="no reply after 4 attempts"):
            client.get_config(Param.CMD_TIMEOUT_MS)
        assert 0.07 <= time.monotonic() - t0 < 1.0
    finally:
        client.close()
        runner.stop()
