"""movex-fit: fit, cross-validate, evaluate and plot energy-shaping hip controllers.

    movex-fit fit      --data SRC... --mode wop|phi --out FILE
    movex-fit cv       --data SRC... --mode wop|phi|both [--holdout subject|group] [--json FILE]
    movex-fit evaluate --controller FILE --data SRC... [--json FILE]
    movex-fit plot     --data SRC... --controller FILE... --out PNG
    movex-fit envelope --data camargo2021:DIR bovi2011:DIR --out FILE

SRC is bovi2011:DIR, locohub:FILE.parquet or csv:FILE (see docs/controller.md).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import sys
import time
from collections.abc import Sequence

import numpy as np

from movexd import __version__
from movexd.controller import basis
from movexd.controller.files import (
    ControllerFileError,
    ControllerSpec,
    load_controller,
    save_controller,
)
from movexd.programs import add_version
from movexd.tools.fit import fitting
from movexd.tools.fit.data import DataError, GaitCycle, SourceInfo, load_sources

TOOL = f"movex-fit {__version__}"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="movex-fit", description=__doc__.split("\n\n")[0])
    add_version(p)
    sub = p.add_subparsers(dest="command", required=True)

    def data_args(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--data", nargs="+", required=True, metavar="SRC",
                        help="bovi2011:DIR, locohub:FILE or csv:FILE (one or more)")

    def fit_args(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--holdout", choices=("subject", "group"), default="subject",
                        help="cross-validation folds (Bovi: subject and group are the same)")
        sp.add_argument("--lam", default="cv",
                        help="L1 weight on unit-norm columns, or 'cv' to choose it (default)")
        sp.add_argument("--weighting", choices=fitting.WEIGHTINGS, default=None,
                        help="task weighting (default: chosen by CV when --lam cv, else "
                        "per-family)")
        sp.add_argument("--stairs-weight", type=float, default=None,
                        help="weight multiplier for SA/SD (default: chosen by CV / 1)")
        sp.add_argument("--tasks", default=None,
                        help="comma-separated task families to train on (e.g. LG,SA,SD) or "
                        "'all' (default: Toe/Heel inclusion chosen by CV)")
        sp.add_argument("--basis", choices=basis.BASIS_SETS, default=None,
                        help="base, or extended = base + theta-only leak terms (a WOP fit then "
                        "is no longer strictly passive); default: chosen by CV when --lam cv, "
                        "else base")
        sp.add_argument("--solver", choices=("fista", "clarabel"), default="fista")
        sp.add_argument("--quiet", action="store_true", help="no progress on stderr")

    f = sub.add_parser("fit", help="fit a controller and write its file")
    data_args(f)
    f.add_argument("--mode", choices=basis.MODES, required=True)
    f.add_argument("--out", required=True, help="controller YAML to write")
    fit_args(f)

    c = sub.add_parser("cv", help="cross-validated SIM/VAF per task (paper Table I layout)")
    data_args(c)
    c.add_argument("--mode", choices=(*basis.MODES, "both"), required=True)
    c.add_argument("--json", metavar="FILE", help="also write the table as JSON")
    fit_args(c)

    e = sub.add_parser("evaluate", help="score a controller file on data")
    e.add_argument("--controller", required=True)
    data_args(e)
    e.add_argument("--json", metavar="FILE")

    pl = sub.add_parser("plot", help="normative torque vs controller output per task (PNG)")
    data_args(pl)
    pl.add_argument("--controller", nargs="+", required=True, help="controller file(s)")
    pl.add_argument("--out", required=True, help="PNG file")
    pl.add_argument("--side", choices=("right", "left"), default="right")

    en = sub.add_parser("envelope", help="derive the normative state envelope that controller "
                        "files are judged against (docs/controller.md, the command bound)")
    en.add_argument("--data", nargs="+", required=True, metavar="SRC",
                    help="camargo2021:DIR and/or bovi2011:DIR")
    en.add_argument("--out", required=True, help="JSON file to write "
                    "(the shipped one: movexd/controller/envelope.json)")
    return p


def _parse_lam(text: str) -> float | None:
    if text == "cv":
        return None
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"--lam: {text!r} is neither a number nor 'cv'") from None
    if not v >= 0 or v == float("inf"):
        raise ValueError(f"--lam: {text!r}; allowed: a finite number >= 0, or 'cv'")
    return v


def _families(text: str | None, cycles: Sequence[GaitCycle]):
    if text is None:
        return "auto"
    if text == "all":
        return None
    fams = tuple(x.strip().upper() for x in text.split(",") if x.strip())
    have = sorted({c.family for c in cycles})
    bad = [f for f in fams if f not in have]
    if bad or not fams:
        raise ValueError(f"--tasks: {bad or text!r} not in the data; families present: "
                         f"{', '.join(have)}")
    return fams


def _progress(args):
    return None if getattr(args, "quiet", False) else fitting.stderr_progress


def _choose(args, cycles: Sequence[GaitCycle], mode: str):
    """The configuration to use: given on the command line, or selected by CV."""
    lam = _parse_lam(args.lam)
    fams = _families(args.tasks, cycles)
    if args.stairs_weight is not None and not args.stairs_weight > 0:
        raise ValueError(f"--stairs-weight: {args.stairs_weight}; allowed: > 0")
    if lam is not None:
        cfg = fitting.FitConfig(mode=mode, lam=lam, weighting=args.weighting or "per-family",
                                stairs_weight=args.stairs_weight or 1.0,
                                train_families=None if fams == "auto" else fams,
                                solver=args.solver, basis=args.basis or "base")
        cv = fitting.cross_validate(cycles, cfg, args.holdout, _progress(args))
        return cfg, cv, None
    sel = fitting.select(
        cycles, mode, args.holdout,
        weightings=[args.weighting] if args.weighting else fitting.WEIGHTINGS,
        stairs_weights=[args.stairs_weight] if args.stairs_weight else (1.0, 2.0),
        family_options=None if fams == "auto" else [fams],
        basis_sets=[args.basis] if args.basis else basis.BASIS_SETS,
        solver=args.solver, progress=_progress(args))
    return sel.best, sel.cv, sel


def _fmt(mean: float, sd: float) -> str:
    return f"{mean:.1f} ({sd:.1f})"


def markdown_table(cvs: dict[str, fitting.CVResult]) -> str:
    """Rows = tasks; columns SIM and VAF per mode, like the paper's Table I."""
    modes = [m for m in ("phi", "wop") if m in cvs]
    tasks: list[str] = []
    for cv in cvs.values():
        for t in cv.per_task:
            if t not in tasks:
                tasks.append(t)
    head = ["Task"] + [f"SIM {m.upper()} [%]" for m in modes] + [f"VAF {m.upper()} [%]"
                                                               for m in modes]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for t in tasks:
        cells = [t + ("" if all(t in cv.trained_tasks for cv in cvs.values()) else " *")]
        for key in ("sim", "vaf"):
            for m in modes:
                s = cvs[m].summary().get(t)
                cells.append(_fmt(s[f"{key}_mean"], s[f"{key}_sd"]) if s else "-")
        lines.append("| " + " | ".join(cells) + " |")
    any_cv = next(iter(cvs.values()))
    lines.append("")
    lines.append(f"mean (SD) over {len(any_cv.folds)} folds, held out by {any_cv.holdout} "
                 f"({', '.join(any_cv.folds)}); left/right averaged; * = task not in training")
    return "\n".join(lines)


