"""Fitting, scoring and (nested) cross-validation of controllers on normative gait cycles.

The fit (paper section III-B, design notes section 4):

    min  sum_k w_k ||Phi_k alpha - Y_k||^2 + w0 ||Phi(0) alpha||^2 + lam ||s * alpha||_1
    s.t. alpha_i <= 0 for dissipative terms
         E_k,h alpha <= 0 for every closed training cycle k and hip h    (energy = "per-cycle")

Phi_k holds the basis terms on cycle k's samples; missing samples (NaN moment) are left out of
the sums. E_k,h alpha is the net energy (J/kg) that the leak and dissipative terms deliver to
hip h over cycle k closed; conservative and gyroscopic terms deliver none by construction. So a
fitted controller takes no net energy out of the run-time tank on any training cycle.

Every cycle's Gram block Phi_k' Phi_k is computed once (Problem); a fit for any weighting and
any subset of cycles is then a weighted sum of blocks and one small solve. That keeps the
nested leave-one-subject-out cross-validation (thousands of fits) to seconds.
"""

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
FAMILY_ORDER = ("LG", "SA", "SD", "RA", "RD", "TOE", "HEEL")  # report order (Table I families)
WEIGHTINGS = ("per-cycle", "per-family")
ENERGY_MODES = ("per-cycle", "none")
MIN_FOLDS_1SE = 5
MIN_SCORED_FRACTION = 0.5  # a side is scored only if at least this share of it is present
MIN_BASIS_GAIN = 0.1  # VAF points per fold a larger basis set must gain to replace the smaller


@dataclass(frozen=True)
class FitConfig:
    mode: str
    lam: float = 1e-3
    weighting: str = "per-family"  # per-cycle: every subject x task equal; per-family: LG once
    stairs_weight: float = 1.0  # multiplier for SA and SD
    train_families: tuple[str, ...] | None = None  # None: every family in the data
    w0: float = 1.0  # weight of u(0, 0)^2
    solver: str = "auto"
    basis: str = "base"  # base | extended (adds the theta-only leak terms, basis.EXTENDED_ONLY)
    sa_flexion_scale: float = 1.0  # positive stair-ascent target torque x this (paper: > 1)
    # per-cycle: leak + damping net energy <= 0 per closed training cycle and hip (the fit then
    # draws nothing from the run-time tank on its own data); none: the leak terms are admitted
    # within the tank's budget only
    energy: str = "none"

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
    n_energy_rows: int = 0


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


