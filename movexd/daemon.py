"""The control daemon: one fixed-rate tick from sensors to torque, and the requests around it.

Threads and ownership:
- the tick thread (``ThreadTickSource``, SCHED_FIFO when permitted) owns the safety layer, the
  estimators and the command stream. Every change of mode, LOA, mass or calibration is posted
  to it as a small function and applied at the start of the next tick, so nothing else mutates
  the torque path;
- the asyncio thread serves the control socket, talks request/reply to the MCU (non-blocking
  futures), pings the systemd watchdog and prints status;
- the link client, the IMU reader and the telemetry writer have their own light threads and
  publish immutable snapshots that the tick only reads.

The tick never blocks: it reads the latest joint state and IMU sample, judges their freshness
in ticks (a VM or scheduler stall delays everyone equally, so "no new sample for N of our own
ticks" is the honest staleness measure), evaluates the controllers the safety layer needs,
lets the safety layer produce the command and sends it.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import math
import time
from array import array
from collections import deque
from collections.abc import Callable
from typing import Any

from firmware_protocol import codec
from firmware_protocol.client import HandshakeError, RequestError, Stm32Client
from firmware_protocol.codec import Op, Param, Result, State

from . import __version__
from .calibration import MAX_ENCODER_ZERO_RAD, Calibration, save_calibration
from .config import Config
from .controller import ControllerSpec
from .estimation import LowPassDifferentiator
from .imu import CalibrationError, ImuReader, ImuSample, MountingCalibration, phi_and_rate
from .loop import DeadlineScheduler, Tick
from .plausibility import SensorPlausibility
from .safety import (
    NO_OUTPUT,
    FaultKind,
    Mode,
    Refused,
    SafetyLayer,
    check_encoder_jump,
    check_imu,
    check_joint_state,
)
from .telemetry.record import FIELDS

# telemetry flag bits
FLAG_SATURATED = 1
FLAG_SLEWED = 2
FLAG_FAULT = 4
FLAG_IMU_VALID = 8
FLAG_MCU_ARMED = 16
FLAG_CROSSFADE = 32

# How long after an ARM reply a STATUS may still show the MCU as IDLE (it is sent at 50 Hz).
_STATUS_GRACE_NS = 60_000_000
_RECENT = 2000  # telemetry samples kept for `movexctl monitor`
# Corrupted frames from the MCU: the firmware's own rule for the other direction (RX_ERRORS:
# 8 bad frames within 100 ms). Counted every _LINK_EVERY ticks (the client's health view
# costs ~8 µs, too much for every tick).
_LINK_ERRORS = 8
_LINK_WINDOW_NS = 100_000_000
_LINK_EVERY = 10
_CAL_INTERRUPTED = ("calibration not applied: the exoskeleton left mode off while it ran (now "
                    "{mode}); the zeros must be taken disarmed. Disarm, stand still and repeat")


class _CalSamples:
    """A calibration's sampling window, filled by the tick (tick thread only)."""

    __slots__ = ("left", "joints", "imu", "interrupted", "_finish")

    def __init__(self, ticks: int, finish: Callable[[_CalSamples], None]) -> None:
        self.left = ticks
        self.joints: list[tuple[float, float]] = []
        self.imu: list[ImuSample] = []
        self.interrupted = False
        self._finish: Callable[[_CalSamples], None] | None = finish

    def tick(self, js: Any, smp: ImuSample | None, leaving_off: bool) -> bool:
        """One tick's samples; True once the window is over (full, or left mode off)."""
        if self._finish is None:
            return True
        if js is not None:
            self.joints.append((js.left.position_rad, js.right.position_rad))
        if smp is not None:
            self.imu.append(smp)
        self.left -= 1
        self.interrupted = self.interrupted or leaving_off
        if self.left <= 0 or self.interrupted:
            finish, self._finish = self._finish, None
            finish(self)
            return True
        return False


def _settle(fut: asyncio.Future[Any], value: Any) -> None:
    if not fut.done():
        fut.set_result(value)


