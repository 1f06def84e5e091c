"""movexctl: operate a running movexd through its control socket.

Exit codes: 0 done; 1 other error (internal daemon error); 2 usage (bad arguments);
3 refused by the daemon, with its reason; 4 daemon unreachable (not running, or no permission).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from collections.abc import Sequence
from typing import Any, TextIO

from movexd.control.client import ControlClient, ControlError, Unreachable, default_socket
from movexd.control.schema import (
    LOA_MAX_PERCENT,
    LOA_MIN_PERCENT,
    MASS_MAX_KG,
    MASS_MIN_KG,
    MODES,
    SchemaError,
    validate_args,
)

__all__ = ["main", "EXIT_OK", "EXIT_ERROR", "EXIT_USAGE", "EXIT_REFUSED", "EXIT_UNREACHABLE"]

EXIT_OK, EXIT_ERROR, EXIT_USAGE, EXIT_REFUSED, EXIT_UNREACHABLE = 0, 1, 2, 3, 4

# Daemon error codes that are the caller's fault (usage) vs the daemon's decision.
_USAGE_CODES = {"invalid_argument", "unknown_op", "bad_request", "too_large"}
_UNREACHABLE_CODES = {"permission_denied", "busy"}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"movexctl: error: {message}\n")


def _number(kind: str, lo: float, hi: float, unit: str):
    def parse(text: str) -> float:
        try:
            value = float(text.rstrip("%") if kind == "LOA" else text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{kind} must be a number in {lo:g}..{hi:g} {unit}, got {text!r}") from None
        if not math.isfinite(value) or not lo <= value <= hi:
            raise argparse.ArgumentTypeError(
                f"{kind} {text} is out of range: allowed {lo:g}..{hi:g} {unit}")
        return value
    return parse


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="movexctl", description="Operate the movexd hip-exoskeleton daemon.",
                epilog="exit codes: 0 done, 2 usage, 3 refused by the daemon, "
                       "4 daemon unreachable. Socket: --socket, else $MOVEXD_SOCKET, else "
                       "/run/movexd/control.sock.")
    p.add_argument("--socket", metavar="PATH", default=None,
                   help="control socket (default: $MOVEXD_SOCKET or /run/movexd/control.sock)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="seconds to wait for the daemon (default 5)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    s = sub.add_parser("status", help="show mode, LOA, sensors, torques, faults, telemetry")
    s.add_argument("--json", action="store_true", help="print the status as JSON")
    s.add_argument("--watch", action="store_true", help="refresh until interrupted")
    s.add_argument("--interval", type=float, default=0.5, metavar="S",
                   help="refresh period for --watch (default 0.5 s)")
    s.add_argument("--count", type=int, default=None, metavar="N",
                   help="with --watch: stop after N refreshes")

    m = sub.add_parser("mode", help="set the mode: " + ", ".join(MODES))
    m.add_argument("mode", choices=MODES, metavar="MODE", help="one of: " + ", ".join(MODES))

    la = sub.add_parser("loa", help="set the level of assistance in percent (e.g. 35)")
    la.add_argument("percent", type=_number("LOA", LOA_MIN_PERCENT, LOA_MAX_PERCENT, "%"),
                    metavar="PERCENT", help="0..100; the daemon enforces its configured maximum")

    ma = sub.add_parser("mass", help="set the wearer's body mass in kg")
    ma.add_argument("kg", type=_number("mass", MASS_MIN_KG, MASS_MAX_KG, "kg"), metavar="KG",
                    help=f"{MASS_MIN_KG:g}..{MASS_MAX_KG:g}")

    sub.add_parser("arm", help="arm the actuators (from off to zero torque)")
    sub.add_parser("disarm", help="fade torque to zero and disarm")
    sub.add_parser("clear", help="clear latched faults (returns to off)")
    sub.add_parser("faults", help="list active and past faults")
    sub.add_parser("calibrate", help="standing calibration: the wearer must stand still")

    mon = sub.add_parser("monitor", help="live view of θ, φ and τ traces")
    mon.add_argument("--interval", type=float, default=0.25, metavar="S",
                     help="refresh period (default 0.25 s)")
    mon.add_argument("--count", type=int, default=None, metavar="N",
                     help="stop after N refreshes (non-interactive use)")
    mon.add_argument("--once", action="store_true", help="draw one frame and exit")
    mon.add_argument("--width", type=int, default=None, help="trace width in characters")

    comp = sub.add_parser("completion", help="print a bash completion script")
    comp.add_argument("shell", choices=["bash"], nargs="?", default="bash")
    return p


# -- rendering --------------------------------------------------------------------------

_STATUS_ORDER = ["mode", "armed", "loa_percent", "mass_kg", "controller", "loop", "sensors",
                 "theta_l", "theta_r", "phi", "tau_l", "tau_r", "passivity", "faults", "telemetry",
                 "versions"]


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return ", ".join(_fmt(v) for v in value) if value else "none"
    return str(value)


def render_status(status: dict[str, Any]) -> str:
    keys = [k for k in _STATUS_ORDER if k in status] + sorted(k for k in status
                                                              if k not in _STATUS_ORDER)
    lines = []
    for key in keys:
        value = status[key]
        if isinstance(value, dict):
            lines.append(f"{key}:")
            for k, v in value.items():
                lines.append(f"  {k}: {_fmt(v) if not isinstance(v, dict) else json.dumps(v)}")
        else:
            lines.append(f"{key}: {_fmt(value)}")
    return "\n".join(lines)


def render_faults(result: dict[str, Any]) -> str:
    out = []
    for title, key in (("active", "active"), ("past", "past")):
        items = result.get(key) or []
        out.append(f"{title} faults: {len(items)}")
        for f in items:
            if isinstance(f, dict):
                out.append("  " + " ".join(f"{k}={_fmt(v)}" for k, v in f.items()))
            else:
                out.append(f"  {f}")
    return "\n".join(out)


_BLOCKS = " ▁▂▃▄▅▆▇█"
_TRACES = (("theta_l", "θl", "rad"), ("theta_r", "θr", "rad"), ("phi", "φ", "rad"),
           ("tau_cmd_l", "τl", "N·m"), ("tau_cmd_r", "τr", "N·m"),
           ("tank_j", "E", "J"), ("tank_fade", "fd", ""))


def sparkline(values: Sequence[float], width: int) -> tuple[str, float, float]:
    vals = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    if not vals:
        return " " * width, math.nan, math.nan
    if len(vals) > width:  # keep the most recent samples, decimated to the width
        step = len(vals) / width
        vals = [vals[int(i * step)] for i in range(width)]
    lo, hi = min(vals), max(vals)
    span = hi - lo or 1.0
    chars = "".join(_BLOCKS[1 + int((v - lo) / span * (len(_BLOCKS) - 2))] for v in vals)
    return chars.rjust(width), lo, hi


def render_monitor(data: dict[str, Any], status: dict[str, Any] | None, width: int) -> str:
    fields = list(data.get("fields") or [])
    samples = data.get("samples") or []
    cols = {name: [row[i] for row in samples if i < len(row)] for i, name in enumerate(fields)}
    head = "movexd monitor"
    if status:
        head += (f"  mode={status.get('mode', '?')} armed={status.get('armed', '?')}"
                 f" loa={_fmt(status.get('loa_percent', '?'))}%")
        tank = status.get("passivity")
        if isinstance(tank, dict):
            head += (f"  tank={_fmt(tank.get('tank_j', '?'))} of "
                     f"{_fmt(tank.get('capacity_j', '?'))} J fade={_fmt(tank.get('fade', '?'))}")
    lines = [head, f"{len(samples)} samples"]
    for key, label, unit in _TRACES:
        series = cols.get(key, [])
        trace, lo, hi = sparkline(series, width)
        now = series[-1] if series else math.nan
        lines.append(f"{label:>2} {trace} {_fmt(now):>8} {unit}  [{_fmt(lo)}, {_fmt(hi)}]")
    return "\n".join(lines)


# -- commands ---------------------------------------------------------------------------

def _completion() -> str:
    cmds = "status mode loa mass arm disarm clear faults calibrate monitor completion"
    return f"""# bash completion for movexctl: eval "$(movexctl completion bash)"
