"""Code generation: a straight-line, plain-float scalar evaluator for the daemon's tick.

Built once when a controller is loaded. Only the nonzero terms appear, with their coefficients
baked in as float literals; small integer powers become products. numpy is not used at run time.

The evaluator returns the command u and, for the safety layer's energy tank, its split by
passivity class, all in one call (OUTPUTS):

    u_l, u_r        the command, N*m/kg (flexion positive)
    leak_l, leak_r  the part of u from leak terms (no passivity proof: the tank meters it)
    diss_l, diss_r  the part of u from dissipative terms (its absorbed power refills the tank)
    storage         Phi(theta) = sum of alpha * V over the conservative terms, J/kg, 0 standing:
                    u_cons = grad Phi, so a change of gain g exchanges -dg * Phi with the wearer

u - leak - diss is the lossless part (conservative + gyroscopic).
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Mapping

from movexd.controller import basis

Output = tuple[float, float, float, float, float, float, float]
Evaluator = Callable[[float, float, float, float, float, float], Output]
OUTPUTS = ("u_l", "u_r", "leak_l", "leak_r", "diss_l", "diss_r", "storage")

_LEFT = {"a": "theta_l", "b": "theta_r", "da": "dtheta_l", "db": "dtheta_r",
         "g": "phi_l", "dg": "dphi_l", "o": "phi", "s": "psi", "ds": "dpsi"}
_RIGHT = {"a": "theta_r", "b": "theta_l", "da": "dtheta_r", "db": "dtheta_l",
          "g": "phi", "dg": "dphi", "o": "phi_l", "s": "psi", "ds": "dpsi"}
_POTENTIAL = {"a": "theta_l", "b": "theta_r"}
_DERIVED = {
    "phi_l": "phi + theta_l - theta_r",
    "dphi_l": "dphi + dtheta_l - dtheta_r",
    "psi": "phi - theta_r",
    "dpsi": "dphi - dtheta_r",
}


class _PowToMul(ast.NodeTransformer):
    def visit_BinOp(self, node: ast.BinOp) -> ast.AST:
        self.generic_visit(node)
        if (isinstance(node.op, ast.Pow) and isinstance(node.right, ast.Constant)
                and node.right.value in (2, 3, 4) and isinstance(node.left, ast.Name)):
            out: ast.expr = node.left
            for _ in range(int(node.right.value) - 1):  # type: ignore[arg-type]
                out = ast.BinOp(left=out, op=ast.Mult(), right=ast.Name(node.left.id, ast.Load()))
            return ast.copy_location(out, node)
        return node


def _scalar_expr(expr: str, mapping: Mapping[str, str]) -> str:
    renamed = basis.rename_expression(expr, mapping)
    tree = _PowToMul().visit(ast.parse(renamed, mode="eval"))
    return ast.unparse(ast.fix_missing_locations(tree))


def _sum(terms: list[str]) -> str:
    return " + ".join(terms) or "0.0"


def generate_source(coefficients: Mapping[str, float], split: bool = True) -> str:
    """Python source of `make(sin, cos) -> evaluator` for these coefficients.

    split=False gives the plain (u_l, u_r) evaluator (the benchmark's baseline).
    """
    parts: dict[str, tuple[list[str], list[str]]] = {k: ([], []) for k in ("rest", "leak",
                                                                           "diss")}
    storage: list[str] = []
    storage_at_zero = 0.0
    for name, value in coefficients.items():
        alpha = float(value)
        if not math.isfinite(alpha):
            raise ValueError(f"coefficient {name} is not finite: {value!r}")
        if alpha == 0.0:
            continue
        term = basis.get(name)
        group = term.cls if term.cls in ("leak", "diss") else "rest"
        parts[group][0].append(f"{alpha!r} * ({_scalar_expr(term.expr, _LEFT)})")
        parts[group][1].append(f"{alpha!r} * ({_scalar_expr(term.expr, _RIGHT)})")
        if term.potential is not None:
            storage.append(f"{alpha!r} * ({_scalar_expr(term.potential, _POTENTIAL)})")
            storage_at_zero += alpha * float(eval(term.potential,  # noqa: S307
                                                  {"__builtins__": {}, "sin": math.sin,
                                                   "cos": math.cos}, {"a": 0.0, "b": 0.0}))
    lines = ["def make(sin, cos):",
             "    def controller(theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi):"]
    body: list[str] = []
    if split:
        out = []
        for side, i in (("l", 0), ("r", 1)):
            for group in ("leak", "diss"):
                terms = parts[group][i]
                if terms:
                    body.append(f"        {group}_{side} = {_sum(terms)}")
            rest = parts["rest"][i] + [f"{g}_{side}" for g in ("leak", "diss") if parts[g][i]]
            out.append(_sum(rest))
        for group in ("leak", "diss"):
            out += [f"{group}_{s}" if parts[group][i] else "0.0" for i, s in ((0, "l"), (1, "r"))]
        if storage and storage_at_zero != 0.0:
            storage.append(repr(-storage_at_zero))
        out.append(_sum(storage))
        ret = "(" + ", ".join(out) + ")"
    else:
        ret = "(" + ", ".join(_sum(parts["rest"][i] + parts["leak"][i] + parts["diss"][i])
                              for i in (0, 1)) + ")"
    used = set().union(*(_names(x.strip()) for x in [ret, *(b.split("=", 1)[1] for b in body)]))
    for var, definition in _DERIVED.items():
        if var in used:
            lines.append(f"        {var} = {definition}")
    lines += body
    lines.append(f"        return {ret}")
    lines.append("    return controller")
    return "\n".join(lines) + "\n"


def _names(expr: str) -> set[str]:
    return {n.id for n in ast.walk(ast.parse(expr, mode="eval")) if isinstance(n, ast.Name)}


def build_evaluator(coefficients: Mapping[str, float], split: bool = True) -> Evaluator:
    """Compile the evaluator (theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi) -> OUTPUTS.

    Units: rad, rad/s in; N*m/kg (and J/kg for storage) out, flexion positive. The generated
    source is kept on the function as `.source` for inspection.
    """
    source = generate_source(coefficients, split)
    namespace: dict[str, object] = {"__builtins__": {}}
    exec(compile(source, "<movexd controller>", "exec"), namespace)  # noqa: S102
    fn = namespace["make"](math.sin, math.cos)  # type: ignore[operator]
    fn.source = source  # type: ignore[attr-defined]
    return fn  # type: ignore[no-any-return]
