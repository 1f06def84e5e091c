"""movex-fit passivity: the energy a controller delivers per closed cycle, before a person wears it.

Three views, all per closed cycle (the wearer's motion comes back to where it started):

1. data cycles: each normative cycle made closed (fitting.closed_inputs), energy per term class;
2. a fixed, seeded set of adversarial closed loops: random multi-harmonic hip and pelvis motions
   over the range of motion, integrated continuously (periodic rule on 2048 samples, exact to
   rounding for these smooth loops), per term class;
3. the same loops through the safety layer (SafetyLayer at 500 Hz with the configured limits,
   saturation active at the given LOA x mass, the energy tanks on), with the energy the command
   delivers, what the tanks booked, and the residual the tanks did not account for.

Energies of views 1 and 2 are in J/kg (per kg of the controller's N*m/kg, i.e. before LOA x
mass); view 3 in J at the given LOA x mass. Positive = delivered to the wearer.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from movexd.config import Config, LimitsConfig, load_config
from movexd.controller import basis
from movexd.controller.files import ControllerSpec
from movexd.safety import NO_OUTPUT, FaultKind, Mode, SafetyLayer
from movexd.tools.fit import fitting
from movexd.tools.fit.data import GaitCycle

CLASSES = ("cons", "gyro", "diss", "leak")
LOOP_SAMPLES = 2048
TICK_S = 0.002
DEFAULT_LOA_MASS_KG = 60.0  # loa_max 60 % x 100 kg: saturation active on most loops
MAX_LOOP_S = 30.0  # a loop through the safety layer runs until the tanks settle, at most this
FADED = 0.1  # a run ends "faded out" when the leak share is below this


@dataclass(frozen=True)
class Loop:
    """A closed motion: hip angles and pelvis angle as Fourier series over one period."""

    period_s: float
    mean: tuple[float, float, float]  # theta_l, theta_r, psi (rad)
    harmonics: tuple[tuple[tuple[float, float], ...], ...]  # per signal: (cos, sin) per k

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, ...]:
        """(theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi) at times t."""
        vals, rates = [], []
        w0 = 2.0 * math.pi / self.period_s
        for m, hs in zip(self.mean, self.harmonics, strict=True):
            v = np.full_like(t, m, dtype=float)
            d = np.zeros_like(t, dtype=float)
            for k, (a, b) in enumerate(hs, start=1):
                w = k * w0
                v += a * np.cos(w * t) + b * np.sin(w * t)
                d += w * (-a * np.sin(w * t) + b * np.cos(w * t))
            vals.append(v)
            rates.append(d)
        tl, tr, ps = vals
        dl, dr, dps = rates
        return tl, tr, dl, dr, tr + ps, dr + dps


def adversarial_loops(n: int, seed: int, limits: LimitsConfig | None = None) -> list[Loop]:
    """n closed loops from a fixed seed, inside the range of motion and the velocity limit.

    A third are gait-like (hips in antiphase), a third in phase (squats, jumps), a third free;
    the pelvis moves with each. Periods 0.5..2.5 s, up to 3 harmonics.
    """
    lim = limits or LimitsConfig()
    rng = np.random.default_rng(seed)
    out: list[Loop] = []
    while len(out) < n:
        kind = len(out) % 3
        T = float(rng.uniform(0.5, 2.5))
        nh = int(rng.integers(1, 4))
        amp = float(rng.uniform(0.05, 0.7))
        base = [[(float(a), float(b)) for a, b in rng.normal(0, 1, (nh, 2)) * amp / (1 + np.arange(
            nh))[:, None]] for _ in range(3)]
        if kind == 0:  # antiphase: the left hip is the right half a period later (odd k flip)
            base[0] = [((-1) ** k * a, (-1) ** k * b) for k, (a, b) in enumerate(base[1], 1)]
        elif kind == 1:
            base[0] = [(a * 0.9, b * 0.9) for a, b in base[1]]
        base[2] = [(a * 0.3, b * 0.3) for a, b in base[2]]  # pelvis: smaller
        mean = (float(rng.uniform(-0.2, 0.8)), float(rng.uniform(-0.2, 0.8)),
                float(rng.uniform(-0.3, 0.3)))
        loop = Loop(T, mean, tuple(tuple(h) for h in base))
        x = loop.sample(np.linspace(0.0, T, 512, endpoint=False))
        ok = (np.all((x[0] >= lim.theta_min_rad) & (x[0] <= lim.theta_max_rad))
              and np.all((x[1] >= lim.theta_min_rad) & (x[1] <= lim.theta_max_rad))
              and np.all((x[4] >= lim.phi_min_rad) & (x[4] <= lim.phi_max_rad))
              and max(np.abs(x[2]).max(), np.abs(x[3]).max(), np.abs(x[5]).max())
              <= 0.8 * lim.max_velocity_rad_s)
        if ok:
            out.append(loop)
    return out


def class_energy(spec: ControllerSpec, inputs: Sequence[np.ndarray], dt: float
                 ) -> dict[str, float]:
    """Net energy (J/kg, both hips) per term class over a closed, uniformly sampled path."""
    nz = spec.nonzero
    names = list(nz)
    out = {c: 0.0 for c in CLASSES}
    if not names:
        return out
    wl, wr = fitting.class_work(names, inputs, dt)
    for n, a, el, er in zip(names, (nz[k] for k in names), wl, wr, strict=True):
        out[basis.get(n).cls] += a * (el + er)
    return out


def _total(e: dict[str, float]) -> float:
    return float(sum(e.values()))


def data_cycle_energy(spec: ControllerSpec, cycles: Sequence[GaitCycle]) -> dict[str, dict]:
    need_phi = spec.mode == "phi"
    per: dict[str, list[dict[str, float]]] = {}
    open_: dict[str, int] = {}
    for c in cycles:
        if not fitting.energy_ready(c):
            open_[c.task] = open_.get(c.task, 0) + 1
            continue
        e = class_energy(spec, fitting.closed_inputs(c, need_phi), c.stride_time_s / c.n)
        per.setdefault(c.task, []).append(e)
    out: dict[str, dict] = {}
    for task in dict.fromkeys([c.task for c in cycles]):
        es = per.get(task, [])
        tot = [_total(e) for e in es]
        out[task] = {"n": len(es), "open_cycles": open_.get(task, 0),
                     "worst_j_per_kg": max(tot) if tot else None,
                     "mean_j_per_kg": float(np.mean(tot)) if tot else None,
                     "by_class_mean": {k: float(np.mean([e[k] for e in es])) for k in CLASSES}
                     if es else {}}
    return out


def loop_energies(spec: ControllerSpec, loops: Sequence[Loop]) -> dict:
    totals: list[float] = []
    by: dict[str, list[float]] = {k: [] for k in CLASSES}
    for lp in loops:
        t = np.arange(LOOP_SAMPLES) * lp.period_s / LOOP_SAMPLES
        e = class_energy(spec, lp.sample(t), lp.period_s / LOOP_SAMPLES)
        totals.append(_total(e))
        for k in CLASSES:
            by[k].append(e[k])
    a = np.array(totals)
    return {"n": len(loops), "worst_j_per_kg": float(a.max()), "mean_j_per_kg": float(a.mean()),
            "max_abs_j_per_kg": float(np.abs(a).max()),
            "injecting_fraction": float(np.mean(a > 1e-9)),
            "by_class": {k: {"worst_j_per_kg": float(np.max(v)), "mean_j_per_kg":
                             float(np.mean(v)), "max_abs_j_per_kg": float(np.max(np.abs(v)))}
                         for k, v in by.items()}}


def _run_closed(ev, mode: Mode, xs: Sequence[np.ndarray], cfg: Config, loa: float,
                mass: float) -> dict:
    """Repeat one closed path (samples on the tick grid) through a fresh SafetyLayer until the
    tanks settle, a fault, or MAX_LOOP_S. Energies in J; per complete period, the energy the
    command delivered and what the tanks booked (their difference is what the tanks missed:
    over whole periods the lossless part delivers nothing)."""
    n = len(xs[0])
    layer = SafetyLayer(cfg.limits, cfg.ramps, mass, passivity=cfg.passivity)
    layer.loa = layer.loa_target = loa
    layer.arm()
    layer.request_mode(mode)
    s0 = tuple(float(v[0]) for v in xs)
    out0 = ev(s0[0], s0[1], 0.0, 0.0, s0[4], 0.0)
    for _ in range(round(2.0 * cfg.ramps.mode_crossfade_s / TICK_S)):  # fade in, at rest
        layer.step(TICK_S, *_args(mode, out0), 0.0, 0.0)
    tank = layer.tank
    cols = [np.asarray(v, dtype=float).tolist() for v in xs]
    delivered_total = 0.0
    unaccounted = 0.0
    saturated = ticks = periods = 0
    first_period_j = first_take_j = None
    settled = False
    residual_after_first = residual_last = None
    while ticks * TICK_S < MAX_LOOP_S and layer.fault is None and not settled:
        books_before = tank.drawn_j - tank.refilled_j + tank.residual_j + tank.stored_j
        tank_before = tank.drawn_j - tank.refilled_j
        level_before = tank.level_j
        delivered = 0.0
        for i in range(n):
            tl, tr, dl, dr, ph, dph = (c[i] for c in cols)
            t_l, t_r = layer.step(TICK_S, *_args(mode, ev(tl, tr, dl, dr, ph, dph)), dl, dr)
            if layer.fault is not None:
                break
            delivered += (t_l * dl + t_r * dr) * TICK_S
            saturated += layer.saturation < 1.0
            ticks += 1
        delivered_total += delivered
        if layer.fault is not None:
            break  # a partial period
        books = tank.drawn_j - tank.refilled_j + tank.residual_j + tank.stored_j - books_before
        unaccounted += delivered - books
        if first_period_j is None:
            first_period_j = delivered
            first_take_j = tank.drawn_j - tank.refilled_j - tank_before
            residual_after_first = tank.residual_j
        periods += 1
        residual_last = tank.residual_j
        settled = periods >= 2 and abs(tank.level_j - level_before) < \
            1e-3 * tank.capacity_j
    # the lossless part's ledger over whole periods at constant gain (same phase at both ends)
    lossless_j = 0.0
    if residual_after_first is not None and residual_last is not None and periods >= 2:
        lossless_j = residual_last - residual_after_first
    return {"delivered_j": delivered_total, "unaccounted_j": unaccounted,
            "lossless_j": lossless_j,
            "first_period_j": first_period_j, "first_period_tank_j": first_take_j,
            "fault": None if layer.fault is None else layer.fault.kind.value,
            "periods": periods, "seconds": ticks * TICK_S,
            "saturated_fraction": saturated / max(ticks, 1),
            "end_fade": tank.fade, "capacity_j": tank.capacity_j}


def _gains(cfg: Config, loa_mass_kg: float) -> tuple[float, float]:
    loa = min(cfg.limits.loa_max, 1.0)
    mass = loa_mass_kg / loa
    if not 20.0 <= mass <= 150.0:
        loa = min(1.0, loa_mass_kg / 100.0)
        mass = loa_mass_kg / loa
    return loa, mass


def _summary(rows: list[dict], loa_mass_kg: float, loa: float, mass: float, cfg: Config
             ) -> dict:
    d = np.array([r["delivered_j"] for r in rows])
    un = np.array([r["unaccounted_j"] for r in rows])
    cap = cfg.passivity.tank_capacity_j
    return {"loa_mass_kg": loa_mass_kg, "loa": loa, "body_mass_kg": mass,
            "torque_limit_nm": cfg.limits.torque_limit_nm, "n": len(rows),
            "worst_j": float(d.max()), "mean_j": float(d.mean()),
            "tank_capacity_j": cap,
            "worst_unaccounted_j": float(np.abs(un).max()),
            "worst_unaccounted_j_per_kg": float(np.abs(un).max()) / loa_mass_kg,
            "worst_lossless_j_per_kg": float(max(abs(r["lossless_j"]) for r in rows))
            / loa_mass_kg,
            "saturated_fraction": float(np.mean([r["saturated_fraction"] for r in rows])),
            "passivity_faults": sum(r["fault"] == FaultKind.PASSIVITY.value for r in rows),
            "other_faults": sum(r["fault"] not in (None, FaultKind.PASSIVITY.value)
                                for r in rows),
            "faded_out": sum(r["end_fade"] < FADED for r in rows)}


def through_safety(spec: ControllerSpec, loops: Sequence[Loop], cfg: Config,
                   loa_mass_kg: float) -> dict:
    """Each loop through the safety layer at LOA x mass, saturation and tanks active."""
    ev = spec.compile()
    mode = Mode.PHI if spec.mode == "phi" else Mode.WOP
    loa, mass = _gains(cfg, loa_mass_kg)
    rows = []
    for lp in loops:
        n = max(8, round(lp.period_s / TICK_S))  # a whole number of ticks per period
        xs = Loop(n * TICK_S, lp.mean, lp.harmonics).sample(np.arange(n) * TICK_S)
        rows.append(_run_closed(ev, mode, xs, cfg, loa, mass))
    return _summary(rows, loa_mass_kg, loa, mass, cfg)


def _on_ticks(x: np.ndarray, n_out: int) -> np.ndarray:
    """A closed cycle's samples resampled periodically (Fourier) onto n_out ticks."""
    return np.fft.irfft(np.fft.rfft(x), n_out) * (n_out / x.shape[0]) if n_out % 2 == 0 else \
        np.interp(np.arange(n_out) / n_out, np.arange(x.shape[0]) / x.shape[0], x, period=1.0)


