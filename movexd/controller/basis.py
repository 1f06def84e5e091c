"""The basis-function library of the energy-shaping hip controller: the only definition.

Each term is written once, for the LEFT hip, as an expression in the per-hip variables

    a, da   own hip angle and rate            (left: theta_l;  right: theta_r)
    b, db   other hip angle and rate          (left: theta_r;  right: theta_l)
    g, dg   own global thigh angle and rate   (left: phi_l = phi + theta_l - theta_r; right: phi)
    o       other global thigh angle          (left: phi;  right: phi_l)
    s, ds   pelvis (trunk) angle and rate, shared: psi = phi - theta_r (backward lean positive)

The right-hip entry is the same expression with the legs swapped, and one coefficient serves both
hips (mirror symmetry). The same expression text drives the vectorised numpy evaluation used by the
fit and the straight-line scalar code generated for the daemon (see compile.py), so the two cannot
drift apart. Angles in rad, rates in rad/s, flexion positive; u in N*m/kg.

Passivity classes, with the argument for each in docs/controller.md ("Passivity"):
  cons  u = alpha * grad V(theta) for a symmetric potential V(theta_l, theta_r): conservative,
        zero work over any closed cycle. theta only: phi is a coordinate of its own, so a term
        in phi is never the gradient of a potential in theta.
  gyro  u_l = c * dtheta_r, u_r = -c * dtheta_l, with c(theta, phi) changing sign when the legs
        swap: zero power at every instant, whatever c depends on.
  diss  u = alpha * k(theta, phi) * dtheta_own with k >= 0 and alpha <= 0: damping, power <= 0.
  leak  anything else (the phi terms with no such structure, and l_db): power through the
        paper's T_ext port; admitted only within the run-time energy tank (movexd/safety.py),
        and the fit holds their net energy per training cycle at or below zero.

Basis sets for fitting: "base" (for WOP: strictly passive, no leak) and "extended", which adds
the theta-only leak terms in EXTENDED_ONLY. RETIRED terms stay loadable (older files) but no fit
chooses them. A controller file may use any term of its mode.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

CLASSES = ("cons", "gyro", "diss", "leak")
INPUTS = ("theta", "dtheta", "phi", "dphi")
MODES = ("wop", "phi")

# Variables an expression may use, and the run-time inputs each one depends on.
_VAR_INPUTS: dict[str, frozenset[str]] = {
    "a": frozenset({"theta"}),
    "b": frozenset({"theta"}),
    "da": frozenset({"dtheta"}),
    "db": frozenset({"dtheta"}),
    "g": frozenset({"theta", "phi"}),
    "dg": frozenset({"dtheta", "dphi"}),
    "o": frozenset({"theta", "phi"}),
    "s": frozenset({"theta", "phi"}),
    "ds": frozenset({"dtheta", "dphi"}),
}
FUNCTIONS = ("sin", "cos")


@dataclass(frozen=True)
class BasisTerm:
    name: str
    cls: str
    expr: str  # left-hip term; right hip by mirror
    doc: str  # potential V (cons), c(theta) (gyro), or a note
    potential: str | None = None  # cons only: V(theta_l, theta_r) as an expression in a, b

    @property
    def variables(self) -> frozenset[str]:
        return _names(self.expr) - frozenset(FUNCTIONS)

    @property
    def inputs(self) -> frozenset[str]:
        out: set[str] = set()
        for v in self.variables:
            out |= _VAR_INPUTS[v]
        return frozenset(out)

    @property
    def needs_imu(self) -> bool:
        return bool(self.inputs & {"phi", "dphi"})

    @property
    def modes(self) -> tuple[str, ...]:
        return ("phi",) if self.needs_imu else ("wop", "phi")


def _names(expr: str) -> frozenset[str]:
    tree = ast.parse(expr, mode="eval")
    return frozenset(n.id for n in ast.walk(tree) if isinstance(n, ast.Name))


# fmt: off
TERMS: tuple[BasisTerm, ...] = (
    # conservative: left-hip entry is dV/dtheta_l; potential given in (a, b) = (theta_l, theta_r)
    BasisTerm("c_lin", "cons", "a", "V = (a**2 + b**2)/2", "(a**2 + b**2)/2"),
    BasisTerm("c_sq", "cons", "a**2", "V = (a**3 + b**3)/3", "(a**3 + b**3)/3"),
    BasisTerm("c_cub", "cons", "a**3", "V = (a**4 + b**4)/4", "(a**4 + b**4)/4"),
    BasisTerm("c_cross", "cons", "b", "V = a*b", "a*b"),
    BasisTerm("c_mix", "cons", "2*a*b + b**2", "V = a**2*b + a*b**2", "a**2*b + a*b**2"),
    BasisTerm("c_sin", "cons", "sin(a)", "V = -(cos(a) + cos(b))", "-(cos(a) + cos(b))"),
    BasisTerm("c_sindiff", "cons", "-sin(a - b)", "V = cos(a - b)", "cos(a - b)"),
    # gyroscopic: c(a, b) * db with c antisymmetric
    BasisTerm("g_lin", "gyro", "(a - b)*db", "c = a - b"),
    BasisTerm("g_sq", "gyro", "(a**2 - b**2)*db", "c = a**2 - b**2"),
    BasisTerm("g_cub", "gyro", "(a**3 - b**3)*db", "c = a**3 - b**3"),
    BasisTerm("g_sin", "gyro", "sin(a - b)*db", "c = sin(a - b)"),
    BasisTerm("g_mix", "gyro", "a*b*(a - b)*db", "c = a*b*(a - b)"),
    # dissipative: coefficient constrained <= 0, weight k >= 0
    BasisTerm("d_visc", "diss", "da", "k = 1 (alpha <= 0)"),
    # leak without phi (extended basis only): the other hip's rate. Not gyroscopic (c = 1 is not
    # antisymmetric), not damping (power 2*alpha*dtheta_l*dtheta_r is indefinite): with
    # alpha < 0 it injects energy while the hips swing in antiphase, as in walking.
    BasisTerm("l_db", "leak", "db", "power 2*alpha*dtheta_l*dtheta_r; injects in antiphase "
              "if alpha < 0"),
    # leak (PHI only): global thigh angle g and pelvis angle s
    BasisTerm("p_sing", "leak", "sin(g)", "gravity-like thigh term"),
    BasisTerm("p_sinpsi", "leak", "sin(s)", "pelvis term, same for both hips"),
    BasisTerm("p_g", "leak", "g", "global thigh angle"),
    BasisTerm("p_g2", "leak", "g**2", ""),
    BasisTerm("p_g3", "leak", "g**3", ""),
    BasisTerm("p_dg", "leak", "dg", "global thigh rate = own hip rate + pelvis rate; alpha > 0 "
              "is negative damping: metered by the tank"),
    BasisTerm("p_gdg", "leak", "g*dg", "anti-damps with the thigh flexed: metered by the tank"),
    BasisTerm("p_cosg", "leak", "cos(g)", "retired: a constant at standing (W0 forbids it)"),
    # gyroscopic in phi (PHI only): c = h(own thigh) - h(other thigh) changes sign with the legs
    BasisTerm("q_sin", "gyro", "(sin(g) - sin(o))*db", "c = sin(phi_l) - sin(phi_r)"),
    BasisTerm("q_sq", "gyro", "(g**2 - o**2)*db", "c = phi_l**2 - phi_r**2"),
    # dissipative in phi (PHI only): damping that grows with the thigh angle
    BasisTerm("r_g2", "diss", "g**2*da", "k = phi_own**2 (alpha <= 0)"),
)
# fmt: on

# Version of this library: the meaning of every term name. Recorded in controller files written
# by movex-fit. 2: the angle zero is standing straight (fit data zeroed as the daemon is); p_cosg
# retired; q_sin, q_sq, r_g2 added.
BASIS_VERSION = 2

BY_NAME: dict[str, BasisTerm] = {t.name: t for t in TERMS}
BASIS_SETS = ("base", "extended")
EXTENDED_ONLY = frozenset({"l_db"})
RETIRED = {
    "p_cosg": "cos(phi) = 1 standing: beyond p_g2 it adds only a constant torque at standing, "
              "which the W0 term exists to forbid",
}


def mode_terms(mode: str) -> tuple[BasisTerm, ...]:
    """Terms allowed in a controller of this mode, in library order."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; allowed: {', '.join(MODES)}")
    return tuple(t for t in TERMS if mode in t.modes)


