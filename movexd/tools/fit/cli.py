"""movex-fit: fit, cross-validate, evaluate, plot and check the passivity of hip controllers.

    movex-fit fit        --data SRC... --mode wop|phi --out FILE
    movex-fit cv         --data SRC... --mode wop|phi|both [--holdout subject|group] [--json FILE]
    movex-fit evaluate   --controller FILE --data SRC... [--json FILE]
    movex-fit plot       --data SRC... --controller FILE... --out PNG
    movex-fit passivity  --controller FILE [--data SRC...] [--json FILE]
    movex-fit envelope   --data camargo2021:DIR bovi2011:DIR --out FILE

SRC is bovi2011:DIR, locohub:FILE (.parquet or .csv) or csv:FILE (see docs/controller.md).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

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
from movexd.tools.fit import fitting, paper
from movexd.tools.fit.data import DataError, GaitCycle, SourceInfo, load_sources

TOOL = f"movex-fit {__version__}"
REPO = Path(__file__).resolve().parents[3]


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="movex-fit", description=__doc__.split("\n\n")[0])
    add_version(p)
    sub = p.add_subparsers(dest="command", required=True)

    def data_args(sp: argparse.ArgumentParser, required: bool = True) -> None:
        sp.add_argument("--data", nargs="+", required=required, metavar="SRC",
                        help="bovi2011:DIR, locohub:FILE or csv:FILE (one or more)")

    def fit_args(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--holdout", choices=("subject", "group"), default="subject",
                        help="cross-validation folds (Bovi: subject and group are the same)")
        sp.add_argument("--lam", default="cv",
                        help="L1 weight on unit-norm columns, or 'cv' to choose it (default; "
                        "cv then runs nested: chosen inside each training fold)")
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
        sp.add_argument("--energy", choices=fitting.ENERGY_MODES, default="none",
                        help="per-cycle: the fit holds the leak and damping terms' net energy "
                        "at or below zero on every closed training cycle and hip; none "
                        "(default): leak terms are admitted within the run-time energy tank "
                        "only")
        sp.add_argument("--sa-flexion-scale", type=float, default=1.0, metavar="K",
                        help="train on stair-ascent torque with its flexion (positive) part "
                        "times K, as the paper does for more flexion assistance (default 1: "
                        "off); scores stay against the normative torque")
        sp.add_argument("--train-only", nargs="+", default=(), metavar="SRC",
                        help="sources added to every training set, never held out or scored")
        sp.add_argument("--solver", choices=("auto", "fista", "clarabel"), default="auto")
        sp.add_argument("--quiet", action="store_true", help="no progress on stderr")

    f = sub.add_parser("fit", help="fit a controller and write its file")
    data_args(f)
    f.add_argument("--mode", choices=basis.MODES, required=True)
    f.add_argument("--out", required=True, help="controller YAML to write")
    f.add_argument("--try-train", nargs="+", default=(), metavar="SRC",
                   help="sources added to training only if they raise the nested CV score")
    fit_args(f)

    c = sub.add_parser("cv", help="cross-validated SIM/VAF per task family, beside Table I")
    data_args(c)
    c.add_argument("--mode", choices=(*basis.MODES, "both"), required=True)
    c.add_argument("--json", metavar="FILE", help="also write the report as JSON")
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

    pa = sub.add_parser("passivity", help="energy per closed cycle: data, adversarial loops, "
                        "through the safety layer")
    pa.add_argument("--controller", required=True)
    data_args(pa, required=False)
    pa.add_argument("--json", metavar="FILE")
    pa.add_argument("--loops", type=int, default=1000, help="adversarial closed loops (1000)")
    pa.add_argument("--seed", type=int, default=2023, help="seed of the loop set")
    pa.add_argument("--loa-mass-kg", type=float, default=None,
                    help="LOA x body mass for the safety-layer run (default: the config's "
                    "loa_max x 100 kg, saturation active)")
    pa.add_argument("--config", default=None,
                    help="daemon configuration for limits and the tank (default: built-in)")
    pa.add_argument("--safety-loops", type=int, default=None,
                    help="how many of the loops to run through the safety layer (default all)")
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


def _check_args(args) -> None:
    if args.stairs_weight is not None and not args.stairs_weight > 0:
        raise ValueError(f"--stairs-weight: {args.stairs_weight}; allowed: > 0")
    k = args.sa_flexion_scale
    if not (k == k and 0.1 <= k <= 10.0):
        raise ValueError(f"--sa-flexion-scale: {k}; allowed: 0.1 .. 10")


def _base_config(args, mode: str) -> fitting.FitConfig:
    return fitting.FitConfig(mode=mode, solver=args.solver, energy=args.energy,
                             sa_flexion_scale=args.sa_flexion_scale)


def _select_kw(args, cycles: Sequence[GaitCycle], mode: str) -> dict:
    fams = _families(args.tasks, cycles)
    return {"weightings": [args.weighting] if args.weighting else fitting.WEIGHTINGS,
            "stairs_weights": [args.stairs_weight] if args.stairs_weight else (1.0, 2.0),
            "family_options": None if fams == "auto" else [fams],
            "basis_sets": [args.basis] if args.basis else _default_basis_sets(mode),
            "base": _base_config(args, mode), "progress": _progress(args)}


def _default_basis_sets(mode: str) -> tuple[str, ...]:
    # WOP is the strictly passive mode (no leak term, so nothing for the tank to meter)
    return ("base",) if mode == "wop" else basis.BASIS_SETS


def _fixed_config(args, cycles, mode: str) -> fitting.FitConfig:
    lam = _parse_lam(args.lam)
    assert lam is not None
    fams = _families(args.tasks, cycles)
    return fitting.FitConfig(mode=mode, lam=lam, weighting=args.weighting or "per-family",
                             stairs_weight=args.stairs_weight or 1.0,
                             train_families=None if fams == "auto" else fams,
                             solver=args.solver, basis=args.basis or "base",
                             energy=args.energy, sa_flexion_scale=args.sa_flexion_scale)


def _fmt(mean: float, sd: float) -> str:
    return f"{mean:.1f} ({sd:.1f})"


def markdown_table(summaries: dict[str, dict[str, dict[str, float]]], note: str) -> str:
    """Rows = task families in Table I order; ours beside the paper's, SIM and VAF per mode."""
    modes = [m for m in ("phi", "wop") if m in summaries]
    fams: list[str] = []
    for s in summaries.values():
        for f in s:
            if f not in fams:
                fams.append(f)
    fams.sort(key=fitting._family_rank)
    head = ["Task"]
    for key in ("SIM", "VAF"):
        for m in modes:
            head += [f"{key} {m.upper()}", f"{key} {m.upper()} (paper)"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for f in fams:
        row = paper.FLOOR_ROW.get(f)
        cells = [f + (f" (paper: {row})" if row and row != f else "")]
        for key, i in (("sim", 0), ("vaf", 2)):
            for m in modes:
                got = summaries[m].get(f)
                cells.append(_fmt(got[f"{key}_mean"], got[f"{key}_sd"]) if got else "-")
                if row:
                    pv = paper.TABLE1[row][m]
                    cells.append(_fmt(pv[i], pv[i + 1]))
                else:
                    cells.append("-")
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append(note)
    return "\n".join(lines)


def _sources_json(infos: Sequence[SourceInfo]) -> list[dict]:
    return [{"source": i.spec, "kind": i.kind, "sha256": i.sha256, "cycles": i.n_cycles,
             "standing_zero": i.reference} for i in infos]


def _cv_json(cv: fitting.CVResult, chosen: list[dict] | None = None) -> dict:
    out = {"holdout": cv.holdout, "folds": cv.folds,
           "nested": chosen is not None,
           "config": None if cv.config is None else cv.config.describe(),
           "per_task": cv.summary(), "per_condition": cv.task_summary(),
           "per_fold": cv.by_family(), "fits": cv.n_fits, "seconds": round(cv.seconds, 3)}
    if chosen is not None:
        out["chosen_per_fold"] = chosen
    return out


def _note(cv: fitting.CVResult, nested: bool) -> str:
    how = ("nested: Lambda, weights and basis set chosen inside each training fold"
           if nested else "fixed configuration")
    return (f"mean (SD) over {len(cv.folds)} held-out {cv.holdout}s ({how}); sides with at "
            f"least {fitting.MIN_SCORED_FRACTION:.0%} of the stride present, left/right "
            "averaged; paper: Zhang et al. 2023, Table I")


def _run_cv(args, cycles, extra, mode: str) -> tuple[fitting.CVResult, list[dict] | None,
                                                    fitting.Study]:
    study = fitting.Study(cycles, mode, args.holdout, extra)
    if _parse_lam(args.lam) is None:
        nested = study.nested(**_select_kw(args, cycles, mode))
        return nested.cv, nested.chosen, study
    cfg = _fixed_config(args, cycles, mode)
    return study.cross_validate(cfg, progress=_progress(args)), None, study


def _git_commit() -> str:
    try:
        head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=5, check=True).stdout.strip()
        # dirty: the code differs from the commit (a refitted controller file does not count)
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain",
                                "--untracked-files=no", "--", "movexd", "pyproject.toml"],
                               capture_output=True, text=True, timeout=5,
                               check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"
    return head + ("-dirty" if dirty else "")


