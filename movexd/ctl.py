"""movexctl: operate a running movexd through its control socket.

Exit codes: 0 done; 1 other error (internal daemon error); 2 usage (bad arguments);
3 refused by the daemon, with its reason (or a mode change that did not take effect);
4 daemon unreachable (not running, not a socket, or no permission).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any, TextIO

from movexd.control.client import (
    MAX_TIMEOUT_S,
    ControlClient,
    ControlError,
    Unreachable,
    check_socket_path,
    check_timeout,
    default_socket,
)
from movexd.control.schema import (
    JOINTS,
    LOA_MAX_PERCENT,
    LOA_MIN_PERCENT,
    MASS_MAX_KG,
    MASS_MIN_KG,
    MODES,
    TEST_TORQUE_MAX_NM,
    TEST_TORQUE_MAX_S,
    SchemaError,
    validate_args,
)
from movexd.programs import add_version
from movexd.views import render_faults, render_monitor, render_status

__all__ = ["main", "build_parser", "EXIT_OK", "EXIT_ERROR", "EXIT_USAGE", "EXIT_REFUSED",
           "EXIT_UNREACHABLE"]

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_REFUSED, EXIT_UNREACHABLE = 0, 1, 2, 3, 4

# Daemon error codes that are the caller's fault (usage) vs the daemon's decision.
_USAGE_CODES = {"invalid_argument", "unknown_op", "bad_request", "too_large"}
_UNREACHABLE_CODES = {"permission_denied", "busy"}
# Refresh periods of --watch and monitor: fast enough to follow, slow enough for the daemon.
INTERVAL_MIN_S, INTERVAL_MAX_S = 0.05, 3600.0
COUNT_MAX = 10**9
WIDTH_MIN, WIDTH_MAX = 10, 1000
SHELLS = ("bash", "zsh")
# What each command leaves the daemon in when it takes effect.
_EXPECTED_MODE: dict[str, Callable[[argparse.Namespace], str]] = {
    "mode": lambda a: a.mode, "disarm": lambda a: "off"}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"movexctl: error: {message}\n")


def _number(kind: str, lo: float, hi: float, unit: str, *, strip: str = "",
            lo_open: bool = False, nonzero: bool = False) -> Callable[[str], float]:
    """An argparse type: a finite number in [lo, hi] (or (lo, hi] with ``lo_open``)."""
    allowed = (f"more than {lo:g} and up to {hi:g} {unit}" if lo_open
               else f"{lo:g}..{hi:g} {unit}") + (", not 0" if nonzero else "")

    def parse(text: str) -> float:
        try:
            value = float(text.rstrip(strip) if strip else text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{kind} must be a number {'' if lo_open else 'in '}{allowed}, got {text!r}"
            ) from None
        if not math.isfinite(value) or not lo <= value <= hi or (lo_open and value == lo) \
                or (nonzero and value == 0):
            raise argparse.ArgumentTypeError(f"{kind} {text} is out of range: allowed {allowed}")
        return value
    return parse


def _integer(kind: str, lo: int, hi: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{kind} must be a whole number from {lo} to {hi}, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(
                f"{kind} {text} is out of range: allowed {lo}..{hi}")
        return value
    return parse


def _socket_path(text: str) -> str:
    try:
        return check_socket_path(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--socket: {exc}") from None


def _timeout(text: str) -> float:
    value = _number("timeout", 0.0, MAX_TIMEOUT_S, "s", lo_open=True)(text)
    return check_timeout(value)


def _interval(default: float) -> dict[str, Any]:
    return {"type": _number("interval", INTERVAL_MIN_S, INTERVAL_MAX_S, "s"),
            "default": default, "metavar": "S"}


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="movexctl", description="Operate the movexd hip-exoskeleton daemon.",
                epilog="exit codes: 0 done, 2 usage, 3 refused by the daemon (or a mode that "
                       "did not take effect), 4 daemon unreachable. Socket: --socket, else "
                       "$MOVEXD_SOCKET, else /run/movexd/control.sock.")
    p.add_argument("--socket", metavar="PATH", default=None, type=_socket_path,
                   help="control socket (default: $MOVEXD_SOCKET or /run/movexd/control.sock)")
    p.add_argument("--timeout", type=_timeout, default=5.0, metavar="S",
                   help=f"seconds to wait for the daemon (default 5, at most {MAX_TIMEOUT_S:g})")
    add_version(p)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    def command(name: str, help: str) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, help=help)
        sp.add_argument("--json", action="store_true",
                        help="print the daemon's answer as JSON (one object a line)")
        return sp

    s = command("status", "show mode, LOA, sensors, torques, faults, telemetry")
    s.add_argument("--watch", action="store_true", help="refresh until interrupted")
    s.add_argument("--interval", **_interval(0.5),
                   help=f"refresh period for --watch (default 0.5 s, {INTERVAL_MIN_S:g}.."
                        f"{INTERVAL_MAX_S:g})")
    s.add_argument("--count", type=_integer("count", 1, COUNT_MAX), default=None,
                   metavar="N", help="with --watch: stop after N refreshes")

    m = command("mode", "set the mode: " + ", ".join(MODES))
    m.add_argument("mode", choices=MODES, metavar="MODE", help="one of: " + ", ".join(MODES))

    la = command("loa", "set the level of assistance in percent (e.g. 35)")
    la.add_argument("percent", metavar="PERCENT", help="0..100; the daemon enforces its "
                    "configured maximum",
                    type=_number("LOA", LOA_MIN_PERCENT, LOA_MAX_PERCENT, "%", strip="%"))

    ma = command("mass", "set the wearer's body mass in kg")
    ma.add_argument("kg", type=_number("mass", MASS_MIN_KG, MASS_MAX_KG, "kg"), metavar="KG",
                    help=f"{MASS_MIN_KG:g}..{MASS_MAX_KG:g}")

    command("arm", "arm the actuators (from off to zero torque)")
    command("disarm", "fade torque to zero and disarm")
    command("clear", "clear latched faults (returns to off)")
    command("faults", "list active and earlier faults")
    command("calibrate", "standing calibration: the wearer must stand still")

    mk = command("mark", "add a trial label to the operator record (telemetry and log)")
    mk.add_argument("text", nargs="+", metavar="TEXT", help="the label (words are joined)")
    sj = command("subject", "record who wears the device (and set the body mass with --mass)")
    sj.add_argument("id", metavar="ID", help="the subject's study id, e.g. S07")
    sj.add_argument("--mass", type=_number("mass", MASS_MIN_KG, MASS_MAX_KG, "kg"),
                    default=None, metavar="KG", help=f"body mass, {MASS_MIN_KG:g}.."
                                                    f"{MASS_MAX_KG:g} kg (only while not "
                                                    "assisting)")
    command("reload", "read the controller files again and cross-fade to them (refused, "
                      "with the reason, if they are invalid)")

    tt = command("test-torque", "nobody wearing it: a small, short torque on one hip, to check "
                                "direction and side")
    tt.add_argument("joint", choices=JOINTS, metavar="JOINT", help="left or right")
    tt.add_argument("torque_nm", metavar="NM", help=f"N·m, flexion positive; nonzero, at most "
                    f"{TEST_TORQUE_MAX_NM:g} either way",
                    type=_number("torque", -TEST_TORQUE_MAX_NM, TEST_TORQUE_MAX_NM, "N·m",
                                 nonzero=True))
    tt.add_argument("--seconds", type=_number("seconds", 0.0, TEST_TORQUE_MAX_S, "s",
                                              lo_open=True),
                    default=0.5, metavar="S",
                    help=f"how long (default 0.5 s, at most {TEST_TORQUE_MAX_S:g} s)")

    mon = command("monitor", "live view of θ, φ and τ traces")
    mon.add_argument("--interval", **_interval(0.25),
                     help="refresh period (default 0.25 s)")
    mon.add_argument("--count", type=_integer("count", 1, COUNT_MAX), default=None,
                     metavar="N", help="stop after N refreshes (non-interactive use)")
    mon.add_argument("--once", action="store_true", help="draw one frame and exit")
    mon.add_argument("--width", type=_integer("width", WIDTH_MIN, WIDTH_MAX), default=None,
                     metavar="N", help=f"trace width in characters ({WIDTH_MIN}..{WIDTH_MAX})")

    comp = sub.add_parser("completion", help="print the bash or zsh completion script for "
                                             "every movexd command")
    comp.add_argument("shell", choices=SHELLS, nargs="?", default="bash")
    return p


# -- commands ---------------------------------------------------------------------------

def _json_line(value: Any) -> str:
    return json.dumps(value, sort_keys=True, default=str) + "\n"


class ModeNotTaken(Exception):
    """The daemon accepted a mode request but reports another mode."""


def _call_args(args: argparse.Namespace) -> dict[str, Any]:
    cmd = args.command
    if cmd == "mode":
        return {"mode": args.mode}
    if cmd == "loa":
        return {"percent": args.percent}
    if cmd == "mass":
        return {"kg": args.kg}
    if cmd == "test-torque":
        return {"joint": args.joint, "torque_nm": args.torque_nm, "seconds": args.seconds}
    if cmd == "mark":
        return {"text": " ".join(args.text)}
    if cmd == "subject":
        return {"id": args.id, **({} if args.mass is None else {"mass_kg": args.mass})}
    return {}


def _run(args: argparse.Namespace, out: TextIO) -> int:
    cmd = args.command
    if cmd == "completion":
        from movexd.completion import bash_script, zsh_script

        out.write(bash_script() if args.shell == "bash" else zsh_script())
        return EXIT_OK
    client = ControlClient(args.socket or default_socket(), timeout_s=args.timeout)
    try:
        if cmd == "status":
            return _status(client, args, out)
        if cmd == "monitor":
            return _monitor(client, args, out)
        op = cmd.replace("-", "_")
        call_args = _call_args(args)
        validate_args(op, call_args)  # mirrors the server; a mismatch is our bug
        result = client.call(op, **call_args)
        expect = _EXPECTED_MODE.get(cmd)
        if expect is not None and "mode" in result and result["mode"] != expect(args):
            msg = result.get("message")
            said = f" ({msg})" if msg and msg != f"mode {result['mode']}" else ""
            raise ModeNotTaken(f"mode {expect(args)} did not take effect: the daemon is in mode "
                               f"{result['mode']}{said}")
        if args.json:
            out.write(_json_line(result))
        elif cmd == "faults":
            out.write(render_faults(result) + "\n")
        else:
            msg = result.get("message") if isinstance(result, dict) else None
            out.write((msg or f"{cmd}: ok") + "\n")
        return EXIT_OK
    finally:
        client.close()


def _status(client: ControlClient, args: argparse.Namespace, out: TextIO) -> int:
    n = 0
    while True:
        status = client.call("status")
        if args.json:
            out.write(_json_line(status))
        else:
            if args.watch and out.isatty():
                out.write("\x1b[H\x1b[2J")
            out.write(render_status(status) + "\n")
            if args.watch:
                out.write("\n")
        out.flush()
        n += 1
        if not args.watch or (args.count is not None and n >= args.count):
            return EXIT_OK
        time.sleep(args.interval)


def _monitor(client: ControlClient, args: argparse.Namespace, out: TextIO) -> int:
    width = args.width or max(20, min(200, shutil.get_terminal_size((100, 24)).columns - 40))
    count = 1 if args.once else args.count
    ansi = out.isatty() and not args.json
    n = 0
    try:
        while True:
            data = client.call("telemetry", max=width * 4)
            status = client.call("status")
            if args.json:
                out.write(_json_line({"status": status, "telemetry": data}))
            else:
                frame = render_monitor(data, status, width)
                out.write(("\x1b[H\x1b[2J" if ansi else "") + frame + "\n")
                if not ansi:
                    out.write("\n")
            out.flush()
            n += 1
            if count is not None and n >= count:
                return EXIT_OK
            time.sleep(args.interval)
    except KeyboardInterrupt:
        return EXIT_OK


def main(argv: Sequence[str] | None = None, *, out: TextIO | None = None,
         err: TextIO | None = None) -> int:
    out = out or sys.stdout
    err = err or sys.stderr
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help/--version (0) or usage (2)
        return int(exc.code or 0)
    if args.socket is None:
        try:
            check_socket_path(default_socket())
        except ValueError as exc:
            err.write(f"movexctl: error: MOVEXD_SOCKET: {exc}\n")
            return EXIT_USAGE
    try:
        return _run(args, out)
    except KeyboardInterrupt:
        return EXIT_OK
    except BrokenPipeError:  # `movexctl status --watch | head`
        return EXIT_OK
    except SchemaError as exc:
        err.write(f"movexctl: error: {exc.message}\n")
        return EXIT_USAGE
    except ModeNotTaken as exc:
        err.write(f"movexctl: refused by movexd: {exc}\n")
        return EXIT_REFUSED
    except Unreachable as exc:
        err.write(f"movexctl: {exc}\n  hint: {exc.hint}\n")
        return EXIT_UNREACHABLE
    except ControlError as exc:
        if exc.code == "refused":
            err.write(f"movexctl: refused by movexd: {exc.message}\n")
            return EXIT_REFUSED
        if exc.code in _UNREACHABLE_CODES:
            sock = args.socket or default_socket()
            err.write(f"movexctl: movexd at {sock} did not accept the connection: {exc.message}\n"
                      "  hint: you must be root or in the daemon's group "
                      "(sudo usermod -aG movex $USER, then log in again)\n"
                      if exc.code == "permission_denied" else
                      f"movexctl: movexd at {sock} is busy: {exc.message}\n")
            return EXIT_UNREACHABLE
        if exc.code in _USAGE_CODES:
            err.write(f"movexctl: the daemon rejected the request: {exc.message}\n")
            return EXIT_USAGE
        err.write(f"movexctl: daemon error ({exc.code}): {exc.message}\n")
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
