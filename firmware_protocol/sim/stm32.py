"""Behavioural model of the STM32F405 motor-board firmware (pure core, injected clock).

The model takes frames and the time in monotonic nanoseconds and returns the frames the board
would send; it never sleeps, reads a clock or does I/O, so tests drive it tick by tick and the
runners in ``stm32_runner`` put it on a real link.

    model = Stm32Model(now_ns=0)
    out = model.receive(now_ns, can_id, data)   # frames answering this one (REPLY, JOINT_STATE)
    out += model.tick(now_ns)                   # periodic frames and timeouts due by now_ns
    model.next_deadline_ns()                    # when tick() next has something to do

Firmware facts modelled (see docs/protocol.md for the wire format):

- States BOOT -> IDLE -> ARMED; any fault -> FAULT, latched. CLEAR returns FAULT -> IDLE (never
  ARMED) and is refused (FAULT_ACTIVE) while a cause persists (e-stop held, injected overtemp...).
  A reset always boots to IDLE and reports its cause in VERSION.
- HELLO carries the host's protocol version; ARM carries the host's schema CRC-32. ARM is
  refused before a successful HELLO (REFUSED_STATE) or on a schema mismatch (SCHEMA_MISMATCH).
- Command timeout (default 20 ms, 5..50 ms by SET_CONFIG, cannot be disabled) is checked every
  MCU tick (TICK_NS = 0.5 ms, 2 kHz) and reloaded only by a fresh TORQUE_CMD with a valid CRC,
  received while ARMED. Requests, e-stops and bad or stale frames never reload it. On expiry the
  output is zero at that tick and CMD_TIMEOUT is latched.
- Two clockings (SET_CONFIG STREAM_PERIOD_US). Host-clocked (0, the boot default): a command
  with a counter different from the last accepted one is fresh, and the board answers it with a
  JOINT_STATE pair sampled at its receipt, labelled with its counter. Board-clocked (a period):
  the board samples on its own timer and sends each pair unasked, labelled with the sample
  counter (+1 mod 256 per timer slot); the only fresh command is the first one carrying the
  latest sample's counter; any other is stale (ignored, counted). TIME_SYNC then goes out right
  after a sample's pair and dates it.
- The board's clock (``BoardClock``) drifts against the host's by ``clock_drift_ppm``: the
  sample timer, the MCU time in TIME_SYNC and FAULT_EVENT, and the measurements run on it (the
  2 kHz housekeeping tick stays on the host clock: at 100 ppm a 20 ms timeout moves by 2 us,
  well inside its 0.5 ms tick). ``board_stats()`` reports, on the board clock: latency from each
  sample to the command for it, samples without a command before the next one, the largest gap
  between fresh commands (``BoardStats``). A simulator that reaches a timer slot late takes the
  sample when it gets there (dated then; later slots already due are skipped and counted), so
  its own scheduling never shows as host latency.
- Torque path, the one place limits apply: mode 0 or not ARMED -> 0; clamp to
  min(TORQUE_CEILING_NM, configured limit); slew-limited ramp of the applied torque (continuous
  in time, like an ISR ramp at a high rate); a fault zeroes the output at once (gate driver
  off, no ramp). Limit flags in STATUS are those active at any time since the previous STATUS.
- Encoder: a 12-bit motor-side encoder (4096 counts/rev) behind the 32:1 gear gives 131072
  counts per output revolution, a resolution of 2*pi/131072 = 47.9 urad (finer than the wire's
  100 urad). Velocity is the count difference over a 2 ms window, as the firmware computes it.
- Measured torque: the applied torque through a first-order lag (1 ms, current loop + sensing).
- An MCU range-of-motion check (ROM_LIMIT) on the true encoder angle while ARMED, and an
  RX_ERRORS fault after a burst of bad frames (8 within 100 ms).

Fault injection hooks (``inject_*``) model the campaign's faults: joint states stop, encoder
freeze or jump, garbage or out-of-range angle on the wire, CRC corruption of outgoing frames,
dropped or delayed frames (both directions), reboot with a reset cause, version or schema
mismatch, e-stop button, persistent hardware faults.
"""

from __future__ import annotations

import heapq
import math
import random
import struct
from dataclasses import dataclass

from .. import codec
from ..codec import MSG, Fault, Op, Param, ResetCause, Result, State
from ..crc import can_crc8
from .boardclock import BoardClock, BoardStats
from .gait import FourierGait, TrajectorySource

Frame = tuple[int, bytes]