def cmd_fit(args) -> int:
    _check_args(args)
    cycles, infos = load_sources(args.data)
    extra, extra_infos = load_sources(args.train_only) if args.train_only else ([], [])
    t0 = time.perf_counter()
    cv, chosen, study = _run_cv(args, cycles, extra, args.mode)
    trial = None
    if args.try_train:
        cand, cand_infos = load_sources(args.try_train)
        cv2, chosen2, study2 = _run_cv(args, cycles, list(extra) + cand, args.mode)
        targets = [f for f in cv.summary() if f not in fitting.EXTRA_FAMILIES]
        s0, s1 = cv.family_score(targets), cv2.family_score(targets)
        added = float(s1.mean()) > float(s0.mean())
        trial = {"sources": _sources_json(cand_infos), "score_without": float(s0.mean()),
                 "score_with": float(s1.mean()), "added": added,
                 "rule": "added only if the nested CV score (mean target-family held-out VAF) "
                 "rises"}
        if added:
            cv, chosen, study = cv2, chosen2, study2
            extra, extra_infos = list(extra) + cand, list(extra_infos) + cand_infos
    cv_seconds = time.perf_counter() - t0
    sel = None
    if _parse_lam(args.lam) is None:
        sel = study.select(**_select_kw(args, cycles, args.mode))
        cfg = sel.best
    else:
        cfg = _fixed_config(args, cycles, args.mode)
    t1 = time.perf_counter()
    res = study.fit(None, cfg)
    fit_seconds = time.perf_counter() - t1
    nz = {k: v for k, v in res.coefficients.items() if v != 0.0}
    summary = cv.summary()
    prov = {
        "tool": TOOL,
        "git_commit": _git_commit(),
        "basis_version": basis.BASIS_VERSION,
        "created": _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat(),
        "command": "movex-fit " + " ".join(_portable_argv(args)),
        "data": _sources_json(infos),
        "train_only": _sources_json(extra_infos),
        "tasks": sorted({c.task for c in fitting.training_cycles(study.cycles, cfg)}),
        "weights": {"weighting": cfg.weighting, "stairs_weight": cfg.stairs_weight,
                    "w0": cfg.w0, "sa_flexion_scale": cfg.sa_flexion_scale,
                    "formula": "w_jk = m_jk / (sum(m) N_jk mean(Y_jk^2)) over the samples "
                    "present; per-family: m = 1 / (tasks of that family for the subject); "
                    "SA/SD x stairs_weight"},
        "energy": {"policy": cfg.energy, "constraint_rows": res.n_energy_rows},
        "basis": {"set": cfg.basis, "terms": res.names,
                  "extended_only": sorted(basis.EXTENDED_ONLY), "retired": sorted(basis.RETIRED)},
        "lam": cfg.lam,
        "lam_on": "unit-norm columns of the stacked weighted design matrix",
        "column_scale": {n: float(s) for n, s in zip(res.names, res.scale, strict=True)},
        "solver": {"name": res.solution.solver, "iterations": res.solution.iterations,
                   "objective": res.solution.objective,
                   "kkt_residual": res.solution.kkt_residual,
                   "rows": res.n_rows, "cycles": res.n_cycles},
        "nonzero_terms": len(nz),
        "fit_seconds": round(fit_seconds, 3),
        "cv_seconds": round(cv_seconds, 3),
        "cv": {"holdout": cv.holdout, "folds": cv.folds, "nested": chosen is not None,
               "per_task": summary, "table1": paper.beside({args.mode: summary})},
    }
    if trial is not None:
        prov["try_train"] = trial
    if sel is not None:
        prov["selection"] = {"rule": sel.rule, "lam_grid": list(fitting.LAM_GRID),
                             "fits": sel.n_fits, "seconds": round(sel.seconds, 3),
                             "table": sel.table}
    spec = ControllerSpec(mode=args.mode, coefficients=res.coefficients, provenance=prov)
    save_controller(spec, args.out, header=(
        f"Movex energy-shaping hip controller, mode {args.mode.upper()}. Generated by {TOOL}; "
        "do not edit by hand,\nrefit with the command in provenance.command "
        "(see docs/controller.md). Terms not listed are zero."))
    print(markdown_table({args.mode: summary}, _note(cv, chosen is not None)))
    print(f"\nwrote {args.out}: {len(nz)} of {len(res.coefficients)} terms nonzero; lam "
          f"{cfg.lam:.3g}, basis {cfg.basis}, weighting {cfg.weighting}, "
          f"stairs x{cfg.stairs_weight:g}, energy {cfg.energy}, trained on "
          f"{'all' if cfg.train_families is None else '+'.join(cfg.train_families)}"
          f"{'' if trial is None else ', try-train ' + _added(trial)}"
          f"; fit {fit_seconds:.2f} s, CV {cv_seconds:.1f} s, selection "
          f"{0.0 if sel is None else sel.seconds:.1f} s")
    return 0