def target(c: GaitCycle, sa_flexion_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """The torque the fit aims at: the normative moment, stair-ascent flexion scaled."""
    if c.family != "SA" or sa_flexion_scale == 1.0:
        return c.y_l, c.y_r
    k = sa_flexion_scale
    return np.where(c.y_l > 0, k * c.y_l, c.y_l), np.where(c.y_r > 0, k * c.y_r, c.y_r)


def closed_inputs(c: GaitCycle, need_phi: bool) -> tuple[np.ndarray, ...]:
    """The cycle made closed: each angle's end-to-start drift removed linearly over the stride
    (and its rate by the drift / stride time), so that energy per cycle is well defined."""
    x = [np.asarray(v, dtype=float) for v in c.inputs(need_phi)]
    ramp = np.arange(c.n) / c.n
    T = c.stride_time_s
    dl, dr, dp = c.drift
    x[0] = x[0] - dl * ramp
    x[1] = x[1] - dr * ramp
    x[2] = x[2] - dl / T
    x[3] = x[3] - dr / T
    if need_phi and c.phi is not None:
        x[4] = x[4] - dp * ramp
        x[5] = x[5] - dp / T
    return tuple(x)


def energy_ready(c: GaitCycle) -> bool:
    return (c.closed and math.isfinite(c.stride_time_s) and c.stride_time_s > 0
            and bool(np.all(c._kinematics_ok())))


def class_work(names: Sequence[str], inputs: Sequence[np.ndarray], dt: float
               ) -> tuple[np.ndarray, np.ndarray]:
    """Work (J/kg per unit coefficient) of each term on each hip over a closed, uniformly sampled
    path: (work_l, work_r), each of length len(names). Periodic rectangle rule (exact to
    rounding for smooth periodic paths)."""
    pl, pr = basis.design_matrix(list(names), *inputs)
    return (pl * inputs[2][:, None]).sum(axis=0) * dt, (pr * inputs[3][:, None]).sum(axis=0) * dt


def training_cycles(cycles: Sequence[GaitCycle], config: FitConfig) -> list[GaitCycle]:
    if config.train_families is None:
        return list(cycles)
    return [c for c in cycles if c.family in config.train_families]


def cycle_weights(cycles: Sequence[GaitCycle], config: FitConfig,
                  msq: Sequence[float] | None = None, n_valid: Sequence[int] | None = None
                  ) -> np.ndarray:
    """w_jk = m_jk / (sum m * N_jk * mean(Y_jk^2)): tasks and subjects count by m, not by size.

    N_jk is the number of samples present (both sides) and the mean is over them.
    """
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
        if msq is None or n_valid is None:
            yl, yr = target(c, config.sa_flexion_scale)
            y = np.concatenate([yl[c.valid_l], yr[c.valid_r]])
            ms, nv = (float(np.mean(y ** 2)) if y.size else 0.0), y.size
        else:
            ms, nv = msq[i], n_valid[i]
        out[i] = m[i] / (max(nv, 1) * max(ms, 1e-12))
    return out


class Problem:
    """Per-cycle Gram blocks, energy rows and design matrices for one mode and basis set."""

    def __init__(self, cycles: Sequence[GaitCycle], mode: str, basis_set: str = "base") -> None:
        self.cycles = list(cycles)
        self.mode = mode
        self.basis_set = basis_set
        self.names = [t.name for t in basis.fit_terms(mode, basis_set)]
        self.nonpos = np.array([basis.get(n).cls == "diss" for n in self.names])
        metered = np.array([basis.get(n).cls in ("leak", "diss") for n in self.names])
        # damping alone always passes (alpha <= 0): energy rows only where a leak term is fitted
        self.has_leak = any(basis.get(n).cls == "leak" for n in self.names)
        need_phi = mode == "phi"
        w = len(self.names)
        k = len(self.cycles)
        self.G = np.empty((k, w, w))
        self.design: list[tuple[np.ndarray, np.ndarray]] = []
        self.energy = np.zeros((k, 2, w))
        self.energy_ok = np.zeros(k, dtype=bool)
        self._c: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        for i, c in enumerate(self.cycles):
            pl, pr = basis.design_matrix(self.names, *c.inputs(need_phi))
            ml, mr = c.valid_l, c.valid_r
            self.design.append((pl, pr))
            self.G[i] = pl[ml].T @ pl[ml] + pr[mr].T @ pr[mr]
            if energy_ready(c):
                el, er = class_work(self.names, closed_inputs(c, need_phi),
                                    c.stride_time_s / c.n)
                self.energy[i, 0] = np.where(metered, el, 0.0)
                self.energy[i, 1] = np.where(metered, er, 0.0)
                self.energy_ok[i] = True
        z0l, z0r = basis.design_matrix(self.names, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self.G0 = z0l.T @ z0l + z0r.T @ z0r

    def rhs(self, sa_flexion_scale: float):
        """Per cycle: c_k = Phi_k' Y_k, Y_k'Y_k, mean(Y^2) and the number of samples present."""
        if sa_flexion_scale not in self._c:
            k, w = len(self.cycles), len(self.names)
            cs, yy, msq, nv = np.empty((k, w)), np.empty(k), np.empty(k), np.empty(k)
            for i, c in enumerate(self.cycles):
                yl, yr = target(c, sa_flexion_scale)
                ml, mr = c.valid_l, c.valid_r
                pl, pr = self.design[i]
                cs[i] = pl[ml].T @ yl[ml] + pr[mr].T @ yr[mr]
                y = np.concatenate([yl[ml], yr[mr]])
                yy[i] = float(y @ y)
                nv[i] = y.size
                msq[i] = float(np.mean(y ** 2)) if y.size else 0.0
            self._c[sa_flexion_scale] = (cs, yy, msq, nv)
        return self._c[sa_flexion_scale]

    def select_train(self, idx: Sequence[int], config: FitConfig) -> list[int]:
        if config.train_families is None:
            return list(idx)
        return [i for i in idx if self.cycles[i].family in config.train_families]

    def fit(self, idx: Sequence[int], config: FitConfig, x0: np.ndarray | None = None
            ) -> FitResult:
        """Fit on the cycles idx (after config.train_families)."""
        t0 = time.perf_counter()
        if config.energy not in ENERGY_MODES:
            raise ValueError(f"energy {config.energy!r}; allowed: {', '.join(ENERGY_MODES)}")
        train = self.select_train(idx, config)
        if not train:
            raise ValueError("no training cycles (check --tasks / the data)")
        cs, yy, msq, nv = self.rhs(config.sa_flexion_scale)
        w = cycle_weights([self.cycles[i] for i in train], config, msq[train], nv[train])
        G = np.einsum("k,kij->ij", w, self.G[train]) + config.w0 * self.G0
        c = w @ cs[train]
        bb = float(w @ yy[train])
        scale = np.sqrt(np.diag(G)).copy()
        scale[scale == 0.0] = 1.0
        Gs = G / np.outer(scale, scale)
        csc = c / scale
        C = None
        if config.energy == "per-cycle" and self.has_leak:
            rows = self.energy[[i for i in train if self.energy_ok[i]]].reshape(-1, len(scale))
            rows = rows / scale
            norm = np.linalg.norm(rows, axis=1)
            keep = norm > 1e-12 * max(1.0, float(norm.max(initial=0.0)))
            C = rows[keep] / norm[keep, None]
        sol = solvers.solve(Gs, csc, bb, config.lam, self.nonpos, C, config.solver, x0)
        alpha = sol.x / scale
        coefficients = {n: float(a) if sx != 0 else 0.0
                        for n, a, sx in zip(self.names, alpha, sol.x, strict=True)}
        n_rows = int(nv[train].sum())
        return FitResult(config, self.names, coefficients, sol.x, scale, sol, len(train),
                         n_rows, time.perf_counter() - t0,
                         0 if C is None else int(C.shape[0]))

    def predict(self, i: int, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pl, pr = self.design[i]
        return pl @ alpha, pr @ alpha

    def alpha(self, coefficients: dict[str, float]) -> np.ndarray:
        return np.array([coefficients.get(n, 0.0) for n in self.names])

    def score_cycles(self, idx: Sequence[int], coefficients: dict[str, float]) -> list[dict]:
        a = self.alpha(coefficients)
        out = []
        for i in idx:
            c = self.cycles[i]
            ul, ur = self.predict(i, a)
            row = score_one(c, ul, ur)
            if row is not None:
                out.append(row)
        return out


def score_one(c: GaitCycle, ul: np.ndarray, ur: np.ndarray) -> dict | None:
    """SIM and VAF of one cycle against its normative moment, the scored sides averaged.

    A side is scored on its samples present, and only if at least MIN_SCORED_FRACTION of it is
    present (the sides that LocoHub gives mostly missing, e.g. the stair contralateral moment,
    would score a fragment of the stride). None if no side qualifies.
    """
    sims, vafs = [], []
    for y, u, m in ((c.y_l, ul, c.valid_l), (c.y_r, ur, c.valid_r)):
        if m.sum() >= max(8, MIN_SCORED_FRACTION * c.n):
            sims.append(sim(y[m], u[m]))
            vafs.append(vaf(y[m], u[m]))
    if not sims:
        return None
    return {"subject": c.subject, "group": c.group, "task": c.task, "family": c.family,
            "sim": float(np.mean(sims)), "vaf": float(np.mean(vafs)), "sides": len(sims)}


def fit(cycles: Sequence[GaitCycle], config: FitConfig) -> FitResult:
    prob = Problem(cycles, config.mode, config.basis)
    t0 = time.perf_counter()
    res = prob.fit(range(len(prob.cycles)), config)
    res.seconds = time.perf_counter() - t0
    return res


def score(coefficients: dict[str, float], cycles: Sequence[GaitCycle], mode: str) -> list[dict]:
    """Per cycle: SIM and VAF, the scored sides averaged (see score_one)."""
    out = []
    for c in cycles:
        ul, ur = basis.evaluate_many(coefficients, *c.inputs(mode == "phi"))
        row = score_one(c, ul, ur)
        if row is not None:
            out.append(row)
    return out


def build_problem(cycles: Sequence[GaitCycle], config: FitConfig):
    """The stacked least-squares system with unit-norm columns, (A, b, scale, nonpos, names),
    and the energy rows C (scaled, unit-norm; None without the energy constraint). For the
    reference solver and tests; fits use the Gram form (Problem)."""
    prob = Problem(training_cycles(cycles, config), config.mode, config.basis)
    cs, yy, msq, nv = prob.rhs(config.sa_flexion_scale)
    w = cycle_weights(prob.cycles, config, msq, nv)
    blocks, rhs = [], []
    for wk, c, (pl, pr) in zip(w, prob.cycles, prob.design, strict=True):
        yl, yr = target(c, config.sa_flexion_scale)
        sw = math.sqrt(wk)
        blocks += [sw * pl[c.valid_l], sw * pr[c.valid_r]]
        rhs += [sw * yl[c.valid_l], sw * yr[c.valid_r]]
    z0l, z0r = basis.design_matrix(prob.names, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    sw0 = math.sqrt(config.w0)
    blocks += [sw0 * z0l, sw0 * z0r]
    rhs += [np.zeros(1), np.zeros(1)]
    A = np.vstack(blocks)
    b = np.concatenate(rhs)
    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0.0] = 1.0
    C = None
    if config.energy == "per-cycle" and prob.has_leak:
        rows = prob.energy[prob.energy_ok].reshape(-1, len(scale)) / scale
        norm = np.linalg.norm(rows, axis=1)
        keep = norm > 1e-12 * max(1.0, float(norm.max(initial=0.0)))
        C = rows[keep] / norm[keep, None]
    return A / scale, b, scale, prob.nonpos, prob.names, C


# ---------------------------------------------------------------- cross-validation


@dataclass
class CVResult:
    config: FitConfig | None  # None for nested CV: each fold chose its own
    holdout: str
    folds: list[str]
    # task -> {"sim": [...per fold], "vaf": [...], "folds": [fold key of each entry]}
    per_task: dict[str, dict[str, list]]
    trained_tasks: list[str]
    seconds: float
    n_fits: int = 0
    extra: dict = field(default_factory=dict)

    def _summ(self, table: dict[str, dict[str, list[float]]]) -> dict[str, dict[str, float]]:
        out = {}
        for key, m in table.items():
            out[key] = {f"{k}_{stat}": v for k in ("sim", "vaf")
                        for stat, v in zip(("mean", "sd"), _mean_sd(m[k]), strict=True)}
            out[key]["n_folds"] = len(m["sim"])
        return out

    def by_family(self) -> dict[str, dict[str, list]]:
        """Per family, per fold: the mean over the family's tasks held out in that fold."""
        fam_of = self.extra["family_of"]
        fams: dict[str, dict[str, dict[str, list[float]]]] = {}
        for task, m in self.per_task.items():
            f = fam_of.get(task, task)
            per = fams.setdefault(f, {"sim": {}, "vaf": {}})
            for k in ("sim", "vaf"):
                for fold, v in zip(m["folds"], m[k], strict=True):
                    per[k].setdefault(fold, []).append(v)
        out: dict[str, dict[str, list]] = {}
        for f in sorted(fams, key=_family_rank):
            folds = sorted(fams[f]["sim"], key=self.folds.index)
            out[f] = {"sim": [float(np.mean(fams[f]["sim"][k])) for k in folds],
                      "vaf": [float(np.mean(fams[f]["vaf"][k])) for k in folds],
                      "folds": folds}
        return out

    def summary(self) -> dict[str, dict[str, float]]:
        """Per family (LG, SA, SD, RA, RD, ...): mean and SD over held-out folds."""
        return self._summ(self.by_family())

    def task_summary(self) -> dict[str, dict[str, float]]:
        """Per task (condition) as in the data, e.g. LG-N, LG-S for Bovi."""
        return self._summ(self.per_task)

    def family_score(self, families: Sequence[str]) -> np.ndarray:
        """Per fold: mean over the given families of the family-mean VAF."""
        fam = self.by_family()
        per = [np.array(fam[f]["vaf"]) for f in families if f in fam]
        return np.mean(per, axis=0)


def _family_rank(f: str) -> tuple[int, str]:
    return (FAMILY_ORDER.index(f) if f in FAMILY_ORDER else len(FAMILY_ORDER), f)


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


class Study:
    """Cross-validation over one set of cycles, with cached problems per basis set.

    `scored` are the cycles folds are made of (held out and scored); `extra_train` cycles are
    added to every training set and never scored (e.g. a second data set under test).
    """

    def __init__(self, scored: Sequence[GaitCycle], mode: str, holdout: str = "subject",
                 extra_train: Sequence[GaitCycle] = ()) -> None:
        self.mode = mode
        self.holdout = holdout
        self.cycles = list(scored) + list(extra_train)
        self.n_scored = len(scored)
        self.keys = fold_keys(scored, holdout)
        self._problems: dict[str, Problem] = {}
        self.key_of = [getattr(c, holdout) if i < self.n_scored else None
                       for i, c in enumerate(self.cycles)]
        self.n_fits = 0

    def problem(self, basis_set: str) -> Problem:
        if basis_set not in self._problems:
            self._problems[basis_set] = Problem(self.cycles, self.mode, basis_set)
        return self._problems[basis_set]

    def indices(self, keys: Sequence[str] | None = None, exclude: Sequence[str] = ()
                ) -> list[int]:
        """Scored cycles of the given fold keys (all if None) minus `exclude`, plus extras."""
        out = []
        for i, k in enumerate(self.key_of):
            if k is None:
                out.append(i)
            elif (keys is None or k in keys) and k not in exclude:
                out.append(i)
        return out

    def held_out(self, key: str) -> list[int]:
        return [i for i, k in enumerate(self.key_of) if k == key]

    def fit(self, keys: Sequence[str] | None, config: FitConfig, x0=None) -> FitResult:
        self.n_fits += 1
        return self.problem(config.basis).fit(self.indices(keys), config, x0)

    def cross_validate(self, config: FitConfig, keys: Sequence[str] | None = None,
                       progress: Callable[[str], None] | None = None) -> CVResult:
        """Leave-one-out over `keys` (default: all) with one fixed configuration."""
        t0 = time.perf_counter()
        keys = list(self.keys if keys is None else keys)
        prob = self.problem(config.basis)
        per_task: dict[str, dict[str, list]] = {}
        for j, key in enumerate(keys):
            res = self.fit([k for k in keys if k != key], config)
            for row in prob.score_cycles(self.held_out(key), res.coefficients):
                m = per_task.setdefault(row["task"], {"sim": [], "vaf": [], "folds": []})
                m["sim"].append(row["sim"])
                m["vaf"].append(row["vaf"])
                m["folds"].append(key)
            if progress:
                progress(f"fold {j + 1}/{len(keys)} ({self.holdout} {key} held out)")
        trained = sorted({c.task for c in training_cycles(self.cycles, config)})
        return CVResult(config, self.holdout, keys, per_task, trained, time.perf_counter() - t0,
                        n_fits=len(keys), extra={"family_of": {c.task: c.family
                                                               for c in self.cycles}})

    def select(self, keys: Sequence[str] | None = None, *,
               lam_grid: Sequence[float] | None = None,
               weightings: Sequence[str] = WEIGHTINGS,
               stairs_weights: Sequence[float] = (1.0, 2.0),
               family_options: Sequence[tuple[str, ...] | None] | None = None,
               basis_sets: Sequence[str] = basis.BASIS_SETS, base: FitConfig | None = None,
               progress: Callable[[str], None] | None = None) -> Selection:
        """Choose weighting, training families, Lambda and the basis set by leave-one-out over
        `keys` (see `select` for the rule)."""
        t0 = time.perf_counter()
        n0 = self.n_fits
        keys = list(self.keys if keys is None else keys)
        lam_grid = tuple(LAM_GRID if lam_grid is None else lam_grid)
        base = base or FitConfig(mode=self.mode)
        cyc = [self.cycles[i] for i in self.indices(keys)]
        families = sorted({c.family for c in cyc}, key=_family_rank)
        targets = [f for f in families if f not in EXTRA_FAMILIES] or families
        if family_options is None:
            family_options = [tuple(targets)]
            if any(f in EXTRA_FAMILIES for f in families):
                family_options.append(None)
        weightings = _distinct_weightings(cyc, weightings)
        table: list[dict] = []
        results: dict[tuple, CVResult] = {}
        combos = [(bs, wt, sw, fo) for bs in basis_sets for wt in weightings
                  for sw in stairs_weights for fo in family_options]
        for i, (bs, wt, sw, fo) in enumerate(combos):
            # Lambda from large to small: each fit starts from the previous one's solution
            per_fold: dict[str, list[dict]] = {k: [] for k in keys}
            x0s: dict[str, np.ndarray | None] = {k: None for k in keys}
            rows_by_lam: dict[float, dict] = {}
            for lam in sorted(lam_grid, reverse=True):
                cfg = replace(base, lam=lam, weighting=wt, stairs_weight=sw, train_families=fo,
                              basis=bs)
                prob = self.problem(bs)
                per_task: dict[str, dict[str, list]] = {}
                for key in keys:
                    res = self.fit([k for k in keys if k != key], cfg, x0s[key])
                    x0s[key] = res.scaled
                    for row in prob.score_cycles(self.held_out(key), res.coefficients):
                        m = per_task.setdefault(row["task"], {"sim": [], "vaf": [], "folds": []})
                        m["sim"].append(row["sim"])
                        m["vaf"].append(row["vaf"])
                        m["folds"].append(key)
                    per_fold[key].append(res.coefficients)
                trained = sorted({c.task for c in training_cycles(cyc, cfg)})
                cv = CVResult(cfg, self.holdout, keys, per_task, trained, 0.0, n_fits=len(keys),
                              extra={"family_of": {c.task: c.family for c in self.cycles}})
                s = cv.family_score(targets)
                results[(bs, wt, sw, fo, lam)] = cv
                rows_by_lam[lam] = {
                    "basis": bs, "weighting": wt, "stairs_weight": sw,
                    "train_families": list(fo) if fo else "all", "lam": lam,
                    "score_mean": float(s.mean()),
                    "score_se": float(s.std(ddof=1) / math.sqrt(s.size)) if s.size > 1 else 0.0,
                    "score_folds": [float(x) for x in s]}
            table += [rows_by_lam[lam] for lam in lam_grid]
            if progress:
                best = max(rows_by_lam.values(), key=lambda r: r["score_mean"])
                progress(f"[{i + 1}/{len(combos)}] {self.mode} basis={bs} weighting={wt} "
                         f"stairs={sw:g} train={'all' if fo is None else '+'.join(fo)}: best VAF "
                         f"{best['score_mean']:.2f} at lam {best['lam']:.1e}")
        chosen, rule = _choose(table, basis_sets, len(keys), targets)
        fo = None if chosen["train_families"] == "all" else tuple(chosen["train_families"])
        cfg = replace(base, lam=chosen["lam"], weighting=chosen["weighting"],
                      stairs_weight=chosen["stairs_weight"], train_families=fo,
                      basis=chosen["basis"])
        cv = results[(cfg.basis, cfg.weighting, cfg.stairs_weight, fo, cfg.lam)]
        return Selection(cfg, cv, table, rule, time.perf_counter() - t0, self.n_fits - n0)

    def nested(self, progress: Callable[[str], None] | None = None, **select_kw) -> NestedCV:
        """Nested leave-one-out: per outer fold, the configuration is selected by leave-one-out
        on the training folds only, fitted on them and scored on the held-out fold."""
        t0 = time.perf_counter()
        n0 = self.n_fits
        per_task: dict[str, dict[str, list]] = {}
        chosen: list[dict] = []
        for j, key in enumerate(self.keys):
            inner = [k for k in self.keys if k != key]
            sel = self.select(inner, **select_kw)
            res = self.fit(inner, sel.best)
            prob = self.problem(sel.best.basis)
            for row in prob.score_cycles(self.held_out(key), res.coefficients):
                m = per_task.setdefault(row["task"], {"sim": [], "vaf": [], "folds": []})
                m["sim"].append(row["sim"])
                m["vaf"].append(row["vaf"])
                m["folds"].append(key)
            chosen.append({"held_out": key, **sel.best.describe(),
                           "nonzero": sum(1 for v in res.coefficients.values() if v != 0.0)})
            if progress:
                progress(f"{self.mode}: outer fold {j + 1}/{len(self.keys)} ({key} held out): "
                         f"lam {sel.best.lam:.1e}, basis {sel.best.basis}, stairs x"
                         f"{sel.best.stairs_weight:g}")
        cv = CVResult(None, self.holdout, list(self.keys), per_task,
                      sorted({c.task for c in self.cycles}), time.perf_counter() - t0,
                      n_fits=self.n_fits - n0,
                      extra={"family_of": {c.task: c.family for c in self.cycles}})
        return NestedCV(cv, chosen)


def _distinct_weightings(cycles: Sequence[GaitCycle], weightings: Sequence[str]) -> list[str]:
    """Drop weightings that give the same weights as an earlier one on these cycles (with one
    task per family and subject, per-family equals per-cycle)."""
    out: list[str] = []
    seen: list[np.ndarray] = []
    for wt in weightings:
        w = cycle_weights(cycles, FitConfig(mode="wop", weighting=wt), [1.0] * len(cycles),
                          [1] * len(cycles))
        if not any(np.allclose(w, s, rtol=1e-12, atol=0) for s in seen):
            out.append(wt)
            seen.append(w)
    return out


def _choose(table: list[dict], basis_sets: Sequence[str], n_folds: int,
            targets: Sequence[str]) -> tuple[dict, str]:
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
        if gain.mean() > max(se, MIN_BASIS_GAIN):
            chosen = winners[bs]
    rule = ("score = mean over target families " + "/".join(targets) + " of held-out VAF; "
            "per basis set, best (weighting, stairs weight, training families) by mean score, "
            "then " + lam_rule)
    if len(basis_sets) > 1:
        rule += ("; a larger basis set replaces " + basis_sets[0] + " only if its per-fold "
                 "score gain over the " + basis_sets[0] + f" winner has mean > SE and > "
                 f"{MIN_BASIS_GAIN:g}")
    return chosen, rule


LAM_GRID = tuple(float(x) for x in np.logspace(-4, 0, 9))


@dataclass
class Selection:
    best: FitConfig
    cv: CVResult
    table: list[dict]  # every configuration tried with its CV score
    rule: str
    seconds: float
    n_fits: int


@dataclass
class NestedCV:
    cv: CVResult
    chosen: list[dict]  # per outer fold: the configuration its inner selection chose


def cross_validate(cycles: Sequence[GaitCycle], config: FitConfig, holdout: str = "subject",
                   progress: Callable[[str], None] | None = None) -> CVResult:
    return Study(cycles, config.mode, holdout).cross_validate(config, progress=progress)


def select(cycles: Sequence[GaitCycle], mode: str, holdout: str = "subject", *,
           lam_grid: Sequence[float] = LAM_GRID, weightings: Sequence[str] = WEIGHTINGS,
           stairs_weights: Sequence[float] = (1.0, 2.0),
           family_options: Sequence[tuple[str, ...] | None] | None = None,
           basis_sets: Sequence[str] = basis.BASIS_SETS,
           solver: str = "auto", progress: Callable[[str], None] | None = None) -> Selection:
    """Choose task weighting, Toe/Heel inclusion, Lambda and the basis set by cross-validation.

    Score per fold: mean over the target families (all but Toe/Heel) of the family-mean held-out
    VAF. Per basis set, the configuration with the best mean score wins; with >= 5 folds the
    largest Lambda within one standard error of it is taken instead (1-SE rule); with fewer folds
    the SE is too noisy to use, so the best Lambda is taken. The extended basis (more terms, a
    power leak in WOP) replaces the base one only if its per-fold gain over the base winner has a
    mean above its standard error (with 2 folds: it wins on both).
    """
    return Study(cycles, mode, holdout).select(
        lam_grid=lam_grid, weightings=weightings, stairs_weights=stairs_weights,
        family_options=family_options, basis_sets=basis_sets,
        base=FitConfig(mode=mode, solver=solver), progress=progress)


def with_lam(config: FitConfig, lam: float) -> FitConfig:
    return replace(config, lam=lam)


def stderr_progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
