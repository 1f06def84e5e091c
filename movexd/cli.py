"""`movexd`: start the control daemon (on hardware, or on the simulators with --sim)."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import math
import sys
from pathlib import Path
from typing import Any

from .config import (
    DEFAULT_CONFIG_PATH,
    DEFAULT_LOG_FORMAT,
    LOG_FORMATS,
    MODES,
    Config,
    ConfigError,
    check_config_main,
    load_config,
)
from .logging import configure as configure_logging
from .logging import mark_uncaught_errors, print_error
from .programs import add_version
from .signals import StopRequested, install_startup_handlers

EXIT_CONFIG = 2
EXIT_STARTUP = 3

_REPO_CONFIG = Path(__file__).resolve().parent.parent / "config"


def default_sim_config() -> Path:
    for p in (_REPO_CONFIG / "sim.yaml", Path("/etc/movexd/sim.yaml")):
        if p.is_file():
            return p
    return _REPO_CONFIG / "sim.yaml"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="movexd",
        description="Movex hip exoskeleton control daemon. `movexd check-config PATH` "
                    "validates a configuration without starting.")
    p.add_argument("--config", type=Path, default=None,
                   help=f"configuration file (default {DEFAULT_CONFIG_PATH}; with --sim the "
                        "shipped config/sim.yaml)")
    p.add_argument("--sim", action="store_true",
                   help="run against the simulated STM32 (virtual CAN, in-process) and the "
                        "simulated IMU, sharing one gait; no hardware")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (fade out, disarm, exit 0)")
    p.add_argument("--socket", type=Path, default=None,
                   help="control socket path (overrides control.socket)")
    p.add_argument("--telemetry-dir", type=Path, default=None,
                   help="telemetry directory (overrides telemetry.dir)")
    p.add_argument("--no-telemetry", action="store_true", help="record no telemetry")
    p.add_argument("--status-interval", type=float, default=None, metavar="S",
                   help="print a status line every S seconds (default 1 with --sim, else off)")
    p.add_argument("--sim-mode", choices=MODES, default="off",
                   help="with --sim: arm and enter this mode once up (the demo uses phi)")
    p.add_argument("--sim-drift-ppm", type=float, default=0.0, metavar="PPM",
                   help="with --sim: the simulated board's clock runs this much fast (negative:"
                        " slow) against the host's, -1000..1000 (default 0)")
    p.add_argument("--sim-still", action="store_true",
                   help="with --sim: the simulated subject stands still and upright (for "
                        "`movexctl calibrate`); default: walking")
    p.add_argument("--sim-inject", action="append", default=[], metavar="KIND[=ARG]@S",
                   help="with --sim: inject a simulator fault S seconds after start "
                        "(STM32 kinds as in `movex-sim stm32 --help`; imu-stop, imu-resume, "
                        "imu-nan, imu-invalid, imu-corrupt; stall=MS blocks the tick thread MS ms)")
    p.add_argument("--log-format", choices=LOG_FORMATS, default=None,
                   help="console (key=value) or json lines (overrides log.format; default "
                        f"{DEFAULT_LOG_FORMAT})")
    p.add_argument("--bench-json", type=Path, default=None,
                   help=argparse.SUPPRESS)  # per-tick timings for `make bench`
    add_version(p)
    return p


def completion_parser() -> argparse.ArgumentParser:
    """The daemon's options plus ``check-config`` as a subcommand, for shell completion."""
    p = build_parser()
    sub = p.add_subparsers(dest="command")
    add_check_config_args(sub.add_parser("check-config",
                                         help="validate a configuration and the files it names"))
    return p


def add_check_config_args(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    p.add_argument("--root", type=Path, default=None, metavar="DIR",
                   help="resolve the configuration's absolute paths inside DIR (a staged "
                        "install, e.g. the DESTDIR of make install)")
    p.add_argument("path", type=Path, metavar="FILE", help="the configuration file")
    return p


def build_check_config_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="movexd check-config",
        description="Validate a configuration and the files it names (controllers, "
                    "calibration, directories). Exit 0 and print OK only if all of it is "
                    "valid; exit 1 with every problem listed if not.")
    add_version(p, "movexd")
    return add_check_config_args(p)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "check-config":
        a = build_check_config_parser().parse_args(argv[1:])
        return check_config_main(a.path, root=a.root)
    args = build_parser().parse_args(argv)
    mark_uncaught_errors()
    if not (math.isfinite(args.sim_drift_ppm) and -1000 <= args.sim_drift_ppm <= 1000):
        print_error(f"movexd: --sim-drift-ppm {args.sim_drift_ppm}: allowed -1000 to 1000")
        return EXIT_CONFIG
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        print_error(f"movexd: --duration must be a positive number of seconds, got "
                    f"{args.duration}")
        return EXIT_CONFIG
    cfg_path = args.config or (default_sim_config() if args.sim else DEFAULT_CONFIG_PATH)
    try:
        cfg = load_config(cfg_path)
    except ConfigError as e:
        print_error(f"movexd: {e}")
        return EXIT_CONFIG
    cfg = _override(cfg, args)
    configure_logging(cfg.log.level, fmt=cfg.log.format)
    from .runtime import Runtime, StartupError

    # from here on no signal ends the process without the teardown (movexd/signals.py)
    install_startup_handlers()
    try:
        rt = Runtime.build(cfg, args)
    except StartupError as e:
        print_error(f"movexd: {e}")
        return e.exit_code
    except StopRequested as e:
        print_error(f"movexd: {e}", priority=5)  # notice: a requested stop, not an error
        return 0
    try:
        return asyncio.run(rt.serve())
    except StopRequested as e:  # arrived before the loop's own handlers were in place
        rt._teardown()
        print_error(f"movexd: {e}", priority=5)
        return 0


def _override(cfg: Config, args: argparse.Namespace) -> Config:
    control, telemetry, log = cfg.control, cfg.telemetry, cfg.log
    if args.log_format is not None:
        log = dataclasses.replace(log, format=args.log_format)
    if args.socket is not None:
        control = dataclasses.replace(control, socket=args.socket)
    if args.telemetry_dir is not None:
        telemetry = dataclasses.replace(telemetry, dir=args.telemetry_dir)
    return dataclasses.replace(cfg, control=control, telemetry=telemetry, log=log)


def write_bench(path: Path, rec: Any, period_ns: int, extra: dict[str, Any]) -> None:
    n = rec.n
    out = {"period_ns": period_ns, "n": n,
           "ref_ns": list(rec.ref[:n]), "wake_ns": list(rec.wake[:n]),
           "cost_ns": list(rec.cost[:n]), "latency_ns": list(rec.latency[:n]),
           "process_cpu": [list(x) for x in rec.cpu], **extra}
    path.write_text(json.dumps(out))


if __name__ == "__main__":
    raise SystemExit(main())
