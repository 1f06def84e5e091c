"""movex-fit plot: normative torque and controller output per task, as in the paper's Fig. 2.

Panels in the Fig. 2 caption's order (LG, RA, RD, SA, SD, then any other task); per panel the
across-subject mean and a +-1 SD band of the normative torque and of each controller's output,
and each controller's SIM and VAF (mean over subjects, scored as `movex-fit evaluate` does).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from movexd.controller.files import ControllerSpec
from movexd.tools.fit import fitting, paper
from movexd.tools.fit.data import GaitCycle

_STYLE = {"wop": (":", "tab:blue"), "phi": ("-.", "tab:red")}


def _rank(task: str, family: str) -> tuple[int, str]:
    order = paper.FIG2_ORDER
    return (order.index(family) if family in order else len(order), task)


def _resampled(curves: Sequence[np.ndarray], n: int) -> np.ndarray:
    out = []
    for y in curves:
        if y.shape[0] == n:
            out.append(y)
            continue
        src = np.arange(y.shape[0]) / y.shape[0]
        dst = np.arange(n) / n
        ok = np.isfinite(y)
        v = np.interp(dst, src[ok], y[ok], period=1.0) if ok.any() else np.full(n, np.nan)
        gap = np.interp(dst, src, (~ok).astype(float), period=1.0) > 0
        v[gap] = np.nan
        out.append(v)
    return np.array(out)


def plot_fit(specs: Sequence[ControllerSpec], cycles: Sequence[GaitCycle], out: str,
             side: str = "right") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fam_of = {c.task: c.family for c in cycles}
    tasks = sorted(dict.fromkeys(c.task for c in cycles), key=lambda t: _rank(t, fam_of[t]))
    ncol = min(3, len(tasks))
    nrow = (len(tasks) + ncol - 1) // ncol
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.4 * ncol, 3.2 * nrow), squeeze=False)
    right = side == "right"
    for ax, task in zip(axes.flat, tasks, strict=False):
        cs = [c for c in cycles if c.task == task]
        n = min(c.n for c in cs)
        pct = 100.0 * np.arange(n) / n
        y = _resampled([c.y_r if right else c.y_l for c in cs], n)
        _band(ax, pct, y, "k", "-", "normative")
        notes = []
        for spec in specs:
            outs = [spec.evaluate_many(*c.inputs(spec.mode == "phi")) for c in cs]
            u = _resampled([o[1] if right else o[0] for o in outs], n)
            u[np.isnan(y)] = np.nan  # drawn where the normative torque is known
            ls, color = _STYLE.get(spec.mode, ("--", "tab:green"))
            _band(ax, pct, u, color, ls, spec.mode.upper())
            rows = fitting.score(spec.coefficients, cs, spec.mode)
            if rows:
                notes.append(f"{spec.mode.upper()} SIM {np.mean([r['sim'] for r in rows]):.1f}"
                             f" VAF {np.mean([r['vaf'] for r in rows]):.1f}")
        ax.set_title(f"{task} (n={len(cs)})")
        if notes:
            ax.text(0.02, 0.03, "\n".join(notes), transform=ax.transAxes, fontsize=7,
                    va="bottom")
        ax.axhline(0.0, color="0.7", lw=0.5)
        ax.set_xlabel("gait cycle [%]")
        ax.set_ylabel("hip torque [N·m/kg], flexion +")
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7, loc="upper right")
    fig.suptitle(f"{side} hip: mean ± SD over subjects", fontsize=9)
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def _band(ax, pct, curves: np.ndarray, color: str, ls: str, label: str) -> None:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a sample missing for everyone
        m = np.nanmean(curves, axis=0)
        sd = np.nanstd(curves, axis=0, ddof=1) if curves.shape[0] > 1 else np.zeros_like(m)
    ax.plot(pct, m, color=color, ls=ls, lw=1.8 if label == "normative" else 1.4, label=label)
    ax.fill_between(pct, m - sd, m + sd, color=color, alpha=0.15, lw=0)