TICK_NS = 500_000  # MCU tick (2 kHz): timeout resolution; torque is zero within one tick
TORQUE_CEILING_NM = 12.8  # compiled actuator rating; no configuration can exceed it
ENCODER_COUNTS_PER_REV = 4096
GEAR_RATIO = 32
COUNTS_PER_RAD = ENCODER_COUNTS_PER_REV * GEAR_RATIO / (2.0 * math.pi)
ENCODER_RESOLUTION_RAD = 1.0 / COUNTS_PER_RAD
VELOCITY_WINDOW_NS = 2_000_000
TORQUE_LAG_S = 0.001
BOOT_DURATION_NS = 5_000_000
STATUS_PERIOD_NS = 20_000_000  # 50 Hz
TIME_SYNC_PERIOD_NS = 100_000_000  # 10 Hz
IDENTITY_PERIOD_NS = 1_000_000_000  # VERSION + SCHEMA_ID at 1 Hz
RX_ERROR_BURST = 8
RX_ERROR_WINDOW_NS = 100_000_000
ROM_LIMITS_RAD = (-1.0, 2.4)  # hard MCU limits, outside any anatomical hip range
FIRMWARE_VERSION = (0, 1, 0)
BOARD_REV = 2
BUILD_ID = 0x0001

# Configurable parameters: (default, min, max) in the wire units named by the key.
CONFIG_LIMITS: dict[Param, tuple[int, int, int]] = {
    Param.CMD_TIMEOUT_MS: (codec.CMD_TIMEOUT_MS_DEFAULT, codec.CMD_TIMEOUT_MS_MIN,
                           codec.CMD_TIMEOUT_MS_MAX),
    Param.TORQUE_LIMIT_MNM: (round(TORQUE_CEILING_NM * 1000), 0, round(TORQUE_CEILING_NM * 1000)),
    Param.SLEW_LIMIT_MNM_PER_MS: (500, 1, 12_800),
    Param.STREAM_PERIOD_US: (0, 0, codec.STREAM_PERIOD_US_MAX),  # 0, or MIN..MAX (_valid)
}


def _valid(param: Param, value: int) -> bool:
    _, lo, hi = CONFIG_LIMITS[param]
    if param == Param.STREAM_PERIOD_US and value != 0:
        lo = codec.STREAM_PERIOD_US_MIN
    return lo <= value <= hi

_JOINTS = ("L", "R")
_JS_ID = {"L": int(MSG.JOINT_STATE_L), "R": int(MSG.JOINT_STATE_R)}
_POS_MAX = 3.2767
_VEL_MAX = 32.767
_TAU_MAX = 32.767
_FAULT_VALUE_MAX = 32.767
_JS_BODY = struct.Struct("<hhhB")


def _sat(x: float, lim: float) -> float:
    return lim if x > lim else -lim if x < -lim else x


@dataclass
class _JointFaults:
    frozen_at_ns: int | None = None
    jumps: list[tuple[int, int]] | None = None  # (from t_ns, +counts)
    wire_angle_rad: float | None = None  # out-of-range angle reported instead of the real one
    wire_garbage_raw: int | None = None  # raw i16 position put on the wire (with a valid CRC)
    velocity_sign: int = 1  # -1: the velocity field has the wrong sign (a firmware/wiring slip)