def _added(trial: dict) -> str:
    return "added" if trial["added"] else "not added"


def _portable_argv(args) -> list[str]:
    """The fit command line, with data paths reduced to their last component."""
    def src(s: str) -> str:
        kind, _, where = s.partition(":")
        return f"{kind}:<{where.rstrip('/').split('/')[-1]}>"

    out = ["fit", "--data", *(src(s) for s in args.data)]
    out += ["--mode", args.mode, "--out", args.out.rstrip("/").split("/")[-1],
            "--holdout", args.holdout, "--lam", str(args.lam), "--solver", args.solver,
            "--energy", args.energy]
    for flag, v in (("--weighting", args.weighting), ("--stairs-weight", args.stairs_weight),
                    ("--tasks", args.tasks), ("--basis", args.basis)):
        if v is not None:
            out += [flag, str(v)]
    if args.sa_flexion_scale != 1.0:
        out += ["--sa-flexion-scale", str(args.sa_flexion_scale)]
    for flag, srcs in (("--train-only", args.train_only), ("--try-train", args.try_train)):
        if srcs:
            out += [flag, *(src(s) for s in srcs)]
    return out


def cmd_cv(args) -> int:
    _check_args(args)
    cycles, infos = load_sources(args.data)
    extra, extra_infos = load_sources(args.train_only) if args.train_only else ([], [])
    modes = basis.MODES if args.mode == "both" else (args.mode,)
    cvs: dict[str, tuple[fitting.CVResult, list[dict] | None]] = {}
    t0 = time.perf_counter()
    for m in modes:
        cv, chosen, _ = _run_cv(args, cycles, extra, m)
        cvs[m] = (cv, chosen)
    elapsed = time.perf_counter() - t0
    summaries = {m: cv.summary() for m, (cv, _) in cvs.items()}
    first = next(iter(cvs.values()))
    print(markdown_table(summaries, _note(first[0], first[1] is not None)))
    mean_sim = {m: float(np.mean([s[f]["sim_mean"] for f in s if f in paper.FLOOR_ROW]))
                for m, s in summaries.items()}
    if len(mean_sim) == 2:
        print(f"\nmean SIM over LG/SA/SD/RA/RD: PHI {mean_sim['phi']:.1f}, WOP "
              f"{mean_sim['wop']:.1f}")
    print(f"cross-validation: {elapsed:.1f} s", file=sys.stderr)
    if args.json:
        doc = {"tool": TOOL, "git_commit": _git_commit(), "basis_version": basis.BASIS_VERSION,
               "data": _sources_json(infos), "train_only": _sources_json(extra_infos),
               "options": {"energy": args.energy, "sa_flexion_scale": args.sa_flexion_scale,
                           "lam": args.lam, "solver": args.solver},
               "modes": {m: _cv_json(cv, chosen) for m, (cv, chosen) in cvs.items()},
               "table1": paper.beside(summaries),
               "mean_sim": mean_sim,
               "seconds": round(elapsed, 3)}
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=2)
    return 0


