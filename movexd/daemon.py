"""The daemon as the control socket sees it: requests to the control cycle, and views of it.

Threads and ownership (docs/daemon.md):

- the cycle thread (movexd/cycle.py, SCHED_FIFO when permitted) owns the torque path: it reads
  the link and the IMU, runs the pure step (movexd/step.py), sends the command and records it.
  Every change of mode, LOA, mass, calibration, controllers is posted to it and applied at the
  start of the next cycle, so nothing else mutates the torque path;
- the asyncio thread (this class's ``async`` methods) serves the control socket and talks
  request/reply to the board through the MCU session (movexd/mcu.py), awaiting futures;
- the telemetry writer has its own thread and only drains what the cycle appended.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import math
import time
from collections.abc import Callable
from typing import Any

from firmware_protocol import codec
from firmware_protocol.client import Stm32Client

from . import __version__
from .calibration import MAX_ENCODER_ZERO_RAD, Calibration, save_calibration
from .config import Config
from .controller import ControllerSpec
from .cycle import BenchRecorder, CycleLoop
from .imu import CalibrationError, ImuSample, MountingCalibration
from .mcu import McuSession
from .safety import Mode, Refused
from .step import CAL_INTERRUPTED, Stepper
from .telemetry.record import FIELDS

__all__ = ["Daemon", "BenchRecorder"]


class _CalSamples:
    """A calibration's sampling window, filled by the cycle thread."""

    __slots__ = ("left", "joints", "imu", "interrupted", "_finish")

    def __init__(self, cycles: int, finish: Callable[[_CalSamples], None]) -> None:
        self.left = cycles
        self.joints: list[tuple[float, float]] = []
        self.imu: list[ImuSample] = []
        self.interrupted = False
        self._finish: Callable[[_CalSamples], None] | None = finish

    def add(self, joints: tuple[float, float] | None, smp: ImuSample | None,
            leaving_off: bool) -> bool:
        """One cycle's samples; True once the window is over (full, or left mode off)."""
        if self._finish is None:
            return True
        if joints is not None:
            self.joints.append(joints)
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