def _cv_json(cv: fitting.CVResult) -> dict:
    return {"holdout": cv.holdout, "folds": cv.folds, "config": cv.config.describe(),
            "trained_tasks": cv.trained_tasks, "per_task": cv.summary(),
            "per_fold": cv.per_task, "seconds": round(cv.seconds, 3)}


def _sources_json(infos: Sequence[SourceInfo]) -> list[dict]:
    return [{"source": i.spec, "kind": i.kind, "sha256": i.sha256, "cycles": i.n_cycles}
            for i in infos]


def cmd_fit(args) -> int:
    cycles, infos = load_sources(args.data)
    t0 = time.perf_counter()
    cfg, cv, sel = _choose(args, cycles, args.mode)
    cv_seconds = time.perf_counter() - t0
    res = fitting.fit(cycles, cfg)
    nz = {k: v for k, v in res.coefficients.items() if v != 0.0}
    prov = {
        "tool": TOOL,
        "created": _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat(),
        "command": "movex-fit " + " ".join(_portable_argv(args)),
        "data": _sources_json(infos),
        "tasks": sorted({c.task for c in fitting.training_cycles(cycles, cfg)}),
        "weights": {"weighting": cfg.weighting, "stairs_weight": cfg.stairs_weight,
                    "w0": cfg.w0,
                    "formula": "w_jk = m_jk / (sum(m) 2N mean(Y_jk^2)); per-family: m = 1 / "
                    "(tasks of that family for the subject); SA/SD x stairs_weight"},
        "basis": {"set": cfg.basis, "terms": res.names,
                  "extended_only": sorted(basis.EXTENDED_ONLY)},
        "lam": cfg.lam,
        "lam_on": "unit-norm columns of the stacked weighted design matrix",
        "column_scale": {n: float(s) for n, s in zip(res.names, res.scale, strict=True)},
        "solver": {"name": res.solution.solver, "iterations": res.solution.iterations,
                   "objective": res.solution.objective,
                   "kkt_residual": res.solution.kkt_residual,
                   "rows": res.n_rows, "cycles": res.n_cycles},
        "nonzero_terms": len(nz),
        "fit_seconds": round(res.seconds, 3),
        "cv_seconds": round(cv_seconds, 3),
        "cv": {"holdout": cv.holdout, "folds": cv.folds, "per_task": cv.summary()},
    }
    if sel is not None:
        prov["selection"] = {"rule": sel.rule, "lam_grid": list(fitting.LAM_GRID),
                             "fits": sel.n_fits, "table": sel.table}
    spec = ControllerSpec(mode=args.mode, coefficients=res.coefficients, provenance=prov)
    save_controller(spec, args.out, header=(
        f"Movex energy-shaping hip controller, mode {args.mode.upper()}. Generated by {TOOL}; "
        "do not edit by hand,\nrefit with the command in provenance.command "
        "(see docs/controller.md)."))
    print(markdown_table({args.mode: cv}))
    print(f"\nwrote {args.out}: {len(nz)} of {len(res.coefficients)} terms nonzero; lam "
          f"{cfg.lam:.3g}, basis {cfg.basis}, weighting {cfg.weighting}, "
          f"stairs x{cfg.stairs_weight:g}, trained on "
          f"{'all' if cfg.train_families is None else '+'.join(cfg.train_families)}; "
          f"fit {res.seconds:.2f} s, CV/selection {cv_seconds:.1f} s")
    return 0


