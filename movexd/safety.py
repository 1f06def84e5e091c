"""The one place torque limits are applied, and the fault latch.

Pipeline per tick (all pure arithmetic, no I/O, no allocation beyond a tuple):

    u_mode (N·m/kg, per active mode: the evaluator's output with its split by passivity class)
      -> mode cross-fade: u = Σ w_mode · u_mode           (weights move linearly, sum ≤ 1)
      -> leak share × fade_i                              (energy tank per hip, passivity.py)
      -> τ_raw = LOA_ramped · body_mass · u
      -> NaN/inf anywhere -> NAN fault (zero, latched)
      -> vector saturation to torque_limit_nm             (one factor for both hips)
      -> vector slew limit                                (one factor for both hips' change)
      -> final per-joint clamp                            (belt and braces against rounding)
      -> energy tanks: book what the command delivers beyond its passive part; a tick that
         would overdraw a tank is a PASSIVITY fault and is not sent

Slew limiting scales the *change* (τ_req − τ_prev) of both hips by one factor so that neither
hip moves by more than slew·dt. The command therefore walks along the straight line from the
previous command to the request. Both end points lie inside the torque box, and the box is
convex, so the slewed command never exceeds the limit either; and the two hips stay in the
proportion the controller asked for during the transient instead of one hip arriving first
(a per-joint clamp would momentarily command a torque pair no controller produced, which
upsets the balance of power between the hips that vector saturation is there to keep).

Faults always win: a latched fault makes every following output exactly zero with no slew
(the MCU and the actuators cope with a step to zero; a person should not wait for a ramp
when the software no longer trusts its inputs). Only :meth:`SafetyLayer.clear` leaves a
fault, and it returns to ``off`` (disarmed), never to assistance.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from enum import StrEnum

from .config import (
    ACTUATOR_TORQUE_RATING_NM,
    TEST_TORQUE_MAX_NM,
    TEST_TORQUE_MAX_S,
    LimitsConfig,
    PassivityConfig,
    RampsConfig,
)
from .passivity import EnergyTank
from .units import shown

_isfinite = math.isfinite

# Ramps and slew use at most this much elapsed time per tick, so a long stall of the process
# cannot complete a ramp or a slew in one step.
MAX_STEP_DT_S = 0.05

# A controller's output for a mode that is not evaluated this tick (the evaluator's layout:
# u_l, u_r, leak_l, leak_r, diss_l, diss_r, storage; see movexd/controller/compile.py).
NO_OUTPUT = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class Mode(StrEnum):
    OFF = "off"    # disarmed
    ZERO = "zero"  # armed, zero torque: the exoskeleton is transparent
    WOP = "wop"
    PHI = "phi"


class FaultKind(StrEnum):
    STALE_JOINT = "stale_joint"
    STALE_IMU = "stale_imu"      # only while PHI contributes
    NAN = "nan"                  # NaN/inf in a sensor value, a controller output or a torque
    ROM = "rom"                  # angle outside the configured range of motion
    VELOCITY = "velocity"        # implausible rate: an encoder jump
    MCU_FAULT = "mcu_fault"
    MCU_RESET = "mcu_reset"
    HANDSHAKE = "handshake"      # protocol or schema mismatch
    OVERRUN = "overrun"          # N consecutive loop overruns
    LINK = "link"                # link lost or corrupted frames beyond tolerance
    FROZEN_ENCODER = "frozen_encoder"  # a hip position held bit-for-bit while the body moves
    RATE_MISMATCH = "rate_mismatch"    # a velocity (board or gyro) contradicts its position
    FROZEN_IMU = "frozen_imu"          # IMU samples repeated bit-for-bit (only while PHI)
    HIP_IMU_DISAGREE = "hip_imu_disagree"  # pelvis angle phi - theta_r implausible
    INTERNAL = "internal"        # a bug caught at run time
    PASSIVITY = "passivity"      # an energy tank is empty and the command still injects


@dataclass(frozen=True, slots=True)
class Fault:
    kind: FaultKind
    detail: str
    t_ns: int


class Refused(Exception):
    """A request the safety layer will not carry out; ``str(e)`` says why."""


# --- pure functions ------------------------------------------------------------------------


def saturate_vector(tau_l: float, tau_r: float, limit_nm: float) -> tuple[float, float, float]:
    """Scale both torques by one factor so max(|τ_l|, |τ_r|) ≤ limit.

    Returns (τ_l, τ_r, factor), factor in [0, 1]. Non-finite input gives (0, 0, 0): the
    caller treats that as a fault.
    """
    if not (_isfinite(tau_l) and _isfinite(tau_r) and _isfinite(limit_nm)) or limit_nm <= 0.0:
        return 0.0, 0.0, 0.0
    peak = max(abs(tau_l), abs(tau_r))
    if peak <= limit_nm:
        return tau_l, tau_r, 1.0
    k = limit_nm / peak
    # min/max guard against k·peak rounding a hair above the limit
    return (min(limit_nm, max(-limit_nm, tau_l * k)),
            min(limit_nm, max(-limit_nm, tau_r * k)), k)


def slew_vector(prev_l: float, prev_r: float, req_l: float, req_r: float,
                max_step_nm: float) -> tuple[float, float]:
    """Move from prev toward req by at most max_step on each joint, along the straight line.

    A non-finite request holds the previous command (the layer faults before this happens).
    """
    dl = req_l - prev_l
    dr = req_r - prev_r
    # max() of a NaN and a number can return the number: test finiteness explicitly
    if not (_isfinite(dl) and _isfinite(dr) and _isfinite(max_step_nm)) or max_step_nm <= 0.0:
        return prev_l, prev_r
    peak = max(abs(dl), abs(dr))
    if peak <= max_step_nm:
        return req_l, req_r
    k = max_step_nm / peak
    return prev_l + dl * k, prev_r + dr * k


def approach(value: float, target: float, max_step: float) -> float:
    """Move value toward target by at most max_step (a rate limiter for ramps)."""
    if target > value:
        return min(target, value + max_step)
    return max(target, value - max_step)


def check_joint_state(theta_l: float, theta_r: float, dtheta_l: float, dtheta_r: float,
                      age_ns: int | None, limits: LimitsConfig) -> tuple[FaultKind, str] | None:
    """Fault found in the latest joint state, or None. NaN first, then age, ROM, velocity."""
    if not (_isfinite(theta_l) and _isfinite(theta_r) and _isfinite(dtheta_l)
            and _isfinite(dtheta_r)):
        return FaultKind.NAN, (f"joint state not finite: theta_l={theta_l!r} theta_r={theta_r!r}"
                               f" dtheta_l={dtheta_l!r} dtheta_r={dtheta_r!r}")
    if age_ns is None or age_ns > limits.stale_joint_ms * 1e6:
        shown = "never received" if age_ns is None else f"{age_ns / 1e6:.2f} ms old"
        return FaultKind.STALE_JOINT, (f"joint state {shown} "
                                       f"(limit {limits.stale_joint_ms:g} ms)")
    lo, hi = limits.theta_min_rad, limits.theta_max_rad
    for name, th in (("theta_l", theta_l), ("theta_r", theta_r)):
        if not lo <= th <= hi:
            return FaultKind.ROM, f"{name}={th:.4f} rad outside [{lo:g}, {hi:g}]"
    vmax = limits.max_velocity_rad_s
    for name, w in (("dtheta_l", dtheta_l), ("dtheta_r", dtheta_r)):
        if abs(w) > vmax:
            return FaultKind.VELOCITY, f"{name}={w:.3f} rad/s beyond ±{vmax:g}"
    return None


def check_encoder_jump(prev_theta: float, theta: float, dt_s: float, name: str,
                       limits: LimitsConfig) -> tuple[FaultKind, str] | None:
    """An encoder step between two samples faster than any hip can move, or None."""
    if not (_isfinite(prev_theta) and _isfinite(theta)):
        return FaultKind.NAN, f"{name} not finite: {prev_theta!r} -> {theta!r}"
    if not _isfinite(dt_s) or dt_s <= 0.0:
        return None  # same sample seen twice: nothing to judge
    rate = (theta - prev_theta) / dt_s
    if abs(rate) > limits.max_velocity_rad_s:
        return FaultKind.VELOCITY, (f"{name} jumped {theta - prev_theta:+.4f} rad in "
                                    f"{dt_s * 1e3:.2f} ms ({rate:.1f} rad/s, "
                                    f"limit ±{limits.max_velocity_rad_s:g})")
    return None


def check_imu(phi: float, dphi: float, age_ns: int | None, stale_ms: float,
              limits: LimitsConfig) -> tuple[FaultKind, str] | None:
    """Fault found in the latest IMU sample, or None. Only matters while PHI contributes."""
    if not (_isfinite(phi) and _isfinite(dphi)):
        return FaultKind.NAN, f"IMU sample not finite: phi={phi!r} dphi={dphi!r}"
    if age_ns is None or age_ns > stale_ms * 1e6:
        shown = "never received" if age_ns is None else f"{age_ns / 1e6:.2f} ms old"
        return FaultKind.STALE_IMU, f"IMU sample {shown} (limit {stale_ms:g} ms)"
    if not limits.phi_min_rad <= phi <= limits.phi_max_rad:
        return FaultKind.ROM, (f"phi={phi:.4f} rad outside "
                               f"[{limits.phi_min_rad:g}, {limits.phi_max_rad:g}]")
    if abs(dphi) > limits.max_velocity_rad_s:
        return FaultKind.VELOCITY, f"dphi={dphi:.3f} rad/s beyond ±{limits.max_velocity_rad_s:g}"
    return None


# --- the stateful layer --------------------------------------------------------------------


class SafetyLayer:
    """Modes, ramps, limits and the fault latch. Values in, values out; the clock is injected.

    The daemon, per tick: run the sensor checks (trip on a fault), evaluate the controller for
    each mode where :meth:`needs` is true, then call :meth:`step` and send what it returns.
    """

    def __init__(self, limits: LimitsConfig, ramps: RampsConfig, body_mass_kg: float, *,
                 imu_available: bool = True, loa: float = 0.0, history: int = 64,
                 passivity: PassivityConfig | None = None) -> None:
        lim = limits.torque_limit_nm
        if not (_isfinite(lim) and 0.0 <= lim):
            raise ValueError(f"torque_limit_nm must be a finite number ≥ 0, got {lim!r}")
        if not (_isfinite(body_mass_kg) and 20.0 <= body_mass_kg <= 150.0):
            raise ValueError(f"body_mass_kg must be 20..150 kg, got {body_mass_kg!r}")
        for name in ("mode_crossfade_s", "stop_fade_s", "loa_rate_per_s"):
            v = getattr(ramps, name)
            if not (_isfinite(v) and v > 0.0):
                raise ValueError(f"ramps.{name} must be a positive number, got {v!r}")
        self.limits = limits
        self.ramps = ramps
        # the actuator's rating bounds the limit whatever the caller passed
        self.torque_limit_nm = min(lim, ACTUATOR_TORQUE_RATING_NM)
        self.imu_available = imu_available
        self.body_mass_kg = body_mass_kg
        self.loa_target = 0.0
        self.loa = 0.0  # ramped value in use
        self.target_mode = Mode.OFF
        self.w_wop = 0.0
        self.w_phi = 0.0
        self.tau_l = 0.0
        self.tau_r = 0.0
        self.raw_l = 0.0  # τ after LOA·m·u, before limits (telemetry)
        self.raw_r = 0.0
        self.saturation = 1.0  # last vector-saturation factor
        self.slewed = False    # the slew limit bit on the last tick
        self.fault: Fault | None = None
        self.history: deque[Fault] = deque(maxlen=history)
        pc = passivity or PassivityConfig()
        self.tank = EnergyTank(pc.tank_capacity_j, pc.fade_start, pc.reserve)
        self._g_wop = 0.0  # gains (LOA · mass · weight) of the last tick, for the tank
        self._g_phi = 0.0
        self.fade = 1.0  # the leak share's factor in the last command
        # a test torque (N·m per hip, added to the request before the limits) and the time it
        # has left; only from off, in zero, on a device nobody wears (the step judges that)
        self.test_l = self.test_r = 0.0
        self.test_left_s = 0.0
        self.test_end: str | None = None  # how the last one ended: completed, disarmed, fault
        if loa:
            self.request_loa(loa)

    # requests (from the control socket); raise Refused

    @property
    def mode(self) -> Mode:
        """The requested mode; while a cross-fade runs, the output is still blending into it."""
        return self.target_mode

    @property
    def armed(self) -> bool:
        """Armed, or still fading to zero after a disarm."""
        return (self.target_mode is not Mode.OFF or self.w_wop > 0.0 or self.w_phi > 0.0
                or self.tau_l != 0.0 or self.tau_r != 0.0)

    @property
    def crossfading(self) -> bool:
        t = self.target_mode
        if t is Mode.WOP:
            return self.w_wop < 1.0
        if t is Mode.PHI:
            return self.w_phi < 1.0
        return self.w_wop > 0.0 or self.w_phi > 0.0

    def request_mode(self, mode: Mode | str) -> None:
        try:
            mode = Mode(mode)
        except ValueError:
            raise Refused(f"unknown mode {mode!r}; modes are off, zero, wop, phi") from None
        if self.testing:
            if mode is Mode.OFF:
                self.disarm()
                return
            raise Refused(f"a test torque is running (ends within {shown(self.test_left_s, 's')}"
                          "); wait for it, or disarm")
        if self.fault is not None:
            if mode is Mode.OFF:
                return
            raise Refused(f"faulted ({self.fault.kind.value}: {self.fault.detail}); clear first")
        if mode is Mode.PHI and not self.imu_available:
            raise Refused("mode phi needs the IMU, which is not available")
        if mode in (Mode.WOP, Mode.PHI) and self.target_mode is Mode.OFF:
            raise Refused(f"not armed: arm (mode zero) before mode {mode.value}")
        self.target_mode = mode

    def arm(self) -> None:
        """off -> zero (armed, no torque), with full energy tanks; a no-op when armed."""
        if self.target_mode is Mode.OFF:
            self.request_mode(Mode.ZERO)
            if not self.armed_output:
                self.tank.reset()

    @property
    def armed_output(self) -> bool:
        """Some torque is still being commanded (a fade to zero in progress)."""
        return (self.w_wop > 0.0 or self.w_phi > 0.0 or self.tau_l != 0.0
                or self.tau_r != 0.0)

    def disarm(self) -> None:
        """Fade to zero within stop_fade_s, then off. Also the SIGTERM path."""
        self.target_mode = Mode.OFF
        self._end_test("disarmed")

    def start_test_torque(self, joint: str, torque_nm: float, seconds: float) -> None:
        """From off: arm in zero and add ``torque_nm`` on one hip for ``seconds``, through the
        limits like any command (slew in and out), then disarm. The caller has checked that
        nobody wears the device."""
        if self.fault is not None:
            raise Refused(f"faulted ({self.fault.kind.value}: {self.fault.detail}); clear first")
        if self.testing:
            raise Refused("a test torque is already running")
        if self.target_mode is not Mode.OFF or self.armed_output:
            raise Refused(f"test torque only from mode off (disarmed); the daemon is in mode "
                          f"{self.target_mode.value}: `movexctl disarm` first")
        if joint not in ("left", "right"):
            raise Refused(f"joint {joint!r} is unknown: allowed left, right")
        if not (isinstance(torque_nm, (int, float)) and _isfinite(torque_nm)
                and 0.0 < abs(torque_nm) <= TEST_TORQUE_MAX_NM):
            raise Refused(f"test torque {shown(torque_nm, 'N·m')} is out of range: allowed a "
                          f"nonzero torque from -{TEST_TORQUE_MAX_NM:g} to "
                          f"{TEST_TORQUE_MAX_NM:g} N·m")
        if not (isinstance(seconds, (int, float)) and _isfinite(seconds)
                and 0.0 < seconds <= TEST_TORQUE_MAX_S):
            raise Refused(f"test torque duration {shown(seconds, 's')} is out of range: allowed "
                          f"more than 0 and at most {TEST_TORQUE_MAX_S:g} s")
        self.arm()
        self.test_l = float(torque_nm) if joint == "left" else 0.0
        self.test_r = float(torque_nm) if joint == "right" else 0.0
        self.test_left_s = float(seconds)
        self.test_end = None

    @property
    def testing(self) -> bool:
        """A test torque is being requested (its fade-out after the end is not included)."""
        return self.test_left_s > 0.0

    def _end_test(self, why: str) -> None:
        if self.test_left_s > 0.0:
            self.test_end = why
        self.test_l = self.test_r = 0.0
        self.test_left_s = 0.0

    def request_loa(self, loa: float) -> None:
        """LOA as a fraction (0.35 = 35 %); refusals say it in percent, as it was asked."""
        lmax = self.limits.loa_max
        if not (isinstance(loa, (int, float)) and not isinstance(loa, bool) and _isfinite(loa)) \
                or not 0.0 <= loa <= lmax:
            pct = loa * 100 if isinstance(loa, (int, float)) else loa
            raise Refused(f"LOA {shown(pct, '%')} is outside 0..{shown(lmax * 100, '%')} "
                          "(limits.loa_max_percent)")
        self.loa_target = float(loa) + 0.0

    def set_body_mass(self, kg: float) -> None:
        if not (isinstance(kg, (int, float)) and _isfinite(kg)) or not 20.0 <= kg <= 150.0:
            raise Refused(f"body mass {shown(kg, 'kg')} is outside 20..150 kg")
        if self.w_wop > 0.0 or self.w_phi > 0.0 or self.target_mode in (Mode.WOP, Mode.PHI):
            raise Refused("body mass can change only while not assisting (mode off or zero)")
        self.body_mass_kg = float(kg)

    def needs(self, mode: Mode) -> bool:
        """Whether this tick's output uses the controller of ``mode`` (evaluate it if so)."""
        if mode is Mode.WOP:
            return self.w_wop > 0.0 or self.target_mode is Mode.WOP
        if mode is Mode.PHI:
            return self.w_phi > 0.0 or self.target_mode is Mode.PHI
        return False

    @property
    def needs_imu(self) -> bool:
        return self.needs(Mode.PHI)

    # faults

    def trip(self, kind: FaultKind, detail: str, t_ns: int = 0) -> Fault:
        """Latch a fault: zero torque from now on, until clear(). The first cause is kept."""
        if self.fault is None:
            self.fault = Fault(kind, detail, t_ns)
            self.history.append(self.fault)
        self._zero()
        return self.fault

    def clear(self) -> Fault | None:
        """Leave a latched fault, back to off (disarmed) with LOA ramped from zero."""
        cleared = self.fault
        self.fault = None
        self._zero()
        return cleared

    def _zero(self) -> None:
        self.tau_l = self.tau_r = 0.0
        self.raw_l = self.raw_r = 0.0
        self.w_wop = self.w_phi = 0.0
        self.loa = 0.0
        self.target_mode = Mode.OFF
        self.saturation = 1.0
        self.slewed = False
        self._g_wop = self._g_phi = 0.0
        self._end_test("fault" if self.fault is not None else "cleared")

    # the tick

    def step(self, dt_s: float, wop: tuple[float, ...] = NO_OUTPUT,
             phi: tuple[float, ...] = NO_OUTPUT, dtheta_l: float = 0.0,
             dtheta_r: float = 0.0) -> tuple[float, float]:
        """Advance ramps by dt and return the torque command (τ_l, τ_r) in N·m.

        wop, phi: the controllers' evaluator outputs (u_l, u_r, leak_l, leak_r, diss_l, diss_r,
        storage), N·m/kg and J/kg; those of modes not needed are ignored. dtheta_l, dtheta_r:
        the hip rates (rad/s) the energy tanks book the command's power with.
        """
        if self.fault is not None:
            return 0.0, 0.0
        dt = dt_s if (_isfinite(dt_s) and dt_s > 0.0) else 0.0
        if dt > MAX_STEP_DT_S:
            dt = MAX_STEP_DT_S
        self._advance_weights(dt)
        self.loa = approach(self.loa, self.loa_target, self.ramps.loa_rate_per_s * dt)

        tank = self.tank
        # the leak share's factor for this tick's command (from the level before this tick)
        self.fade = tank.fade
        keep = 1.0 - self.fade  # share of the leak terms taken out of the command
        mass_loa = self.loa * self.body_mass_kg
        gw = mass_loa * self.w_wop
        gp = mass_loa * self.w_phi
        req_l = req_r = pas_l = pas_r = dis_l = dis_r = 0.0
        stored_j = 0.0
        for name, used, g, out in (("WOP", self.w_wop > 0.0 or self._g_wop > 0.0, gw, wop),
                                   ("PHI", self.w_phi > 0.0 or self._g_phi > 0.0, gp, phi)):
            if not used:
                continue
            ul, ur, nl, nr, d_l, d_r, v = out
            if not _isfinite(ul + ur + nl + nr + d_l + d_r + v):
                self.trip(FaultKind.NAN, f"{name} controller output not finite: {out!r}")
                return 0.0, 0.0
            pas_l += g * (ul - nl)
            pas_r += g * (ur - nr)
            req_l += g * (ul - keep * nl)
            req_r += g * (ur - keep * nr)
            dis_l += g * d_l
            dis_r += g * d_r
            stored_j += g * v
        if not (_isfinite(req_l) and _isfinite(req_r)):
            self.trip(FaultKind.NAN, f"torque request not finite: ({req_l!r}, {req_r!r})")
            return 0.0, 0.0
        if self.test_left_s > 0.0:
            # counted down by the ticks that carry it; at its end, off (the slew takes it out)
            req_l += self.test_l
            req_r += self.test_r
            self.test_left_s -= dt
            if self.test_left_s <= 0.0:
                self._end_test("completed")
                self.disarm()
        self.raw_l, self.raw_r = req_l, req_r

        lim = self.torque_limit_nm
        sat_l, sat_r, self.saturation = saturate_vector(req_l, req_r, lim)
        tl, tr = slew_vector(self.tau_l, self.tau_r, sat_l, sat_r,
                             self.limits.slew_nm_per_s * dt)
        self.slewed = tl != sat_l or tr != sat_r
        # the final clamp: never reached in exact arithmetic, kept against rounding
        tl = lim if tl > lim else (-lim if tl < -lim else tl)
        tr = lim if tr > lim else (-lim if tr < -lim else tr)

        diss_w = -(dis_l * dtheta_l + dis_r * dtheta_r)
        why = tank.account(dt, (tl - pas_l) * dtheta_l, (tr - pas_r) * dtheta_r, diss_w,
                           (pas_l - dis_l) * dtheta_l + (pas_r - dis_r) * dtheta_r, stored_j)
        if why is not None:
            if why == "empty":
                self.trip(FaultKind.PASSIVITY, (
                    f"energy tank empty and the command still injects (level "
                    f"{tank.level_j:.3f} J of {tank.capacity_j:g} J, "
                    f"{tank.available_j:.3f} J available; non-passive energy so far "
                    f"{tank.np_l_j:+.2f}/{tank.np_r_j:+.2f} J left/right; "
                    f"tau=({tl:.2f}, {tr:.2f}) N·m, saturation {self.saturation:.3f})"))
            else:
                self.trip(FaultKind.NAN, f"energy tank booking not finite (rates "
                          f"{dtheta_l!r}, {dtheta_r!r})")
            return 0.0, 0.0
        self._g_wop, self._g_phi = gw, gp
        self.tau_l, self.tau_r = tl, tr
        return tl, tr

    def _advance_weights(self, dt: float) -> None:
        target = self.target_mode
        ww, wp = self.w_wop, self.w_phi
        if target is Mode.WOP or target is Mode.PHI:
            rate = 1.0 / self.ramps.mode_crossfade_s
            w_t = ww if target is Mode.WOP else wp
            w_o = wp if target is Mode.WOP else ww
            new_t = min(1.0, w_t + rate * dt)
            rest_before = 1.0 - w_t
            # the other assisting mode gives way in proportion, so the weights never sum above 1
            new_o = w_o * (1.0 - new_t) / rest_before if rest_before > 0.0 else 0.0
            if new_t >= 1.0:
                new_o = 0.0
            if target is Mode.WOP:
                ww, wp = new_t, new_o
            else:
                wp, ww = new_t, new_o
        else:
            fade_s = self.ramps.stop_fade_s if target is Mode.OFF else self.ramps.mode_crossfade_s
            total = ww + wp
            if total > 0.0:
                new_total = total - dt / fade_s
                if new_total <= 0.0:
                    ww = wp = 0.0
                else:
                    k = new_total / total
                    ww *= k
                    wp *= k
        self.w_wop, self.w_phi = ww, wp
