"""The real daemon's cycle driven one cycle at a time on an injected clock, with a scripted board
and IMU.

No threads, no sockets, no wall-clock slack: each ``step()`` advances the clock one period,
writes into the board's joint pair and the IMU's state what a gait source gives for that instant
(as the board and the IMU would: wire-quantised positions, the board's velocity, the sensor's
noise), and runs one cycle of the real CycleLoop (requests, the MCU session, the pure step, the
command). Requests (mode, LOA, calibrate ...) are awaited on an asyncio loop that the rig runs
between cycles, so a test can place a request exactly between two cycles.
"""

from __future__ import annotations

import asyncio
import math
from concurrent.futures import Future
from dataclasses import replace
from typing import Any

from firmware_protocol import codec
from firmware_protocol.client import JointPair, LinkHealth, Reply
from firmware_protocol.codec import Result
from firmware_protocol.sim.gait import FourierGait, GaitSample
from movexd.config import Config
from movexd.controller import load_controller
from movexd.daemon import Daemon
from movexd.imu.attitude import matrix_to_quat
from movexd.imu.layout import ImuState
from movexd.imu.sim import (
    REALISTIC_ATTITUDE_NOISE_RAD,
    REALISTIC_GYRO_NOISE_RAD_S,
    SimulatedImu,
)
from tests.daemon_proc import REPO


class FakeClient:
    """What the cycle and the MCU session read from and send to Stm32Client, recorded."""

    def __init__(self, clock) -> None:
        self.clock = clock
        self.handshake_ok = True
        self.handshake_error: str | None = None
        self.identity = None
        self.mcu_time = None
        self.status = None
        self.schema_crc32 = codec.SCHEMA_CRC32
        self.pair = JointPair()
        self.sent: list[tuple[float, float, int]] = []
        self.requests: list[str] = []

    @property
    def health(self) -> LinkHealth:
        return LinkHealth(0, 0, 0, len(self.sent), 0, 0, 0, 0, 0, 0)

    def submit(self, op, param: int = 0, value: int = 0) -> Future:
        self.requests.append(codec.Op(op).name)
        fut: Future = Future()
        fut.set_result(Reply(int(op), 0, int(Result.OK), value, self.clock()))
        return fut

    def send_torque(self, tau_l: float, tau_r: float, mode: int = 1) -> int:
        self.sent.append((tau_l, tau_r, mode))
        return 0

    def send_heartbeat(self) -> int:
        return self.send_torque(0.0, 0.0, 0)

    def fileno(self) -> None:
        return None

    def publish(self, pos_l: float, pos_r: float, vel_l: float, vel_r: float) -> None:
        p = self.pair
        t = self.clock()
        p.position_l_rad, p.position_r_rad = pos_l, pos_r
        p.velocity_l_rad_s, p.velocity_r_rad_s = vel_l, vel_r
        p.counter = (p.counter + 1) & 0xFF
        p.rx_ns = t
        p.sample_ns = t - 300_000
        p.seq += 1


class FakeImu:
    def __init__(self) -> None:
        self.state = ImuState()

    def fileno(self) -> None:
        return None

    def publish(self, q, rate, recv_ns: int) -> None:
        st = self.state
        st.descriptor_set, st.recv_ns = 0x82, recv_ns
        st.quaternion, st.angular_rate = q, rate
        st.attitude_valid = st.rate_valid = True
        st.filter_state, st.filter_flags = 2, 0
        st.seq += 1


class TickRig:
    def __init__(self, cfg: Config | None = None, gait=None, *, imu: bool = True,
                 seed: int = 5) -> None:
        self.cfg = cfg or Config()
        self.t_ns = 1_000_000_000
        self.period_ns = self.cfg.loop.period_ns
        self.client = FakeClient(lambda: self.t_ns)
        self.imu = FakeImu() if imu else None
        ctrl = REPO / "config" / "controllers"
        specs = {m: load_controller(ctrl / f"{m}.yaml") for m in ("wop", "phi")}
        self.d = Daemon(self.cfg, self.client, specs, imu_reader=self.imu,
                        clock=lambda: self.t_ns)
        self.gait = gait if gait is not None else FourierGait()
        self._imu_model = SimulatedImu(self.gait, attitude_noise_rad=REALISTIC_ATTITUDE_NOISE_RAD,
                                       gyro_noise_rad_s=REALISTIC_GYRO_NOISE_RAD_S, seed=seed)
        self.k = 0
        self.loop = asyncio.new_event_loop()
        # what the scripted hardware does differently from the gait (tests set these)
        self.offset = {"l": 0.0, "r": 0.0}  # added to the wire positions
        self.frozen: dict[str, float | None] = {"l": None, "r": None}
        self.joints_silent = False

    def close(self) -> None:
        self.loop.close()

    # ------------------------------------------------------------------ hardware
    def _publish(self) -> None:
        g: GaitSample = self.gait.sample(self.k * self.period_ns / 1e9)
        pos, vel = {}, {}
        for side, th, w in (("l", g.theta_l, g.dtheta_l), ("r", g.theta_r, g.dtheta_r)):
            f = self.frozen[side]
            pos[side] = f if f is not None else round((th + self.offset[side]) * 1e4) / 1e4
            vel[side] = 0.0 if f is not None else round(w * 1e3) / 1e3
        if not self.joints_silent:
            self.client.publish(pos["l"], pos["r"], vel["l"], vel["r"])
        if self.imu is not None:
            q, rate = self._imu_model._noisy(self.k * self.period_ns / 1e9)
            self.imu.publish(q, rate, self.t_ns - 200_000)

    # ------------------------------------------------------------------ time
    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.t_ns += self.period_ns
            self.k += 1
            self._publish()
            self.d.cycle._cycle(self.t_ns, self.t_ns, new_pair=not self.joints_silent,
                                ref_ns=self.t_ns)
            self.loop.run_until_complete(asyncio.sleep(0))  # let requests advance a step

    def start(self, coro: Any) -> asyncio.Task[Any]:
        """Begin a daemon request (it advances as the rig ticks)."""
        return self.loop.create_task(coro)

    def request(self, coro: Any, max_ticks: int = 2000, *, pace_s: float = 0.0) -> Any:
        """Run a daemon request to completion, ticking meanwhile; returns or raises its result."""
        task = coro if isinstance(coro, asyncio.Task) else self.loop.create_task(coro)
        return self.until(task, max_ticks, pace_s=pace_s)

    def until(self, task: asyncio.Task[Any], max_ticks: int = 2000, *,
              pace_s: float = 0.0) -> Any:
        for _ in range(max_ticks):
            self.loop.run_until_complete(asyncio.sleep(pace_s))
            if task.done():
                return task.result()
            self.step()
        raise AssertionError(f"request not done after {max_ticks} ticks")

    @property
    def torque(self) -> tuple[float, float]:
        st = self.d.stepper
        return st.tau_l, st.tau_r

    def fault(self) -> str | None:
        f = self.d.safety.fault
        return None if f is None else f.kind.value


def config(**sections: dict[str, Any]) -> Config:
    cfg = Config()
    for name, values in sections.items():
        cfg = replace(cfg, **{name: replace(getattr(cfg, name), **values)})
    return cfg


def quat(phi: float) -> tuple[float, float, float, float]:
    from movexd.imu.attitude import euler_to_matrix

    return matrix_to_quat(euler_to_matrix(0.0, phi, 0.0))


__all__ = ["TickRig", "config", "quat", "math"]