def _portable_argv(args) -> list[str]:
    """The fit command line, with data paths reduced to their last component."""
    out = ["fit", "--data"]
    for s in args.data:
        kind, _, where = s.partition(":")
        out.append(f"{kind}:<{where.rstrip('/').split('/')[-1]}>")
    out += ["--mode", args.mode, "--out", args.out.rstrip("/").split("/")[-1],
            "--holdout", args.holdout, "--lam", str(args.lam), "--solver", args.solver]
    for flag, v in (("--weighting", args.weighting), ("--stairs-weight", args.stairs_weight),
                    ("--tasks", args.tasks), ("--basis", args.basis)):
        if v is not None:
            out += [flag, str(v)]
    return out


def cmd_cv(args) -> int:
    cycles, infos = load_sources(args.data)
    modes = basis.MODES if args.mode == "both" else (args.mode,)
    cvs = {}
    t0 = time.perf_counter()
    for m in modes:
        cfg, cv, _ = _choose(args, cycles, m)
        cvs[m] = cv
    elapsed = time.perf_counter() - t0
    print(markdown_table(cvs))
    print(f"cross-validation and selection: {elapsed:.1f} s", file=sys.stderr)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"tool": TOOL, "data": _sources_json(infos),
                       "modes": {m: _cv_json(cv) for m, cv in cvs.items()},
                       "seconds": round(elapsed, 3)}, f, indent=2)
    return 0


