"""``movex-sim``: the hardware simulators as processes.

    movex-sim stm32 --uart pty        simulated motor board (firmware_protocol.sim.stm32_runner)
    movex-sim imu ...                 simulated IMU (movexd.imu.sim)

Subcommands are imported only when used, so one simulator's dependencies never break another.
"""

from __future__ import annotations

import argparse
import sys

from .programs import add_version, version_text

USAGE = "usage: movex-sim {stm32,imu} [options]   (movex-sim SUBCOMMAND --help for details)"


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(USAGE)
        return 0 if args else 2
    if args[0] == "--version":
        print(version_text("movex-sim"))
        return 0
    cmd, rest = args[0], args[1:]
    if cmd == "stm32":
        from firmware_protocol.sim.stm32_runner import main as stm32_main

        return stm32_main(rest)
    if cmd == "imu":
        try:
            from movexd.imu.sim import main as imu_main
        except ImportError as e:
            print(f"movex-sim imu: the IMU simulator (movexd.imu.sim) is not available: {e}",
                  file=sys.stderr)
            return 1
        return int(imu_main(rest) or 0)
    print(f"movex-sim: unknown simulator {cmd!r}; choose stm32 or imu\n{USAGE}", file=sys.stderr)
    return 2


def completion_parser() -> argparse.ArgumentParser:
    """movex-sim as one parser (the simulators' own parsers as subcommands), for completion."""
    from firmware_protocol.sim.stm32_runner import _build_parser as stm32_parser
    from movexd.imu.sim import build_arg_parser as imu_parser

    p = argparse.ArgumentParser(prog="movex-sim", description="the hardware simulators")
    add_version(p)
    sub = p.add_subparsers(dest="command")
    sub.add_parser("stm32", parents=[stm32_parser()], add_help=False,
                   help="the simulated STM32 motor board")
    sub.add_parser("imu", parents=[imu_parser()], add_help=False,
                   help="the simulated thigh IMU (MIP over a serial port)")
    return p


if __name__ == "__main__":
    sys.exit(main())
