"""Transports, link specs, the slcan adapter front end and the movex-sim CLI, piece by piece."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import pytest

from firmware_protocol import codec, framing
from firmware_protocol.client import Stm32Client
from firmware_protocol.codec import MSG
from firmware_protocol.link import LinkSpecError, parse_link
from firmware_protocol.sim.slcan import SlcanAdapterTransport
from firmware_protocol.sim.stm32_runner import parse_injection
from firmware_protocol.transport import TransportClosed
from firmware_protocol.transport.can import CanTransport
from firmware_protocol.transport.uart import UartTransport, open_pty_pair
from movexd import simcli

REPO = Path(__file__).resolve().parents[1]


def test_parse_link_specs():
    assert str(parse_link("uart:/dev/ttyAMA0")) == "uart:/dev/ttyAMA0@1000000"
    assert parse_link("uart:/dev/pts/3@2000000").baudrate == 2_000_000
    s = parse_link("socketcan:vcan0")
    assert (s.kind, s.interface, s.channel) == ("can", "socketcan", "vcan0")
    assert parse_link("slcan:/dev/ttyACM0").interface == "slcan"
    assert parse_link("virtual").channel == "movex"
    for bad in ("", "uart:", "uart:/dev/x@fast", "socketcan:", "vcan0"):
        with pytest.raises(LinkSpecError):
            parse_link(bad)


def test_can_transport_stamps_monotonic_and_filters_bad_frames():
    ch = "unit-" + uuid.uuid4().hex[:8]
    a = CanTransport(interface="virtual", channel=ch)
    raw = can.Bus(interface="virtual", channel=ch)
    try:
        raw.send(can.Message(arbitration_id=0x31, data=b"\x00" * 4, is_extended_id=False))
        raw.send(can.Message(arbitration_id=0x31, data=b"\x00" * 8, is_extended_id=True))
        before = time.monotonic_ns()
        raw.send(can.Message(arbitration_id=0x41, data=bytes(range(8)), is_extended_id=False))
        rx = a.receive(1.0)
        assert rx is not None and rx.can_id == 0x41 and rx.data == bytes(range(8))
        assert before <= rx.rx_ns <= time.monotonic_ns()
        assert a.stats["bad_frames"] == 2
        assert a.receive(0.0) is None
    finally:
        a.close()
        raw.shutdown()
    with pytest.raises(TransportClosed):
        a.send(0x21, bytes(8))


def test_virtual_bus_stuck_receiver_never_blocks_the_sender():
    ch = "unit-" + uuid.uuid4().hex[:8]
    tx = CanTransport(interface="virtual", channel=ch)
    stuck = can.Bus(interface="virtual", channel=ch, rx_queue_size=4)  # never reads
    try:
        t0 = time.monotonic()
        for i in range(50):
            tx.send(0x21, codec.encode_torque_cmd(0.0, 0.0, 0, i))
        assert time.monotonic() - t0 < 0.5
        assert tx.stats["tx_dropped"] == 46
    finally:
        tx.close()
        stuck.shutdown()


def test_uart_transport_over_pty_resyncs_and_counts():
    master, slave, path = open_pty_pair()
    try:
        host = UartTransport.open(path)
        dev = UartTransport(master, name="dev")
        _, data = codec.encode_joint_state("L", 0.1, 0.2, 0.3, 7)
        good = framing.encode_frame(0, MSG.JOINT_STATE_L, data)
        bad = bytearray(good)
        bad[6] ^= 0x10
        os.write(master, b"\x7e\x7e garbage" + bytes(bad) + good)
        rx = host.receive(1.0)
        assert rx is not None and rx.can_id == MSG.JOINT_STATE_L and rx.data == data
        assert host.stats["bad_frames"] >= 1 and host.stats["frames_rx"] == 1
        host.send(MSG.TORQUE_CMD, codec.encode_torque_cmd(1.0, 2.0, 1, 3))
        got = dev.receive(1.0)
        assert got is not None and codec.decode_torque_cmd(got.data) == (1.0, 2.0, 1, 3)
        host.close()
    finally:
        os.close(slave)
        os.close(master)


def test_slcan_adapter_speaks_lawicel():
    master, slave, path = open_pty_pair()
    try:
        adapter = SlcanAdapterTransport(master)
        os.write(slave, b"t0218" + bytes(8).hex().encode() + b"\r")  # channel closed: refused
        assert adapter.receive(0.2) is None
        assert os.read(slave, 64) == b"\a"
        os.write(slave, b"C\rS8\r\rV\rO\r")
        assert adapter.receive(0.2) is None
        time.sleep(0.01)
        assert os.read(slave, 64) == b"\r\r\rV1013\r\r"
        assert adapter.is_open and adapter.bitrate_code == "S8"
        data = codec.encode_torque_cmd(1.5, -1.5, 1, 9)
        os.write(slave, b"t0218" + data.hex().upper().encode() + b"\r")
        rx = adapter.receive(1.0)
        assert rx is not None and rx.can_id == MSG.TORQUE_CMD and rx.data == data
        adapter.send(0x041, bytes(range(8)))
        assert os.read(slave, 64) == b"t0418" + bytes(range(8)).hex().upper().encode() + b"\r"
        os.write(slave, b"T000000218" + data.hex().encode() + b"\rtZZZ1\r")
        assert adapter.receive(0.2) is None
        assert adapter.stats["bad_frames"] == 2
    finally:
        os.close(slave)
        os.close(master)


def test_parse_injection():
    inj = parse_injection("encoder-stop@5.0")
    assert (inj.kind, inj.at_s, inj.arg) == ("encoder-stop", 5.0, None)
    assert parse_injection("reboot=brownout@2").arg == "brownout"
    assert parse_injection("crc-burst=30@1.5").arg == "30"
    with pytest.raises(ValueError, match="unknown injection 'melt'.*allowed: encoder-stop"):
        parse_injection("melt@1")
    with pytest.raises(ValueError, match="not a number"):
        parse_injection("estop@soon")
    with pytest.raises(ValueError, match="bad argument"):
        parse_injection("reboot=SOMETIMES@1")


def _sim(*args: str, timeout: float = 10.0) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "movexd.simcli", *args], capture_output=True,
                          text=True, timeout=timeout, env=env)


def test_cli_rejects_bad_arguments_clearly():
    r = _sim("stm32", "--uart", "pty", "--inject", "melt@1")
    assert r.returncode == 2 and "unknown injection 'melt'" in r.stderr
    r = _sim("stm32", "--uart", "pty", "--cmd-timeout-ms", "0")
    assert r.returncode == 2 and "CMD_TIMEOUT_MS=0 outside [5, 50]" in r.stderr
    r = _sim("stm32", "--can", "vcan0")
    assert r.returncode == 2 and "INTERFACE:CHANNEL" in r.stderr
    r = _sim("warpdrive")
    assert r.returncode == 2 and "unknown simulator 'warpdrive'" in r.stderr


def test_cli_imu_dispatch_is_lazy(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "movexd.imu.sim", None)  # make the import fail
    assert simcli.main(["imu", "--help"]) == 1
    assert "IMU simulator (movexd.imu.sim) is not available" in capsys.readouterr().err


def test_cli_injection_reaches_the_client_over_a_pty():
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "movexd.simcli", "stm32", "--uart", "pty",
                             "--inject", "encoder-stop@1.5", "--inject", "reboot=BROWNOUT@1.0"],
                            stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        with Stm32Client(UartTransport.open(path)) as client:
            end = time.monotonic() + 4.0
            while time.monotonic() < end:
                client.send_heartbeat()
                time.sleep(0.002)
                h = client.health
                if h.reboots_detected and h.awaiting_states > 10:
                    break
            h = client.health
            assert h.reboots_detected == 1
            assert client.identity is not None
            assert client.identity.reset_cause == codec.ResetCause.BROWNOUT
            assert h.awaiting_states > 10  # joint states stopped: the daemon sees the link lost
    finally:
        proc.terminate()
        assert proc.wait(5) == 0


def test_cli_serves_an_existing_serial_port():
    """--uart PORT --baud N: the simulator opens a device with pyserial (a pty stands in)."""
    master, slave, path = open_pty_pair()
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "movexd.simcli", "stm32", "--uart", path,
                             "--baud", "2000000"], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == path
        with Stm32Client(UartTransport(master, name="test-master")) as client:
            ident = client.handshake()
            assert ident.schema_crc32 == codec.SCHEMA_CRC32
            client.arm()
            client.disarm()
    finally:
        proc.terminate()
        assert proc.wait(5) == 0
        os.close(slave)


def test_a_garbled_adapter_line_is_a_bad_frame_not_a_closed_link():
    """python-can's slcan parser raises ValueError on a line cut short (an adapter whose buffer
    overflowed while the daemon was stopped): counted, skipped, and reading goes on."""
    import can

    from firmware_protocol.transport.can import CanTransport

    good = can.Message(arbitration_id=0x041, data=bytes(8), is_extended_id=False)
    script = [ValueError("non-hexadecimal number found in fromhex()"), good, None]

    class Bus:
        channel_info = "fake"

        def recv(self, timeout=None):
            item = script.pop(0)
            if isinstance(item, Exception):
                raise item
            return item

        def shutdown(self):
            pass

    t = CanTransport(Bus())
    got = []
    assert t.read_available(lambda cid, buf, off, n, rx: got.append(cid)) == 1
    assert got == [0x041] and t.stats["bad_frames"] == 1