def evaluate_table(spec: ControllerSpec, cycles: Sequence[GaitCycle]) -> dict[str, dict]:
    rows = fitting.score(spec.coefficients, cycles, spec.mode)
    out: dict[str, dict] = {}
    for task in dict.fromkeys(r["task"] for r in rows):
        r = [x for x in rows if x["task"] == task]
        out[task] = {"sim_mean": float(np.mean([x["sim"] for x in r])),
                     "sim_sd": float(np.std([x["sim"] for x in r], ddof=1)) if len(r) > 1 else 0.0,
                     "vaf_mean": float(np.mean([x["vaf"] for x in r])),
                     "vaf_sd": float(np.std([x["vaf"] for x in r], ddof=1)) if len(r) > 1 else 0.0,
                     "n": len(r)}
    return out


def cmd_evaluate(args) -> int:
    spec = load_controller(args.controller)
    cycles, infos = load_sources(args.data)
    table = evaluate_table(spec, cycles)
    print(f"| Task | SIM {spec.mode.upper()} [%] | VAF {spec.mode.upper()} [%] | n |")
    print("|---|---|---|---|")
    for task, s in table.items():
        print(f"| {task} | {_fmt(s['sim_mean'], s['sim_sd'])} | "
              f"{_fmt(s['vaf_mean'], s['vaf_sd'])} | {s['n']} |")
    print("\nin-sample unless the data were held out of the fit; mean (SD) over subjects")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump({"tool": TOOL, "controller": args.controller, "mode": spec.mode,
                       "data": _sources_json(infos), "per_task": table}, f, indent=2)
    return 0


def cmd_plot(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    specs = [load_controller(p) for p in args.controller]
    cycles, _ = load_sources(args.data)
    tasks = list(dict.fromkeys(c.task for c in cycles))
    ncol = min(3, len(tasks))
    nrow = (len(tasks) + ncol - 1) // ncol
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.0 * nrow), squeeze=False)
    styles = {"wop": ":", "phi": "-."}
    right = args.side == "right"
    for ax, task in zip(axes.flat, tasks, strict=False):
        cs = [c for c in cycles if c.task == task]
        n = min(c.n for c in cs)
        pct = 100.0 * np.arange(n) / n
        y = np.mean([(c.y_r if right else c.y_l)[:n] for c in cs], axis=0)
        ax.plot(pct, y, "k-", lw=2, label="normative")
        for spec in specs:
            outs = [spec.evaluate_many(*c.inputs(spec.mode == "phi")) for c in cs]
            u = np.mean([(o[1] if right else o[0])[:n] for o in outs], axis=0)
            ax.plot(pct, u, styles.get(spec.mode, "--"), lw=1.6, label=spec.mode.upper())
        ax.set_title(task)
        ax.axhline(0.0, color="0.7", lw=0.5)
        ax.set_xlabel("gait cycle [%]")
        ax.set_ylabel("hip torque [N·m/kg], flexion +")
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
    return 0


def cmd_envelope(args) -> int:
    from movexd.tools.fit.envelope import cmd_envelope as run

    return run(args)


COMMANDS = {"fit": cmd_fit, "cv": cmd_cv, "evaluate": cmd_evaluate, "plot": cmd_plot,
            "envelope": cmd_envelope}


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except (DataError, ControllerFileError) as e:
        print(f"movex-fit: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"movex-fit: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"movex-fit: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
