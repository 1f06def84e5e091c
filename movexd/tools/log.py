"""movex-log: summarise, export and plot movexd telemetry files.

  movex-log summary FILE [FILE ...]
  movex-log export FILE [FILE ...] --csv OUT [--parquet OUT]
  movex-log plot FILE [FILE ...] --out PNG

Several FILEs are read in order as one recording (a rotated series). Files cut short by a
crash are read up to their last whole record, and the summary says so.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

from movexd.programs import add_version
from movexd.telemetry.reader import TelemetryLog, read_logs

__all__ = ["main", "summarize", "detect_cycles", "export_csv"]


def _load(paths: Sequence[str]) -> TelemetryLog:
    for p in paths:
        if not os.path.isfile(p):
            raise SystemExit(f"movex-log: {p}: no such file")
    log = read_logs(paths)
    if log.header is None and not log.records:
        raise SystemExit(f"movex-log: {', '.join(paths)}: no movexd telemetry found"
                         + (f" ({log.errors[0]})" if log.errors else ""))
    return log


def detect_cycles(t_s: Any, theta_r: Any, min_period_s: float = 0.5, max_period_s: float = 3.0,
                  max_cv: float = 0.25) -> list[tuple[int, int]]:
    """Gait cycles as (start, end) index pairs between successive peaks of right-hip flexion.

    Returns [] unless the motion is periodic: at least 3 cycles whose durations vary by less
    than ``max_cv`` (coefficient of variation) and lie within the period bounds.
    """
    import numpy as np
    t = np.asarray(t_s, dtype=float)
    x = np.asarray(theta_r, dtype=float)
    ok = np.isfinite(x)
    if ok.sum() < 20:
        return []
    span = np.nanmax(x) - np.nanmin(x)
    if not span > 0.05:  # < 3° of motion: standing, not walking
        return []
    mid = np.nanmin(x) + 0.6 * span
    peaks: list[int] = []
    i, n = 1, len(x)
    while i < n - 1:
        if ok[i] and x[i] >= mid and x[i] >= x[i - 1] and x[i] > x[i + 1]:
            if not peaks or t[i] - t[peaks[-1]] >= min_period_s:
                peaks.append(i)
            elif x[i] > x[peaks[-1]]:
                peaks[-1] = i
        i += 1
    if len(peaks) < 4:
        return []
    durations = np.diff(t[peaks])
    if durations.mean() > max_period_s or durations.std() / durations.mean() > max_cv:
        return []
    return list(zip(peaks[:-1], peaks[1:], strict=True))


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
    if n:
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


def export_csv(log: TelemetryLog, out_path: str) -> int:
    with open(out_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(log.fields)
        for r in log.records:
            w.writerow(["" if v is None else v for v in r])
    return len(log.records)


def export_parquet(log: TelemetryLog, out_path: str) -> int:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise SystemExit("movex-log: --parquet needs pyarrow, which is not installed "
                         "(pip install 'movexd[parquet]'); --csv works without it") from None
    c = log.columns()
    table = pa.table({k: (list(v) if k == "mode" else v) for k, v in c.items()})
    pq.write_table(table, out_path)
    return len(log.records)


def plot(log: TelemetryLog, out_path: str) -> dict[str, Any]:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit("movex-log: plot needs matplotlib (pip install 'movexd[tools]')") from None
    import numpy as np
    if not log.records:
        raise SystemExit("movex-log: nothing to plot: the file has no records")
    c = log.columns()
    t = (c["time_ns"] - c["time_ns"][0]) / 1e9
    cycles = detect_cycles(t, c["theta_r"])
    rows = 4 if cycles else 3
    fig, axes = plt.subplots(rows, 1, figsize=(11, 2.6 * rows), constrained_layout=True)
    ax = axes[0]
    for key, label in (("theta_l", "θl"), ("theta_r", "θr"), ("phi", "φ")):
        ax.plot(t, np.degrees(c[key]), label=label, lw=0.8)
    ax.set_ylabel("angle (deg)")
    ax.legend(loc="upper right", ncol=3)
    ax.set_title(os.path.basename(log.paths[0]) + (f" (+{len(log.paths) - 1} files)"
                                                    if len(log.paths) > 1 else ""))
    ax = axes[1]
    for key, label in (("tau_cmd_l", "τ cmd l"), ("tau_cmd_r", "τ cmd r"),
                       ("tau_meas_l", "τ meas l"), ("tau_meas_r", "τ meas r")):
        if np.isfinite(c[key]).any():
            ax.plot(t, c[key], label=label, lw=0.8, ls="-" if "cmd" in key else ":")
    ax.set_ylabel("torque (N·m)")
    ax.legend(loc="upper right", ncol=4)
    ax = axes[2]
    modes = ["off", "zero", "wop", "phi"]
    code = np.array([modes.index(m) if m in modes else -1 for m in c["mode"]])
    ax.step(t, code, where="post", color="k", lw=1, label="mode")
    ax.set_yticks(range(len(modes)), modes)
    ax.set_ylabel("mode")
    ax2 = ax.twinx()
    ax2.plot(t, 100 * c["loa"], color="tab:red", lw=1, label="LOA")
    ax2.set_ylabel("LOA (%)", color="tab:red")
    ax.set_xlabel("time (s)")
    for m in log.markers:
        if m.get("type") == "dropped" and "time_ns" in m:
            ax.axvline((m["time_ns"] - c["time_ns"][0]) / 1e9, color="orange", lw=0.8)
    if cycles:
        ax = axes[3]
        grid = np.linspace(0, 100, 101)
        for side, color in (("l", "tab:blue"), ("r", "tab:orange")):
            curves = []
            for a, b in cycles:
                phase = (t[a:b + 1] - t[a]) / (t[b] - t[a]) * 100
                curves.append(np.interp(grid, phase, c[f"tau_cmd_{side}"][a:b + 1]))
                ax.plot(grid, curves[-1], color=color, lw=0.4, alpha=0.35)
            ax.plot(grid, np.nanmean(curves, axis=0), color=color, lw=2, label=f"τ cmd {side}")
        ax.set_xlabel("gait cycle (%), from peak right-hip flexion")
        ax.set_ylabel("torque (N·m)")
        ax.set_title(f"{len(cycles)} gait cycles overlaid")
        ax.legend(loc="upper right")
    fig.savefig(out_path, dpi=100)
    plt.close(fig)
    return {"cycles": len(cycles), "panels": rows}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="movex-log", description="Analyse movexd telemetry files.")
    add_version(p)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    s = sub.add_parser("summary", help="print what a recording contains")
    s.add_argument("files", nargs="+", metavar="FILE")
    s.add_argument("--json", action="store_true", help="print JSON")
    e = sub.add_parser("export", help="export records to CSV (and Parquet with pyarrow)")
    e.add_argument("files", nargs="+", metavar="FILE")
    e.add_argument("--csv", metavar="OUT")
    e.add_argument("--parquet", metavar="OUT")
    pl = sub.add_parser("plot", help="plot angles, torques, mode and LOA (+ gait-cycle overlay)")
    pl.add_argument("files", nargs="+", metavar="FILE")
    pl.add_argument("--out", required=True, metavar="PNG")
    return p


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
            if not args.csv and not args.parquet:
                print("movex-log: export needs --csv OUT and/or --parquet OUT", file=sys.stderr)
                return 2
            if args.csv:
                print(f"{export_csv(log, args.csv)} records -> {args.csv}")
            if args.parquet:
                print(f"{export_parquet(log, args.parquet)} records -> {args.parquet}")
        elif args.command == "plot":
            info = plot(log, args.out)
            extra = f", {info['cycles']} gait cycles overlaid" if info["cycles"] else \
                ", no periodic gait found (no cycle overlay)"
            print(f"plot -> {args.out}{extra}")
    except SystemExit as exc:
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
            return 1
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())