class Stm32Model:
    """The firmware's behaviour as a pure state machine; all times are monotonic ns."""

    def __init__(
        self,
        now_ns: int = 0,
        *,
        trajectory: TrajectorySource | None = None,
        reset_cause: ResetCause = ResetCause.POWER_ON,
        proto_version: tuple[int, int] = codec.PROTOCOL_VERSION,
        schema_crc32: int = codec.SCHEMA_CRC32,
        boot_duration_ns: int = BOOT_DURATION_NS,
        rom_limits_rad: tuple[float, float] = ROM_LIMITS_RAD,
        seed: int = 0,
        boot_config: dict[Param, int] | None = None,
        trajectory_t0_ns: int | None = None,
        clock_drift_ppm: float = 0.0,
    ) -> None:
        self._boot_config = {p: lim[0] for p, lim in CONFIG_LIMITS.items()}
        for p, v in (boot_config or {}).items():
            _, lo, hi = CONFIG_LIMITS[Param(p)]
            if not _valid(Param(p), v):
                raise ValueError(f"boot config {Param(p).name}={v} outside [{lo}, {hi}]")
            self._boot_config[Param(p)] = v
        # The crystal: survives reboots. Stats are the bench's, not the firmware's: they too.
        self.clock = BoardClock(now_ns, clock_drift_ppm)
        self._stats = BoardStats(self.clock.board_ns(now_ns))
        self._judge_open = True
        self._next_slot = 0
        self.trajectory: TrajectorySource = trajectory if trajectory is not None else FourierGait()
        self.proto_version = proto_version
        self.schema_crc32 = schema_crc32 & 0xFFFFFFFF
        self.rom_limits_rad = rom_limits_rad
        self._boot_duration_ns = boot_duration_ns
        # Trajectory time origin (monotonic ns; default now). Give the IMU simulator the same
        # origin and both report one gait. The wearer keeps walking across MCU reboots.
        self.trajectory_t0_ns = now_ns if trajectory_t0_ns is None else trajectory_t0_ns
        self._rng = random.Random(seed)
        self._sample_cache: dict[int, tuple[float, float]] = {}
        self._now_ns = now_ns
        self._outbox: list[Frame] = []
        self._delayed: list[tuple[int, int, Frame]] = []
        self._delayed_seq = 0
        # fault injection state (survives reboots: it models the world, not the firmware)
        self._causes: set[Fault] = set()
        self._jf = {j: _JointFaults() for j in _JOINTS}
        self.joint_states_enabled = True
        self.hellos = 0  # HELLO requests received since power-on (reboots do not reset it)
        self.tx_corrupt_remaining = 0
        self.tx_drop_remaining = 0
        self.tx_drop_probability = 0.0
        self.tx_delay_ns = 0
        self.rx_drop_remaining = 0
        self.rx_drop_probability = 0.0
        self.frames_dropped_tx = 0
        self.frames_dropped_rx = 0
        self._boot(now_ns, reset_cause)

    # ------------------------------------------------------------------ public interface
    def receive(self, now_ns: int, can_id: int, data: bytes) -> list[Frame]:
        """Handle one frame from the host; returns every frame due by now_ns."""
        self._advance(now_ns)
        if self.rx_drop_remaining > 0:
            self.rx_drop_remaining -= 1
            self.frames_dropped_rx += 1
        elif self.rx_drop_probability and self._rng.random() < self.rx_drop_probability:
            self.frames_dropped_rx += 1
        elif self._state != State.BOOT:
            self._handle(now_ns, can_id, data)
        return self._flush()

    def tick(self, now_ns: int) -> list[Frame]:
        """Advance the firmware to now_ns (ticks, timeouts, periodic frames)."""
        self._advance(now_ns)
        return self._flush()

    def next_deadline_ns(self) -> int:
        """Earliest time at which tick() has work (a tick-grid time or a delayed frame)."""
        t = min(self._next_status_ns, self._next_identity_ns)
        if not self._stream_ns:  # board-clocked, TIME_SYNC goes out with a sample
            t = min(t, self._next_sync_ns)
        if self._state == State.BOOT:
            t = min(t, self._boot_done_ns)
        if self._state == State.ARMED:
            t = min(t, self._timeout_tick_ns())
        if self._delayed:
            t = min(t, self._delayed[0][0])
        if self._stream_ns:
            t = min(t, self.clock.host_ns(self._next_sample_b))
        return t

    # read-only views for tests and runners
    @property
    def state(self) -> State:
        return self._state

    @property
    def hello_ok(self) -> bool:
        return self._hello_ok

    @property
    def applied_torque_nm(self) -> tuple[float, float]:
        """Torque the power stage applies now (after clamp, slew and fault gating)."""
        return self._applied[0], self._applied[1]

    @property
    def measured_torque_nm(self) -> tuple[float, float]:
        return self._measured[0], self._measured[1]

    @property
    def first_fault(self) -> Fault:
        return self._first_fault

    @property
    def latched_faults(self) -> frozenset[Fault]:
        return frozenset(self._latched)

    @property
    def persistent_causes(self) -> frozenset[Fault]:
        return frozenset(self._causes)

    @property
    def reset_cause(self) -> ResetCause:
        return self._reset_cause

    @property
    def rx_errors(self) -> int:
        return self._rx_errors

    @property
    def last_command_ns(self) -> int:
        """When the command timeout was last reloaded (a fresh TORQUE_CMD while ARMED, or boot)."""
        return self._last_feed_ns

    @property
    def last_accepted_counter(self) -> int | None:
        return self._last_counter

    def config(self, param: Param) -> int:
        return self._config[Param(param)]

    @property
    def board_clocked(self) -> bool:
        return self._stream_ns > 0

    def mcu_time_us(self, now_ns: int) -> int:
        return ((self.clock.board_ns(now_ns) - self._boot_start_b) // 1000) & 0xFFFFFFFF

    def board_stats(self, now_ns: int) -> BoardStats:
        """A copy of the board's measurements since the last reset (summarise with
        ``.as_dict(model.clock.board_ns(now_ns))``, outside any lock: it takes milliseconds)."""
        return self._stats.copy()

    def reset_board_stats(self, now_ns: int) -> None:
        """Start a new measurement window now (e.g. after arming, for the steady part)."""
        self._stats = BoardStats(self.clock.board_ns(now_ns))
        self._judge_open = False  # a sample taken before the window is not judged in it

    def true_angles_rad(self, now_ns: int) -> tuple[float, float]:
        """Quantised encoder angles as the firmware sees them (before wire faults)."""
        return (self._counts("L", now_ns) / COUNTS_PER_RAD,
                self._counts("R", now_ns) / COUNTS_PER_RAD)

    # ------------------------------------------------------------------ fault injection
    def inject_joint_states_stop(self, stopped: bool = True) -> None:
        """Stop (or resume) sending JOINT_STATE frames; commands are still accepted."""
        self.joint_states_enabled = not stopped

    def inject_encoder_freeze(self, now_ns: int, joint: str = "LR", frozen: bool = True) -> None:
        """The encoder reading stops changing (a stuck sensor): position holds, velocity 0.
        ``frozen=False``: it follows the joint again (from where the joint is now)."""
        for j in self._joints(joint):
            self._jf[j].frozen_at_ns = now_ns if frozen else None

    def inject_encoder_jump(self, now_ns: int, delta_rad: float, joint: str = "R") -> None:
        """The encoder reading steps by delta_rad from now on (a slipped or glitched count)."""
        for j in self._joints(joint):
            jf = self._jf[j]
            jf.jumps = (jf.jumps or []) + [(now_ns, round(delta_rad * COUNTS_PER_RAD))]

    def inject_wire_angle(self, angle_rad: float | None, joint: str = "R") -> None:
        """Report angle_rad (e.g. beyond the range of motion) instead of the real angle."""
        for j in self._joints(joint):
            self._jf[j].wire_angle_rad = angle_rad

    def inject_velocity_sign(self, sign: int, joint: str = "R") -> None:
        """Report the velocity with this sign (-1: reversed against the position; 1: right)."""
        for j in self._joints(joint):
            self._jf[j].velocity_sign = -1 if sign < 0 else 1

    def inject_wire_garbage(self, raw: int | None = -32768, joint: str = "R") -> None:
        """Put a garbage raw position (default i16 min, 'NaN-like') on the wire, CRC valid."""
        for j in self._joints(joint):
            self._jf[j].wire_garbage_raw = raw

    def inject_tx_crc_corruption(self, frames: int) -> None:
        """Corrupt the CRC byte of the next `frames` outgoing frames."""
        self.tx_corrupt_remaining += frames

    def inject_tx_drop(self, frames: int = 0, probability: float = 0.0) -> None:
        self.tx_drop_remaining += frames
        self.tx_drop_probability = probability

    def inject_tx_delay(self, delay_ns: int) -> None:
        self.tx_delay_ns = max(0, int(delay_ns))

    def inject_rx_drop(self, frames: int = 0, probability: float = 0.0) -> None:
        """Lose frames from the host before the firmware sees them."""
        self.rx_drop_remaining += frames
        self.rx_drop_probability = probability

    def inject_reboot(self, now_ns: int, cause: ResetCause = ResetCause.IWDG) -> list[Frame]:
        """Reset the MCU now (IWDG by default): boots again, forgets HELLO, config and faults."""
        self._advance(now_ns)
        self._boot(now_ns, ResetCause(cause))
        return self._flush()

    def inject_identity(self, proto_version: tuple[int, int] | None = None,
                        schema_crc32: int | None = None) -> None:
        """Pretend to be different firmware (version or schema mismatch at the next HELLO)."""
        if proto_version is not None:
            self.proto_version = proto_version
        if schema_crc32 is not None:
            self.schema_crc32 = schema_crc32 & 0xFFFFFFFF

    def inject_estop_button(self, now_ns: int, pressed: bool = True) -> list[Frame]:
        """The wearer's e-stop button: latches ESTOP, and CLEAR is refused while held."""
        return self.inject_hardware_fault(now_ns, Fault.ESTOP, active=pressed)

    def inject_hardware_fault(self, now_ns: int, code: Fault, active: bool = True,
                              value: float = 0.0, joint: int = 0) -> list[Frame]:
        """A persistent cause (e.g. OVERTEMP): latched while active, blocks CLEAR until gone."""
        self._advance(now_ns)
        if active:
            self._causes.add(Fault(code))
            self._latch(Fault(code), joint, value)
        else:
            self._causes.discard(Fault(code))
        return self._flush()

    # ------------------------------------------------------------------ internals: time
    def _boot(self, now_ns: int, cause: ResetCause) -> None:
        self._state = State.BOOT
        self._reset_cause = cause
        self._boot_start_ns = now_ns
        self._boot_start_b = self.clock.board_ns(now_ns)
        self._stream_ns = 0  # board-clocked period (board ns); 0 = host-clocked
        self._next_sample_b = 0
        self._awaiting: tuple[int, int] | None = None  # (counter, board ns) of the open sample
        self._boot_done_ns = now_ns + self._boot_duration_ns
        self._hello_ok = False
        self._config = dict(self._boot_config)
        self._latched: set[Fault] = set()
        self._first_fault = Fault.NONE
        self._rx_errors = 0
        self._rx_error_times: list[int] = []
        self._limit_flags = 0
        self._last_counter: int | None = None
        self._last_feed_ns = now_ns
        self._target = [0.0, 0.0]
        self._applied = [0.0, 0.0]
        self._measured = [0.0, 0.0]
        self._t_int_ns = now_ns
        self._counters = {MSG.STATUS: 0, MSG.TIME_SYNC: 0, MSG.SCHEMA_ID: 0, MSG.FAULT_EVENT: 0}
        self._last_request: tuple[int, int, int, int] | None = None  # op, token, result, value
        far = now_ns + (1 << 62)
        self._next_status_ns = self._next_sync_ns = self._next_identity_ns = far
        self._delayed.clear()

    def _grid_ceil(self, t_ns: int) -> int:
        """First MCU tick at or after t_ns."""
        k = -((self._boot_start_ns - t_ns) // TICK_NS)
        return self._boot_start_ns + k * TICK_NS

    def _timeout_tick_ns(self) -> int:
        return self._grid_ceil(self._last_feed_ns + self._config[Param.CMD_TIMEOUT_MS] * 1_000_000)

    def _advance(self, now_ns: int) -> None:
        if now_ns < self._now_ns:
            raise ValueError(f"clock went backwards: {now_ns} ns < {self._now_ns} ns")
        if self._state == State.BOOT and now_ns >= self._boot_done_ns:
            self._integrate(self._boot_done_ns)
            self._state = State.IDLE
            t = self._boot_done_ns
            self._next_status_ns = t
            self._next_sync_ns = t
            self._next_identity_ns = t
            for c in sorted(self._causes):  # a held e-stop or hardware fault survives a reset
                self._latch(c, 0, 0.0, at_ns=t)
            self._set_stream(t, self._config[Param.STREAM_PERIOD_US])
        if self._state == State.ARMED:
            t_exp = self._timeout_tick_ns()
            if t_exp <= now_ns:
                self._integrate(t_exp)
                elapsed_s = (t_exp - self._last_feed_ns) * 1e-9
                self._latch(Fault.CMD_TIMEOUT, 0, elapsed_s, at_ns=t_exp)
        self._integrate(now_ns)
        self._now_ns = now_ns
        if self._state != State.BOOT:
            if self._stream_ns:
                b = self.clock.board_ns(now_ns)
                if b >= self._next_sample_b:
                    self._take_sample(now_ns, b)
            self._periodic(now_ns)
        while self._delayed and self._delayed[0][0] <= now_ns:
            self._outbox.append(heapq.heappop(self._delayed)[2])

    def _integrate(self, t_ns: int) -> None:
        """Slew ramp and measured-torque lag from the last integration time to t_ns."""
        dt_ns = t_ns - self._t_int_ns
        if dt_ns <= 0:
            return
        dt_s = dt_ns * 1e-9
        step = self._config[Param.SLEW_LIMIT_MNM_PER_MS] * 1e-3 * dt_s * 1e3  # N·m in dt
        alpha = 1.0 - math.exp(-dt_s / TORQUE_LAG_S)
        for i in (0, 1):
            d = self._target[i] - self._applied[i]
            if d > step:
                self._applied[i] += step
                self._limit_flags |= 4 << i
            elif d < -step:
                self._applied[i] -= step
                self._limit_flags |= 4 << i
            else:
                self._applied[i] = self._target[i]
            self._measured[i] += (self._applied[i] - self._measured[i]) * alpha
        self._t_int_ns = t_ns

    def _periodic(self, now_ns: int) -> None:
        if now_ns >= self._next_status_ns:
            self._send_status()
            self._next_status_ns = self._next_due(self._next_status_ns, STATUS_PERIOD_NS, now_ns)
        if now_ns >= self._next_sync_ns and not self._stream_ns:  # board-clocked: with a sample
            self._send_time_sync(now_ns, 0)
            self._next_sync_ns = self._next_due(self._next_sync_ns, TIME_SYNC_PERIOD_NS, now_ns)
        if now_ns >= self._next_identity_ns:
            self._send_identity()
            self._next_identity_ns = self._next_due(self._next_identity_ns, IDENTITY_PERIOD_NS,
                                                    now_ns)

    def _take_sample(self, now_ns: int, b: int) -> None:
        """The timer fired (maybe several slots ago, if the simulator was late): sample now."""
        period = self._stream_ns
        skipped = (b - self._next_sample_b) // period
        slot = self._next_slot + skipped
        nominal = self._next_sample_b + skipped * period
        self._next_slot = slot + 1
        self._next_sample_b = nominal + period
        counter = slot & 0xFF
        self._stats.on_sample(b - nominal, skipped, self._judge_open and self._awaiting is not None)
        self._judge_open = True
        self._awaiting = (counter, b)
        if self.joint_states_enabled:
            for i, j in enumerate(_JOINTS):
                self._send_joint_state(now_ns, j, i, counter)
        if now_ns >= self._next_sync_ns:
            self._send_time_sync(now_ns, counter)
            self._next_sync_ns = self._next_due(self._next_sync_ns, TIME_SYNC_PERIOD_NS, now_ns)

    def _set_stream(self, now_ns: int, period_us: int) -> None:
        self._stream_ns = period_us * 1000
        self._awaiting = None
        if period_us:  # the timer starts now; the counter carries on from the last slot
            self._next_sample_b = self.clock.board_ns(now_ns) + self._stream_ns

    @staticmethod
    def _next_due(due: int, period: int, now_ns: int) -> int:
        # A late MCU sends once and keeps its phase; it never bursts to catch up.
        return due + period * ((now_ns - due) // period + 1)

    # ------------------------------------------------------------------ internals: frames in
    def _handle(self, now_ns: int, can_id: int, data: bytes) -> None:
        try:
            if can_id == MSG.TORQUE_CMD:
                self._on_torque(now_ns, *codec.decode_torque_cmd(data))
                return
            name, sig = codec.decode(can_id, data)
        except codec.DecodeError:
            self._rx_error(now_ns)
            return
        if name == "REQUEST":
            self._on_request(now_ns, int(sig["op"]), int(sig["token"]), int(sig["param"]),
                             int(sig["value"]))
        elif name == "ESTOP":
            self._latch(Fault.ESTOP, 0, float(sig["reason"]))
        # other ids (our own outputs echoed, other nodes) are ignored, as a CAN filter would

    def _rx_error(self, now_ns: int) -> None:
        self._rx_errors = min(255, self._rx_errors + 1)
        times = [t for t in self._rx_error_times if now_ns - t < RX_ERROR_WINDOW_NS]
        times.append(now_ns)
        self._rx_error_times = times
        if len(times) >= RX_ERROR_BURST and self._state != State.FAULT:
            self._latch(Fault.RX_ERRORS, 0, float(len(times)))

    def _on_torque(self, now_ns: int, tau_l: float, tau_r: float, mode: int, counter: int) -> None:
        if mode not in (0, 1):
            self._rx_error(now_ns)
            return
        b = self.clock.board_ns(now_ns)
        if self._stream_ns:
            open_sample = self._awaiting
            if open_sample is None or counter != open_sample[0]:
                self._stats.stale_commands += 1  # an older or answered sample: no feed
                return
            self._awaiting = None
            self._stats.on_command(b, b - open_sample[1])
        elif counter == self._last_counter:
            self._stats.stale_commands += 1
            return  # a repeated buffer is not a fresh command: no feed, no reply
        else:
            self._stats.on_command(b, None)
        self._last_counter = counter
        if self._state == State.ARMED:
            self._last_feed_ns = now_ns
            lo, hi = self.rom_limits_rad
            for i, j in enumerate(_JOINTS):
                a = self._counts(j, now_ns) / COUNTS_PER_RAD
                if not lo <= a <= hi:
                    self._latch(Fault.ROM_LIMIT, i + 1, a)
                    break
        if self._state == State.ARMED and mode == 1:
            limit = min(TORQUE_CEILING_NM, self._config[Param.TORQUE_LIMIT_MNM] * 1e-3)
            slew_tick = self._config[Param.SLEW_LIMIT_MNM_PER_MS] * 1e-3 * TICK_NS * 1e-6
            for i, tau in enumerate((tau_l, tau_r)):
                if tau > limit:
                    tau = limit
                    self._limit_flags |= 1 << i
                elif tau < -limit:
                    tau = -limit
                    self._limit_flags |= 1 << i
                self._target[i] = tau
                if abs(tau - self._applied[i]) > slew_tick:
                    self._limit_flags |= 4 << i
        else:
            self._target[0] = self._target[1] = 0.0
            if self._state != State.ARMED:
                self._applied[0] = self._applied[1] = 0.0
        if self.joint_states_enabled and not self._stream_ns:
            for i, j in enumerate(_JOINTS):
                self._send_joint_state(now_ns, j, i, counter)

    def _on_request(self, now_ns: int, op: int, token: int, param: int, value: int) -> None:
        if op == Op.HELLO:
            self.hellos += 1
            ok = (value >> 8, value & 0xFF) == tuple(self.proto_version)
            self._hello_ok = ok
            self._reply(op, token, Result.OK if ok else Result.VERSION_MISMATCH,
                        self.proto_version[0] << 8 | self.proto_version[1])
            self._send_identity()
            return
        if op == Op.GET_CONFIG:
            if param in CONFIG_LIMITS:
                self._reply(op, token, Result.OK, self._config[Param(param)])
            else:
                self._reply(op, token, Result.BAD_PARAM, 0)
            return
        last = self._last_request
        if last is not None and last[0] == op and last[1] == token:
            self._reply(op, token, last[2], last[3])  # a retry: same answer, no second effect
            return
        if op == Op.ARM:
            result, rvalue = self._arm(now_ns, value)
        elif op == Op.DISARM:
            if self._state == State.ARMED:
                self._enter_idle()
            result, rvalue = Result.OK, int(self._state)
        elif op == Op.CLEAR:
            result, rvalue = self._clear()
        elif op == Op.SET_CONFIG:
            result, rvalue = self._set_config(now_ns, param, value)
        else:
            result, rvalue = Result.UNKNOWN_OP, op
        self._last_request = (op, token, int(result), rvalue)
        self._reply(op, token, result, rvalue)

    def _arm(self, now_ns: int, value: int) -> tuple[Result, int]:
        own = codec.u32_to_i32(self.schema_crc32)
        if self._state == State.FAULT:
            return Result.FAULT_ACTIVE, codec.fault_mask(self._latched)
        if self._state == State.ARMED:
            return Result.OK, own
        if not self._hello_ok:
            return Result.REFUSED_STATE, int(self._state)
        if codec.i32_to_u32(value) != self.schema_crc32:
            return Result.SCHEMA_MISMATCH, own
        self._state = State.ARMED
        self._last_feed_ns = now_ns  # the timeout window opens at ARM
        self._target = [0.0, 0.0]
        return Result.OK, own

    def _clear(self) -> tuple[Result, int]:
        if self._state == State.ARMED:
            return Result.REFUSED_STATE, int(self._state)
        if self._state != State.FAULT:
            return Result.OK, int(self._state)
        if self._causes:
            return Result.FAULT_ACTIVE, codec.fault_mask(self._causes)
        self._latched.clear()
        self._first_fault = Fault.NONE
        self._rx_error_times = []
        self._enter_idle()
        return Result.OK, int(self._state)

    def _set_config(self, now_ns: int, param: int, value: int) -> tuple[Result, int]:
        if param not in CONFIG_LIMITS:
            return Result.BAD_PARAM, 0
        p = Param(param)
        if self._state == State.ARMED:
            return Result.REFUSED_STATE, self._config[p]
        if not _valid(p, value):
            return Result.BAD_PARAM, self._config[p]
        self._config[p] = value
        if p == Param.STREAM_PERIOD_US:
            self._set_stream(now_ns, value)
        return Result.OK, value

    def _enter_idle(self) -> None:
        self._state = State.IDLE
        self._target = [0.0, 0.0]
        self._applied = [0.0, 0.0]

    def _latch(self, code: Fault, joint: int, value: float, at_ns: int | None = None) -> None:
        if self._state == State.BOOT:
            return
        self._state = State.FAULT
        self._target = [0.0, 0.0]
        self._applied = [0.0, 0.0]  # gate driver off: no ramp down
        if code in self._latched:
            return
        self._latched.add(code)
        if self._first_fault == Fault.NONE:
            self._first_fault = code
        t = self._now_ns if at_ns is None else at_ns
        self._emit_encoded("FAULT_EVENT", {
            "code": int(code), "joint": joint,
            "value": _sat(value if math.isfinite(value) else _FAULT_VALUE_MAX, _FAULT_VALUE_MAX),
            "mcu_time_ms": ((self.clock.board_ns(t) - self._boot_start_b) // 1_000_000) & 0xFFFF,
            "counter": self._next_counter(MSG.FAULT_EVENT)})

    # ------------------------------------------------------------------ internals: frames out
    def _sample(self, t_ns: int) -> tuple[float, float]:
        """Trajectory hip angles at t_ns; the last few times are cached (a command needs the
        angles now and one velocity window ago, for both joints and the ROM check)."""
        hit = self._sample_cache.get(t_ns)
        if hit is None:
            s = self.trajectory.sample((t_ns - self.trajectory_t0_ns) * 1e-9)
            hit = (s.theta_l, s.theta_r)
            if len(self._sample_cache) >= 4:
                self._sample_cache.clear()
            self._sample_cache[t_ns] = hit
        return hit

    def _counts(self, joint: str, t_ns: int) -> int:
        jf = self._jf[joint]
        if jf.frozen_at_ns is not None and t_ns > jf.frozen_at_ns:
            t_ns = jf.frozen_at_ns
        angle = self._sample(t_ns)[0 if joint == "L" else 1]
        if not math.isfinite(angle):
            angle = 0.0
        counts = round(angle * COUNTS_PER_RAD)
        if jf.jumps:
            counts += sum(c for t, c in jf.jumps if t_ns >= t)
        return counts

    def _send_joint_state(self, now_ns: int, joint: str, i: int, echo: int) -> None:
        c_now = self._counts(joint, now_ns)
        c_old = self._counts(joint, now_ns - VELOCITY_WINDOW_NS)
        pos = c_now / COUNTS_PER_RAD
        jf = self._jf[joint]
        vel = jf.velocity_sign * (c_now - c_old) / COUNTS_PER_RAD / (VELOCITY_WINDOW_NS * 1e-9)
        tau = self._measured[i]
        if jf.wire_angle_rad is not None:
            pos = jf.wire_angle_rad
        can_id = _JS_ID[joint]
        if jf.wire_garbage_raw is not None:
            body = _JS_BODY.pack(max(-32768, min(32767, jf.wire_garbage_raw)),
                                 round(_sat(vel, _VEL_MAX) * 1000),
                                 round(_sat(tau, _TAU_MAX) * 1000), echo)
            self._emit(can_id, body + bytes((can_crc8(can_id, body),)))
            return
        _, data = codec.encode_joint_state(joint, _sat(pos, _POS_MAX), _sat(vel, _VEL_MAX),
                                           _sat(tau, _TAU_MAX), echo)
        self._emit(can_id, data)

    def _send_status(self) -> None:
        self._emit_encoded("STATUS", {
            "state": int(self._state), "first_fault": int(self._first_fault),
            "active_faults": codec.fault_mask(self._latched), "limit_flags": self._limit_flags,
            "rx_errors": self._rx_errors, "counter": self._next_counter(MSG.STATUS)})
        self._limit_flags = 0

    def _send_time_sync(self, now_ns: int, sample_counter: int) -> None:
        self._emit_encoded("TIME_SYNC", {"mcu_time_us": self.mcu_time_us(now_ns),
                                         "sample_counter": sample_counter,
                                         "counter": self._next_counter(MSG.TIME_SYNC)})

    def _send_identity(self) -> None:
        fw = FIRMWARE_VERSION
        self._emit_encoded("VERSION_INFO", {
            "proto_major": self.proto_version[0], "proto_minor": self.proto_version[1],
            "fw_major": fw[0], "fw_minor": fw[1], "fw_patch": fw[2], "board_rev": BOARD_REV,
            "reset_cause": int(self._reset_cause)})
        self._emit_encoded("SCHEMA_ID", {"schema_crc32": self.schema_crc32, "build_id": BUILD_ID,
                                         "counter": self._next_counter(MSG.SCHEMA_ID)})

    def _reply(self, op: int, token: int, result: int, value: int) -> None:
        self._emit_encoded("REPLY", {"op": op & 0xFF, "token": token, "result": int(result),
                                     "value": value})

    def _next_counter(self, msg: MSG) -> int:
        c = self._counters[msg]
        self._counters[msg] = (c + 1) & 0xFF
        return c

    def _emit_encoded(self, name: str, signals: dict[str, float | int]) -> None:
        self._emit(*codec.encode(name, signals))

    def _emit(self, can_id: int, data: bytes) -> None:
        if self.tx_drop_remaining > 0:
            self.tx_drop_remaining -= 1
            self.frames_dropped_tx += 1
            return
        if self.tx_drop_probability and self._rng.random() < self.tx_drop_probability:
            self.frames_dropped_tx += 1
            return
        if self.tx_corrupt_remaining > 0:
            self.tx_corrupt_remaining -= 1
            data = data[:7] + bytes((data[7] ^ 0xA5,))
        if self.tx_delay_ns > 0:
            self._delayed_seq += 1
            heapq.heappush(self._delayed, (self._now_ns + self.tx_delay_ns, self._delayed_seq,
                                           (can_id, data)))
            return
        self._outbox.append((can_id, data))

    def _flush(self) -> list[Frame]:
        out, self._outbox = self._outbox, []
        return out

    @staticmethod
    def _joints(joint: str) -> tuple[str, ...]:
        js = tuple(j for j in _JOINTS if j in joint.upper())
        if not js:
            raise ValueError(f"joint must contain 'L' and/or 'R', got {joint!r}")
        return js
