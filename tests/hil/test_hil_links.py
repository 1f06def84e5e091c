"""The same scenarios over every link, as deployed: movexd under NOTIFY_SOCKET, the simulated
STM32 and IMU in their own processes (UART pty; python-can slcan against the emulated adapter;
vcan0 where present), or in-process on python-can's virtual bus (`movexd --sim`); controlled
through movexctl."""

from __future__ import annotations

import json
import time

from .harness import LOA, MODE, TAU_L, TAU_R, Rig, peak_torque


def test_assist_change_mode_and_loa_then_stop_cleanly(link, tmp_path):
    rig = Rig(link, tmp_path).start()
    try:
        assert rig.systemd is not None and rig.systemd.wait_for("READY", 1)
        st = json.loads(rig.ctl_ok("status", "--json"))
        assert st["mode"] == "off" and not st["armed"] and st["faults"]["active"] is None
        rows = rig.assist("phi", 35)
        assert 0.5 < peak_torque(rows) <= 10.0  # assisting, never above the torque limit
        assert all(abs(r[LOA] - 0.35) < 1e-9 for r in rows[-50:])
        if rig.mcu is not None:  # the board applies what the daemon commands
            board = rig.mcu_status()
            assert board["state"] == "ARMED" and max(map(abs, board["applied_torque_nm"])) > 0
        rows = rig.assist("wop", 20)
        assert {r[MODE] for r in rows[-50:]} == {"wop"}
        assert rig.systemd.wait_for("WATCHDOG", 2) and rig.systemd.pings()
        rig.ctl_ok("disarm")
        time.sleep(0.5)
        rows = rig.telemetry(time.monotonic_ns() - 150_000_000)
        assert rows and all(r[TAU_L] == 0.0 and r[TAU_R] == 0.0 for r in rows)
        if rig.mcu is not None:
            assert rig.mcu_status()["state"] == "IDLE"
    finally:
        rc = rig.stop()
    assert rc == 0, rig.log_tail()
    assert any("STOPPING" in f for _, f in rig.systemd.messages)