def fit_terms(mode: str, basis_set: str = "base") -> tuple[BasisTerm, ...]:
    """Terms a fit of this mode may choose from: the base basis, or base + EXTENDED_ONLY."""
    if basis_set not in BASIS_SETS:
        raise ValueError(f"unknown basis set {basis_set!r}; allowed: {', '.join(BASIS_SETS)}")
    terms = tuple(t for t in mode_terms(mode) if t.name not in RETIRED)
    if basis_set == "base":
        terms = tuple(t for t in terms if t.name not in EXTENDED_ONLY)
    return terms


def get(name: str) -> BasisTerm:
    try:
        return BY_NAME[name]
    except KeyError:
        raise KeyError(f"unknown basis term {name!r}; allowed: {', '.join(BY_NAME)}") from None


def _check_library() -> None:
    for t in TERMS:
        if t.cls not in CLASSES:
            raise AssertionError(f"{t.name}: class {t.cls!r}")
        bad = t.variables - set(_VAR_INPUTS)
        if bad:
            raise AssertionError(f"{t.name}: unknown variables {sorted(bad)}")
        calls = {n.func.id for n in ast.walk(ast.parse(t.expr, mode="eval"))
                 if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
        if calls - set(FUNCTIONS):
            raise AssertionError(f"{t.name}: functions {sorted(calls - set(FUNCTIONS))}")
        if t.cls == "cons" and t.needs_imu:
            raise AssertionError(f"{t.name}: a cons term may depend on theta only")
        if t.cls == "gyro" and not (t.expr.endswith("*db") and "db" not in t.expr[:-3]):
            raise AssertionError(f"{t.name}: a gyro term is c * db with c free of rates")
        if (t.cls == "cons") != (t.potential is not None):
            raise AssertionError(f"{t.name}: potential iff conservative")


_check_library()


# ---------------------------------------------------------------- per-hip variable mapping

def hip_variables(theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi):
    """(left, right) dicts of the expression variables; works on floats and numpy arrays."""
    psi = phi - theta_r
    dpsi = dphi - dtheta_r
    phi_l = phi + theta_l - theta_r
    dphi_l = dphi + dtheta_l - dtheta_r
    left = {"a": theta_l, "b": theta_r, "da": dtheta_l, "db": dtheta_r,
            "g": phi_l, "dg": dphi_l, "o": phi, "s": psi, "ds": dpsi}
    right = {"a": theta_r, "b": theta_l, "da": dtheta_r, "db": dtheta_l,
             "g": phi, "dg": dphi, "o": phi_l, "s": psi, "ds": dpsi}
    return left, right


_NUMPY_FUNCS = {"sin": np.sin, "cos": np.cos}
_MATH_FUNCS = {"sin": math.sin, "cos": math.cos}
_CODE = {t.name: compile(t.expr, f"<basis {t.name}>", "eval") for t in TERMS}


def design_matrix(names: Sequence[str], theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi):
    """Vectorised basis evaluation: (Phi_l, Phi_r), each of shape (n, len(names)).

    Inputs are arrays of equal length (or scalars); u_l = Phi_l @ alpha, u_r = Phi_r @ alpha.
    """
    arrays = [np.asarray(x, dtype=np.float64) for x in
              (theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi)]
    shape = np.broadcast_shapes(*(x.shape for x in arrays))
    arrays = [np.broadcast_to(x, shape).reshape(-1) for x in arrays]
    left, right = hip_variables(*arrays)
    n = arrays[0].shape[0]
    out_l = np.empty((n, len(names)))
    out_r = np.empty((n, len(names)))
    for j, name in enumerate(names):
        code = _CODE[get(name).name]
        out_l[:, j] = eval(code, {"__builtins__": {}, **_NUMPY_FUNCS}, left)  # noqa: S307
        out_r[:, j] = eval(code, {"__builtins__": {}, **_NUMPY_FUNCS}, right)  # noqa: S307
    return out_l, out_r


def evaluate_many(coefficients: Mapping[str, float], theta_l, theta_r, dtheta_l, dtheta_r,
                  phi, dphi):
    """Vectorised controller output (u_l, u_r) in N*m/kg for arrays of states."""
    names = list(coefficients)
    alpha = np.array([float(coefficients[n]) for n in names])
    phi_l, phi_r = design_matrix(names, theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi)
    return phi_l @ alpha, phi_r @ alpha


def potential(name: str, theta_l, theta_r):
    """Potential V of a conservative term (u = grad V), vectorised; V = 0 standing (theta = 0)."""
    t = get(name)
    if t.potential is None:
        raise ValueError(f"{name} is a {t.cls} term; only cons terms have a potential")
    env = {"__builtins__": {}, **_NUMPY_FUNCS}
    v = eval(t.potential, env, {"a": np.asarray(theta_l, float),  # noqa: S307
                                "b": np.asarray(theta_r, float)})
    return v - eval(t.potential, env, {"a": 0.0, "b": 0.0})  # noqa: S307


def class_of(name: str) -> str:
    return get(name).cls


def rename_expression(expr: str, mapping: Mapping[str, str]) -> str:
    """The expression with its variables renamed (for code generation)."""

    class _Rename(ast.NodeTransformer):
        def visit_Name(self, node: ast.Name) -> ast.AST:
            if node.id in mapping:
                return ast.copy_location(ast.Name(id=mapping[node.id], ctx=node.ctx), node)
            return node

    tree = _Rename().visit(ast.parse(expr, mode="eval"))
    return ast.unparse(ast.fix_missing_locations(tree))
