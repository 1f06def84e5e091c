"""Fitting, scoring and cross-validation of controllers on normative gait cycles."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from movexd.controller import basis
from movexd.tools.fit import solver as solvers
from movexd.tools.fit.data import GaitCycle

EXTRA_FAMILIES = ("TOE", "HEEL")  # candidates whose inclusion is decided by CV
WEIGHTINGS = ("per-cycle", "per-family")
MIN_FOLDS_1SE = 5


@dataclass(frozen=True)
class FitConfig:
    mode: str
    lam: float = 1e-3
    weighting: str = "per-family"  # per-cycle: every subject x task equal; per-family: LG once
    stairs_weight: float = 1.0  # multiplier for SA and SD
    train_families: tuple[str, ...] | None = None  # None: every family in the data
    w0: float = 1.0  # weight of u(0, 0)^2
    solver: str = "fista"
    basis: str = "base"  # base | extended (adds the theta-only leak terms, basis.EXTENDED_ONLY)

    def describe(self) -> dict:
        d = asdict(self)
        d["train_families"] = list(self.train_families) if self.train_families else "all"
        return d


@dataclass
class FitResult:
    config: FitConfig
    names: list[str]
    coefficients: dict[str, float]
    scaled: np.ndarray
    scale: np.ndarray
    solution: solvers.Solution
    n_cycles: int
    n_rows: int
    seconds: float


def sim(a: np.ndarray, b: np.ndarray) -> float:
    """Cosine similarity in %, A the normative curve."""
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if na == 0.0 or nb == 0.0:
        return 0.0
    return 100.0 * float(a @ b) / (na * nb)


def vaf(a: np.ndarray, b: np.ndarray) -> float:
    """Variance accounted for in %, A the normative curve."""
    va = float(np.var(a))
    return 100.0 * (1.0 - float(np.var(a - b)) / va) if va > 0 else float("nan")


def training_cycles(cycles: Sequence[GaitCycle], config: FitConfig) -> list[GaitCycle]:
    if config.train_families is None:
        return list(cycles)
    return [c for c in cycles if c.family in config.train_families]


def cycle_weights(cycles: Sequence[GaitCycle], config: FitConfig) -> np.ndarray:
    """w_jk = m_jk / (sum m * 2N * mean(Y_jk^2)): tasks and subjects count by m, not by size."""
    if config.weighting not in WEIGHTINGS:
        raise ValueError(f"weighting {config.weighting!r}; allowed: {', '.join(WEIGHTINGS)}")
    m = np.ones(len(cycles))
    if config.weighting == "per-family":
        per_subject_family: dict[tuple[str, str], int] = {}
        for c in cycles:
            per_subject_family[(c.subject, c.family)] = (
                per_subject_family.get((c.subject, c.family), 0) + 1)
        m = np.array([1.0 / per_subject_family[(c.subject, c.family)] for c in cycles])
    m = m * np.array([config.stairs_weight if c.family in ("SA", "SD") else 1.0 for c in cycles])
    m = m / m.sum()
    out = np.empty(len(cycles))
    for i, c in enumerate(cycles):
        ms = float(np.mean(np.concatenate([c.y_l, c.y_r]) ** 2))
        out[i] = m[i] / (2 * c.n * max(ms, 1e-12))
    return out


def build_problem(cycles: Sequence[GaitCycle], config: FitConfig):
    """Stacked least-squares problem with unit-norm columns: (A, b, scale, nonpos, names)."""
    names = [t.name for t in basis.fit_terms(config.mode, config.basis)]
    need_phi = config.mode == "phi"
    w = cycle_weights(cycles, config)
    blocks, rhs = [], []
    for wk, c in zip(w, cycles, strict=True):
        pl, pr = basis.design_matrix(names, *c.inputs(need_phi))
        sw = math.sqrt(wk)
        blocks += [sw * pl, sw * pr]
        rhs += [sw * c.y_l, sw * c.y_r]
    z0l, z0r = basis.design_matrix(names, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    sw0 = math.sqrt(config.w0)
    blocks += [sw0 * z0l, sw0 * z0r]
    rhs += [np.zeros(1), np.zeros(1)]
    A = np.vstack(blocks)
    b = np.concatenate(rhs)
    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0.0] = 1.0
    nonpos = np.array([basis.get(n).cls == "diss" for n in names])
    return A / scale, b, scale, nonpos, names


def fit(cycles: Sequence[GaitCycle], config: FitConfig) -> FitResult:
    t0 = time.perf_counter()
    train = training_cycles(cycles, config)
    if not train:
        raise ValueError("no training cycles (check --tasks / the data)")
    A, b, scale, nonpos, names = build_problem(train, config)
    sol = solvers.SOLVERS[config.solver](A, b, config.lam, nonpos)
    alpha = sol.x / scale
    coefficients = {n: float(a) if abs(sx) > 0 else 0.0
                    for n, a, sx in zip(names, alpha, sol.x, strict=True)}
    return FitResult(config, names, coefficients, sol.x, scale, sol, len(train), A.shape[0],
                     time.perf_counter() - t0)


def score(coefficients: dict[str, float], cycles: Sequence[GaitCycle], mode: str) -> list[dict]:
    """Per cycle: SIM and VAF, left and right averaged."""
    out = []
    for c in cycles:
        ul, ur = basis.evaluate_many(coefficients, *c.inputs(mode == "phi"))
        out.append({"subject": c.subject, "group": c.group, "task": c.task, "family": c.family,
                    "sim": 0.5 * (sim(c.y_l, ul) + sim(c.y_r, ur)),
                    "vaf": 0.5 * (vaf(c.y_l, ul) + vaf(c.y_r, ur))})
    return out


@dataclass
class CVResult:
    config: FitConfig
    holdout: str
    folds: list[str]
    per_task: dict[str, dict[str, list[float]]]  # task -> {"sim": [...per fold], "vaf": [...]}
    trained_tasks: list[str]
    seconds: float
    n_fits: int = 0
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for task, m in self.per_task.items():
            out[task] = {f"{k}_{stat}": v for k in ("sim", "vaf")
                         for stat, v in zip(("mean", "sd"), _mean_sd(m[k]), strict=True)}
            out[task]["n_folds"] = len(m["sim"])
        return out

    def family_score(self, families: Sequence[str]) -> np.ndarray:
        """Per fold: mean over the given families of the family-mean VAF."""
        fams: dict[str, list[np.ndarray]] = {}
        for task, m in self.per_task.items():
            fam = task.split("-")[0] if "-" in task else task
            fams.setdefault(self.extra["family_of"].get(task, fam), []).append(np.array(m["vaf"]))
        per = [np.mean(v, axis=0) for f, v in fams.items() if f in families]
        return np.mean(per, axis=0)


def _mean_sd(v: Sequence[float]) -> tuple[float, float]:
    a = np.asarray(v, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def fold_keys(cycles: Sequence[GaitCycle], holdout: str) -> list[str]:
    if holdout not in ("subject", "group"):
        raise ValueError(f"holdout {holdout!r}; allowed: subject, group")
    keys: list[str] = []
    for c in cycles:
        k = getattr(c, holdout)
        if k not in keys:
            keys.append(k)
    if len(keys) < 2:
        raise ValueError(f"cross-validation by {holdout} needs at least 2, found {keys}")
    return keys


def cross_validate(cycles: Sequence[GaitCycle], config: FitConfig, holdout: str = "subject",
                   progress: Callable[[str], None] | None = None) -> CVResult:
    t0 = time.perf_counter()
    keys = fold_keys(cycles, holdout)
    per_task: dict[str, dict[str, list[float]]] = {}
    tasks = []
    for c in cycles:
        if c.task not in tasks:
            tasks.append(c.task)
    for task in tasks:
        per_task[task] = {"sim": [], "vaf": []}
    for i, key in enumerate(keys):
        train = [c for c in cycles if getattr(c, holdout) != key]
        test = [c for c in cycles if getattr(c, holdout) == key]
        res = fit(train, config)
        rows = score(res.coefficients, test, config.mode)
        for task in tasks:
            r = [x for x in rows if x["task"] == task]
            if r:
                per_task[task]["sim"].append(float(np.mean([x["sim"] for x in r])))
                per_task[task]["vaf"].append(float(np.mean([x["vaf"] for x in r])))
        if progress:
            progress(f"fold {i + 1}/{len(keys)} ({holdout} {key} held out)")
    trained = sorted({c.task for c in training_cycles(cycles, config)})
    return CVResult(config, holdout, keys, per_task, trained, time.perf_counter() - t0,
                    n_fits=len(keys), extra={"family_of": {c.task: c.family for c in cycles}})


LAM_GRID = tuple(float(x) for x in np.logspace(-4, 0, 9))


@dataclass
class Selection:
    best: FitConfig
    cv: CVResult
    table: list[dict]  # every configuration tried with its CV score
    rule: str
    seconds: float
    n_fits: int


def select(cycles: Sequence[GaitCycle], mode: str, holdout: str = "subject", *,
           lam_grid: Sequence[float] = LAM_GRID, weightings: Sequence[str] = WEIGHTINGS,
           stairs_weights: Sequence[float] = (1.0, 2.0),
           family_options: Sequence[tuple[str, ...] | None] | None = None,
           basis_sets: Sequence[str] = basis.BASIS_SETS,
           solver: str = "fista", progress: Callable[[str], None] | None = None) -> Selection:
    """Choose task weighting, Toe/Heel inclusion, Lambda and the basis set by cross-validation.

    Score per fold: mean over the target families (all but Toe/Heel) of the family-mean held-out
    VAF. Per basis set, the configuration with the best mean score wins; with >= 5 folds the
    largest Lambda within one standard error of it is taken instead (1-SE rule); with fewer folds
    the SE is too noisy to use, so the best Lambda is taken. The extended basis (more terms, a
    power leak in WOP) replaces the base one only if its per-fold gain over the base winner has a
    mean above its standard error (with 2 folds: it wins on both).
    """
    t0 = time.perf_counter()
    families = sorted({c.family for c in cycles})
    targets = [f for f in families if f not in EXTRA_FAMILIES]
    if not targets:
        targets = families
    if family_options is None:
        family_options = [tuple(targets)]
        if any(f in EXTRA_FAMILIES for f in families):
            family_options.append(None)
    n_folds = len(fold_keys(cycles, holdout))
    table: list[dict] = []
    results: dict[tuple, CVResult] = {}
    combos = [(bs, wt, sw, fo, lam) for bs in basis_sets for wt in weightings
              for sw in stairs_weights for fo in family_options for lam in lam_grid]
    n_fits = 0
    for i, (bs, wt, sw, fo, lam) in enumerate(combos):
        cfg = FitConfig(mode=mode, lam=lam, weighting=wt, stairs_weight=sw, train_families=fo,
                        solver=solver, basis=bs)
        cv = cross_validate(cycles, cfg, holdout)
        n_fits += cv.n_fits
        s = cv.family_score(targets)
        results[(bs, wt, sw, fo, lam)] = cv
        table.append({"basis": bs, "weighting": wt, "stairs_weight": sw,
                      "train_families": list(fo) if fo else "all", "lam": lam,
                      "score_mean": float(s.mean()),
                      "score_se": float(s.std(ddof=1) / math.sqrt(s.size)) if s.size > 1 else 0.0,
                      "score_folds": [float(x) for x in s]})
        if progress:
            progress(f"[{i + 1}/{len(combos)}] {mode} basis={bs} weighting={wt} stairs={sw:g} "
                     f"train={'all' if fo is None else '+'.join(fo)} lam={lam:.1e}: "
                     f"VAF {s.mean():.2f}")
    winners = {}
    for bs in basis_sets:
        rows = [r for r in table if r["basis"] == bs]
        best_row = max(rows, key=lambda r: r["score_mean"])
        same = [r for r in rows if (r["weighting"], r["stairs_weight"], r["train_families"]) ==
                (best_row["weighting"], best_row["stairs_weight"], best_row["train_families"])]
        if n_folds >= MIN_FOLDS_1SE:
            ok = [r for r in same
                  if r["score_mean"] >= best_row["score_mean"] - best_row["score_se"]]
            winners[bs] = max(ok, key=lambda r: r["lam"])
        else:
            winners[bs] = best_row
    if n_folds >= MIN_FOLDS_1SE:
        lam_rule = "the largest Lambda within one SE (over folds) of its best score (1-SE rule)"
    else:
        lam_rule = (f"the Lambda with the best mean score (only {n_folds} folds: the 1-SE rule "
                    f"needs >= {MIN_FOLDS_1SE})")
    chosen = winners[basis_sets[0]]
    for bs in basis_sets[1:]:
        gain = np.array(winners[bs]["score_folds"]) - np.array(chosen["score_folds"])
        se = float(gain.std(ddof=1) / math.sqrt(gain.size)) if gain.size > 1 else math.inf
        if gain.mean() > se:
            chosen = winners[bs]
    fo = None if chosen["train_families"] == "all" else tuple(chosen["train_families"])
    best = FitConfig(mode=mode, lam=chosen["lam"], weighting=chosen["weighting"],
                     stairs_weight=chosen["stairs_weight"], train_families=fo, solver=solver,
                     basis=chosen["basis"])
    cv = results[(best.basis, best.weighting, best.stairs_weight, fo, best.lam)]
    rule = ("score = mean over target families " + "/".join(targets) + " of held-out VAF; "
            "per basis set, best (weighting, stairs weight, training families) by mean score, "
            "then " + lam_rule)
    if len(basis_sets) > 1:
        rule += ("; a larger basis set replaces " + basis_sets[0] + " only if its per-fold "
                 "score gain over the " + basis_sets[0] + " winner has mean > SE")
    return Selection(best, cv, table, rule, time.perf_counter() - t0, n_fits)


def with_lam(config: FitConfig, lam: float) -> FitConfig:
    return replace(config, lam=lam)


def stderr_progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
