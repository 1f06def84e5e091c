"""``movex-log plot``: the recording over time, and torque over the gait cycle.

Time panels: hip and thigh angles, torques, mode and LOA, with a red line at each fault and a
grey one at each operator event (marks labelled). Cycle panels: one row per (mode, LOA) group,
strides from heel strike to heel strike (:mod:`movexd.tools.gait_events`; each side from its
own hip angle), torque as mean ± SD in N·m and in N·m/kg. A stride counts only if the mode
stays the same and the LOA within ±0.5 % through it and no fault flag is set in it; the others
are counted as excluded.

Body mass for N·m/kg: the tick field ``body_mass_kg`` when the file has it; else the last
accepted ``mass``/``subject`` event before the stride; else the configuration in the header.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np

from movexd.config import MODES
from movexd.telemetry.reader import TelemetryLog
from movexd.telemetry.record import FLAG_FAULT, OP_MARK, OP_SUBJECT
from movexd.tools.gait_events import cycles_from_strikes, heel_strikes

__all__ = ["Selection", "parse_when", "parse_loa", "parse_modes", "body_mass_kg",
           "cycle_groups", "plot"]

LOA_TOLERANCE_PERCENT = 0.5
MAX_GROUPS = 6


class SelectionError(ValueError):
    pass


@dataclass
class Selection:
    start_ns: int | None = None  # monotonic, inclusive
    end_ns: int | None = None
    modes: tuple[str, ...] | None = None
    loa_percent: tuple[float, float] | None = None


def parse_when(text: str, log: TelemetryLog, what: str) -> int:
    """Seconds from the recording's first tick (``12.5``) or a UTC time
    (``2026-05-01T10:22:05Z``) → monotonic ns."""
    t = log.columns()["time_ns"]
    if not len(t):
        raise SelectionError("the recording has no records")
    try:
        return int(t[0] + float(text) * 1e9)
    except ValueError:
        pass
    try:
        when = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise SelectionError(f"{what} {text!r}: expected seconds from the start of the "
                             "recording (e.g. 12.5) or a UTC time (e.g. "
                             "2026-05-01T10:22:05Z)") from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    utc = int(round(when.timestamp() * 1e6)) * 1000
    pairs = log.clock_pairs()
    if not len(pairs):
        raise SelectionError(f"{what} {text!r}: the file has no clock pairs, so UTC times "
                             "cannot be used; give seconds from the start")
    k = int(np.argmin(np.abs(pairs.mono_ns + pairs.offset_ns - utc)))
    return int(utc - pairs.offset_ns[k])


def parse_loa(text: str) -> tuple[float, float]:
    """``35`` (35 ± 0.5 %) or ``30-40`` (percent, inclusive)."""
    try:
        if "-" in text.strip("-"):
            lo, hi = (float(v) for v in text.split("-", 1))
        else:
            v = float(text)
            lo, hi = v - LOA_TOLERANCE_PERCENT, v + LOA_TOLERANCE_PERCENT
    except ValueError:
        raise SelectionError(f"--loa {text!r}: expected a percentage (35) or a range "
                             "(30-40)") from None
    if not (0 <= lo <= hi <= 100 + LOA_TOLERANCE_PERCENT):
        raise SelectionError(f"--loa {text!r}: allowed: percentages from 0 to 100, low-high")
    return lo, hi


def parse_modes(text: str) -> tuple[str, ...]:
    modes = tuple(m.strip() for m in text.split(",") if m.strip())
    bad = [m for m in modes if m not in MODES]
    if bad or not modes:
        raise SelectionError(f"--mode {text!r}: allowed: one or more of {', '.join(MODES)}, "
                             "comma-separated")
    return modes


def _event_mass(e: dict[str, Any]) -> float | None:
    if e.get("result") != "ok":
        return None
    args = e.get("args") or {}
    if e.get("op") == "mass":
        v = args.get("kg")
    elif e.get("op") == OP_SUBJECT:
        v = args.get("mass_kg", args.get("kg"))
    else:
        return None
    try:
        kg = float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return kg if math.isfinite(kg) and kg > 0 else None


def body_mass_kg(log: TelemetryLog, time_ns: Any) -> np.ndarray:
    """Body mass (kg) in force at each of ``time_ns``; NaN where unknown."""
    t = np.asarray(time_ns, dtype=np.int64)
    out = np.full(len(t), np.nan)
    meta = (log.header or {}).get("meta") or {}
    try:
        cfg_mass = float(meta["config"]["subject"]["body_mass_kg"])
        out[:] = cfg_mass
    except (KeyError, TypeError, ValueError):
        pass
    changes = sorted((int(e["time_ns"]), kg) for e in log.events
                     if (kg := _event_mass(e)) is not None)
    for when, kg in changes:
        out[t >= when] = kg
    cols = log.columns()
    if "body_mass_kg" in cols:
        col = cols["body_mass_kg"]
        idx = np.clip(np.searchsorted(cols["time_ns"], t), 0, max(len(col) - 1, 0))
        if len(col):
            vals = np.asarray(col[idx], dtype=float)
            out = np.where(np.isfinite(vals) & (vals > 0), vals, out)
    return out


@dataclass
class CycleGroups:
    groups: dict[tuple[str, int], dict[str, list[tuple[int, int]]]] = field(default_factory=dict)
    excluded: dict[str, int] = field(default_factory=lambda: {"transition": 0, "fault": 0,
                                                              "filtered": 0})


def cycle_groups(log: TelemetryLog, sel: Selection) -> CycleGroups:
    """Strides of each side within the selection, grouped by (mode, LOA %)."""
    c = log.columns()
    t_ns = c["time_ns"]
    out = CycleGroups()
    if len(t_ns) < 20:
        return out
    keep = np.ones(len(t_ns), dtype=bool)
    if sel.start_ns is not None:
        keep &= t_ns >= sel.start_ns
    if sel.end_ns is not None:
        keep &= t_ns <= sel.end_ns
    t = (t_ns - t_ns[0]) / 1e9
    mode, loa, flags = c["mode"], c["loa"] * 100, c["flags"]
    for side in ("l", "r"):
        for a, b in cycles_from_strikes(t, heel_strikes(t[keep], c[f"theta_{side}"][keep])):
            if not (keep[a] and keep[b]):
                continue
            seg = slice(a, b + 1)
            if np.any(flags[seg] & FLAG_FAULT):
                out.excluded["fault"] += 1
                continue
            ms = set(mode[seg])
            lo, hi = float(np.nanmin(loa[seg])), float(np.nanmax(loa[seg]))
            if len(ms) != 1 or hi - lo > 2 * LOA_TOLERANCE_PERCENT:
                out.excluded["transition"] += 1
                continue
            m, pct = ms.pop(), float(np.nanmedian(loa[seg]))
            if (sel.modes is not None and m not in sel.modes) or (
                    sel.loa_percent is not None
                    and not sel.loa_percent[0] <= pct <= sel.loa_percent[1]):
                out.excluded["filtered"] += 1
                continue
            g = out.groups.setdefault((str(m), int(round(pct))), {"l": [], "r": []})
            g[side].append((a, b))
    return out


def _overlay(t: np.ndarray, y: np.ndarray, cycles: Sequence[tuple[int, int]],
             scale: np.ndarray | None = None) -> np.ndarray:
    grid = np.linspace(0, 100, 101)
    curves = []
    for a, b in cycles:
        ph = (t[a:b + 1] - t[a]) / (t[b] - t[a]) * 100
        v = y[a:b + 1] / (scale[a] if scale is not None else 1.0)
        curves.append(np.interp(grid, ph, v))
    return np.array(curves)


def plot(log: TelemetryLog, out_path: str, sel: Selection | None = None) -> dict[str, Any]:
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit("movex-log: plot needs matplotlib (pip install 'movexd[tools]')") from None
    sel = sel or Selection()
    if not log.records:
        raise SystemExit("movex-log: nothing to plot: the file has no records")
    c = log.columns()
    t_ns = c["time_ns"]
    win = np.ones(len(t_ns), dtype=bool)
    if sel.start_ns is not None:
        win &= t_ns >= sel.start_ns
    if sel.end_ns is not None:
        win &= t_ns <= sel.end_ns
    if not win.any():
        raise SystemExit("movex-log: nothing to plot: no records between --start and --end")
    t = (t_ns - t_ns[0]) / 1e9
    groups = cycle_groups(log, sel)
    ranked = sorted(groups.groups.items(),
                    key=lambda kv: (MODES.index(kv[0][0]) if kv[0][0] in MODES else 9, kv[0][1]))
    shown = sorted(ranked, key=lambda kv: -(len(kv[1]["l"]) + len(kv[1]["r"])))[:MAX_GROUPS]
    shown = [kv for kv in ranked if kv in shown]
    rows = 3 + len(shown)
    fig = plt.figure(figsize=(12, 2.6 * rows), constrained_layout=True)
    gs = fig.add_gridspec(rows, 2)
    tw = t[win]

    def marks(ax: Any, labels: bool) -> None:
        lo, hi = t_ns[win][0], t_ns[win][-1]
        for f in log.faults:
            if lo <= f["time_ns"] <= hi:
                x = (f["time_ns"] - t_ns[0]) / 1e9
                ax.axvline(x, color="red", lw=1.0)
                if labels:
                    ax.text(x, 1.0, f" {f.get('kind')}", color="red", fontsize=7,
                            transform=ax.get_xaxis_transform(), va="top")
        for e in log.events:
            if lo <= e["time_ns"] <= hi:
                x = (e["time_ns"] - t_ns[0]) / 1e9
                is_mark = e.get("op") == OP_MARK
                ax.axvline(x, color="tab:purple" if is_mark else "0.6", lw=0.8,
                           ls="-" if is_mark else ":")
                if labels:
                    text = (e.get("args") or {}).get("text") if is_mark else e.get("op")
                    ax.text(x, 0.02, f" {text}", fontsize=7, rotation=90, color="0.3",
                            transform=ax.get_xaxis_transform(), va="bottom")

    ax = fig.add_subplot(gs[0, :])
    for key, label in (("theta_l", "θl"), ("theta_r", "θr"), ("phi", "φ")):
        ax.plot(tw, np.degrees(c[key][win]), label=label, lw=0.8)
    ax.set_ylabel("angle (deg)")
    ax.legend(loc="upper right", ncol=3)
    title = os.path.basename(log.paths[0]) + (f" (+{len(log.paths) - 1} files)"
                                              if len(log.paths) > 1 else "")
    utc = log.utc_ns(t_ns[win][:1])
    if utc is not None:
        title += "  —  start " + datetime.fromtimestamp(int(utc[0]) / 1e9, UTC).strftime(
            "%Y-%m-%d %H:%M:%S UTC")
    ax.set_title(title)
    marks(ax, labels=True)
    ax = fig.add_subplot(gs[1, :], sharex=ax)
    for key, label in (("tau_cmd_l", "τ cmd l"), ("tau_cmd_r", "τ cmd r"),
                       ("tau_meas_l", "τ meas l"), ("tau_meas_r", "τ meas r")):
        if np.isfinite(c[key][win]).any():
            ax.plot(tw, c[key][win], label=label, lw=0.8, ls="-" if "cmd" in key else ":")
    ax.set_ylabel("torque (N·m)")
    ax.legend(loc="upper right", ncol=4)
    marks(ax, labels=False)
    ax = fig.add_subplot(gs[2, :], sharex=ax)
    code = np.array([MODES.index(m) if m in MODES else -1 for m in c["mode"][win]])
    ax.step(tw, code, where="post", color="k", lw=1)
    ax.set_yticks(range(len(MODES)), MODES)
    ax.set_ylabel("mode")
    ax2 = ax.twinx()
    ax2.plot(tw, 100 * c["loa"][win], color="tab:red", lw=1)
    ax2.set_ylabel("LOA (%)", color="tab:red")
    ax.set_xlabel("time (s from the first record)")
    marks(ax, labels=False)
    for m in log.markers:
        if m.get("type") == "dropped" and "time_ns" in m:
            ax.axvline((m["time_ns"] - t_ns[0]) / 1e9, color="orange", lw=0.8)

    mass = body_mass_kg(log, t_ns)
    grid = np.linspace(0, 100, 101)
    info_groups: list[dict[str, Any]] = []
    for row, ((mode, pct), sides) in enumerate(shown, start=3):
        axn = fig.add_subplot(gs[row, 0])
        axk = fig.add_subplot(gs[row, 1], sharex=axn)
        peaks: dict[str, float | None] = {}
        for side, color in (("l", "tab:blue"), ("r", "tab:orange")):
            cyc = sides[side]
            if not cyc:
                continue
            y = c[f"tau_cmd_{side}"]
            for axis, scale in ((axn, None), (axk, mass)):
                curves = _overlay(t, y, cyc, scale)
                if scale is not None and not np.isfinite(curves).any():
                    continue
                mu, sd = np.nanmean(curves, axis=0), np.nanstd(curves, axis=0)
                unit = "nm" if scale is None else "nm_per_kg"
                peaks[f"peak_abs_mean_{side}_{unit}"] = round(float(np.nanmax(np.abs(mu))), 4)
                axis.fill_between(grid, mu - sd, mu + sd, color=color, alpha=0.25, lw=0)
                axis.plot(grid, mu, color=color, lw=2,
                          label=f"τ cmd {side} (n={len(cyc)}), mean ± SD")
        axn.set_ylabel("torque (N·m)")
        axk.set_ylabel("torque (N·m/kg)")
        for axis in (axn, axk):
            axis.set_title(f"mode {mode}, LOA {pct} %", fontsize=10)
            axis.axhline(0, color="0.8", lw=0.6)
            axis.set_xlabel("gait cycle (%), from heel strike (each side its own)")
            if axis.get_legend_handles_labels()[0]:
                axis.legend(loc="upper right", fontsize=8)
        if not np.isfinite(mass).any():
            axk.text(0.5, 0.5, "body mass unknown", ha="center", transform=axk.transAxes)
        info_groups.append({"mode": mode, "loa_percent": pct, "cycles_l": len(sides["l"]),
                            "cycles_r": len(sides["r"]), **peaks})
    fig.savefig(out_path, dpi=100)
    plt.close(fig)
    return {"cycles": sum(g["cycles_l"] + g["cycles_r"] for g in info_groups),
            "groups": info_groups, "groups_not_shown": len(ranked) - len(shown),
            "excluded": groups.excluded, "panels": rows}
