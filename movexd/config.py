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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .imu.attitude import CalibrationError, MountingCalibration

# The Movex actuator's continuous torque rating (N·m). A hard ceiling: configuration may only go
# lower. The STM32 enforces its own compiled ceiling too; this is the Pi's copy.
ACTUATOR_TORQUE_RATING_NM = 12.8
# LOA can never exceed 100 % of the controller's output, whatever loa_max_percent says.
LOA_HARD_MAX = 1.0

DEFAULT_CONFIG_PATH = Path("/etc/movexd/movexd.yaml")
MODES = ("off", "zero", "wop", "phi")
LOG_LEVELS = ("debug", "info", "warning", "error")
LINK_KINDS = ("can", "uart")
CAN_INTERFACES = ("socketcan", "virtual", "slcan")
IMU_AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
IMU_BAUDS = (9600, 19200, 115200, 230400, 460800, 921600)


@dataclass(frozen=True, slots=True)
class ConfigIssue:
    key: str  # dotted key path, e.g. "limits.torque_limit_nm"
    value: Any
    allowed: str

    def __str__(self) -> str:
        return f"{self.key}: got {self.value!r}; allowed: {self.allowed}"


class ConfigError(Exception):
    """All problems found in one configuration, each naming key, value and what is allowed."""

    def __init__(self, source: str, errors: list[ConfigIssue]) -> None:
        self.source = source
        self.errors = list(errors)
        lines = [f"{source}: {len(self.errors)} configuration error(s):"]
        lines += [f"  - {e}" for e in self.errors]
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
    overrun_fault_count: int = 5  # this many consecutive overrun ticks are a fault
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


@dataclass(frozen=True, slots=True)
class CalibrationConfig:
    # Where `movexctl calibrate` keeps the standing calibration (IMU mounting, encoder zeros),
    # so that a restarted daemon uses it.
    file: Path = Path("/var/lib/movexd/calibration.json")


@dataclass(frozen=True, slots=True)
class LogConfig:
    level: str = "info"


@dataclass(frozen=True, slots=True)
class Config:
    link: LinkConfig = field(default_factory=LinkConfig)
    imu: ImuConfig = field(default_factory=ImuConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    passivity: PassivityConfig = field(default_factory=PassivityConfig)
    ramps: RampsConfig = field(default_factory=RampsConfig)
    subject: SubjectConfig = field(default_factory=SubjectConfig)
    controllers: ControllersConfig = field(default_factory=ControllersConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    telemetry: TelemetryConfig = field(default_factory=TelemetryConfig)
    log: LogConfig = field(default_factory=LogConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    source: Path | None = None  # the file it came from, if any


# --- validation ----------------------------------------------------------------------------

_MISSING = object()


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
        if not isinstance(raw, str) or not raw.strip():
            self.bad(f"{prefix}{name}", raw, "a non-empty string")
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
        elif not isinstance(raw, str) or not raw.strip():
            self.bad(f"{prefix}{name}", raw, "a file path (string)")
            p = default
        else:
            p = Path(raw).expanduser()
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
    sections = ("link", "imu", "loop", "estimation", "limits", "passivity", "ramps", "subject",
                "controllers", "control", "telemetry", "log", "calibration")
    r.unknown(data, "", sections)

    # link
    d = r.section(data, "link", "", ("kind", "can", "uart", "command_timeout_ms"))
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
                                                      integer=True, unit="ms")))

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

    d = r.section(data, "subject", "", ("body_mass_kg", "loa_percent", "mode"))
    subject = SubjectConfig(
        body_mass_kg=r.number(d, "body_mass_kg", "subject.", 75.0, 20.0, 150.0, unit="kg"),
        loa=r.number(d, "loa_percent", "subject.", 0.0, 0.0, 100.0, unit="%") / 100,
        mode=_mode(r, d, "subject.mode"),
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
            if not p.is_file():
                r.bad(f"controllers.{name}", str(p), "an existing controller file")

    d = r.section(data, "control", "", ("socket", "group"))
    control = ControlConfig(
        socket=r.path(d, "socket", "control.", Path("/run/movexd/control.sock"), base_dir),
        group=r.string(d, "group", "control.", "movex"),
    )

    d = r.section(data, "telemetry", "", ("dir", "rotate_mb", "buffer_records"))
    telemetry = TelemetryConfig(
        dir=r.path(d, "dir", "telemetry.", Path("/var/lib/movexd/telemetry"), base_dir),
        rotate_mb=r.number(d, "rotate_mb", "telemetry.", 64.0, 1.0, 4096.0, unit="MB"),
        buffer_records=int(r.number(d, "buffer_records", "telemetry.", 4096, 64, 1_000_000,
                                    integer=True, unit="records")),
    )

    d = r.section(data, "log", "", ("level",))
    log = LogConfig(level=r.string(d, "level", "log.", "info", LOG_LEVELS))

    d = r.section(data, "calibration", "", ("file",))
    calibration = CalibrationConfig(
        file=r.path(d, "file", "calibration.", Path("/var/lib/movexd/calibration.json"), base_dir))

    if r.errors:
        raise ConfigError(source, r.errors)
    return Config(link=link, imu=imu, loop=loop, estimation=estimation, limits=limits,
                  passivity=passivity, ramps=ramps, subject=subject, controllers=controllers,
                  control=control,
                  telemetry=telemetry, log=log, calibration=calibration,
                  source=Path(source) if source != "<config>" else None)


def load_config(path: str | Path, *, check_files: bool = True) -> Config:
    """Read and validate a YAML configuration file. Raises ConfigError (with all problems)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise ConfigError(str(p), [ConfigIssue("<file>", str(p),
                                               f"a readable file ({e.strerror})")]) from e
    except UnicodeDecodeError as e:
        raise ConfigError(str(p), [ConfigIssue("<file>", f"byte {e.start}",
                                               "UTF-8 text (this is not)")]) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "somewhere"
        raise ConfigError(str(p), [ConfigIssue("<yaml>", where,
                                               f"valid YAML ({getattr(e, 'problem', e)})")]) from e
    return parse_config(data, p.resolve().parent, source=str(p), check_files=check_files)


def check_config_main(path: str | Path, *, out: Callable[[str], None] | None = None,
                      err: Callable[[str], None] | None = None) -> int:
    """``movexd check-config PATH``: print every problem; 0 if valid, 1 if not."""
    out = out or (lambda s: print(s, file=sys.stdout))
    err = err or (lambda s: print(s, file=sys.stderr))
    try:
        cfg = load_config(path, check_files=True)
    except ConfigError as e:
        err(str(e))
        return 1
    lim = cfg.limits
    out(f"{path}: OK (link {cfg.link.kind}, loop {cfg.loop.rate_hz} Hz, torque limit "
        f"{lim.torque_limit_nm:g} N·m, LOA max {lim.loa_max * 100:g} %, "
        f"IMU {'on' if cfg.imu.enabled else 'off'})")
    return 0
