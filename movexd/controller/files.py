"""Controller files (YAML): load with full validation, save with provenance.

Layout (see docs/controller.md):

    format: movexd-controller/1
    mode: wop | phi
    units: {torque: N*m/kg, angle: rad, rate: rad/s}
    conventions: {flexion_positive: true, theta: pelvis_to_thigh, phi: right_thigh_to_vertical}
    terms: {<basis name>: <coefficient>, ...}   # left-hip formula, right hip by mirror
    provenance: {...}                            # free-form record of how it was made

A file is bounded before it is parsed (movexd.safeio.CONTROLLER_YAML: size, nesting, aliases)
and refused when its command over the normative states exceeds the bound of
movexd.controller.envelope; messages show values from the file bounded (safeio.brief).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from movexd.controller import basis
from movexd.controller.compile import Evaluator, build_evaluator
from movexd.controller.envelope import command_excess
from movexd.safeio import CONTROLLER_YAML, FileRefused, brief, clip, load_yaml, write_atomic

FORMAT = "movexd-controller/1"
UNITS = {"torque": "N*m/kg", "angle": "rad", "rate": "rad/s"}
CONVENTIONS = {"flexion_positive": True, "theta": "pelvis_to_thigh",
               "phi": "right_thigh_to_vertical"}
REQUIRED = ("format", "mode", "units", "conventions", "terms", "provenance")


class ControllerFileError(ValueError):
    """A controller file is invalid; the message names the file, the key and what is allowed."""

    def __init__(self, path: str, key: str, problem: str) -> None:
        self.path, self.key, self.problem = path, key, problem
        super().__init__(f"{path}: {key}: {problem}")


@dataclass(frozen=True)
class ControllerSpec:
    """A validated controller: mode, one coefficient per basis term (both hips), provenance."""

    mode: str
    coefficients: dict[str, float]
    provenance: dict[str, Any] = field(default_factory=dict)
    path: str | None = None

    @property
    def nonzero(self) -> dict[str, float]:
        return {k: v for k, v in self.coefficients.items() if v != 0.0}

    @property
    def needs_imu(self) -> bool:
        """True if any nonzero term uses phi or dphi (the thigh IMU)."""
        return any(basis.get(k).needs_imu for k in self.nonzero)

    @property
    def inputs(self) -> frozenset[str]:
        out: set[str] = set()
        for k in self.nonzero:
            out |= basis.get(k).inputs
        return frozenset(out)

    def compile(self) -> Evaluator:
        """Scalar evaluator (theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi) -> compile.OUTPUTS:
        (u_l, u_r, leak_l, leak_r, diss_l, diss_r, storage)."""
        return build_evaluator(self.nonzero)

    def evaluate_many(self, theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi):
        """Vectorised (numpy) output, for tools and tests."""
        return basis.evaluate_many(self.coefficients, theta_l, theta_r, dtheta_l, dtheta_r,
                                   phi, dphi)


def validate(doc: Any, path: str = "<controller>") -> ControllerSpec:
    """Check a parsed document and build the spec; raises ControllerFileError."""
    if not isinstance(doc, Mapping):
        raise ControllerFileError(path, "<top level>",
                                  f"expected a mapping with keys {', '.join(REQUIRED)}")
    for key in REQUIRED:
        if key not in doc:
            raise ControllerFileError(path, key, f"missing; required keys: {', '.join(REQUIRED)}")
    extra = sorted(set(doc) - set(REQUIRED), key=str)
    if extra:
        raise ControllerFileError(path, clip(str(extra[0]), 80),
                                  f"unknown key; allowed: {', '.join(REQUIRED)}")
    if doc["format"] != FORMAT:
        raise ControllerFileError(path, "format",
                                  f"got {brief(doc['format'])}; allowed: {FORMAT!r}")
    mode = doc["mode"]
    if mode not in basis.MODES:
        raise ControllerFileError(path, "mode",
                                  f"got {brief(mode)}; allowed: {', '.join(basis.MODES)}")
    _check_fixed(path, "units", doc["units"], UNITS)
    _check_fixed(path, "conventions", doc["conventions"], CONVENTIONS)
    terms = doc["terms"]
    if not isinstance(terms, Mapping) or not terms:
        raise ControllerFileError(path, "terms", "expected a non-empty mapping name: coefficient")
    allowed = [t.name for t in basis.mode_terms(mode)]
    coefficients = {name: 0.0 for name in allowed}
    for name, value in terms.items():
        key = f"terms.{clip(str(name), 80)}"
        if name not in basis.BY_NAME:
            raise ControllerFileError(path, key,
                                      f"unknown basis term; allowed: {', '.join(allowed)}")
        term = basis.BY_NAME[name]
        if mode not in term.modes:
            raise ControllerFileError(
                path, key, f"uses {'/'.join(sorted(term.inputs & {'phi', 'dphi'}))} (thigh IMU), "
                f"not allowed in a {mode} controller; allowed: {', '.join(allowed)}")
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ControllerFileError(path, key, f"got {brief(value)}; expected a finite number")
        value = float(value)
        if not math.isfinite(value):
            raise ControllerFileError(path, key, f"got {value!r}; expected a finite number")
        if term.cls == "diss" and value > 0.0:
            raise ControllerFileError(path, key, f"got {value!r}; a dissipative term must be <= 0 "
                                      "(a positive value injects energy)")
        coefficients[name] = value
    provenance = doc["provenance"]
    if not isinstance(provenance, Mapping) or not all(isinstance(k, str) for k in provenance):
        raise ControllerFileError(path, "provenance", "expected a mapping with string keys")
    excess = command_excess(coefficients)
    if excess is not None:
        raise ControllerFileError(path, f"terms.{excess.term}", excess.describe())
    return ControllerSpec(mode=mode, coefficients=coefficients, provenance=dict(provenance),
                          path=path)


def _check_fixed(path: str, key: str, value: Any, expected: Mapping[str, Any]) -> None:
    if not isinstance(value, Mapping):
        raise ControllerFileError(path, key, f"expected a mapping {dict(expected)}")
    for k, want in expected.items():
        if k not in value:
            raise ControllerFileError(path, f"{key}.{k}", f"missing; required: {want!r}")
        if value[k] != want or type(value[k]) is not type(want):
            raise ControllerFileError(path, f"{key}.{k}",
                                      f"got {brief(value[k])}; allowed: {want!r}")
    extra = sorted(set(value) - set(expected), key=str)
    if extra:
        raise ControllerFileError(path, f"{key}.{clip(str(extra[0]), 80)}",
                                  f"unknown key; allowed: {', '.join(expected)}")


def load_controller(path: str | Path) -> ControllerSpec:
    """Read and validate a controller file."""
    p = str(path)
    try:
        doc = load_yaml(p, CONTROLLER_YAML)
    except FileRefused as e:
        raise ControllerFileError(p, f"<{e.rule}>", f"{e.got}; allowed: {e.allowed}") from None
    return validate(doc, p)


def to_document(spec: ControllerSpec) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "mode": spec.mode,
        "units": dict(UNITS),
        "conventions": dict(CONVENTIONS),
        "terms": {k: float(v) for k, v in spec.coefficients.items() if v != 0.0},  # absent = 0
        "provenance": spec.provenance,
    }


class _NoAliasDumper(yaml.SafeDumper):
    """Writes a value shared by two keys twice, never as an anchor and alias."""

    def ignore_aliases(self, data: Any) -> bool:
        return True


def save_controller(spec: ControllerSpec, path: str | Path, header: str = "") -> None:
    """Write a controller file (validated on the way out: it must load back identically).

    The file is replaced at once (safeio.write_atomic): never half-written, a symbolic link at
    ``path`` is refused, not followed.
    """
    doc = to_document(spec)
    validate(doc, str(path))
    text = yaml.dump(doc, Dumper=_NoAliasDumper, sort_keys=False, allow_unicode=True, width=100)
    comment = "".join(f"# {line}\n" if line else "#\n" for line in header.splitlines())
    write_atomic(path, (comment + text).encode("utf-8"), mode=0o644)