_movexctl() {{
  local cur prev; cur="${{COMP_WORDS[COMP_CWORD]}}"; prev="${{COMP_WORDS[COMP_CWORD-1]}}"
  case "$prev" in
    mode) COMPREPLY=( $(compgen -W "{' '.join(MODES)}" -- "$cur") ); return;;
    --socket) COMPREPLY=( $(compgen -f -- "$cur") ); return;;
  esac
  if [[ $COMP_CWORD -eq 1 || "$prev" == --socket* ]]; then
    COMPREPLY=( $(compgen -W "{cmds} --socket --help" -- "$cur") )
  else
    COMPREPLY=( $(compgen -W "--help --json --watch --count --once" -- "$cur") )
  fi
}}
complete -F _movexctl movexctl
"""


def _run(args: argparse.Namespace, out: TextIO) -> int:
    cmd = args.command
    if cmd == "completion":
        out.write(_completion())
        return EXIT_OK
    client = ControlClient(args.socket or default_socket(), timeout_s=args.timeout)
    try:
        if cmd == "status":
            n = 0
            while True:
                status = client.call("status")
                if args.json:
                    out.write(json.dumps(status, sort_keys=True, default=str) + "\n")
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
                time.sleep(max(0.05, args.interval))
        if cmd == "monitor":
            return _monitor(client, args, out)
        call_args: dict[str, Any] = {}
        if cmd == "mode":
            call_args = {"mode": args.mode}
        elif cmd == "loa":
            call_args = {"percent": args.percent}
        elif cmd == "mass":
            call_args = {"kg": args.kg}
        validate_args(cmd, call_args)  # mirrors the server; a mismatch is our bug
        result = client.call(cmd, **call_args)
        if cmd == "faults":
            out.write(render_faults(result) + "\n")
        else:
            msg = result.get("message") if isinstance(result, dict) else None
            out.write((msg or f"{cmd}: ok") + "\n")
        return EXIT_OK
    finally:
        client.close()


def _monitor(client: ControlClient, args: argparse.Namespace, out: TextIO) -> int:
    width = args.width or max(20, min(200, shutil.get_terminal_size((100, 24)).columns - 40))
    count = 1 if args.once else args.count
    ansi = out.isatty()
    n = 0
    try:
        while True:
            data = client.call("telemetry", max=width * 4)
            status = client.call("status")
            frame = render_monitor(data, status, width)
            out.write(("\x1b[H\x1b[2J" if ansi else "") + frame + "\n")
            if not ansi:
                out.write("\n")
            out.flush()
            n += 1
            if count is not None and n >= count:
                return EXIT_OK
            time.sleep(max(0.05, args.interval))
    except KeyboardInterrupt:
        return EXIT_OK


def main(argv: Sequence[str] | None = None, *, out: TextIO | None = None,
         err: TextIO | None = None) -> int:
    out = out or sys.stdout
    err = err or sys.stderr
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help (0) or usage (2)
        return int(exc.code or 0)
    try:
        return _run(args, out)
    except KeyboardInterrupt:
        return EXIT_OK
    except SchemaError as exc:
        err.write(f"movexctl: error: {exc.message}\n")
        return EXIT_USAGE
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
