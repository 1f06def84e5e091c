"""One control cycle as a pure step: the inputs in, the torque command and the record out.

:class:`Stepper` holds everything the cycle decides with (the safety layer, the sensor checks,
the estimators, the standing calibration, the controllers) and nothing that talks to hardware:
the cycle thread (movexd/cycle.py) fills a :class:`StepInputs` from the link and the IMU, calls
:meth:`Stepper.step`, sends what it decided and records the tuple it returns. The same step runs
under the tests with an injected clock, and under ``movex-log replay`` on a recorded walk.

Requests (mode, LOA, mass, arm, a calibration, clear, reload, test torque) are data, applied by
:meth:`Stepper.apply` at the start of a cycle in the cycle thread, and judged there against the
state at that moment.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from .calibration import Calibration
from .config import Config
from .controller import ControllerSpec
from .estimation import LowPassDifferentiator
from .plausibility import SensorPlausibility
from .safety import (
    NO_OUTPUT,
    Fault,
    FaultKind,
    Mode,
    Refused,
    SafetyLayer,
    check_encoder_jump,
    check_imu,
    check_joint_state,
)
from .telemetry.record import (
    FLAG_CROSSFADE,
    FLAG_FAULT,
    FLAG_IMU_INVALID,
    FLAG_IMU_NEW,
    FLAG_IMU_VALID,
    FLAG_JOINT_NEW,
    FLAG_MCU_ARMED,
    FLAG_RELOADING,
    FLAG_SATURATED,
    FLAG_SLEWED,
    FLAG_TEST_TORQUE,
)

_isfinite = math.isfinite
_nan = math.nan

Evaluator = Callable[[float, float, float, float, float, float], tuple[float, ...]]

CAL_INTERRUPTED = ("calibration not applied: the exoskeleton left mode off while it ran (now "
                   "{mode}); the zeros must be taken disarmed. Disarm, stand still and repeat")


class StepInputs:
    """What one cycle reads: filled in place by the cycle thread (or a test, or the replay)."""

    __slots__ = ("now_ns", "joint_new", "raw_l", "raw_r", "vel_l", "vel_r", "tau_meas_l",
                 "tau_meas_r", "sample_ns", "rx_ns", "imu_new", "imu_invalid", "phi", "dphi",
                 "faults", "mcu_armed", "overruns")

    def __init__(self) -> None:
        self.now_ns = 0
        self.joint_new = False      # a new joint pair this cycle (else the last one holds)
        self.raw_l = self.raw_r = 0.0  # wire positions, rad (before the encoder zeros)
        self.vel_l = self.vel_r = 0.0  # the board's velocities, rad/s
        self.tau_meas_l = self.tau_meas_r = 0.0
        self.sample_ns = 0          # when the board took the pair (host clock, ns)
        self.rx_ns = 0              # when its last byte was read
        self.imu_new = False        # a new IMU sample this cycle
        self.imu_invalid: str | None = None  # why the new sample must not be used, if so
        self.phi = self.dphi = _nan  # the new sample, through the mounting calibration
        self.faults: list[tuple[FaultKind, str]] = []  # from the MCU session, the supervisor
        self.mcu_armed = False      # for the record only
        self.overruns = 0           # for the record only


class Stepper:
    """The cycle's state and its decisions. Values in, values out; no I/O, no clock."""

    def __init__(self, cfg: Config, controllers: dict[str, ControllerSpec], *,
                 imu_available: bool = True, calibration: Calibration | None = None) -> None:
        self.cfg = cfg
        self.specs = dict(controllers)
        self.wop: Evaluator = controllers["wop"].compile()
        self.phi_ctrl: Evaluator = controllers["phi"].compile()
        self.imu_available = imu_available
        self.cal = calibration or Calibration()
        self.safety = s = SafetyLayer(cfg.limits, cfg.ramps, cfg.subject.body_mass_kg,
                                      imu_available=imu_available, loa=cfg.subject.loa,
                                      passivity=cfg.passivity)
        self.limits = s.limits
        self.period_ns = cfg.loop.period_ns
        self.period_s = self.period_ns / 1e9
        ms = self.period_ns / 1e6
        self.joint_stale_cycles = max(2, math.ceil(cfg.limits.stale_joint_ms / ms))
        self.imu_stale_cycles = max(2, math.ceil(cfg.imu.stale_ms / ms))
        self.mcu_velocity = cfg.estimation.theta_velocity_source == "mcu"
        cut = cfg.estimation.theta_velocity_cutoff_hz
        self.diff_l = LowPassDifferentiator(cut)
        self.diff_r = LowPassDifferentiator(cut)
        self.plaus = SensorPlausibility(cfg.plausibility, self.period_ns,
                                        round(1e9 / cfg.imu.rate_hz),
                                        check_joint_rates=self.mcu_velocity)
        # reload: the old evaluators fade out over the mode cross-fade time
        self._old: tuple[Evaluator, Evaluator] | None = None
        self._reload_w = 1.0
        # cycle state
        self.last_now_ns = 0
        self.cycles = 0
        self.js_stale = 10**9  # no joint pair yet
        self.imu_stale = 10**9
        self.imu_seen = False
        self._prev_theta: tuple[float, float] | None = None
        self._prev_smp_ns = 0
        self._prev_rx_ns = 0
        self.theta_l = self.theta_r = 0.0
        self.dtheta_l = self.dtheta_r = 0.0
        self.phi = self.dphi = _nan
        self.u_l = self.u_r = 0.0
        self.tau_l = self.tau_r = 0.0
        self.tau_meas_l = self.tau_meas_r = 0.0
        self.peak_tau = 0.0
        self.fault_log: list[dict[str, Any]] = []
        self.new_faults: list[dict[str, Any]] = []  # latched since the shell last took them
        self.test: TestTorqueWatch | None = None  # the last test torque, as it went

    # ------------------------------------------------------------------ faults
    def trip(self, kind: FaultKind, detail: str, now_ns: int) -> None:
        first = self.safety.fault is None
        f = self.safety.trip(kind, detail, now_ns)
        if first:
            self._note(f)

    def _note(self, f: Fault) -> None:
        rec = {"kind": f.kind.value, "detail": f.detail, "t_ns": f.t_ns or self.last_now_ns,
               "theta_l": self.theta_l, "theta_r": self.theta_r, "phi": self.phi,
               "tau_l": self.tau_l, "tau_r": self.tau_r}
        self.fault_log.append(rec)
        self.new_faults.append(rec)

    # ------------------------------------------------------------------ requests
    def apply(self, op: str, args: dict[str, Any]) -> Any:
        """One request, at the start of a cycle; raises Refused with the reason."""
        fn = getattr(self, "_r_" + op, None)
        if fn is None:
            raise Refused(f"request {op!r} is not known to the control cycle")
        return fn(**args)

    def _r_noop(self) -> None:
        return None

    def _r_arm(self) -> None:
        """off -> zero. Arming starts a new context for the sensor cross-checks (what the
        sensors did while the device lay on a bench proves nothing)."""
        if self.safety.target_mode is Mode.OFF:
            self.safety.arm()
            self.plaus.reset()

    def _r_disarm(self) -> None:
        self.safety.disarm()

    def _r_mode(self, mode: str) -> None:
        self.safety.request_mode(Mode(mode))

    def _r_loa(self, fraction: float) -> None:
        self.safety.request_loa(fraction)

    def _r_mass(self, kg: float) -> None:
        self.safety.set_body_mass(kg)

    def _r_clear(self) -> dict[str, str] | None:
        cleared = self.safety.clear()
        return None if cleared is None else {"kind": cleared.kind.value,
                                             "detail": cleared.detail}

    def _r_calibration(self, calibration: Calibration) -> None:
        s = self.safety
        # judged here, where it takes effect: an arm or a fault may have come in meanwhile
        if s.target_mode is not Mode.OFF or s.armed or s.fault is not None:
            raise Refused(CAL_INTERRUPTED.format(mode=s.target_mode.value))
        old, new = self.cal, calibration
        if self._prev_theta is not None:
            # the encoder-jump reference moves with the zero: the next sample is compared in
            # the new frame, so the check stays armed across the calibration
            pl, pr = self._prev_theta
            self._prev_theta = (pl + old.theta_zero_l - new.theta_zero_l,
                                pr + old.theta_zero_r - new.theta_zero_r)
        self.cal = new

    def _r_test_torque(self, joint: str, torque_nm: float, seconds: float) -> TestTorqueWatch:
        """A test torque on a device nobody wears (the configuration says so; it is read at
        start only, so no request can allow it)."""
        if not self.cfg.subject.unworn:
            raise Refused("test_torque needs subject.unworn: true in the configuration (only "
                          "while nobody wears the device; read at start: set it and restart "
                          "movexd)")
        self.safety.start_test_torque(joint, torque_nm, seconds)
        i = 0 if joint == "left" else 1
        self.test = TestTorqueWatch(joint, torque_nm, seconds,
                                    (self.theta_l, self.theta_r)[i])
        return self.test

    def _r_reload(self, controllers: dict[str, ControllerSpec]) -> None:
        """New controller files, cross-faded in over ``ramps.mode_crossfade_s``."""
        self._old = (self.wop, self.phi_ctrl)
        self._reload_w = 0.0
        self.wop = controllers["wop"].compile()
        self.phi_ctrl = controllers["phi"].compile()
        self.specs = dict(controllers)

    # ------------------------------------------------------------------ the step
    def step(self, inp: StepInputs) -> tuple[Any, ...]:
        """One cycle: the sensor checks, the controllers, the safety layer. Afterwards
        ``tau_l``, ``tau_r`` are the command and ``safety.armed`` says whether it is wanted.
        Returns the telemetry record (FIELDS order)."""
        now = inp.now_ns
        s = self.safety
        last = self.last_now_ns
        dt = (now - last) / 1e9 if last else self.period_s
        self.last_now_ns = now
        for kind, detail in inp.faults:
            self.trip(kind, detail, now)
        flags = 0

        # --- joints
        jump = implausible = None
        if inp.joint_new:
            flags |= FLAG_JOINT_NEW
            self.js_stale = 0
            raw_l, raw_r = inp.raw_l, inp.raw_r
            th_l = raw_l - self.cal.theta_zero_l
            th_r = raw_r - self.cal.theta_zero_r
            self.tau_meas_l, self.tau_meas_r = inp.tau_meas_l, inp.tau_meas_r
            t_smp = inp.sample_ns or inp.rx_ns
            prev = self._prev_theta
            if prev is not None and t_smp > self._prev_smp_ns:
                # the longest plausible gap, and at least one period: neither a late cycle nor
                # a late board turns normal motion into a "jump"
                jdt = max(t_smp - self._prev_smp_ns, inp.rx_ns - self._prev_rx_ns,
                          self.period_ns) / 1e9
                jump = (check_encoder_jump(prev[0], th_l, jdt, "theta_l", s.limits)
                        or check_encoder_jump(prev[1], th_r, jdt, "theta_r", s.limits))
            self._prev_theta = (th_l, th_r)
            self._prev_smp_ns = t_smp
            self._prev_rx_ns = inp.rx_ns
            self.theta_l, self.theta_r = th_l, th_r
            if self.mcu_velocity:
                self.dtheta_l, self.dtheta_r = inp.vel_l, inp.vel_r
            elif _isfinite(th_l) and _isfinite(th_r):
                # raw positions: the estimate does not step when a calibration moves the zero
                self.dtheta_l = self.diff_l.update(raw_l, t_smp)
                self.dtheta_r = self.diff_r.update(raw_r, t_smp)
            implausible = self.plaus.joint(raw_l, raw_r, inp.vel_l, inp.vel_r, t_smp, th_r)
        else:
            self.js_stale += 1
        if s.fault is None:
            stale = self.js_stale
            bad = check_joint_state(self.theta_l, self.theta_r, self.dtheta_l, self.dtheta_r,
                                    0 if stale < self.joint_stale_cycles
                                    else min(stale, 10**6) * self.period_ns, s.limits)
            # a reading out of range (or not finite) also looks like a jump: name that cause
            # first; the jump names an in-range step better than the filtered velocity does
            if jump is not None and (bad is None or bad[0] is FaultKind.VELOCITY):
                bad = jump
            if bad is not None:
                self.trip(bad[0], bad[1], now)

        # --- IMU
        imu_implausible = None
        if inp.imu_new:
            flags |= FLAG_IMU_NEW
            self.imu_stale = 0
            self.imu_seen = True
            if inp.imu_invalid is None:
                self.phi, self.dphi = inp.phi, inp.dphi
                flags |= FLAG_IMU_VALID
                # the sample's identity is its phi and rate: a stuck filter repeats both
                imu_implausible = self.plaus.imu((inp.phi, inp.dphi), inp.phi, inp.dphi, now)
                if implausible is None and not self.plaus.imu_frozen and \
                        self.js_stale < self.joint_stale_cycles:
                    implausible = self.plaus.pelvis(inp.phi, inp.dphi)
            else:
                flags |= FLAG_IMU_INVALID
                self.phi = self.dphi = _nan
        else:
            self.imu_stale += 1
            if self.imu_seen and _isfinite(self.phi):
                flags |= FLAG_IMU_VALID
        if s.needs_imu and s.fault is None:
            if inp.imu_new and inp.imu_invalid is not None:
                self.trip(FaultKind.NAN, "IMU sample invalid: " + inp.imu_invalid, now)
            else:
                stale = self.imu_stale
                age = None if not self.imu_seen else (
                    0 if stale < self.imu_stale_cycles else min(stale, 10**6) * self.period_ns)
                bad = check_imu(self.phi, self.dphi, age, self.cfg.imu.stale_ms, s.limits)
                if bad is not None:
                    self.trip(bad[0], bad[1], now)
                elif imu_implausible is not None:
                    self.trip(imu_implausible[0], imu_implausible[1], now)
        # a sensor that talks but no longer measures: judged while armed (a device on the
        # bench may legitimately sit still while someone carries the IMU about)
        if implausible is not None and s.fault is None and s.target_mode is not Mode.OFF:
            self.trip(implausible[0], implausible[1], now)

        # --- controllers and the safety layer (the one place limits are applied)
        ow: tuple[float, ...] = NO_OUTPUT  # (u_l, u_r, leak_l, leak_r, diss_l, diss_r, storage)
        op: tuple[float, ...] = NO_OUTPUT
        tl, tr, wl, wr = self.theta_l, self.theta_r, self.dtheta_l, self.dtheta_r
        if s.fault is None:
            old = self._old
            if s.needs(Mode.WOP):
                ow = self.wop(tl, tr, wl, wr, 0.0, 0.0)
                if old is not None:
                    ow = _blend(old[0](tl, tr, wl, wr, 0.0, 0.0), ow, self._reload_w)
            if s.needs(Mode.PHI):
                ph, dph = self.phi, self.dphi
                op = self.phi_ctrl(tl, tr, wl, wr, ph, dph)
                if old is not None:
                    op = _blend(old[1](tl, tr, wl, wr, ph, dph), op, self._reload_w)
            if old is not None:
                flags |= FLAG_RELOADING
                w = self._reload_w + min(dt, 0.05) / self.cfg.ramps.mode_crossfade_s
                if w >= 1.0:
                    self._old = None
                    w = 1.0
                self._reload_w = w
        was_ok = s.fault is None
        tau_l, tau_r = s.step(dt, ow, op, wl, wr)
        if was_ok and s.fault is not None:  # step() latched it: a NaN output, passivity
            self._note(s.fault)
        self.u_l = s.w_wop * ow[0] + s.w_phi * op[0]
        self.u_r = s.w_wop * ow[1] + s.w_phi * op[1]
        self.tau_l, self.tau_r = tau_l, tau_r
        a = tau_l if tau_l >= 0.0 else -tau_l
        b = tau_r if tau_r >= 0.0 else -tau_r
        if a < b:
            a = b
        if a > self.peak_tau:
            self.peak_tau = a
        self.cycles += 1
        tw = self.test
        if tw is not None and not tw.done:
            flags |= FLAG_TEST_TORQUE if s.testing else 0
            tw.observe(self, s)

        flags |= ((FLAG_SATURATED if s.saturation < 1.0 else 0)
                  | (FLAG_SLEWED if s.slewed else 0)
                  | (FLAG_FAULT if s.fault is not None else 0)
                  | (FLAG_MCU_ARMED if inp.mcu_armed else 0)
                  | (FLAG_CROSSFADE if s.crossfading else 0))
        tank = s.tank
        return (now, tl, tr, wl, wr, self.phi, self.dphi, self.u_l, self.u_r, tau_l, tau_r,
                self.tau_meas_l, self.tau_meas_r, s.target_mode.value, s.loa, flags,
                inp.overruns, s.body_mass_kg, tank.level_j, s.fade, tank.np_l_j, tank.np_r_j,
                inp.raw_l, inp.raw_r, inp.sample_ns)


