"""The convex fit, in Gram form:

    min  x'Gx - 2c'x + bb + lam ||x||_1   subject to  x[i] <= 0 (i in nonpos),  C x <= 0

(G = A'A, c = A'b, bb = b'b for the stacked weighted least-squares system with unit-norm columns,
see fitting.py). The rows of C bound the net energy a training cycle's leak and damping terms
deliver per hip (fitting.Problem): the fit enforces passivity on the data itself.

Solvers, all deterministic:
  fista     numpy FISTA with adaptive restart and an exact active-set polish; no C rows.
  clarabel  the Clarabel interior-point solver called directly (QP in x+, x- >= 0), then the
            same exact polish on the support and the active energy rows; handles C.
  auto      clarabel if it is installed (about 2 ms a fit, 10-50x faster than fista on the
            collinear PHI basis), else fista; C rows need clarabel.
reference() solves the same problem through cvxpy + Clarabel from (A, b), for tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SOLVER_NAMES = ("auto", "fista", "clarabel")


@dataclass(frozen=True)
class Solution:
    x: np.ndarray
    objective: float
    iterations: int
    kkt_residual: float
    solver: str
    active_energy_rows: int = 0


def objective(A: np.ndarray, b: np.ndarray, lam: float, x: np.ndarray) -> float:
    r = A @ x - b
    return float(r @ r + lam * np.abs(x).sum())


def gram_objective(G: np.ndarray, c: np.ndarray, bb: float, lam: float, x: np.ndarray) -> float:
    return float(x @ G @ x - 2.0 * c @ x + bb + lam * np.abs(x).sum())


def kkt_residual(G: np.ndarray, c: np.ndarray, lam: float, x: np.ndarray, nonpos: np.ndarray,
                 C: np.ndarray | None = None, mu: np.ndarray | None = None) -> float:
    """Largest violation of the optimality conditions (gradient units).

    With energy rows C and their multipliers mu >= 0: stationarity of the Lagrangian, primal
    feasibility C x <= 0, dual feasibility and complementary slackness.
    """
    g = 2.0 * (G @ x - c)
    extra = 0.0
    if C is not None and C.shape[0]:
        if mu is None:
            mu = np.zeros(C.shape[0])
        g = g + C.T @ mu
        cx = C @ x
        extra = max(float(np.max(cx, initial=0.0)), float(np.max(-mu, initial=0.0)),
                    float(np.max(np.abs(mu * cx), initial=0.0)))
    res = np.zeros_like(x)
    pos, neg, zero = x > 0, x < 0, x == 0
    res[pos] = np.abs(g[pos] + lam)
    res[neg] = np.abs(g[neg] - lam)
    # at zero: need |g| <= lam; a nonpositive coordinate may only move down, so g <= lam
    free0 = zero & ~nonpos
    res[free0] = np.maximum(np.abs(g[free0]) - lam, 0.0)
    con0 = zero & nonpos
    res[con0] = np.maximum(g[con0] - lam, 0.0)
    return max(float(res.max(initial=0.0)), extra)


def _prox(z: np.ndarray, t: float, nonpos: np.ndarray) -> np.ndarray:
    out = np.sign(z) * np.maximum(np.abs(z) - t, 0.0)
    out[nonpos] = np.minimum(z[nonpos] + t, 0.0)
    return out


def _polish(G, c, lam, x, nonpos, C=None, active=None):
    """Solve the optimality conditions exactly on x's support and signs (and the given active
    energy rows, as equalities). Returns (x, mu) or None if the result is inconsistent."""
    support = x != 0
    if not support.any():
        return np.zeros_like(x), np.zeros(0 if C is None else C.shape[0])
    sign = np.sign(x[support])
    Gs = G[np.ix_(support, support)]
    rhs = c[support] - 0.5 * lam * sign
    m = 0 if C is None or active is None else int(active.sum())
    try:
        if m:
            Ca = C[np.ix_(active, support)]
            K = np.block([[2.0 * Gs, Ca.T], [Ca, np.zeros((m, m))]])
            sol = np.linalg.solve(K, np.concatenate([2.0 * rhs, np.zeros(m)]))
            xs, mua = sol[:support.sum()], sol[support.sum():]
        else:
            xs, mua = np.linalg.solve(Gs, rhs), np.zeros(0)
    except np.linalg.LinAlgError:
        return None
    if np.any(np.sign(xs) != sign) or np.any(mua < 0):
        return None
    out = np.zeros_like(x)
    out[support] = xs
    mu = np.zeros(0 if C is None else C.shape[0])
    if m:
        mu[active] = mua
    return out, mu


def fista(G: np.ndarray, c: np.ndarray, bb: float, lam: float, nonpos: np.ndarray, *,
          x0: np.ndarray | None = None, tol: float = 1e-13, kkt_tol: float = 1e-11,
          polish_every: int = 200, max_iter: int = 500_000) -> Solution:
    """FISTA with adaptive restart on the Gram form, from x0 (default 0).

    Every `polish_every` iterations the support and signs of the iterate are used to solve the
    optimality conditions exactly; it stops as soon as that point satisfies them (residual below
    kkt_tol) or the iterates stop moving (tol).
    """
    nonpos = np.asarray(nonpos, dtype=bool)
    L = 2.0 * float(np.linalg.eigvalsh(G)[-1])
    step = 1.0 / L
    t_l1 = lam * step
    x = np.zeros(G.shape[0]) if x0 is None else np.array(x0, dtype=float)
    x[nonpos] = np.minimum(x[nonpos], 0.0)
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
            if p is not None and kkt_residual(G, c, lam, p[0], nonpos) < kkt_tol:
                best = p[0]
                break
        if dx < tol:
            break
    if best is None:
        p = _polish(G, c, lam, x, nonpos)
        best = x
        if p is not None and kkt_residual(G, c, lam, p[0], nonpos) <= kkt_residual(
                G, c, lam, x, nonpos):
            best = p[0]
    return Solution(best, gram_objective(G, c, bb, lam, best), it,
                    kkt_residual(G, c, lam, best, nonpos), "fista")


def clarabel(G: np.ndarray, c: np.ndarray, bb: float, lam: float, nonpos: np.ndarray,
             C: np.ndarray | None = None) -> Solution:
    """Clarabel on the QP in z = (x+, x-) >= 0, then an exact polish of its active set."""
    import clarabel as cl
    from scipy import sparse

    nonpos = np.asarray(nonpos, dtype=bool)
    w = G.shape[0]
    P = 2.0 * np.block([[G, -G], [-G, G]])
    q = np.concatenate([-2.0 * c + lam, 2.0 * c + lam])
    eye = np.eye(2 * w)
    rows = [-eye]  # z >= 0
    rhs = [np.zeros(2 * w)]
    if nonpos.any():
        rows.append(eye[:w][nonpos])  # x+ = 0 where x <= 0 is required
        rhs.append(np.zeros(int(nonpos.sum())))
    m = 0 if C is None else C.shape[0]
    if C is not None and m:
        rows.append(np.hstack([C, -C]))
        rhs.append(np.zeros(m))
    A = sparse.csc_matrix(np.vstack(rows))
    b = np.concatenate(rhs)
    settings = cl.DefaultSettings()
    settings.verbose = False
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
    settings.max_iter = 200
    solver = cl.DefaultSolver(sparse.csc_matrix(np.triu(P)), q, A, b,
                              [cl.NonnegativeConeT(A.shape[0])], settings)
    sol = solver.solve()
    z = np.asarray(sol.x, dtype=float)
    if z.size != 2 * w or not np.all(np.isfinite(z)):
        raise RuntimeError(f"Clarabel failed: {sol.status}")
    x_ip = z[:w] - z[w:]
    duals = np.asarray(sol.z, dtype=float)
    mu_ip = duals[-m:] if m else np.zeros(0)
    scale = max(1.0, float(np.max(np.abs(x_ip))))
    best, best_mu, best_res = None, None, np.inf
    # interior-point iterates never hit zero exactly: try supports and active rows at a few
    # thresholds, keep the exact point that satisfies the optimality conditions best
    for thr in (1e-9, 1e-8, 1e-7, 1e-6, 1e-5):
        xt = np.where(np.abs(x_ip) < thr * scale, 0.0, x_ip)
        active = None
        if m:
            active = mu_ip > thr * max(1.0, float(np.max(mu_ip, initial=0.0)))
        p = _polish(G, c, lam, xt, nonpos, C, active)
        if p is None:
            continue
        r = kkt_residual(G, c, lam, p[0], nonpos, C, p[1])
        if r < best_res:
            best, best_mu, best_res = p[0], p[1], r
        if r < 1e-10:
            break
    if best is None:  # keep the interior-point solution
        best = np.where(np.abs(x_ip) < 1e-9 * scale, 0.0, x_ip)
        if m:
            best_mu = np.maximum(mu_ip, 0.0)
        best_res = kkt_residual(G, c, lam, best, nonpos, C, best_mu)
    n_active = 0 if best_mu is None else int(np.count_nonzero(best_mu > 0))
    return Solution(best, gram_objective(G, c, bb, lam, best), int(sol.iterations), best_res,
                    "clarabel", n_active)


def solve(G: np.ndarray, c: np.ndarray, bb: float, lam: float, nonpos: np.ndarray,
          C: np.ndarray | None = None, solver: str = "auto",
          x0: np.ndarray | None = None) -> Solution:
    if solver not in SOLVER_NAMES:
        raise ValueError(f"solver {solver!r}; allowed: {', '.join(SOLVER_NAMES)}")
    constrained = C is not None and C.shape[0] > 0
    if solver == "fista" and constrained:
        raise ValueError("the fista solver cannot hold the energy constraints; use clarabel "
                         "(or auto)")
    if solver == "auto":
        solver = "clarabel" if _have_clarabel() else "fista"
        if solver == "fista" and constrained:
            raise ValueError("the energy constraints need the clarabel solver: pip install "
                             "'movexd[tools]'")
    if solver == "clarabel":
        return clarabel(G, c, bb, lam, nonpos, C)
    return fista(G, c, bb, lam, nonpos, x0=x0)


def _have_clarabel() -> bool:
    try:
        import clarabel  # noqa: F401
        import scipy  # noqa: F401
    except ImportError:
        return False
    return True


def reference(A: np.ndarray, b: np.ndarray, lam: float, nonpos: np.ndarray,
              C: np.ndarray | None = None) -> Solution:
    """The same problem from (A, b) through cvxpy + Clarabel (tight tolerances), for tests."""
    import cvxpy as cp

    nonpos = np.asarray(nonpos, dtype=bool)
    x = cp.Variable(A.shape[1])
    cons = [x[np.flatnonzero(nonpos)] <= 0] if nonpos.any() else []
    if C is not None and C.shape[0]:
        cons.append(C @ x <= 0)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(A @ x - b) + lam * cp.norm1(x)), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12,
               max_iter=500)
    if x.value is None:
        raise RuntimeError(f"Clarabel failed: {prob.status}")
    xv = np.asarray(x.value, dtype=float)
    G, c = A.T @ A, A.T @ b
    xk = np.where(np.abs(xv) < 1e-9, 0.0, xv)
    mu = None
    if C is not None and C.shape[0]:
        mu = np.asarray(cons[-1].dual_value, dtype=float)
    return Solution(xv, objective(A, b, lam, xv), int(prob.solver_stats.num_iters or 0),
                    kkt_residual(G, c, lam, xk, nonpos, C, mu), "cvxpy+clarabel")
