"""movex-log: summarise, export and plot movexd telemetry files.

  movex-log summary FILE [FILE ...] [--json]
  movex-log export FILE [FILE ...] --csv OUT [--parquet OUT]
  movex-log export FILE [FILE ...] --format csv|parquet|mcap --out OUT
  movex-log events FILE [FILE ...] [--json]
  movex-log plot FILE [FILE ...] --out PNG [--start T] [--end T] [--mode M[,M]] [--loa PCT]

Several FILEs are read in order as one recording (a rotated series). Files cut short by a
crash are read up to their last whole record, and the summary says so.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Any

from movexd.programs import add_version
from movexd.telemetry.reader import TelemetryLog, read_logs
from movexd.tools.gait_events import cycles_from_strikes, heel_strikes

__all__ = ["main", "summarize", "detect_cycles", "export_csv", "export_parquet",
           "event_rows", "export_columns"]


def _load(paths: Sequence[str]) -> TelemetryLog:
    for p in paths:
        if not os.path.isfile(p):
            raise SystemExit(f"movex-log: {p}: no such file")
    log = read_logs(paths)
    if log.header is None and not log.records:
        raise SystemExit(f"movex-log: {', '.join(paths)}: no movexd telemetry found"
                         + (f" ({log.errors[0]})" if log.errors else ""))
    return log


def detect_cycles(t_s: Any, theta_r: Any, min_period_s: float = 0.5,
                  max_period_s: float = 3.0) -> list[tuple[int, int]]:
    """Gait cycles as (start, end) index pairs from one right heel strike to the next
    (detected from the hip angle: :mod:`movexd.tools.gait_events`); [] when not walking."""
    strikes = heel_strikes(t_s, theta_r, min_period_s=min_period_s, max_period_s=max_period_s)
    return cycles_from_strikes(t_s, strikes, min_period_s=min_period_s,
                               max_period_s=max_period_s)


def summarize(log: TelemetryLog) -> dict[str, Any]:
    import numpy as np
    c = log.columns()
    n = len(log.records)
    out: dict[str, Any] = {"files": log.paths, "records": n, "dropped": log.dropped,
                           "truncated_bytes": log.truncated_bytes, "errors": log.errors,
                           "clean_end": log.clean_end}
    meta = (log.header or {}).get("meta", {})
    for key in ("daemon_version", "controller", "protocol_version", "firmware_version"):
        if key in meta:
            out[key] = meta[key]
    pairs = log.clock_pairs()
    out["utc_source"] = pairs.source
    out["clock_pairs"] = len(log.clocks)
    if any(p.get("step") for p in log.clocks):
        out["clock_steps"] = sum(1 for p in log.clocks if p.get("step"))
    out["events"] = len(log.events)
    out["faults"] = len(log.faults)
    if log.sync_edges:
        out["sync_edges"] = len(log.sync_edges)
    if n:
        utc = log.utc_ns(c["time_ns"][[0, -1]])
        if utc is not None:
            out["start_utc"] = _iso(int(utc[0]))
            out["end_utc"] = _iso(int(utc[1]))
        t = (c["time_ns"] - c["time_ns"][0]) / 1e9
        duration = float(t[-1]) if n > 1 else 0.0
        out["duration_s"] = round(duration, 3)
        out["rate_hz"] = round((n - 1) / duration, 1) if duration > 0 else None
        modes, counts = np.unique(c["mode"].astype(str), return_counts=True)
        out["mode_share"] = {str(m): round(float(k) / n, 4) for m, k in zip(modes, counts,
                                                                            strict=True)}
        out["loa_range_percent"] = [round(100 * float(np.nanmin(c["loa"])), 3),
                                    round(100 * float(np.nanmax(c["loa"])), 3)]
        for side in ("l", "r"):
            tau = np.abs(c[f"tau_cmd_{side}"])
            out[f"peak_abs_tau_cmd_{side}_nm"] = (round(float(np.nanmax(tau)), 4)
                                                  if np.isfinite(tau).any() else None)
            th = c[f"theta_{side}"]
            out[f"theta_{side}_range_rad"] = [round(float(np.nanmin(th)), 4),
                                              round(float(np.nanmax(th)), 4)]
        out["overruns"] = int(c["overruns"][-1])
        gaps = np.diff(c["time_ns"]) if n > 1 else np.array([0])
        med = float(np.median(gaps)) if n > 1 else 0.0
        out["gaps_over_1_5_periods"] = int((gaps > 1.5 * med).sum()) if med > 0 else 0
        cycles = detect_cycles(t, c["theta_r"])
        out["gait_cycles"] = len(cycles)
        if cycles:
            out["cycle_period_s"] = round(float(np.mean([t[b] - t[a] for a, b in cycles])), 3)
    return out


def _iso(utc_ns: int) -> str:
    return datetime.fromtimestamp(utc_ns // 1000 / 1e6, UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def export_columns(log: TelemetryLog) -> tuple[list[str], dict[str, Any]]:
    """The export table: ``time_ns``, ``utc_ns`` (from the clock pairs; None if the file
    has none), then every field of the file in its order."""
    c = dict(log.columns())
    utc = log.utc_ns()
    names = ["time_ns", "utc_ns"] + [f for f in log.fields if f != "time_ns"]
    c["utc_ns"] = utc if utc is not None else [None] * len(log.records)
    return names, c


def export_csv(log: TelemetryLog, out_path: str) -> int:
    names, c = export_columns(log)
    idx = [log.fields.index(n) if n in log.fields else -1 for n in names]
    utc = c["utc_ns"]
    with open(out_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for i, r in enumerate(log.records):
            row = []
            for name, k in zip(names, idx, strict=True):
                v = (utc[i] if name == "utc_ns" else (r[k] if 0 <= k < len(r) else None))
                row.append("" if v is None else int(v) if name == "utc_ns" else v)
            w.writerow(row)
    return len(log.records)


def export_parquet(log: TelemetryLog, out_path: str) -> int:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise SystemExit("movex-log: --parquet needs pyarrow, which is not installed "
                         "(pip install 'movexd[parquet]'); --csv works without it") from None
    names, c = export_columns(log)
    table = pa.table({k: (list(c[k]) if getattr(c[k], "dtype", None) is None
                          or c[k].dtype == object else c[k]) for k in names})
    pq.write_table(table, out_path)
    return len(log.records)


def event_rows(log: TelemetryLog) -> list[dict[str, Any]]:
    """Operator events and faults in time order, each with utc_ns, uid, op, args, result."""
    rows = []
    for e in log.events:
        rows.append({"type": "event", "utc": _iso(int(e["utc_ns"])), "utc_ns": e["utc_ns"],
                     "time_ns": e["time_ns"], "uid": e.get("uid"), "op": e.get("op"),
                     "args": e.get("args") or {}, "result": e.get("result"),
                     "message": e.get("message")})
    for f in log.faults:
        rows.append({"type": "fault", "utc": _iso(int(f["utc_ns"])), "utc_ns": f["utc_ns"],
                     "time_ns": f["time_ns"], "uid": None, "op": "fault",
                     "args": {"kind": f.get("kind"), "values": f.get("values") or {}},
                     "result": "latched", "message": f.get("detail")})
    rows.sort(key=lambda r: r["time_ns"])
    return rows


def _event_line(r: dict[str, Any]) -> str:
    args = " ".join(f"{k}={v}" for k, v in r["args"].items() if k != "values")
    who = "uid -" if r["uid"] is None else f"uid {r['uid']}"
    text = f"{r['utc']}  {who:<9} {r['op']:<10} {args:<24} {r['result']}"
    return text + (f"  {r['message']}" if r["message"] else "")


EXPORT_FORMATS = ("csv", "parquet", "mcap")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="movex-log", description="Analyse movexd telemetry files.")
    add_version(p)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    s = sub.add_parser("summary", help="print what a recording contains")
    s.add_argument("files", nargs="+", metavar="FILE")
    s.add_argument("--json", action="store_true", help="print JSON")
    e = sub.add_parser("export", help="export records to CSV, Parquet (pyarrow) or MCAP (mcap)")
    e.add_argument("files", nargs="+", metavar="FILE")
    e.add_argument("--csv", metavar="OUT")
    e.add_argument("--parquet", metavar="OUT")
    e.add_argument("--format", choices=EXPORT_FORMATS, help="with --out: the format to write")
    e.add_argument("--out", metavar="OUT", help="with --format: the file to write")
    ev = sub.add_parser("events", help="list operator events (commands, marks, subject) and "
                                       "faults")
    ev.add_argument("files", nargs="+", metavar="FILE")
    ev.add_argument("--json", action="store_true",
                    help="one JSON object per line (utc_ns, uid, op, args, result, ...)")
    rp = sub.add_parser("replay", help="run the daemon's step again over a recorded session "
                                       "and report every tick where it decides differently")
    rp.add_argument("files", nargs="+", metavar="FILE",
                    help="every file of the session, in order (a replay starts at the start)")
    rp.add_argument("--config", metavar="YAML", help="a daemon configuration to replay with "
                    "(default: the one that recorded it)")
    rp.add_argument("--controller", action="append", metavar="FILE",
                    help="a controller file to replay with, in place of the recorded one of "
                         "its mode (may be given twice)")
    rp.add_argument("--tolerance-nm", type=float, default=1e-3, metavar="NM",
                    help="torque difference that counts (default 0.001 N·m: the file keeps "
                         "32-bit floats)")
    rp.add_argument("--json", metavar="OUT", help="write the figures as JSON")
    pl = sub.add_parser("plot", help="plot angles, torques, mode and LOA, and torque over the "
                                     "gait cycle per mode and LOA")
    pl.add_argument("files", nargs="+", metavar="FILE")
    pl.add_argument("--out", required=True, metavar="PNG")
    pl.add_argument("--start", metavar="T", help="from T: seconds from the first record, or a "
                                                 "UTC time such as 2026-05-01T10:22:05Z")
    pl.add_argument("--end", metavar="T", help="up to T (same forms as --start)")
    pl.add_argument("--mode", metavar="M[,M]", help="cycle overlays of these modes only "
                                                    "(off, zero, wop, phi)")
    pl.add_argument("--loa", metavar="PCT", help="cycle overlays at this LOA (35: 35 ± 0.5 %%) "
                                                 "or range (30-40)")
    return p


def _export(log: TelemetryLog, args: argparse.Namespace) -> int:
    if (args.format is None) != (args.out is None):
        print("movex-log: --format and --out go together (e.g. --format mcap --out x.mcap)",
              file=sys.stderr)
        return 2
    jobs = [(fmt, path) for fmt, path in (("csv", args.csv), ("parquet", args.parquet),
                                          (args.format, args.out)) if path]
    if not jobs:
        print("movex-log: export needs --csv OUT, --parquet OUT or --format FMT --out OUT",
              file=sys.stderr)
        return 2
    for fmt, path in jobs:
        if fmt == "mcap":
            from movexd.tools.mcap_export import export_mcap
            counts = export_mcap(log, path)
            print(f"{len(log.records)} records, {len(log.events)} events, {len(log.faults)} "
                  f"faults -> {path} ({', '.join(f'{k} {v}' for k, v in counts.items())})")
        else:
            n = export_csv(log, path) if fmt == "csv" else export_parquet(log, path)
            print(f"{n} records -> {path}")
    return 0


def _replay(log: TelemetryLog, args: argparse.Namespace) -> int:
    from movexd.config import ConfigError, load_config
    from movexd.controller import ControllerFileError
    from movexd.tools import replay as rp

    if not (math.isfinite(args.tolerance_nm) and args.tolerance_nm >= 0):
        print(f"movex-log: --tolerance-nm {args.tolerance_nm}: allowed a number >= 0",
              file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config, check_files=False) if args.config else None
        base = rp.recorded_controllers(log) if not args.controller or \
            len(args.controller) < 2 else {}
        specs = rp.controllers_from_args(args.controller, base) if args.controller else None
        res = rp.replay(log, config=cfg, controllers=specs, tolerance_nm=args.tolerance_nm)
    except (rp.ReplayError, ConfigError, ControllerFileError) as e:
        print(f"movex-log replay: {e}", file=sys.stderr)
        return 2
    print(rp.render(res))
    if args.json:
        rp.write_json(res, args.json)
    return 0


def _plot(log: TelemetryLog, args: argparse.Namespace) -> int:
    from movexd.tools.logplot import (
        Selection,
        SelectionError,
        parse_loa,
        parse_modes,
        parse_when,
        plot,
    )
    try:
        sel = Selection(
            start_ns=None if args.start is None else parse_when(args.start, log, "--start"),
            end_ns=None if args.end is None else parse_when(args.end, log, "--end"),
            modes=None if args.mode is None else parse_modes(args.mode),
            loa_percent=None if args.loa is None else parse_loa(args.loa))
    except SelectionError as e:
        print(f"movex-log: {e}", file=sys.stderr)
        return 2
    info = plot(log, args.out, sel)
    if info["groups"]:
        extra = ", cycles overlaid: " + "; ".join(
            f"{g['mode']} {g['loa_percent']} % (L {g['cycles_l']}, R {g['cycles_r']})"
            for g in info["groups"])
    else:
        extra = ", no periodic gait found in the selection (no cycle overlay)"
    ex = {k: v for k, v in info["excluded"].items() if v}
    if ex:
        extra += "; strides left out: " + ", ".join(f"{k} {v}" for k, v in ex.items())
    print(f"plot -> {args.out}{extra}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        log = _load(args.files)
        if args.command == "summary":
            s = summarize(log)
            if args.json:
                print(json.dumps(s, indent=2, default=str))
            else:
                for k, v in s.items():
                    print(f"{k}: {v}")
                if log.truncated_bytes:
                    print(f"note: the recording ends mid-record ({log.truncated_bytes} bytes "
                          "after the last whole record: the daemon stopped abruptly)")
                if log.dropped:
                    print(f"note: the daemon dropped {log.dropped} records (counted in the file)")
        elif args.command == "export":
            return _export(log, args)
        elif args.command == "events":
            for r in event_rows(log):
                print(json.dumps(r, default=str) if args.json else _event_line(r))
        elif args.command == "plot":
            return _plot(log, args)
        elif args.command == "replay":
            return _replay(log, args)
    except SystemExit as exc:
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
            return 1
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())