class Daemon:
    def __init__(self, cfg: Config, client: Stm32Client, controllers: dict[str, ControllerSpec],
                 *, imu_reader: Any = None, imu_error: str | None = None,
                 calibration: Calibration | None = None, telemetry: Any = None,
                 log: Any = None, clock: Callable[[], int] = time.monotonic_ns,
                 bench: BenchRecorder | None = None, session: McuSession | None = None) -> None:
        self.cfg = cfg
        self.client = client
        self.imu = imu_reader
        self.imu_error = imu_error
        self.telemetry = telemetry
        self.log = log
        self.clock = clock
        self.stepper = st = Stepper(cfg, controllers, imu_available=imu_reader is not None,
                                    calibration=calibration)
        self.safety = st.safety
        self.session = session or McuSession(client, cfg)
        self.cycle = CycleLoop(cfg, st, self.session, client, imu_reader, telemetry=telemetry,
                               bench=bench, on_faults=self._faults_found,
                               on_imu_lost=self._imu_lost, on_link_lost=self._link_lost,
                               clock=clock)
        self.cycle.after_step = self._after_step
        self.subject_id: str | None = None  # `movexctl subject`: who wears it
        self._cal_window: _CalSamples | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    # ------------------------------------------------------------------ life cycle
    def start(self) -> Daemon:
        """Start the cycle thread (call from the asyncio thread: faults are logged there)."""
        try:
            self._loop = asyncio.get_running_loop()
        except RuntimeError:
            self._loop = None
        self.cycle.start()
        return self

    def stop(self) -> None:
        self.cycle.stop()

    # the views the runtime and the tools read
    @property
    def ticks(self) -> int:
        return self.cycle.cycles

    @property
    def last_tick_ns(self) -> int:
        return self.cycle.last_cycle_ns

    @property
    def mcu_armed(self) -> bool:
        return self.session.armed

    @property
    def fault_log(self) -> list[dict[str, Any]]:
        return self.stepper.fault_log

    @property
    def cal(self) -> Calibration:
        return self.stepper.cal

    # ------------------------------------------------------------------ reports from the cycle
    def _faults_found(self, faults: list[dict[str, Any]]) -> None:
        """In the cycle thread: the record is a bounded append; the log line is formatted in
        the asyncio thread, off the hot path."""
        if self.telemetry is not None:
            for rec in faults:
                self.telemetry.fault(rec["kind"], rec["detail"], time_ns=rec["t_ns"],
                                     values={k: rec[k] for k in ("theta_l", "theta_r", "phi",
                                                                 "tau_l", "tau_r")})
        self._in_loop(self._log_faults, faults)

    def _log_faults(self, faults: list[dict[str, Any]]) -> None:
        if self.log is not None:
            for rec in faults:
                self.log.error("fault", **rec)

    def _imu_lost(self, why: str) -> None:
        self._in_loop(lambda: self.log is not None and self.log.error(
            "imu_lost", error=why, effect="no more IMU samples: stale_imu in PHI"))

    def _link_lost(self, why: str) -> None:
        self._in_loop(lambda: self.log is not None and self.log.error(
            "link_lost", error=why, effect="no more joint states: stale_joint"))

    def _in_loop(self, fn: Callable[..., Any], *args: Any) -> None:
        loop = self._loop
        if loop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(fn, *args)
                return
            except RuntimeError:
                pass
        fn(*args)

    def _after_step(self, joints: tuple[float, float] | None, smp: Any) -> None:
        """In the cycle thread after each step: a running calibration takes its samples."""
        cw = self._cal_window
        if cw is not None:
            s = self.safety
            snap = smp.snapshot() if smp is not None else None
            if cw.add(joints, snap, s.target_mode is not Mode.OFF or s.fault is not None):
                self._cal_window = None

    # ------------------------------------------------------------------ requests to the cycle
    def post(self, fn: Callable[[], Any]) -> concurrent.futures.Future[Any]:
        """Run fn in the cycle thread at the start of the next cycle (tests and test hooks)."""
        return self.cycle.post(fn)

    async def _wait(self, fut: concurrent.futures.Future[Any], timeout_s: float = 1.0) -> Any:
        try:
            return await asyncio.wait_for(asyncio.wrap_future(fut), timeout_s)
        except TimeoutError:
            raise Refused("the control loop did not run the request within "
                          f"{timeout_s:g} s (loop stalled?)") from None

    async def run_in_tick(self, fn: Callable[[], Any], timeout_s: float = 1.0) -> Any:
        return await self._wait(self.cycle.post(fn), timeout_s)

    async def request(self, op: str, args: dict[str, Any] | None = None, *,
                      record: dict[str, Any] | None = None, timeout_s: float = 1.0) -> Any:
        """A request to the step, applied (and judged) at the next cycle, recorded for replay."""
        return await self._wait(self.cycle.post_request(op, args, record), timeout_s)

    # ------------------------------------------------------------------ operations (asyncio)
    async def arm(self) -> None:
        s = self.safety
        if s.fault is not None:
            raise Refused(f"faulted ({s.fault.kind.value}: {s.fault.detail}); "
                          "`movexctl clear` first")
        if not self.session.armed:
            await self.session.arm()

            def mark() -> None:
                # the board armed first: should the step refuse now (a fault since the
                # request), this cycle sees it armed without cause and disarms it
                self.session.mark_armed(self.clock())
                self.cycle.apply_request("arm", {})
            await self.run_in_tick(mark)
        else:
            await self.request("arm")

    async def set_mode(self, mode: str | Mode) -> None:
        m = Mode(mode)
        s = self.safety
        if m is Mode.OFF:
            await self.request("disarm")
            return
        if m is Mode.PHI and self.imu is None:
            raise Refused("mode phi needs the IMU, which is not available"
                          + (f" ({self.imu_error})" if self.imu_error else ""))
        if s.target_mode is Mode.OFF:
            await self.arm()
        await self.request("mode", {"mode": m.value})

    async def set_loa(self, fraction: float) -> None:
        await self.request("loa", {"fraction": fraction})

    async def set_mass(self, kg: float) -> None:
        await self.request("mass", {"kg": kg})

    async def clear(self) -> dict[str, Any]:
        cleared_ns = await self.session.clear()
        if not self.client.handshake_ok:
            await self.session.rehandshake()
        st = self.stepper
        if st.js_stale >= st.joint_stale_cycles:
            raise Refused(f"joint states still stale (none for {min(st.js_stale, 10**6)} "
                          "cycles); check the link to the motor board")

        def before() -> None:
            if cleared_ns:
                self.session.cleared_ns = cleared_ns
            self.cycle.reset_overrun_fault()
        await self.run_in_tick(before)
        cleared = await self.request("clear")
        return {"cleared": cleared}

    async def reload(self, specs: dict[str, ControllerSpec]) -> dict[str, Any]:
        """Swap in new (already validated) controllers at a cycle boundary, cross-faded."""
        await self.request("reload", {"controllers": specs},
                           record={m: {"path": str(specs[m].path),
                                       "terms": dict(specs[m].coefficients)}
                                   for m in ("wop", "phi")})
        return {"wop": str(specs["wop"].path), "phi": str(specs["phi"].path),
                "crossfade_s": self.cfg.ramps.mode_crossfade_s}

    async def test_torque(self, joint: str, torque_nm: float, seconds: float) -> dict[str, Any]:
        """A small torque on one hip of a device nobody wears, from off and back to off;
        returns what the hip did (the operator judges side and direction by it)."""
        s = self.safety
        if not self.cfg.subject.unworn:  # judged again by the step, where it applies
            raise Refused("test_torque needs subject.unworn: true in the configuration (only "
                          "while nobody wears the device; read at start: set it and restart "
                          "movexd)")
        if s.fault is not None:
            raise Refused(f"faulted ({s.fault.kind.value}: {s.fault.detail}); "
                          "`movexctl clear` first")
        if s.target_mode is not Mode.OFF or s.armed:
            raise Refused(f"test torque only from mode off (disarmed); the daemon is in mode "
                          f"{s.target_mode.value}: `movexctl disarm` first")
        args = {"joint": joint, "torque_nm": torque_nm, "seconds": seconds}
        loop = asyncio.get_running_loop()
        done: asyncio.Future[None] = loop.create_future()

        def start() -> Any:
            if arming:
                self.session.mark_armed(self.clock())
            w = self.cycle.apply_request("test_torque", args)
            # the step observes it until the command is back at zero (slew in and out)
            w.on_done = lambda: loop.call_soon_threadsafe(_settle, done, None)
            return w
        arming = not self.session.armed
        if arming:
            await self.session.arm()
        watch = await self.run_in_tick(start)
        try:
            await asyncio.wait_for(done, seconds + 1.0)
        except TimeoutError:
            self.post(self.safety.disarm)
            raise Refused("the control loop did not finish the test torque (loop stalled?); "
                          "disarmed") from None
        if watch.interrupted is not None:
            raise Refused(f"test torque interrupted ({watch.interrupted}) after "
                          f"{watch.cycles} cycles")
        return {"joint": joint, "torque_nm": torque_nm, "seconds": seconds,
                "peak_command_nm": watch.peak_command_nm,
                "peak_measured_nm": watch.peak_measured_nm,
                "moved_rad": watch.moved_rad, "cycles": watch.cycles}

    async def calibrate(self, seconds: float = 1.0) -> dict[str, Any]:
        """Standing calibration: the subject stands still and upright; refuses otherwise."""
        s = self.safety
        if s.target_mode is not Mode.OFF or s.armed:
            raise Refused("calibrate only in mode off (disarmed); the subject stands still")
        if s.fault is not None:
            raise Refused(f"faulted ({s.fault.kind.value}); clear first")
        if self._cal_window is not None:
            raise Refused("a calibration is already running; wait for its result")
        # the samples are taken by the cycle itself, one per new joint pair and IMU sample, for
        # a window counted in cycles: exactly what the controller sees, on the daemon's clock
        loop = asyncio.get_running_loop()
        done: asyncio.Future[_CalSamples] = loop.create_future()

        def finish(c: _CalSamples) -> None:
            loop.call_soon_threadsafe(_settle, done, c)
        window = _CalSamples(max(1, round(seconds / self.stepper.period_s)), finish)
        await self.run_in_tick(lambda: setattr(self, "_cal_window", window))
        try:
            got = await asyncio.wait_for(done, seconds * 3 + 1.0)
        except TimeoutError:
            raise Refused("the control loop did not collect the calibration samples (loop "
                          "stalled?)") from None
        finally:  # (the cycle ends a full window itself; this ends one given up on)
            self.post(lambda: self._end_cal_window(window))
        if got.interrupted:
            raise Refused(CAL_INTERRUPTED.format(mode=s.target_mode.value))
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
        m = self.cfg.imu.mounting
        base = MountingCalibration.from_axes(m.forward, m.right, m.distal)
        mounting = self.cal.mounting
        if self.imu is not None:
            try:
                mounting = base.refined_by_standing(imu)
            except CalibrationError as e:
                raise Refused(str(e)) from None
        cal = Calibration(zl, zr, mounting, f"standing calibration {time.strftime('%F %T')}")
        await self.request("calibration", {"calibration": cal}, record=cal.to_json())
        saved = save_calibration(self.cfg.calibration.file, cal)
        return {"theta_zero_l_rad": zl, "theta_zero_r_rad": zr, "imu": self.imu is not None,
                "saved": saved, "samples": {"joint": len(joints), "imu": len(imu)}}

    def _end_cal_window(self, window: _CalSamples) -> None:
        if self._cal_window is window:
            self._cal_window = None

    # ------------------------------------------------------------------ views
    def status(self) -> dict[str, Any]:
        s = self.safety
        st = self.stepper
        c = self.client
        now = self.clock()
        pair = c.pair
        imu_age = None
        if self.imu is not None:
            rx = self.imu.state.recv_ns if self.imu.state.seq else 0
            imu_age = round((now - rx) / 1e6, 3) if rx else None
        ident = c.identity
        tel = self.telemetry.stats() if self.telemetry is not None else {"enabled": False}
        f = s.fault
        spec_w, spec_p = st.specs["wop"], st.specs["phi"]
        return {
            "mode": s.target_mode.value,
            "armed": s.armed,
            "mcu_armed": self.session.armed,
            "loa_percent": round(s.loa * 100, 3),
            "loa_target_percent": round(s.loa_target * 100, 3),
            "loa_max_percent": round(s.limits.loa_max * 100, 3),
            "mass_kg": s.body_mass_kg,
            "subject": self.subject_id,
            "controller": {"wop": str(getattr(spec_w, "path", "")),
                           "phi": str(getattr(spec_p, "path", "")),
                           "wop_provenance": _provenance(spec_w),
                           "phi_provenance": _provenance(spec_p)},
            "loop": {"rate_hz": self.cfg.loop.rate_hz, **self.cycle.stats()},
            "sensors": {"joint_age_ms": round((now - pair.rx_ns) / 1e6, 3) if pair.seq
                        else None, "imu_age_ms": imu_age, "imu": self.imu is not None,
                        "imu_error": self.imu_error or self.cycle.imu_lost},
            "theta_l": st.theta_l, "theta_r": st.theta_r, "phi": _num(st.phi),
            "tau_l": st.tau_l, "tau_r": st.tau_r,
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
        rows = [list(r) for r in list(self.cycle.recent)[-max_n:] if r[0] > since_ns]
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
