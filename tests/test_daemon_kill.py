"""Killing the daemon hard leaves the motor board at zero torque within its command timeout.

The simulated STM32 runs as its own process on a UART pty (as on the Pi), so it outlives the
daemon; its state is read from outside through its stdin status channel.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from typing import Any

import pytest

from .daemon_proc import DaemonProc

TICK_NS = 500_000  # the MCU's tick: the timeout is checked on this grid
# frames written before the kill may reach the board after it: a pty holds a few, and the
# simulator process may lag on a loaded host
IN_FLIGHT_NS = 20_000_000


class SimBoard:
    """``movex-sim stm32 --uart pty`` with its status channel."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "movexd.simcli", "stm32", "--uart",
                                      "pty", *args], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, bufsize=1)
        assert self.proc.stdout is not None
        self.port = self.proc.stdout.readline().strip()
        assert self.port.startswith("/dev/"), f"no pty announced: {self.port!r}"

    def status(self) -> dict[str, Any]:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write("status\n")
        self.proc.stdin.flush()
        return json.loads(self.proc.stdout.readline())

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture
def board():
    b = SimBoard("--rt-priority", "5")  # like a real MCU, never descheduled (if permitted)
    yield b
    b.close()


def test_sim_status_channel_answers_without_breaking_the_cli(board):
    s = board.status()
    assert s["state"] in ("BOOT", "IDLE") and s["applied_torque_nm"] == [0.0, 0.0]
    assert s["first_fault"] == "NONE" and s["latched_faults"] == []
    assert s["cmd_timeout_ms"] == 20 and s["reset_cause"] == "POWER_ON"
    assert board.status()["t_ns"] > s["t_ns"]
    board.proc.stdin.write("bogus\n")
    board.proc.stdin.flush()
    assert "status" in json.loads(board.proc.stdout.readline())["error"]


def test_sigkill_leaves_the_board_at_zero_within_its_command_timeout(tmp_path, board):
    d = DaemonProc(tmp_path, sim=False, overrides={
        "link": {"kind": "uart", "uart": {"port": board.port, "baud": 1_000_000}},
        "imu": {"enabled": False},
        "limits": {"stale_joint_ms": 60.0}})
    try:
        timeout_ms = d.config["link"]["command_timeout_ms"]
        d.assisting("wop", min_tau_nm=0.3)
        end = time.monotonic() + 3.0
        s = board.status()
        while not (s["state"] == "ARMED" and max(map(abs, s["applied_torque_nm"])) > 0.1):
            assert time.monotonic() < end, f"board not applying torque: {s}"
            time.sleep(0.02)
            s = board.status()
        assert s["cmd_timeout_ms"] == timeout_ms  # the daemon configured it at the handshake
        t_kill = time.monotonic_ns()
        d.proc.kill()  # SIGKILL: no fade, no DISARM, nothing more on the wire
        seen = []
        while True:
            s = board.status()
            seen.append(s)
            if s["state"] != "ARMED" or s["t_ns"] - t_kill > 2e9:
                break
            time.sleep(0.002)
    finally:
        d.kill()
        d.stop()
    assert s["state"] == "FAULT" and s["first_fault"] == "CMD_TIMEOUT", s
    assert s["applied_torque_nm"] == [0.0, 0.0]
    last_cmd = s["last_command_ns"]
    # the last command the board took was already on its way at the kill
    assert last_cmd - t_kill <= IN_FLIGHT_NS, (last_cmd - t_kill) / 1e6
    zero_ns = last_cmd + timeout_ms * 1_000_000  # the firmware zeroes at the next MCU tick
    assert zero_ns - t_kill <= timeout_ms * 1_000_000 + IN_FLIGHT_NS
    # and seen from outside: every answer from after that instant shows zero torque
    for x in seen:
        if x["t_ns"] >= zero_ns + TICK_NS:
            assert x["applied_torque_nm"] == [0.0, 0.0], x
    first_zero = next(x for x in seen if x["applied_torque_nm"] == [0.0, 0.0])
    print(f"\nSIGKILL: board zero {(zero_ns - t_kill) / 1e6:.1f} ms after the kill "
          f"(timeout {timeout_ms} ms; last command received "
          f"{(last_cmd - t_kill) / 1e6:+.1f} ms from the kill); first seen zero "
          f"{(first_zero['t_ns'] - t_kill) / 1e6:.1f} ms after")
    time.sleep(0.1)
    s = board.status()
    assert s["state"] == "FAULT" and s["applied_torque_nm"] == [0.0, 0.0]  # stays latched