def data_through_safety(spec: ControllerSpec, cycles: Sequence[GaitCycle], cfg: Config,
                        loa_mass_kg: float) -> dict[str, dict]:
    """Each closed data cycle repeated as steady walking through the safety layer: energy per
    stride (J), what the tanks book per stride, and how the session ends (faded, fault)."""
    ev = spec.compile()
    mode = Mode.PHI if spec.mode == "phi" else Mode.WOP
    loa, mass = _gains(cfg, loa_mass_kg)
    per: dict[str, list[dict]] = {}
    for c in cycles:
        if not fitting.energy_ready(c):
            continue
        n = 2 * max(4, round(c.stride_time_s / TICK_S / 2))
        xs = [_on_ticks(np.asarray(v, dtype=float), n)
              for v in fitting.closed_inputs(c, spec.mode == "phi")]
        per.setdefault(c.task, []).append(_run_closed(ev, mode, xs, cfg, loa, mass))
    out = {}
    for task, rows in per.items():
        fp = [r["first_period_j"] for r in rows if r["first_period_j"] is not None]
        ft = [r["first_period_tank_j"] for r in rows if r["first_period_tank_j"] is not None]
        out[task] = {"n": len(rows), "stride_j_mean": float(np.mean(fp)) if fp else None,
                     "stride_tank_j_mean": float(np.mean(ft)) if ft else None,
                     "passivity_faults": sum(r["fault"] == "passivity" for r in rows),
                     "faded_out": sum(r["end_fade"] < FADED for r in rows),
                     "seconds_mean": float(np.mean([r["seconds"] for r in rows])),
                     "worst_unaccounted_j": float(max(abs(r["unaccounted_j"]) for r in rows))}
    return out