class TestTorqueWatch:
    """What a test torque did, observed by the step until its command is back at zero."""

    __slots__ = ("joint", "torque_nm", "seconds", "theta_start", "theta_min", "theta_max",
                 "peak_command_nm", "peak_measured_nm", "cycles", "done", "interrupted",
                 "on_done")

    def __init__(self, joint: str, torque_nm: float, seconds: float, theta: float) -> None:
        self.joint, self.torque_nm, self.seconds = joint, torque_nm, seconds
        self.theta_start = self.theta_min = self.theta_max = theta
        self.peak_command_nm = self.peak_measured_nm = 0.0  # signed, largest magnitude
        self.cycles = 0
        self.done = False
        self.interrupted: str | None = None
        self.on_done: Callable[[], Any] | None = None  # called once, in the cycle thread

    def observe(self, st: Stepper, s: SafetyLayer) -> None:
        left = self.joint == "left"
        th = st.theta_l if left else st.theta_r
        cmd = st.tau_l if left else st.tau_r
        meas = st.tau_meas_l if left else st.tau_meas_r
        self.theta_min = min(self.theta_min, th)
        self.theta_max = max(self.theta_max, th)
        if abs(cmd) > abs(self.peak_command_nm):
            self.peak_command_nm = cmd
        if _isfinite(meas) and abs(meas) > abs(self.peak_measured_nm):
            self.peak_measured_nm = meas
        self.cycles += 1
        if s.fault is not None:
            self.interrupted = f"fault {s.fault.kind.value}: {s.fault.detail}"
        elif not s.testing and s.test_end not in (None, "completed"):
            self.interrupted = str(s.test_end)
        if not (s.testing or s.armed_output):  # a fault zeroes it at once
            self.done = True
            if self.on_done is not None:
                self.on_done()

    @property
    def moved_rad(self) -> float:
        """The largest excursion from the starting angle, signed (flexion positive)."""
        up, down = self.theta_max - self.theta_start, self.theta_start - self.theta_min
        return up if up >= down else -down


def _blend(old: tuple[float, ...], new: tuple[float, ...], w: float) -> tuple[float, ...]:
    """(1 - w)·old + w·new, output by output (every output is linear in the coefficients)."""
    k = 1.0 - w
    return tuple(k * a + w * b for a, b in zip(old, new, strict=True))
