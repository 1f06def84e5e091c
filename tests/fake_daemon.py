"""A stand-in for the daemon's control handler, and a way to serve it from a thread or process.

Not the daemon: it models just enough state (mode, LOA maximum, faults, IMU presence) for the
control API and movexctl to be tested on their own. Run as a script to serve a socket:
``python tests/fake_daemon.py SOCKET [--mode 0o666] [--group NAME]``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import math
import os
import sys
import threading
import time
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from movexd.control import ControlServer, Refused  # noqa: E402
from movexd.telemetry.record import FIELDS  # noqa: E402


class FakeDaemon:
    def __init__(self, loa_max_percent: float = 60.0, imu: bool = True) -> None:
        self.mode = "off"
        self.armed = False
        self.loa = 0.0
        self.mass = 75.0
        self.loa_max = loa_max_percent
        self.imu = imu
        self.moving = False
        self.unworn = False  # the config flag that allows test_torque
        self.mode_sticks = True  # False: a mode request is accepted but does not take effect
        self.faults: list[dict[str, Any]] = []
        self.past: list[dict[str, Any]] = []
        self.calls: list[tuple[str, dict[str, Any]]] = []
        self.t0 = time.monotonic_ns()

    def handle(self, op: str, args: dict[str, Any]) -> dict[str, Any]:
        self.calls.append((op, args))
        return getattr(self, "op_" + op)(**args)

    def op_status(self) -> dict[str, Any]:
        return {"mode": self.mode, "armed": self.armed, "loa_percent": self.loa,
                "mass_kg": self.mass, "faults": [f["code"] for f in self.faults],
                "loop": {"rate_hz": 500.0, "overruns": 0},
                "telemetry": {"file": "/tmp/x.msgpack", "dropped": 0}}

    def op_mode(self, mode: str) -> dict[str, Any]:
        if mode == "phi" and not self.imu:
            raise Refused("mode phi needs the IMU, and none is configured")
        if mode != "off" and not self.armed:
            raise Refused(f"cannot enter {mode}: not armed (movexctl arm)")
        if not self.mode_sticks:  # e.g. a latched fault keeps it in off
            return {"mode": self.mode, "message": f"mode {self.mode}"}
        self.mode = mode
        return {"mode": mode, "message": f"mode {mode}"}

    def op_loa(self, percent: float) -> dict[str, Any]:
        if percent > self.loa_max:
            raise Refused(f"LOA {percent:g} % is above the configured maximum of "
                          f"{self.loa_max:g} %")
        self.loa = percent
        return {"message": f"loa ramping to {percent:g} %"}

    def op_mass(self, kg: float) -> dict[str, Any]:
        self.mass = kg
        return {}

    def op_arm(self) -> dict[str, Any]:
        if self.faults:
            raise Refused("cannot arm while faulted: " + ", ".join(f["code"] for f in self.faults)
                          + " (movexctl clear)")
        self.armed, self.mode = True, "zero"
        return {"message": "armed (zero torque)"}

    def op_disarm(self) -> dict[str, Any]:
        self.armed, self.mode = False, "off"
        return {}

    def op_clear(self) -> dict[str, Any]:
        self.past += self.faults
        self.faults = []
        self.mode = "off"
        return {"message": "faults cleared; mode off"}

    def op_faults(self) -> dict[str, Any]:
        return {"active": self.faults, "past": self.past}

    def op_calibrate(self) -> dict[str, Any]:
        if self.moving:
            raise Refused("the wearer is moving (gyro 0.8 rad/s > 0.05): stand still")
        return {"message": "calibrated"}

    def op_test_torque(self, joint: str, torque_nm: float, seconds: float) -> dict[str, Any]:
        if not self.unworn:
            raise Refused("test_torque needs subject.unworn: true in the configuration "
                          "(nobody wears the device)")
        return {"joint": joint, "torque_nm": torque_nm, "seconds": seconds,
                "message": f"{joint} hip: {torque_nm:g} N·m for {seconds:g} s"}

    def op_telemetry(self, max: int = 100, since_ns: int = 0) -> dict[str, Any]:
        rows = []
        for i in range(max):
            t = i * 0.002
            s = math.sin(2 * math.pi * t)
            rows.append([self.t0 + i * 2_000_000, 0.4 * s, -0.4 * s, 0.0, 0.0, 0.3 * s, 0.0,
                         0.1 * s, -0.1 * s, 2.0 * s, -2.0 * s, None, None, self.mode,
                         self.loa / 100, 0, 0])
        return {"fields": list(FIELDS), "samples": rows}


@contextlib.contextmanager
def serve_in_thread(path: str, handler: Any, **kwargs: Any):
    """Run a ControlServer in a background asyncio loop; yields the server."""
    loop = asyncio.new_event_loop()
    server = ControlServer(path, handler, **kwargs)
    started = threading.Event()
    errors: list[BaseException] = []

    def run() -> None:
        asyncio.set_event_loop(loop)
        try:
            loop.run_until_complete(server.start())
        except BaseException as exc:  # surface bind errors to the test
            errors.append(exc)
            started.set()
            return
        started.set()
        loop.run_forever()
        loop.run_until_complete(server.close())
        rest = asyncio.all_tasks(loop)
        for t in rest:
            t.cancel()
        loop.run_until_complete(asyncio.gather(*rest, return_exceptions=True))
        loop.close()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    started.wait(10)
    if errors:
        raise errors[0]
    try:
        server.loop = loop  # type: ignore[attr-defined]
        yield server
    finally:
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("socket")
    ap.add_argument("--mode", default="0o660")
    ap.add_argument("--group", default="movex")
    ap.add_argument("--rate", type=float, default=100.0, help="per-connection requests/s")
    a = ap.parse_args()

    async def run() -> None:
        server = ControlServer(a.socket, FakeDaemon(), mode=int(a.mode, 0), group=a.group,
                               rate_per_s=a.rate, global_rate_per_s=max(500.0, a.rate))
        await server.start()
        print("ready", flush=True)
        await asyncio.Event().wait()

    asyncio.run(run())


if __name__ == "__main__":
    main()