class BenchRecorder:
    """Preallocated per-tick timings for `make bench` (off unless asked for)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.n = 0
        self.deadline = array("q", bytes(8 * capacity))
        self.wake = array("q", bytes(8 * capacity))
        self.cost = array("q", bytes(8 * capacity))
        self.latency = array("q", bytes(8 * capacity))  # sensor frame rx -> command sent, or -1

    def add(self, deadline: int, wake: int, cost: int, latency: int) -> None:
        i = self.n
        if i < self.capacity:
            self.deadline[i] = deadline
            self.wake[i] = wake
            self.cost[i] = cost
            self.latency[i] = latency
            self.n = i + 1


class Daemon:
    def __init__(self, cfg: Config, client: Stm32Client, controllers: dict[str, ControllerSpec],
                 *, imu_reader: ImuReader | None = None, imu_error: str | None = None,
                 calibration: Calibration | None = None, telemetry: Any = None,
                 log: Any = None, clock: Callable[[], int] = time.monotonic_ns,
                 bench: BenchRecorder | None = None) -> None:
        self.cfg = cfg
        self.client = client
        self.specs = controllers
        self.wop = controllers["wop"].compile()
        self.phi_ctrl = controllers["phi"].compile()
        self.imu = imu_reader
        self.imu_error = imu_error
        self.cal = calibration or Calibration()
        self.telemetry = telemetry
        self.log = log
        self.clock = clock
        self.bench = bench
        self.safety = SafetyLayer(cfg.limits, cfg.ramps, cfg.subject.body_mass_kg,
                                  imu_available=imu_reader is not None, loa=cfg.subject.loa,
                                  passivity=cfg.passivity)
        self.period_ns = cfg.loop.period_ns
        self.period_s = self.period_ns / 1e9
        ms = self.period_ns / 1e6
        self.joint_stale_ticks = max(2, math.ceil(cfg.limits.stale_joint_ms / ms))
        self.imu_stale_ticks = max(2, math.ceil(cfg.imu.stale_ms / ms))
        self.mcu_velocity = cfg.estimation.theta_velocity_source == "mcu"
        cut = cfg.estimation.theta_velocity_cutoff_hz
        self.diff_l = LowPassDifferentiator(cut)
        self.diff_r = LowPassDifferentiator(cut)
        self.plaus = SensorPlausibility(cfg.plausibility, self.period_ns,
                                        round(1e9 / cfg.imu.rate_hz),
                                        check_joint_rates=self.mcu_velocity)
        self.scheduler: DeadlineScheduler | None = None
        self.inbox: deque[tuple[Callable[[], Any], concurrent.futures.Future[Any]]] = deque()
        self.recent: deque[tuple[Any, ...]] = deque(maxlen=_RECENT)
        # tick-owned state
        self.mcu_armed = False
        self.mcu_armed_ns = 0
        self.handshake_seen = client.handshake_ok
        self._reset_wait = 0
        self._reset_suspect_ns = 0
        self._last_js = client.joint_states
        self._last_status = client.status
        self._js_stale = 0
        self._imu_last: ImuSample | None = None
        self._imu_stale = 0
        self._prev_theta: tuple[float, float] | None = None
        self._prev_smp_ns = 0
        self._prev_rx_ns = 0
        self._last_deadline = 0
        self.theta_l = self.theta_r = 0.0
        self.dtheta_l = self.dtheta_r = 0.0
        self.phi = self.dphi = math.nan
        self.u_l = self.u_r = 0.0
        self.tau_l = self.tau_r = 0.0
        self.tau_meas_l = self.tau_meas_r = 0.0
        self.peak_tau = 0.0
        self.last_tick_ns = 0
        self.ticks = 0
        self.sent = 0
        self.fault_log: list[dict[str, Any]] = []
        self._link_errs: deque[tuple[int, int]] = deque()  # (t_ns, corrupted frames so far)
        self._mcu_cleared_ns = 0  # receive time of the MCU's last CLEAR reply
        self._cal_window: _CalSamples | None = None  # a standing calibration collecting
        self.subject_id: str | None = None  # `movexctl subject`: who wears it (status, record)

    # ------------------------------------------------------------------ requests to the tick
    def post(self, fn: Callable[[], Any]) -> concurrent.futures.Future[Any]:
        """Run fn in the tick thread at the start of the next tick; its result or exception."""
        fut: concurrent.futures.Future[Any] = concurrent.futures.Future()
        self.inbox.append((fn, fut))
        return fut

    async def run_in_tick(self, fn: Callable[[], Any], timeout_s: float = 1.0) -> Any:
        try:
            return await asyncio.wait_for(asyncio.wrap_future(self.post(fn)), timeout_s)
        except TimeoutError:
            raise Refused("the control loop did not run the request within "
                          f"{timeout_s:g} s (loop stalled?)") from None

    def _drain_inbox(self) -> None:
        inbox = self.inbox
        # only what was posted before this tick: a request posted from a request runs at the
        # next tick, as post() promises, instead of looping inside this one
        for _ in range(len(inbox)):
            fn, fut = inbox.popleft()
            if not fut.set_running_or_notify_cancel():
                # The requester gave up (run_in_tick timed out and told its client "refused"):
                # applying it late would change what the client was told did not happen, and
                # set_result on a cancelled future would raise and kill the tick thread.
                continue
            try:
                fut.set_result(fn())
            except BaseException as e:  # noqa: BLE001 - handed back to the requester
                fut.set_exception(e)

    # ------------------------------------------------------------------ faults
    def trip(self, kind: FaultKind, detail: str, now_ns: int) -> None:
        first = self.safety.fault is None
        f = self.safety.trip(kind, detail, now_ns)
        if first:
            self._record_fault(f)

    def _record_fault(self, f: Any) -> None:
        rec = {"kind": f.kind.value, "detail": f.detail, "t_ns": f.t_ns,
               "theta_l": self.theta_l, "theta_r": self.theta_r, "phi": self.phi,
               "tau_l": self.tau_l, "tau_r": self.tau_r}
        self.fault_log.append(rec)
        if self.log is not None:
            self.log.error("fault", **rec)
        if self.telemetry is not None:  # a bounded append; written by the writer's thread
            self.telemetry.fault(f.kind.value, f.detail, time_ns=f.t_ns,
                                 values={k: rec[k] for k in ("theta_l", "theta_r", "phi",
                                                             "tau_l", "tau_r")})

    def on_overrun_fault(self, consecutive: int) -> None:
        # called from the scheduler inside the tick thread
        self.trip(FaultKind.OVERRUN, f"{consecutive} consecutive loop overruns "
                  f"(limit loop.overrun_fault_count={self.cfg.loop.overrun_fault_count})",
                  self.clock())

    def _check_link(self, now: int) -> None:
        h = self.client.health
        errs = h.decode_errors + h.transport_bad_frames
        w = self._link_errs
        w.append((now, errs))
        while len(w) > 1 and now - w[1][0] >= _LINK_WINDOW_NS:
            w.popleft()
        n = errs - w[0][1]
        if n >= _LINK_ERRORS and self.safety.fault is None:
            self.trip(FaultKind.LINK, f"{n} corrupted frames from the MCU within "
                      f"{(now - w[0][0]) / 1e6:.0f} ms (tolerance {_LINK_ERRORS - 1} per "
                      f"{_LINK_WINDOW_NS // 1_000_000} ms)", now)
            w.clear()

    # ------------------------------------------------------------------ the tick
    def tick(self, tick: Tick) -> None:
        now = tick.now_ns
        if self.inbox:
            self._drain_inbox()
        s = self.safety
        c = self.client
        dt = (tick.deadline_ns - self._last_deadline) / 1e9 if self._last_deadline else \
            self.period_s
        self._last_deadline = tick.deadline_ns

        # --- MCU state. A reboot first: its STATUS then shows IDLE, and the cause is the reset.
        if (self.handshake_seen and not c.handshake_ok) or self._reset_suspect_ns:
            # Heartbeats only from now (zero on the wire); latch once the VERSION the rebooted
            # MCU sends right after the TIME_SYNC that revealed the reboot names the cause.
            self.mcu_armed = False
            ident, sync = c.identity, c.mcu_time
            since = max(sync[1] if sync is not None else 0, self._reset_suspect_ns)
            fresh = ident is not None and ident.rx_ns >= since and since > 0
            if fresh or self._reset_wait >= 2:
                self.handshake_seen = False
                self._reset_wait = 0
                self._reset_suspect_ns = 0
                cause = ident.reset_cause.name if fresh and ident else "not reported yet"
                self.trip(FaultKind.MCU_RESET, f"MCU reset detected (reset cause {cause}); "
                          "handshake lost", now)
            else:
                self._reset_wait += 1
        st = c.status
        if st is not self._last_status and st is not None:
            prev = self._last_status
            self._last_status = st
            if st.state == State.FAULT:
                # a STATUS received before the MCU's CLEAR reply predates the CLEAR
                if s.fault is None and st.rx_ns > self._mcu_cleared_ns:
                    self.trip(FaultKind.MCU_FAULT, f"MCU latched {st.first_fault.name} "
                              f"(active {[f.name for f in st.active_faults]})", now)
                self.mcu_armed = False
            elif self.mcu_armed and st.state != State.ARMED and \
                    st.rx_ns > self.mcu_armed_ns + _STATUS_GRACE_NS:
                self.mcu_armed = False
                # STATUS comes first after a boot, before the TIME_SYNC that tells the client;
                # a counter restarted at 0 means a reset: the block above names its cause
                if st.counter == 0 and prev is not None and prev.counter != 255:
                    self._reset_suspect_ns = st.rx_ns
                else:
                    self.trip(FaultKind.MCU_FAULT, f"MCU left ARMED unexpectedly (state "
                              f"{State(st.state).name})", now)

        if self.ticks % _LINK_EVERY == 0:
            self._check_link(now)

        # --- joint state
        js = c.joint_states
        latency = -1
        jump: tuple[FaultKind, str] | None = None
        implausible: tuple[FaultKind, str] | None = None
        if js is not self._last_js and js is not None:
            self._last_js = js
            self._js_stale = 0
            th_l = js.left.position_rad - self.cal.theta_zero_l
            th_r = js.right.position_rad - self.cal.theta_zero_r
            self.tau_meas_l = js.left.torque_nm
            self.tau_meas_r = js.right.torque_nm
            # The MCU samples the encoders when a command arrives, so the send time of the
            # command a state echoes dates the sample; receive times bunch up when frames
            # arrive together, and echo steps hide a late tick.
            # Neither time is exact (a late MCU or a late tick shifts one of them), so the jump
            # check takes the longest plausible gap, and at least one period.
            t_smp = js.cmd_sent_ns or js.rx_ns
            if self._prev_theta is not None and t_smp > self._prev_smp_ns:
                jdt = max(t_smp - self._prev_smp_ns, js.rx_ns - self._prev_rx_ns,
                          self.period_ns) / 1e9
                jump = (check_encoder_jump(self._prev_theta[0], th_l, jdt, "theta_l", s.limits)
                        or check_encoder_jump(self._prev_theta[1], th_r, jdt, "theta_r",
                                              s.limits))
            self._prev_theta = (th_l, th_r)
            self._prev_smp_ns = t_smp
            self._prev_rx_ns = js.rx_ns
            self.theta_l, self.theta_r = th_l, th_r
            if self.mcu_velocity:
                self.dtheta_l = js.left.velocity_rad_s
                self.dtheta_r = js.right.velocity_rad_s
            elif math.isfinite(th_l) and math.isfinite(th_r):
                # raw positions: the estimate does not step when a calibration moves the zero
                self.dtheta_l = self.diff_l.update(js.left.position_rad, t_smp)
                self.dtheta_r = self.diff_r.update(js.right.position_rad, t_smp)
            implausible = self.plaus.joint(js.left.position_rad, js.right.position_rad,
                                           js.left.velocity_rad_s, js.right.velocity_rad_s,
                                           t_smp, th_r)
            latency = js.rx_ns
        else:
            self._js_stale += 1
        if s.fault is None:
            bad = check_joint_state(self.theta_l, self.theta_r, self.dtheta_l, self.dtheta_r,
                                    0 if self._js_stale < self.joint_stale_ticks
                                    else self._js_stale * self.period_ns, s.limits)
            # a reading out of range (or not finite) also looks like a jump: name that cause
            # first; the jump names an in-range step better than the filtered velocity does
            if jump is not None and (bad is None or bad[0] is FaultKind.VELOCITY):
                bad = jump
            if bad is not None:
                self.trip(bad[0], bad[1], now)

        # --- IMU
        imu_valid = False
        imu_implausible: tuple[FaultKind, str] | None = None
        if self.imu is not None:
            smp = self.imu.latest()
            if smp is not self._imu_last and smp is not None:
                self._imu_last = smp
                self._imu_stale = 0
                if smp.valid:
                    self.phi, self.dphi = phi_and_rate(smp, self.cal.mounting)
                    imu_valid = True
                    imu_implausible = self.plaus.imu((smp.quaternion, smp.angular_rate),
                                                     self.phi, self.dphi, smp.recv_ns)
                    if implausible is None and not self.plaus.imu_frozen and \
                            self._js_stale < self.joint_stale_ticks:
                        implausible = self.plaus.pelvis(self.phi, self.dphi)
                else:
                    self.phi = self.dphi = math.nan
            else:
                self._imu_stale += 1
                imu_valid = self._imu_last is not None and math.isfinite(self.phi)
            if s.needs_imu and s.fault is None:
                if self._imu_last is not None and not self._imu_last.valid:
                    self.trip(FaultKind.NAN, "IMU sample invalid: "
                              f"{self._imu_last.invalid_reason()}", now)
                else:
                    age = None if self._imu_last is None else (
                        0 if self._imu_stale < self.imu_stale_ticks
                        else self._imu_stale * self.period_ns)
                    bad = check_imu(self.phi, self.dphi, age, self.cfg.imu.stale_ms, s.limits)
                    if bad is not None:
                        self.trip(bad[0], bad[1], now)
                    elif imu_implausible is not None:
                        self.trip(imu_implausible[0], imu_implausible[1], now)
        # a sensor that talks but no longer measures: judged while armed (a device on the
        # bench may legitimately sit still while someone carries the IMU about)
        if implausible is not None and s.fault is None and s.target_mode is not Mode.OFF:
            self.trip(implausible[0], implausible[1], now)

        cw = self._cal_window
        if cw is not None and cw.tick(self._last_js if latency >= 0 else None,
                                      self._imu_last if imu_valid and self._imu_stale == 0
                                      else None,
                                      s.target_mode is not Mode.OFF or s.fault is not None):
            self._cal_window = None

        # --- controllers and the safety layer (the one place limits are applied)
        ow = op = NO_OUTPUT  # (u_l, u_r, leak_l, leak_r, diss_l, diss_r, storage)
        tl, tr, wl, wr = self.theta_l, self.theta_r, self.dtheta_l, self.dtheta_r
        if s.fault is None:
            if s.needs(Mode.WOP):
                ow = self.wop(tl, tr, wl, wr, 0.0, 0.0)
            if s.needs(Mode.PHI):
                op = self.phi_ctrl(tl, tr, wl, wr, self.phi, self.dphi)
        was_ok = s.fault is None
        tau_l, tau_r = s.step(dt, ow, op, wl, wr)
        if was_ok and s.fault is not None:  # step() latched it: a NaN output, passivity
            self._record_fault(s.fault)
        self.u_l = s.w_wop * ow[0] + s.w_phi * op[0]
        self.u_r = s.w_wop * ow[1] + s.w_phi * op[1]

        # --- the command
        if self.mcu_armed and not s.armed:
            # faded out (or faulted): zero went out last tick; leave ARMED on the MCU too
            self.mcu_armed = False
            c.submit(Op.DISARM)
        if self.mcu_armed:
            c.send_torque(tau_l, tau_r, 1)
        else:
            c.send_heartbeat()
        sent = self.clock()
        self.tau_l, self.tau_r = tau_l, tau_r
        a = abs(tau_l) if abs(tau_l) > abs(tau_r) else abs(tau_r)
        if a > self.peak_tau:
            self.peak_tau = a
        self.ticks += 1
        self.last_tick_ns = now

        flags = ((FLAG_SATURATED if s.saturation < 1.0 else 0) | (FLAG_SLEWED if s.slewed else 0)
                 | (FLAG_FAULT if s.fault is not None else 0)
                 | (FLAG_IMU_VALID if imu_valid else 0)
                 | (FLAG_MCU_ARMED if self.mcu_armed else 0)
                 | (FLAG_CROSSFADE if s.crossfading else 0))
        rec = (now, self.theta_l, self.theta_r, self.dtheta_l, self.dtheta_r, self.phi,
               self.dphi, self.u_l, self.u_r, tau_l, tau_r, self.tau_meas_l, self.tau_meas_r,
               s.target_mode.value, s.loa, flags,
               self.scheduler.overruns if self.scheduler is not None else 0, s.body_mass_kg,
               s.tank.level_j, s.fade, s.tank.np_l_j, s.tank.np_r_j)
        self.recent.append(rec)
        if self.telemetry is not None:
            self.telemetry.record(rec)
        if self.bench is not None:
            self.bench.add(tick.deadline_ns, now, self.clock() - now,
                           sent - latency if latency >= 0 else -1)

    # ------------------------------------------------------------------ operations (asyncio)
    async def arm(self) -> None:
        s = self.safety
        if s.fault is not None:
            raise Refused(f"faulted ({s.fault.kind.value}: {s.fault.detail}); "
                          "`movexctl clear` first")
        if not self.client.handshake_ok:
            raise Refused("the MCU handshake has not succeeded: "
                          f"{self.client.handshake_error or 'not connected'}")
        if not self.mcu_armed:
            fut = self.client.submit(Op.ARM, value=codec.u32_to_i32(self.client.schema_crc32))
            try:
                reply = await asyncio.wait_for(asyncio.wrap_future(fut), 1.0)
            except TimeoutError:
                raise Refused("the MCU did not answer ARM within 1 s") from None
            except RequestError as e:
                raise Refused(f"the MCU did not answer ARM ({e}); check the link to the "
                              "motor board") from None
            if reply.result != Result.OK:
                raise Refused(f"the MCU refused ARM: {Result(reply.result).name}")

            def mark() -> None:
                # MCU armed first: should the safety layer refuse now (a fault since the
                # request), the next tick sees it armed without cause and disarms it
                self.mcu_armed = True
                self.mcu_armed_ns = self.clock()
                self._arm_safety()
            await self.run_in_tick(mark)
        else:
            await self.run_in_tick(self._arm_safety)

    def _arm_safety(self) -> None:
        """In the tick: off -> zero. Arming starts a new context for the sensor cross-checks
        (what the sensors did while the device lay on a bench proves nothing)."""
        if self.safety.target_mode is Mode.OFF:
            self.safety.arm()
            self.plaus.reset()

    async def set_mode(self, mode: str) -> None:
        m = Mode(mode)
        s = self.safety
        if m is Mode.OFF:
            await self.run_in_tick(s.disarm)
            return
        if m is Mode.PHI and self.imu is None:
            raise Refused("mode phi needs the IMU, which is not available"
                          + (f" ({self.imu_error})" if self.imu_error else ""))
        if s.target_mode is Mode.OFF:
            await self.arm()
        await self.run_in_tick(lambda: s.request_mode(m))

    async def clear(self) -> dict[str, Any]:
        s = self.safety
        c = self.client
        st = c.status
        mcu_cleared_ns = 0
        if st is not None and st.state == State.FAULT:
            try:
                reply = await asyncio.wait_for(asyncio.wrap_future(c.submit(Op.CLEAR)), 1.0)
            except TimeoutError:
                raise Refused("the MCU did not answer CLEAR within 1 s") from None
            except RequestError as e:
                raise Refused(f"the MCU did not answer CLEAR ({e}); the fault stays latched: "
                              "check the link to the motor board") from None
            if reply.result != Result.OK:
                raise Refused(f"the MCU refused CLEAR: {Result(reply.result).name} "
                              "(the cause is still present)")
            mcu_cleared_ns = reply.rx_ns
        if not c.handshake_ok:
            await self.handshake()
        if self._js_stale >= self.joint_stale_ticks:
            raise Refused(f"joint states still stale (none for {self._js_stale} ticks); "
                          "check the link to the motor board")
        if self.scheduler is not None:
            self.scheduler.reset_fault()

        def do_clear() -> Any:
            if mcu_cleared_ns:
                self._mcu_cleared_ns = mcu_cleared_ns
            return s.clear()
        cleared = await self.run_in_tick(do_clear)
        return {"cleared": None if cleared is None else
                {"kind": cleared.kind.value, "detail": cleared.detail}}

    async def handshake(self) -> None:
        loop = asyncio.get_running_loop()
        c = self.client
        try:
            await loop.run_in_executor(None, c.handshake, 1.0)
            await loop.run_in_executor(None, c.set_config, Param.CMD_TIMEOUT_MS,
                                       self.cfg.link.command_timeout_ms)
        except (HandshakeError, RequestError) as e:
            raise Refused(f"MCU handshake failed: {e}") from None
        self.handshake_seen = True

    async def calibrate(self, seconds: float = 1.0) -> dict[str, Any]:
        """Standing calibration: the subject stands still and upright; refuses otherwise."""
        s = self.safety
        if s.target_mode is not Mode.OFF or s.armed:
            raise Refused("calibrate only in mode off (disarmed); the subject stands still")
        if s.fault is not None:
            raise Refused(f"faulted ({s.fault.kind.value}); clear first")
        if self._cal_window is not None:
            raise Refused("a calibration is already running; wait for its result")
        # the samples are taken by the tick itself, one per new joint pair and IMU sample, for
        # a window counted in ticks: exactly what the controller sees, on the daemon's clock
        loop = asyncio.get_running_loop()
        done: asyncio.Future[_CalSamples] = loop.create_future()
        def finish(c: _CalSamples) -> None:
            loop.call_soon_threadsafe(_settle, done, c)
        window = _CalSamples(max(1, round(seconds / self.period_s)), finish)
        await self.run_in_tick(lambda: setattr(self, "_cal_window", window))
        try:
            got = await asyncio.wait_for(done, seconds * 3 + 1.0)
        except TimeoutError:
            raise Refused("the control loop did not collect the calibration samples (loop "
                          "stalled?)") from None
        finally:  # (the tick ends a full window itself; this ends one given up on)
            self.post(lambda: self._end_cal_window(window))
        if got.interrupted:
            raise Refused(_CAL_INTERRUPTED.format(mode=s.target_mode.value))
        joints, imu = got.joints, got.imu
        if len(joints) < 10:
            raise Refused(f"calibration needs joint states; got {len(joints)} in {seconds} s")
        spread = max(max(j[i] for j in joints) - min(j[i] for j in joints) for i in (0, 1))
        if spread > math.radians(1.0):
            raise Refused(f"the subject moved: a hip angle varied by {math.degrees(spread):.1f}°"
                          " (allowed 1.0°); stand still, upright, and repeat")
        zl = sum(j[0] for j in joints) / len(joints)
        zr = sum(j[1] for j in joints) / len(joints)
        if abs(zl) > MAX_ENCODER_ZERO_RAD or abs(zr) > MAX_ENCODER_ZERO_RAD:
            raise Refused(f"hip angles ({math.degrees(zl):.1f}°, {math.degrees(zr):.1f}°) are "
                          f"not upright (allowed ±{math.degrees(MAX_ENCODER_ZERO_RAD):.0f}°); "
                          "stand upright and repeat")
        base = MountingCalibration.from_axes(self.cfg.imu.mounting.forward,
                                             self.cfg.imu.mounting.right,
                                             self.cfg.imu.mounting.distal)
        mounting = self.cal.mounting
        if self.imu is not None:
            try:
                mounting = base.refined_by_standing(imu)
            except CalibrationError as e:
                raise Refused(str(e)) from None
        cal = Calibration(zl, zr, mounting, f"standing calibration {time.strftime('%F %T')}")

        def apply() -> None:
            # judged here, where it takes effect: an arm or a fault may have come in meanwhile
            if s.target_mode is not Mode.OFF or s.armed or s.fault is not None:
                raise Refused(_CAL_INTERRUPTED.format(mode=s.target_mode.value))
            old = self.cal
            if self._prev_theta is not None:
                # the encoder-jump reference moves with the zero: the next sample is compared
                # in the new frame, so the check stays armed across the calibration
                pl, pr = self._prev_theta
                self._prev_theta = (pl + old.theta_zero_l - cal.theta_zero_l,
                                    pr + old.theta_zero_r - cal.theta_zero_r)
            self.cal = cal
        await self.run_in_tick(apply)
        saved = save_calibration(self.cfg.calibration.file, cal)
        return {"theta_zero_l_rad": zl, "theta_zero_r_rad": zr, "imu": self.imu is not None,
                "saved": saved, "samples": {"joint": len(joints), "imu": len(imu)}}

    def _end_cal_window(self, window: _CalSamples) -> None:
        if self._cal_window is window:
            self._cal_window = None

    # ------------------------------------------------------------------ views
    def status(self) -> dict[str, Any]:
        s = self.safety
        c = self.client
        now = self.clock()
        sched = self.scheduler.stats() if self.scheduler is not None else {}
        js = c.joint_states
        imu_age = None
        if self.imu is not None:
            a = self.imu.age_ns(now)
            imu_age = None if a is None else round(a / 1e6, 3)
        ident = c.identity
        tel = self.telemetry.stats() if self.telemetry is not None else {"enabled": False}
        f = s.fault
        spec_w, spec_p = self.specs["wop"], self.specs["phi"]
        return {
            "mode": s.target_mode.value,
            "armed": s.armed,
            "mcu_armed": self.mcu_armed,
            "loa_percent": round(s.loa * 100, 3),
            "loa_target_percent": round(s.loa_target * 100, 3),
            "loa_max_percent": round(s.limits.loa_max * 100, 3),
            "mass_kg": s.body_mass_kg,
            "subject": self.subject_id,
            "controller": {"wop": str(getattr(spec_w, "path", "")),
                           "phi": str(getattr(spec_p, "path", "")),
                           "wop_provenance": _provenance(spec_w),
                           "phi_provenance": _provenance(spec_p)},
            "loop": {"rate_hz": self.cfg.loop.rate_hz, **sched},
            "sensors": {"joint_age_ms": None if js is None else round((now - js.rx_ns) / 1e6, 3),
                        "imu_age_ms": imu_age, "imu": self.imu is not None,
                        "imu_error": self.imu_error},
            "theta_l": self.theta_l, "theta_r": self.theta_r, "phi": _num(self.phi),
            "tau_l": self.tau_l, "tau_r": self.tau_r,
            "passivity": s.tank.status(),
            "faults": {"active": None if f is None else {"kind": f.kind.value,
                                                         "detail": f.detail},
                       "past": len(s.history)},
            "telemetry": tel,
            "calibration": self.cal.source,
            "versions": {"daemon": __version__,
                         "protocol": ".".join(map(str, codec.PROTOCOL_VERSION)),
                         "schema_crc32": f"0x{codec.SCHEMA_CRC32:08X}",
                         "firmware": None if ident is None else
                         ".".join(map(str, ident.fw_version)),
                         "firmware_protocol": None if ident is None else
                         ".".join(map(str, ident.proto_version)),
                         "reset_cause": None if ident is None else ident.reset_cause.name,
                         "imu": self.imu_error or ("ok" if self.imu is not None else None)},
        }

    def faults(self) -> dict[str, Any]:
        f = self.safety.fault
        return {"active": [] if f is None else [{"kind": f.kind.value, "detail": f.detail,
                                                 "t_ns": f.t_ns}],
                "past": [{"kind": h.kind.value, "detail": h.detail, "t_ns": h.t_ns}
                         for h in self.safety.history]}

    def recent_samples(self, max_n: int = 500, since_ns: int = 0) -> dict[str, Any]:
        rows = [list(r) for r in list(self.recent)[-max_n:] if r[0] > since_ns]
        for r in rows:
            for i, v in enumerate(r):
                if isinstance(v, float) and not math.isfinite(v):
                    r[i] = None
        return {"fields": list(FIELDS), "samples": rows}


def _num(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _provenance(spec: Any) -> Any:
    p = getattr(spec, "provenance", None)
    if isinstance(p, dict):
        keep = ("tool_version", "date", "data", "tasks", "solver", "lam")
        return {k: p[k] for k in keep if k in p} or {"keys": sorted(p)[:8]}
    return p
