"""Code generation: a straight-line, plain-float scalar evaluator for the daemon's tick.

Built once when a controller is loaded. Only the nonzero terms appear, with their coefficients
baked in as float literals; small integer powers become products. numpy is not used at run time.
"""

from __future__ import annotations

import ast
import math
from collections.abc import Callable, Mapping

from movexd.controller import basis

Evaluator = Callable[[float, float, float, float, float, float], tuple[float, float]]

_LEFT = {"a": "theta_l", "b": "theta_r", "da": "dtheta_l", "db": "dtheta_r",
         "g": "phi_l", "dg": "dphi_l", "s": "psi", "ds": "dpsi"}
_RIGHT = {"a": "theta_r", "b": "theta_l", "da": "dtheta_r", "db": "dtheta_l",
          "g": "phi", "dg": "dphi", "s": "psi", "ds": "dpsi"}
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
                and node.right.value in (2, 3) and isinstance(node.left, ast.Name)):
            out: ast.expr = node.left
            for _ in range(int(node.right.value) - 1):  # type: ignore[arg-type]
                out = ast.BinOp(left=out, op=ast.Mult(), right=ast.Name(node.left.id, ast.Load()))
            return ast.copy_location(out, node)
        return node


def _scalar_expr(expr: str, mapping: Mapping[str, str]) -> str:
    renamed = basis.rename_expression(expr, mapping)
    tree = _PowToMul().visit(ast.parse(renamed, mode="eval"))
    return ast.unparse(ast.fix_missing_locations(tree))


def generate_source(coefficients: Mapping[str, float]) -> str:
    """Python source of `make(sin, cos) -> evaluator` for these coefficients."""
    terms_l: list[str] = []
    terms_r: list[str] = []
    for name, value in coefficients.items():
        alpha = float(value)
        if not math.isfinite(alpha):
            raise ValueError(f"coefficient {name} is not finite: {value!r}")
        if alpha == 0.0:
            continue
        term = basis.get(name)
        terms_l.append(f"{alpha!r} * ({_scalar_expr(term.expr, _LEFT)})")
        terms_r.append(f"{alpha!r} * ({_scalar_expr(term.expr, _RIGHT)})")
    body_l = " + ".join(terms_l) or "0.0"
    body_r = " + ".join(terms_r) or "0.0"
    lines = ["def make(sin, cos):",
             "    def controller(theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi):"]
    used = _names(body_l) | _names(body_r)
    for var, definition in _DERIVED.items():
        if var in used:
            lines.append(f"        {var} = {definition}")
    lines.append(f"        return ({body_l}, {body_r})")
    lines.append("    return controller")
    return "\n".join(lines) + "\n"


def _names(expr: str) -> set[str]:
    return {n.id for n in ast.walk(ast.parse(expr, mode="eval")) if isinstance(n, ast.Name)}


def build_evaluator(coefficients: Mapping[str, float]) -> Evaluator:
    """Compile the evaluator (theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi) -> (u_l, u_r).

    Units: rad, rad/s in; N*m/kg out, flexion positive. The generated source is kept on the
    function as `.source` for inspection.
    """
    source = generate_source(coefficients)
    namespace: dict[str, object] = {"__builtins__": {}}
    exec(compile(source, "<movexd controller>", "exec"), namespace)  # noqa: S102
    fn = namespace["make"](math.sin, math.cos)  # type: ignore[operator]
    fn.source = source  # type: ignore[attr-defined]
    return fn  # type: ignore[no-any-return]
