"""The daemon's configuration: YAML loaded into frozen dataclasses, validated whole.

Every problem is collected (key path, bad value, what is allowed) and raised together in one
:class:`ConfigError`, so an operator fixes a file in one pass. Bounds that protect the wearer come
from the hardware, not the file: no configuration can raise the torque limit above the actuator's
continuous rating or the LOA above 100 %.

LOA is written in percent in the file (as the paper and ``movexctl`` state it) and stored as a
fraction here (``loa_max=0.60``).
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from .imu.attitude import CalibrationError, MountingCalibration
from .logging import DEFAULT_FORMAT as DEFAULT_LOG_FORMAT
from .logging import FORMATS as LOG_FORMATS
from .safeio import CONFIG_YAML, FileRefused, brief, clip, load_yaml

# The Movex actuator's continuous torque rating (N·m). A hard ceiling: configuration may only go
# lower. The STM32 enforces its own compiled ceiling too; this is the Pi's copy.
ACTUATOR_TORQUE_RATING_NM = 12.8
# LOA can never exceed 100 % of the controller's output, whatever loa_max_percent says.
LOA_HARD_MAX = 1.0
# `movexctl test-torque` (the direction and side check on a device nobody wears): small, short.
TEST_TORQUE_MAX_NM = 2.0
TEST_TORQUE_MAX_S = 1.0

DEFAULT_CONFIG_PATH = Path("/etc/movexd/movexd.yaml")
MODES = ("off", "zero", "wop", "phi")
LOG_LEVELS = ("debug", "info", "warning", "error")
LINK_KINDS = ("can", "uart")
LINK_CLOCKS = ("board", "host")
CAN_INTERFACES = ("socketcan", "virtual", "slcan")
IMU_AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
IMU_BAUDS = (9600, 19200, 115200, 230400, 460800, 921600)


@dataclass(frozen=True, slots=True)
class ConfigIssue:
    key: str  # dotted key path, e.g. "limits.torque_limit_nm"
    value: Any
    allowed: str
    said: str | None = None  # how to show the value, when it is our own description of it

    def __str__(self) -> str:
        # key and value may come from a hostile file: both are shown bounded
        got = clip(self.said) if self.said is not None else brief(self.value)
        return f"{clip(self.key, 80)}: got {got}; allowed: {self.allowed}"


MAX_LISTED = 40  # problems listed in one ConfigError message


class ConfigError(Exception):
    """All problems found in one configuration, each naming key, value and what is allowed."""

    def __init__(self, source: str, errors: list[ConfigIssue]) -> None:
        self.source = source
        self.errors = list(errors)
        lines = [f"{source}: {len(self.errors)} configuration error(s):"]
        lines += [f"  - {e}" for e in self.errors[:MAX_LISTED]]
        if len(self.errors) > MAX_LISTED:  # a message stays readable whatever the file holds
            lines.append(f"  - ... and {len(self.errors) - MAX_LISTED} more")
        super().__init__("\n".join(lines))


# --- typed sections ------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CanLinkConfig:
    interface: str = "socketcan"  # python-can interface name
    channel: str = "can0"
    bitrate: int = 1_000_000


@dataclass(frozen=True, slots=True)
class UartLinkConfig:
    port: str = "/dev/ttyAMA0"  # the Pi's PL011, not the mini UART
    baud: int = 1_000_000


@dataclass(frozen=True, slots=True)
class LinkConfig:
    kind: str = "can"
    can: CanLinkConfig = field(default_factory=CanLinkConfig)
    uart: UartLinkConfig = field(default_factory=UartLinkConfig)
    command_timeout_ms: int = 20  # sent to the MCU: it zeroes torque if commands stop
    # "board": the board samples on its timer at loop.rate_hz and streams the pairs; the cycle
    # answers each one (docs/daemon.md). "host": the board only answers commands; the daemon's
    # own timer paces the loop.
    clock: str = "board"


@dataclass(frozen=True, slots=True)
class ImuMountingConfig:
    # Which signed sensor axis points forward (anterior), to the subject's right, and distally
    # (down the thigh) when the subject stands upright. A standing calibration refines it.
    forward: str = "+x"
    right: str = "+y"
    distal: str = "+z"


@dataclass(frozen=True, slots=True)
class ImuConfig:
    enabled: bool = True
    port: str = "/dev/movex-imu"
    baud: int = 921600
    rate_hz: int = 500
    mounting: ImuMountingConfig = field(default_factory=ImuMountingConfig)
    stale_ms: float = 10.0


@dataclass(frozen=True, slots=True)
class LoopConfig:
    rate_hz: int = 500
    overrun_fault_count: int = 5  # this many late cycles within twice as many are a fault
    cpu: int | None = None  # pin the process to this CPU; None: leave affinity alone
    sched_fifo_priority: int | None = 80  # None: stay SCHED_OTHER
    mlockall: bool = True
    # Wake this long before each deadline and spin up to it: exact wakes and a warm CPU, for
    # spin_us / period of one core. 0: sleep on the timer to the deadline itself.
    spin_us: int = 0

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


@dataclass(frozen=True, slots=True)
class EstimationConfig:
    # "mcu": the board's velocity (encoder counts over 2 ms on the MCU clock: immune to host and
    # link timing); "host": a low-pass filtered derivative of the positions on the Pi.
    theta_velocity_source: str = "mcu"
    theta_velocity_cutoff_hz: float = 40.0  # low-pass on the encoder finite difference (host)


@dataclass(frozen=True, slots=True)
class LimitsConfig:
    torque_limit_nm: float = 10.0
    slew_nm_per_s: float = 200.0
    loa_max: float = 0.60  # fraction (file: loa_max_percent)
    theta_min_rad: float = -0.70
    theta_max_rad: float = 2.10
    phi_min_rad: float = -1.00
    phi_max_rad: float = 2.20
    max_velocity_rad_s: float = 12.0
    stale_joint_ms: float = 10.0


@dataclass(frozen=True, slots=True)
class PlausibilityConfig:
    """Cross-checks of the sensors (movexd/plausibility.py says what each one catches)."""

    freeze_ms: float = 150.0        # a hip position repeated bit-for-bit this long ...
    motion_rad: float = 0.08        # ... while the other hip or phi moved this much: frozen
    rate_window_ms: float = 40.0    # velocity integrated over this window must match the
    rate_tolerance_rad: float = 0.03  # position change within this (+ a quarter of the change)
    imu_repeat_samples: int = 5     # this many IMU samples in a row bit-identical: frozen IMU
    psi_min_rad: float = -1.75      # pelvis angle phi - theta_r (0 at the standing
    psi_max_rad: float = 0.80       # calibration; trunk forward is negative) stays within these
    psi_rate_max_rad_s: float = 3.0  # |dphi - dtheta_r| beyond this ...
    psi_rate_samples: int = 3       # ... for this many IMU samples running: they disagree


@dataclass(frozen=True, slots=True)
class PassivityConfig:
    # The energy tank (movexd/passivity.py), both hips: the most energy, in J, the parts of the
    # command without a passivity proof (leak terms, saturation, slew, gain changes) may deliver
    # beyond what they take back. Full at arming; refilled only by energy taken out of the wearer.
    tank_capacity_j: float = 40.0
    fade_start: float = 0.5  # fraction (file: fade_start_percent): the leak share fades below
    reserve: float = 0.1  # fraction (file: reserve_percent): leak share zero at and below


@dataclass(frozen=True, slots=True)
class RampsConfig:
    loa_rate_per_s: float = 0.20  # fraction per second (file: loa_rate_percent_per_s)
    mode_crossfade_s: float = 1.0
    stop_fade_s: float = 0.25  # disarm and shutdown fade; at most 0.3 s


@dataclass(frozen=True, slots=True)
class SubjectConfig:
    body_mass_kg: float = 75.0
    loa: float = 0.0  # initial target LOA, fraction (file: loa_percent)
    mode: str = "off"  # a daemon always starts disarmed
    unworn: bool = False  # nobody wears the device: allows test torques (read at start only)


@dataclass(frozen=True, slots=True)
class ControllersConfig:
    wop: Path = Path("controllers/wop.yaml")
    phi: Path = Path("controllers/phi.yaml")


@dataclass(frozen=True, slots=True)
class ControlConfig:
    socket: Path = Path("/run/movexd/control.sock")
    group: str = "movex"


@dataclass(frozen=True, slots=True)
class TelemetryConfig:
    dir: Path = Path("/var/lib/movexd/telemetry")
    rotate_mb: float = 64.0
    buffer_records: int = 4096
    # The directory's telemetry files may take this much; the oldest go first (never the one
    # being written). None: no cap.
    max_total_mb: float | None = 4096.0


@dataclass(frozen=True, slots=True)
class LslConfig:
    """A Lab Streaming Layer outlet of the tick records (needs pylsl; off by default)."""

    enabled: bool = False
    stream_name: str = "movexd"
    markers: bool = True  # a second outlet with the operator events as string markers


@dataclass(frozen=True, slots=True)
class SyncPulseConfig:
    """A TTL sync pulse on a GPIO line (needs the gpiod binding; off by default)."""

    enabled: bool = False
    chip: str = "/dev/gpiochip0"  # the Pi's header GPIOs (BCM numbering for the line)
    line: int = 17                # BCM GPIO17 = header pin 11
    interval_s: float = 1.0       # one edge per interval: a square wave of twice that period
    active_low: bool = False


@dataclass(frozen=True, slots=True)
class CalibrationConfig:
    # Where `movexctl calibrate` keeps the standing calibration (IMU mounting, encoder zeros),
    # so that a restarted daemon uses it.
    file: Path = Path("/var/lib/movexd/calibration.json")


@dataclass(frozen=True, slots=True)
class LogConfig:
    level: str = "info"
    format: str = DEFAULT_LOG_FORMAT  # console (key=value) or json, one event a line


@dataclass(frozen=True, slots=True)
class Config:
    link: LinkConfig = field(default_factory=LinkConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    plausibility: PlausibilityConfig = field(default_factory=PlausibilityConfig)
    passivity: PassivityConfig = field(default_factory=PassivityConfig)
    ramps: RampsConfig = field(default_factory=RampsConfig)
    subject: SubjectConfig = field(default_factory=SubjectConfig)
    controllers: ControllersConfig = field(default_factory=ControllersConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    log: LogConfig = field(default_factory=LogConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    lsl: LslConfig = field(default_factory=LslConfig)
    sync_pulse: SyncPulseConfig = field(default_factory=SyncPulseConfig)
    source: Path | None = None  # the file it came from, if any


# --- validation ----------------------------------------------------------------------------

_MISSING = object()
# Longest string or path a setting may hold (PATH_MAX); a NUL would make the OS call refuse it.
MAX_TEXT = 4095


def _plain_text(raw: Any) -> bool:
    return (isinstance(raw, str) and bool(raw.strip()) and len(raw) <= MAX_TEXT
            and "\0" not in raw)


class _Reader:
    """Reads values out of nested mappings, recording every problem instead of stopping."""

    def __init__(self) -> None:
        self.errors: list[ConfigIssue] = []

    def bad(self, key: str, value: Any, allowed: str) -> None:
        self.errors.append(ConfigIssue(key, value, allowed))

    def section(self, data: Mapping[str, Any], name: str, prefix: str, known: tuple[str, ...]
                ) -> Mapping[str, Any]:
        key = f"{prefix}{name}"
        raw = data.get(name, _MISSING)
        if raw is _MISSING or raw is None:
            return {}
        if not isinstance(raw, Mapping):
            self.bad(key, raw, "a mapping of keys")
            return {}
        self.unknown(raw, key + ".", known)
        return raw

    def unknown(self, data: Mapping[str, Any], prefix: str, known: tuple[str, ...]) -> None:
        # Typos must not silently fall back to a default on a device worn by a person.
        for k in data:
            if k not in known:
                self.bad(f"{prefix}{k}", data[k], "one of the keys " + ", ".join(known))

    def number(self, data: Mapping[str, Any], name: str, prefix: str, default: float,
               lo: float, hi: float, *, integer: bool = False, unit: str = "") -> float:
        key = f"{prefix}{name}"
        raw = data.get(name, _MISSING)
        if raw is _MISSING:
            return default
        kind = "an integer" if integer else "a number"
        allowed = f"{kind} from {lo:g} to {hi:g}{(' ' + unit) if unit else ''}"
        ok_type = isinstance(raw, int) if integer else isinstance(raw, (int, float))
        if isinstance(raw, bool) or not ok_type:
            self.bad(key, raw, allowed)
            return default
        if not (math.isfinite(raw) and lo <= raw <= hi):
            self.bad(key, raw, allowed)
            return default
        return int(raw) if integer else float(raw)

    def optional_int(self, data: Mapping[str, Any], name: str, prefix: str, default: int | None,
                     lo: int, hi: int, what: str) -> int | None:
        raw = data.get(name, _MISSING)
        if raw is _MISSING:
            return default
        if raw is None:
            return None
        if isinstance(raw, bool) or not isinstance(raw, int) or not lo <= raw <= hi:
            self.bad(f"{prefix}{name}", raw, f"null ({what}) or an integer from {lo} to {hi}")
            return default
        return raw

    def boolean(self, data: Mapping[str, Any], name: str, prefix: str, default: bool) -> bool:
        raw = data.get(name, _MISSING)
        if raw is _MISSING:
            return default
        if not isinstance(raw, bool):
            self.bad(f"{prefix}{name}", raw, "true or false")
            return default
        return raw

    def string(self, data: Mapping[str, Any], name: str, prefix: str, default: str,
               choices: tuple[str, ...] | None = None) -> str:
        raw = data.get(name, _MISSING)
        if raw is _MISSING:
            return default
        if choices is not None:
            if raw not in choices:
                self.bad(f"{prefix}{name}", raw, "one of " + ", ".join(choices))
                return default
            return str(raw)
        if not _plain_text(raw):
            self.bad(f"{prefix}{name}", raw, f"a non-empty string of at most {MAX_TEXT} "
                     "characters, without NUL")
            return default
        return raw

    def choice_int(self, data: Mapping[str, Any], name: str, prefix: str, default: int,
                   choices: tuple[int, ...]) -> int:
        raw = data.get(name, _MISSING)
        if raw is _MISSING:
            return default
        if isinstance(raw, bool) or raw not in choices:
            self.bad(f"{prefix}{name}", raw, "one of " + ", ".join(str(c) for c in choices))
            return default
        return int(raw)

    def path(self, data: Mapping[str, Any], name: str, prefix: str, default: Path,
             base_dir: Path | None) -> Path:
        raw = data.get(name, _MISSING)
        if raw is _MISSING:
            p = default
        elif not _plain_text(raw):
            self.bad(f"{prefix}{name}", raw, f"a file path (a string of at most {MAX_TEXT} "
                     "characters, without NUL)")
            p = default
        else:
            try:
                p = Path(raw).expanduser()
            except RuntimeError:  # ~user that does not exist, or no home directory
                self.bad(f"{prefix}{name}", raw, "a file path whose ~ names a known home")
                p = default
        if not p.is_absolute() and base_dir is not None:
            p = Path(os.path.normpath(base_dir / p))
        return p


def _mode(r: _Reader, data: Mapping[str, Any], key: str) -> str:
    raw = data.get("mode", _MISSING)
    if raw is _MISSING or raw == "off" or raw is False:
        # YAML 1.1 reads a bare `off` as false: accept it as the mode name it was meant to be.
        return "off"
    r.bad(key, raw, "off (the daemon always starts disarmed; change mode with movexctl)")
    return "off"


def _max_total_mb(r: _Reader, d: Mapping[str, Any]) -> float | None:
    key = "telemetry.max_total_mb"
    default = TelemetryConfig().max_total_mb
    rotate = d.get("rotate_mb", TelemetryConfig().rotate_mb)
    raw = d.get("max_total_mb", _MISSING)
    if raw is _MISSING:
        return default
    if raw is None:
        return None
    lo = float(rotate) if isinstance(rotate, (int, float)) and not isinstance(rotate, bool) \
        else 1.0
    allowed = (f"null (no cap) or a number of MB from telemetry.rotate_mb ({lo:g}) to "
               "10000000")
    if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw) \
            or not lo <= raw <= 10_000_000:
        r.bad(key, raw, allowed)
        return default
    return float(raw)


def _lsl(r: _Reader, data: Mapping[str, Any]) -> LslConfig:
    d = r.section(data, "lsl", "", ("enabled", "stream_name", "markers"))
    return LslConfig(enabled=r.boolean(d, "enabled", "lsl.", False),
                     stream_name=r.string(d, "stream_name", "lsl.", "movexd"),
                     markers=r.boolean(d, "markers", "lsl.", True))


def _sync_pulse(r: _Reader, data: Mapping[str, Any]) -> SyncPulseConfig:
    d = r.section(data, "sync_pulse", "", ("enabled", "chip", "line", "interval_s",
                                           "active_low"))
    p = "sync_pulse."
    return SyncPulseConfig(
        enabled=r.boolean(d, "enabled", p, False),
        chip=r.string(d, "chip", p, "/dev/gpiochip0"),
        line=int(r.number(d, "line", p, 17, 0, 511, integer=True, unit="(line offset)")),
        interval_s=r.number(d, "interval_s", p, 1.0, 0.1, 10.0, unit="s"),
        active_low=r.boolean(d, "active_low", p, False))


def parse_config(data: Any, base_dir: Path | None = None, *, source: str = "<config>",
                 check_files: bool = False) -> Config:
    """Validate a decoded YAML document; raise ConfigError listing every problem.

    Relative controller paths resolve against ``base_dir`` (the config file's directory).
    With ``check_files`` the controller files must exist.
    """
    r = _Reader()
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(source, [ConfigIssue("<top level>", data, "a mapping of sections")])
    sections = ("link", "imu", "loop", "estimation", "limits", "plausibility", "passivity",
                "ramps", "subject", "controllers", "control", "telemetry", "log", "calibration",
                "lsl", "sync_pulse")
    r.unknown(data, "", sections)

    # link
    d = r.section(data, "link", "", ("kind", "can", "uart", "command_timeout_ms", "clock"))
    kind = r.string(d, "kind", "link.", "can", LINK_KINDS)
    dc = r.section(d, "can", "link.", ("interface", "channel", "bitrate"))
    can = CanLinkConfig(
        interface=r.string(dc, "interface", "link.can.", "socketcan", CAN_INTERFACES),
        channel=r.string(dc, "channel", "link.can.", "can0"),
        bitrate=r.choice_int(dc, "bitrate", "link.can.", 1_000_000,
                             (125_000, 250_000, 500_000, 1_000_000)),
    )
    du = r.section(d, "uart", "link.", ("port", "baud"))
    uart = UartLinkConfig(
        port=r.string(du, "port", "link.uart.", "/dev/ttyAMA0"),
        baud=int(r.number(du, "baud", "link.uart.", 1_000_000, 9600, 4_000_000, integer=True,
                          unit="baud")),
    )
    link = LinkConfig(kind=kind, can=can, uart=uart,
                      command_timeout_ms=int(r.number(d, "command_timeout_ms", "link.", 20, 5, 50,
                                                      integer=True, unit="ms")),
                      clock=r.string(d, "clock", "link.", "board", LINK_CLOCKS))

    # imu
    d = r.section(data, "imu", "", ("enabled", "port", "baud", "rate_hz", "mounting", "stale_ms"))
    dm = r.section(d, "mounting", "imu.", ("forward", "right", "distal"))
    axes = {k: r.string(dm, k, "imu.mounting.", dflt, IMU_AXES)
            for k, dflt in (("forward", "+x"), ("right", "+y"), ("distal", "+z"))}
    if len({a[1] for a in axes.values()}) == 3:
        try:
            MountingCalibration.from_axes(axes["forward"], axes["right"], axes["distal"])
        except CalibrationError:
            r.bad("imu.mounting", axes, "a right-handed set: forward x right = distal")
    else:
        r.bad("imu.mounting", axes, "three different sensor axes for forward, right, distal")
    imu = ImuConfig(
        enabled=r.boolean(d, "enabled", "imu.", True),
        port=r.string(d, "port", "imu.", "/dev/movex-imu"),
        baud=r.choice_int(d, "baud", "imu.", 921600, IMU_BAUDS),
        rate_hz=int(r.number(d, "rate_hz", "imu.", 500, 50, 500, integer=True, unit="Hz")),
        mounting=ImuMountingConfig(**axes),
        stale_ms=r.number(d, "stale_ms", "imu.", 10.0, 1.0, 100.0, unit="ms"),
    )

    # loop
    d = r.section(data, "loop", "", ("rate_hz", "overrun_fault_count", "cpu",
                                     "sched_fifo_priority", "mlockall", "spin_us"))
    loop = LoopConfig(
        rate_hz=int(r.number(d, "rate_hz", "loop.", 500, 100, 1000, integer=True, unit="Hz")),
        overrun_fault_count=int(r.number(d, "overrun_fault_count", "loop.", 5, 1, 1000,
                                         integer=True, unit="ticks")),
        cpu=r.optional_int(d, "cpu", "loop.", None, 0, 1023, "no pinning"),
        sched_fifo_priority=r.optional_int(d, "sched_fifo_priority", "loop.", 80, 1, 99,
                                           "stay SCHED_OTHER"),
        mlockall=r.boolean(d, "mlockall", "loop.", True),
        spin_us=int(r.number(d, "spin_us", "loop.", 0, 0, 400, integer=True, unit="µs")),
    )
    if link.clock == "board":
        from firmware_protocol.codec import STREAM_PERIOD_US_MAX, STREAM_PERIOD_US_MIN

        us = 1e6 / loop.rate_hz
        if us != int(us) or not STREAM_PERIOD_US_MIN <= us <= STREAM_PERIOD_US_MAX:
            r.bad("loop.rate_hz", loop.rate_hz,
                  f"with link.clock: board, a rate whose period is a whole number of µs from "
                  f"{STREAM_PERIOD_US_MIN} to {STREAM_PERIOD_US_MAX} (the board's timer), e.g. "
                  "500 or 1000 Hz; or link.clock: host")
    if loop.spin_us * 2000 >= loop.period_ns:
        r.bad("loop.spin_us", loop.spin_us, "less than half the loop period")

    d = r.section(data, "estimation", "", ("theta_velocity_source", "theta_velocity_cutoff_hz"))
    estimation = EstimationConfig(
        theta_velocity_source=r.string(d, "theta_velocity_source", "estimation.", "mcu",
                                       ("mcu", "host")),
        theta_velocity_cutoff_hz=r.number(d, "theta_velocity_cutoff_hz", "estimation.",
                                          min(40.0, loop.rate_hz / 4.0),
                                          1.0, loop.rate_hz / 4.0, unit="Hz (at most rate/4)"),
    )

    # limits
    d = r.section(data, "limits", "", ("torque_limit_nm", "slew_nm_per_s", "loa_max_percent",
                                       "theta_min_rad", "theta_max_rad", "phi_min_rad",
                                       "phi_max_rad", "max_velocity_rad_s", "stale_joint_ms"))
    lp = "limits."
    limits = LimitsConfig(
        torque_limit_nm=r.number(d, "torque_limit_nm", lp, 10.0, 0.0, ACTUATOR_TORQUE_RATING_NM,
                                 unit="N·m (the actuator's continuous rating is the ceiling)"),
        slew_nm_per_s=r.number(d, "slew_nm_per_s", lp, 200.0, 1.0, 5000.0, unit="N·m/s"),
        loa_max=r.number(d, "loa_max_percent", lp, 60.0, 0.0, LOA_HARD_MAX * 100, unit="%") / 100,
        theta_min_rad=r.number(d, "theta_min_rad", lp, -0.70, -math.pi, math.pi, unit="rad"),
        theta_max_rad=r.number(d, "theta_max_rad", lp, 2.10, -math.pi, math.pi, unit="rad"),
        phi_min_rad=r.number(d, "phi_min_rad", lp, -1.00, -math.pi, math.pi, unit="rad"),
        phi_max_rad=r.number(d, "phi_max_rad", lp, 2.20, -math.pi, math.pi, unit="rad"),
        max_velocity_rad_s=r.number(d, "max_velocity_rad_s", lp, 12.0, 0.5, 50.0, unit="rad/s"),
        stale_joint_ms=r.number(d, "stale_joint_ms", lp, 10.0, 1.0, 100.0, unit="ms"),
    )
    if limits.theta_min_rad >= limits.theta_max_rad:
        r.bad("limits.theta_min_rad", limits.theta_min_rad,
              f"less than limits.theta_max_rad ({limits.theta_max_rad:g})")
    if limits.phi_min_rad >= limits.phi_max_rad:
        r.bad("limits.phi_min_rad", limits.phi_min_rad,
              f"less than limits.phi_max_rad ({limits.phi_max_rad:g})")
    period_ms = 1e3 / loop.rate_hz
    if limits.stale_joint_ms < 2 * period_ms:
        r.bad("limits.stale_joint_ms", limits.stale_joint_ms,
              f"at least two loop periods ({2 * period_ms:g} ms at {loop.rate_hz} Hz)")

    pd = PlausibilityConfig()
    names = tuple(PlausibilityConfig.__dataclass_fields__)
    d = r.section(data, "plausibility", "", names)
    pp = "plausibility."
    plausibility = PlausibilityConfig(
        freeze_ms=r.number(d, "freeze_ms", pp, pd.freeze_ms, 20.0, 2000.0, unit="ms"),
        motion_rad=r.number(d, "motion_rad", pp, pd.motion_rad, 0.01, 1.0, unit="rad"),
        rate_window_ms=r.number(d, "rate_window_ms", pp, pd.rate_window_ms, 10.0, 500.0,
                                unit="ms"),
        rate_tolerance_rad=r.number(d, "rate_tolerance_rad", pp, pd.rate_tolerance_rad, 0.005,
                                    0.5, unit="rad"),
        imu_repeat_samples=int(r.number(d, "imu_repeat_samples", pp, pd.imu_repeat_samples, 2,
                                        100, integer=True, unit="samples")),
        psi_min_rad=r.number(d, "psi_min_rad", pp, pd.psi_min_rad, -math.pi, 0.0, unit="rad"),
        psi_max_rad=r.number(d, "psi_max_rad", pp, pd.psi_max_rad, 0.0, math.pi, unit="rad"),
        psi_rate_max_rad_s=r.number(d, "psi_rate_max_rad_s", pp, pd.psi_rate_max_rad_s, 0.5,
                                    20.0, unit="rad/s"),
        psi_rate_samples=int(r.number(d, "psi_rate_samples", pp, pd.psi_rate_samples, 1, 100,
                                      integer=True, unit="samples")),
    )
    if plausibility.rate_window_ms < 4 * 1e3 / loop.rate_hz:
        r.bad("plausibility.rate_window_ms", plausibility.rate_window_ms,
              f"at least four loop periods ({4e3 / loop.rate_hz:g} ms at {loop.rate_hz} Hz)")

    d = r.section(data, "passivity", "", ("tank_capacity_j", "fade_start_percent",
                                          "reserve_percent"))
    dflt = PassivityConfig()
    passivity = PassivityConfig(
        tank_capacity_j=r.number(d, "tank_capacity_j", "passivity.", dflt.tank_capacity_j, 0.1,
                                 1000.0, unit="J"),
        fade_start=r.number(d, "fade_start_percent", "passivity.", dflt.fade_start * 100, 1.0,
                            100.0, unit="% of the capacity") / 100,
        reserve=r.number(d, "reserve_percent", "passivity.", dflt.reserve * 100, 0.0, 99.0,
                         unit="% of the capacity") / 100,
    )
    if passivity.reserve >= passivity.fade_start:
        r.bad("passivity.reserve_percent", round(passivity.reserve * 100, 6),
              f"less than passivity.fade_start_percent ({passivity.fade_start * 100:g} %)")

    d = r.section(data, "ramps", "", ("loa_rate_percent_per_s", "mode_crossfade_s",
                                      "stop_fade_s"))
    ramps = RampsConfig(
        loa_rate_per_s=r.number(d, "loa_rate_percent_per_s", "ramps.", 20.0, 1.0, 100.0,
                                unit="%/s") / 100,
        mode_crossfade_s=r.number(d, "mode_crossfade_s", "ramps.", 1.0, 0.05, 10.0, unit="s"),
        stop_fade_s=r.number(d, "stop_fade_s", "ramps.", 0.25, 0.01, 0.3, unit="s"),
    )

    d = r.section(data, "subject", "", ("body_mass_kg", "loa_percent", "mode", "unworn"))
    subject = SubjectConfig(
        body_mass_kg=r.number(d, "body_mass_kg", "subject.", 75.0, 20.0, 150.0, unit="kg"),
        loa=r.number(d, "loa_percent", "subject.", 0.0, 0.0, 100.0, unit="%") / 100,
        mode=_mode(r, d, "subject.mode"),
        unworn=r.boolean(d, "unworn", "subject.", False),
    )
    if subject.loa > limits.loa_max + 1e-12:
        r.bad("subject.loa_percent", round(subject.loa * 100, 6),
              f"at most limits.loa_max_percent ({limits.loa_max * 100:g} %)")

    d = r.section(data, "controllers", "", ("wop", "phi"))
    controllers = ControllersConfig(
        wop=r.path(d, "wop", "controllers.", Path("controllers/wop.yaml"), base_dir),
        phi=r.path(d, "phi", "controllers.", Path("controllers/phi.yaml"), base_dir),
    )
    if check_files:
        for name in ("wop", "phi"):
            p = getattr(controllers, name)
            try:
                exists = p.is_file()
            except OSError as e:  # e.g. a name component longer than the file system allows
                r.bad(f"controllers.{name}", str(p), f"an existing controller file ({e.strerror})")
                continue
            if not exists:
                r.bad(f"controllers.{name}", str(p), "an existing controller file")

    d = r.section(data, "control", "", ("socket", "group"))
    control = ControlConfig(
        socket=r.path(d, "socket", "control.", Path("/run/movexd/control.sock"), base_dir),
        group=r.string(d, "group", "control.", "movex"),
    )

    d = r.section(data, "telemetry", "", ("dir", "rotate_mb", "buffer_records",
                                          "max_total_mb"))
    telemetry = TelemetryConfig(
        dir=r.path(d, "dir", "telemetry.", Path("/var/lib/movexd/telemetry"), base_dir),
        rotate_mb=r.number(d, "rotate_mb", "telemetry.", 64.0, 1.0, 4096.0, unit="MB"),
        buffer_records=int(r.number(d, "buffer_records", "telemetry.", 4096, 64, 1_000_000,
                                    integer=True, unit="records")),
        max_total_mb=_max_total_mb(r, d),
    )
    lsl, sync_pulse = _lsl(r, data), _sync_pulse(r, data)

    d = r.section(data, "log", "", ("level", "format"))
    log = LogConfig(level=r.string(d, "level", "log.", "info", LOG_LEVELS),
                    format=r.string(d, "format", "log.", DEFAULT_LOG_FORMAT, LOG_FORMATS))

    d = r.section(data, "calibration", "", ("file",))
    calibration = CalibrationConfig(
        file=r.path(d, "file", "calibration.", Path("/var/lib/movexd/calibration.json"), base_dir))

    if r.errors:
        raise ConfigError(source, r.errors)
    return Config(link=link, imu=imu, loop=loop, estimation=estimation, limits=limits,
                  plausibility=plausibility, passivity=passivity, ramps=ramps,
                  subject=subject, controllers=controllers, control=control,
                  telemetry=telemetry, log=log, calibration=calibration, lsl=lsl,
                  sync_pulse=sync_pulse,
                  source=Path(source) if source != "<config>" else None)


def load_config(path: str | Path, *, check_files: bool = True) -> Config:
    """Read and validate a YAML configuration file. Raises ConfigError (with all problems).

    The file is bounded before it is parsed (size, nesting, alias expansion: safeio.CONFIG_YAML).
    """
    p = Path(path)
    try:
        data = load_yaml(p, CONFIG_YAML)
    except FileRefused as e:
        raise ConfigError(str(p), [ConfigIssue(f"<{e.rule}>", e.got, e.allowed,
                                               said=e.got)]) from None
    return parse_config(data, p.resolve().parent, source=str(p), check_files=check_files)


def config_under_root(cfg: Config, root: str | Path) -> Config:
    """``cfg`` with each absolute path moved inside ``root`` (a staged install, e.g. DESTDIR).

    ``/etc/movexd/controllers/wop.yaml`` becomes ``ROOT/etc/movexd/controllers/wop.yaml``.
    Paths already inside ``root`` (relative ones, resolved against the directory of a config
    file that lies in the stage) stay as they are.
    """
    base = Path(root).resolve()

    def inside(p: Path) -> Path:
        if not p.is_absolute() or p.is_relative_to(base):
            return p
        return base / p.relative_to(p.anchor)

    return replace(
        cfg,
        controllers=replace(cfg.controllers, wop=inside(cfg.controllers.wop),
                            phi=inside(cfg.controllers.phi)),
        control=replace(cfg.control, socket=inside(cfg.control.socket)),
        telemetry=replace(cfg.telemetry, dir=inside(cfg.telemetry.dir)),
        calibration=replace(cfg.calibration, file=inside(cfg.calibration.file)))


def _dir_issue(key: str, directory: Path) -> ConfigIssue | None:
    """A directory the daemon creates at start: wrong only if something else is in the way."""
    p = directory
    while not p.exists():
        if p.parent == p:
            return None
        p = p.parent
    if p.is_dir():
        return None
    what = "the path" if p == directory else f"{p} (on the way to it)"
    return ConfigIssue(key, str(directory), f"a directory the daemon can create; {what} is "
                                            "a file")


def deployment_issues(cfg: Config) -> tuple[list[ConfigIssue], list[str]]:
    """What the files a valid configuration names would make the daemon refuse or ignore.

    Returns (problems, notes): the controller files (present, valid, of the right mode), the
    calibration file (valid if present), and the telemetry and socket directories (nothing
    that is not a directory in their way). Notes say what the daemon will create itself.
    """
    from .calibration import Calibration
    from .controller import ControllerFileError, load_controller

    issues: list[ConfigIssue] = []
    notes: list[str] = []
    for name in ("wop", "phi"):
        key, path = f"controllers.{name}", getattr(cfg.controllers, name)
        if not path.is_file():
            issues.append(ConfigIssue(key, str(path), "an existing controller file"))
            continue
        try:
            spec = load_controller(path)
        except ControllerFileError as e:
            issues.append(ConfigIssue(key, str(path),
                                      f"a valid controller file (its {e.key}: {e.problem})"))
            continue
        if spec.mode != name:
            issues.append(ConfigIssue(key, str(path), f"a {name} controller file (this one is "
                                                      f"a {spec.mode} controller)"))
    cal = cfg.calibration.file
    if os.path.lexists(cal):
        from .safeio import CALIBRATION_JSON, load_json

        m = cfg.imu.mounting
        try:
            Calibration.from_json(load_json(cal, CALIBRATION_JSON),
                                  MountingCalibration.from_axes(m.forward, m.right, m.distal))
        except (FileRefused, CalibrationError) as e:
            issues.append(ConfigIssue("calibration.file", str(cal),
                                      "a calibration written by `movexctl calibrate`, or no "
                                      f"file (the daemon would ignore this one: {clip(str(e))})"))
    else:
        notes.append(f"no calibration file yet ({cal}): `movexctl calibrate` writes it")
    for key, directory in (("telemetry.dir", cfg.telemetry.dir),
                           ("control.socket", cfg.control.socket.parent)):
        issue = _dir_issue(key, directory)
        if issue is not None:
            issues.append(issue)
        elif not directory.is_dir():
            notes.append(f"{key}: {directory} does not exist yet; created at start")
    return issues, notes


def check_config_main(path: str | Path, *, root: str | Path | None = None,
                      out: Callable[[str], None] | None = None,
                      err: Callable[[str], None] | None = None) -> int:
    """``movexd check-config [--root DIR] PATH``: 0 and "OK" only if every check passes.

    Every check runs before anything is printed: the file itself, then the files and
    directories it names (:func:`deployment_issues`), inside ``root`` if given. Problems go to
    ``err`` all at once and the result is 1; "OK" goes to ``out`` only with 0.
    """
    out = out or (lambda s: print(s, file=sys.stdout))
    err = err or (lambda s: print(s, file=sys.stderr))
    try:
        # Under a root the named files are looked for only once the paths are moved inside it.
        cfg = load_config(path, check_files=root is None)
    except ConfigError as e:
        err(str(e))
        return 1
    if root is not None:
        if not Path(root).is_dir():
            err(f"{path}: --root {root} is not a directory")
            return 1
        cfg = config_under_root(cfg, root)
    issues, notes = deployment_issues(cfg)
    if issues:
        err(str(ConfigError(str(path), issues)))
        return 1
    lim = cfg.limits
    out(f"{path}: OK (link {cfg.link.kind}, loop {cfg.loop.rate_hz} Hz, torque limit "
        f"{lim.torque_limit_nm:g} N·m, LOA max {lim.loa_max * 100:g} %, "
        f"IMU {'on' if cfg.imu.enabled else 'off'}, controllers "
        f"{cfg.controllers.wop.name} and {cfg.controllers.phi.name})"
        + "".join(f"\n  note: {n}" for n in notes))
    return 0