def evaluate_table(spec: ControllerSpec, cycles: Sequence[GaitCycle]) -> dict[str, dict]:
    """Per task family: SIM and VAF over the cycles (mean, SD over subjects)."""
    rows = fitting.score(spec.coefficients, cycles, spec.mode)
    out: dict[str, dict] = {}
    fams = sorted(dict.fromkeys(r["family"] for r in rows), key=fitting._family_rank)
    for fam in fams:
        r = [x for x in rows if x["family"] == fam]
        sims, vafs = [x["sim"] for x in r], [x["vaf"] for x in r]
        out[fam] = {"sim_mean": float(np.mean(sims)),
                    "sim_sd": float(np.std(sims, ddof=1)) if len(r) > 1 else 0.0,
                    "vaf_mean": float(np.mean(vafs)),
                    "vaf_sd": float(np.std(vafs, ddof=1)) if len(r) > 1 else 0.0,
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
    from movexd.tools.fit.plot import plot_fit

    specs = [load_controller(p) for p in args.controller]
    cycles, _ = load_sources(args.data)
    plot_fit(specs, cycles, args.out, args.side)
    print(f"wrote {args.out}")
    return 0


def cmd_envelope(args) -> int:
    from movexd.tools.fit.envelope import cmd_envelope as run

    return run(args)



def cmd_passivity(args) -> int:
    from movexd.tools.fit import passivity

    spec = load_controller(args.controller)
    cycles, infos = load_sources(args.data) if args.data else ([], [])
    if args.loops < 1:
        raise ValueError(f"--loops: {args.loops}; allowed: >= 1")
    report = passivity.report(spec, cycles, n_loops=args.loops, seed=args.seed,
                              loa_mass_kg=args.loa_mass_kg, config_path=args.config,
                              safety_loops=args.safety_loops)
    report = {"tool": TOOL, "controller": args.controller, "data": _sources_json(infos),
              **report}
    print(passivity.render(report))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(report, f, indent=2)
    return 0


COMMANDS = {"fit": cmd_fit, "cv": cmd_cv, "evaluate": cmd_evaluate, "plot": cmd_plot,
            "passivity": cmd_passivity, "envelope": cmd_envelope}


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