def _args(mode: Mode, out: tuple[float, ...]) -> tuple[tuple[float, ...], tuple[float, ...]]:
    return (out, NO_OUTPUT) if mode is Mode.WOP else (NO_OUTPUT, out)


def report(spec: ControllerSpec, cycles: Sequence[GaitCycle], *, n_loops: int = 1000,
           seed: int = 2023, loa_mass_kg: float | None = None, config_path: str | None = None,
           safety_loops: int | None = None) -> dict:
    cfg = load_config(config_path, check_files=False) if config_path else Config()
    ev = spec.compile()
    standing = ev(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    loops = adversarial_loops(n_loops, seed, cfg.limits)
    data = data_cycle_energy(spec, cycles)
    lm = DEFAULT_LOA_MASS_KG if loa_mass_kg is None else float(loa_mass_kg)
    if not 1.0 <= lm <= 150.0:
        raise ValueError(f"--loa-mass-kg: {lm}; allowed: 1 .. 150")
    safety_set = loops if safety_loops is None else loops[:max(1, safety_loops)]
    ts = through_safety(spec, safety_set, cfg, lm)
    if cycles:
        ts["data_cycles"] = data_through_safety(spec, cycles, cfg, lm)
    return {"mode": spec.mode, "seed": seed,
            "standing_u_nm_kg": [standing[0], standing[1]],
            "data_cycles": {t: d["worst_j_per_kg"] for t, d in data.items()},
            "data_cycles_detail": data,
            "random_loops": loop_energies(spec, loops),
            "through_safety": ts}


def render(rep: dict) -> str:
    lines = [f"controller {rep['controller']} ({rep['mode'].upper()})",
             f"standing straight (theta = phi = 0, still): u = {rep['standing_u_nm_kg'][0]:+.4g}, "
             f"{rep['standing_u_nm_kg'][1]:+.4g} N*m/kg"]
    if rep["data_cycles_detail"]:
        lines.append("data cycles, net energy per closed cycle [J/kg], both hips:")
        for task, d in rep["data_cycles_detail"].items():
            if d["n"]:
                cls = ", ".join(f"{k} {v:+.3g}" for k, v in d["by_class_mean"].items())
                lines.append(f"  {task}: worst {d['worst_j_per_kg']:+.4f}, mean "
                             f"{d['mean_j_per_kg']:+.4f} (n={d['n']}; mean by class: {cls})"
                             + (f"; {d['open_cycles']} open cycles skipped"
                                if d["open_cycles"] else ""))
            else:
                lines.append(f"  {task}: no closed cycle ({d['open_cycles']} open)")
    r = rep["random_loops"]
    lines.append(f"adversarial closed loops (n={r['n']}, seed {rep['seed']}): worst "
                 f"{r['worst_j_per_kg']:+.3g} J/kg, mean {r['mean_j_per_kg']:+.3g}, max |.| "
                 f"{r['max_abs_j_per_kg']:.3g}, injecting {100 * r['injecting_fraction']:.0f} %")
    for k, v in r["by_class"].items():
        lines.append(f"  {k}: worst {v['worst_j_per_kg']:+.3g}, mean {v['mean_j_per_kg']:+.3g}")
    s = rep["through_safety"]
    lines.append(f"through the safety layer at LOA x mass {s['loa_mass_kg']:g} kg (torque limit "
                 f"{s['torque_limit_nm']:g} N*m, saturated {100 * s['saturated_fraction']:.0f} % "
                 f"of ticks), n={s['n']}: worst delivered {s['worst_j']:+.3f} J, mean "
                 f"{s['mean_j']:+.3f} J; tank {s['tank_capacity_j']:g} J; not accounted by the "
                 "tank "
                 f"{s['worst_unaccounted_j']:.2e} J; lossless part per whole period "
                 f"{s['worst_lossless_j_per_kg']:.1e} J/kg; passivity faults "
                 f"{s['passivity_faults']}, "
                 f"faded out {s['faded_out']}")
    for task, d in s.get("data_cycles", {}).items():
        lines.append(f"  {task} walked on (n={d['n']}): {d['stride_j_mean']:+.2f} J per stride "
                     f"delivered, {d['stride_tank_j_mean']:+.2f} J per stride from the tank; "
                     f"faded out {d['faded_out']}, passivity faults {d['passivity_faults']} "
                     f"within {d['seconds_mean']:.0f} s")
    return "\n".join(lines)
