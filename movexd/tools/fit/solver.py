"""The convex fit: min ||A x - b||^2 + lam ||x||_1  subject to x[i] <= 0 for i in nonpos.

A has unit-norm columns (see fitting.build_problem). FISTA (numpy, default) works on the w x w
Gram matrix, with adaptive restart, then polishes the active set exactly; cvxpy + Clarabel is the
reference. Both are deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Solution:
    x: np.ndarray
    objective: float
    iterations: int
    kkt_residual: float
    solver: str


def objective(A: np.ndarray, b: np.ndarray, lam: float, x: np.ndarray) -> float:
    r = A @ x - b
    return float(r @ r + lam * np.abs(x).sum())


def kkt_residual(G: np.ndarray, c: np.ndarray, lam: float, x: np.ndarray,
                 nonpos: np.ndarray) -> float:
    """Largest violation of the optimality conditions (gradient units)."""
    g = 2.0 * (G @ x - c)
    res = np.zeros_like(x)
    pos, neg, zero = x > 0, x < 0, x == 0
    res[pos] = np.abs(g[pos] + lam)
    res[neg] = np.abs(g[neg] - lam)
    # at zero: need |g| <= lam; a nonpositive coordinate may only move down, so g <= lam
    free0 = zero & ~nonpos
    res[free0] = np.maximum(np.abs(g[free0]) - lam, 0.0)
    con0 = zero & nonpos
    res[con0] = np.maximum(g[con0] - lam, 0.0)
    return float(res.max(initial=0.0))


def _prox(z: np.ndarray, t: float, nonpos: np.ndarray) -> np.ndarray:
    out = np.sign(z) * np.maximum(np.abs(z) - t, 0.0)
    out[nonpos] = np.minimum(z[nonpos] + t, 0.0)
    return out


def _polish(G, c, lam, x, nonpos):
    """Solve the KKT system on the support found by FISTA; keep it if it is consistent."""
    support = x != 0
    if not support.any():
        return x
    sign = np.sign(x[support])
    Gs = G[np.ix_(support, support)]
    try:
        xs = np.linalg.solve(Gs, c[support] - 0.5 * lam * sign)
    except np.linalg.LinAlgError:
        return x
    if np.any(np.sign(xs) != sign):
        return x
    out = np.zeros_like(x)
    out[support] = xs
    return out


def fista(A: np.ndarray, b: np.ndarray, lam: float, nonpos: np.ndarray, *,
          tol: float = 1e-13, kkt_tol: float = 1e-11, polish_every: int = 200,
          max_iter: int = 500_000) -> Solution:
    """FISTA with adaptive restart on the Gram form, from x = 0.

    Every `polish_every` iterations the support and signs of the iterate are used to solve the
    optimality conditions exactly; it stops as soon as that point satisfies them (residual below
    kkt_tol) or the iterates stop moving (tol).
    """
    G = A.T @ A
    c = A.T @ b
    bb = float(b @ b)
    nonpos = np.asarray(nonpos, dtype=bool)
    L = 2.0 * float(np.linalg.eigvalsh(G)[-1])
    step = 1.0 / L
    t_l1 = lam * step
    x = np.zeros(A.shape[1])
    y = x.copy()
    t = 1.0
    it = 0
    best = None
    for it in range(1, max_iter + 1):
        x_new = _prox(y - step * 2.0 * (G @ y - c), t_l1, nonpos)
        if (y - x_new) @ (x_new - x) > 0.0:  # adaptive restart: momentum points uphill
            t = 1.0
            y = x.copy()
            x_new = _prox(y - step * 2.0 * (G @ y - c), t_l1, nonpos)
        dx = np.max(np.abs(x_new - x))
        t_new = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
        y = x_new + ((t - 1.0) / t_new) * (x_new - x)
        x, t = x_new, t_new
        if it % polish_every == 0 or dx < tol:
            p = _polish(G, c, lam, x, nonpos)
            if kkt_residual(G, c, lam, p, nonpos) < kkt_tol:
                best = p
                break
        if dx < tol:
            break
    if best is None:
        p = _polish(G, c, lam, x, nonpos)
        best = p if kkt_residual(G, c, lam, p, nonpos) <= kkt_residual(G, c, lam, x, nonpos) else x
    f = float(best @ G @ best - 2.0 * c @ best + bb + lam * np.abs(best).sum())
    return Solution(best, f, it, kkt_residual(G, c, lam, best, nonpos), "fista")


def clarabel(A: np.ndarray, b: np.ndarray, lam: float, nonpos: np.ndarray) -> Solution:
    """Reference solution with cvxpy + Clarabel (tight tolerances)."""
    import cvxpy as cp

    nonpos = np.asarray(nonpos, dtype=bool)
    x = cp.Variable(A.shape[1])
    cons = [x[np.flatnonzero(nonpos)] <= 0] if nonpos.any() else []
    prob = cp.Problem(cp.Minimize(cp.sum_squares(A @ x - b) + lam * cp.norm1(x)), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12,
               max_iter=500)
    if x.value is None:
        raise RuntimeError(f"Clarabel failed: {prob.status}")
    xv = np.asarray(x.value, dtype=float)
    G, c = A.T @ A, A.T @ b
    # interior-point iterates never hit zero exactly; judge optimality on the thresholded point
    xk = np.where(np.abs(xv) < 1e-9, 0.0, xv)
    return Solution(xv, objective(A, b, lam, xv), int(prob.solver_stats.num_iters or 0),
                    kkt_residual(G, c, lam, xk, nonpos), "clarabel")


SOLVERS = {"fista": fista, "clarabel": clarabel}
