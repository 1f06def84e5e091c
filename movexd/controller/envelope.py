"""The command bound: a controller's output over the normative states, against the normative moment.

``envelope.json`` (beside this module) holds the normative states of walking, stairs and ramps
and the normative peak hip moment, derived from Camargo 2021 and Bovi 2011 by
``movex-fit envelope`` (provenance inside). A controller file is refused when its command over
those states exceeds ``COMMAND_MULTIPLE`` times that peak; the refusal names the term that
contributes most where the command is largest (docs/controller.md, "The command bound").
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from movexd.controller import basis

FORMAT = "movexd-envelope/1"
VARIABLES = ("theta_l", "theta_r", "dtheta_l", "dtheta_r", "phi", "dphi")
ENVELOPE_FILE = Path(__file__).with_name("envelope.json")
# K: the largest |command| over the normative states, in multiples of the normative peak moment.
# A controller fitted to the normative moment stays near 1x (the shipped ones: 0.3-0.5x); one
# subject's own peak is 1.4x the mean stride's; 2x leaves room for that and for a deliberately
# stronger research controller, and refuses a coefficient off by an order of magnitude.
COMMAND_MULTIPLE = 2.0


@dataclass(frozen=True)
class Envelope:
    states: tuple[np.ndarray, ...]  # VARIABLES, each of shape (n,)
    where: tuple[str, ...]  # per state: "<source> <task> (<group>) at <phase> %"
    peak_moment_nm_kg: float

    @property
    def limit_nm_kg(self) -> float:
        return COMMAND_MULTIPLE * self.peak_moment_nm_kg


@dataclass(frozen=True)
class Excess:
    """A command over the bound: how far, where, and the term that contributes most there."""

    command_nm_kg: float
    limit_nm_kg: float
    peak_moment_nm_kg: float
    where: str
    hip: str
    term: str
    coefficient: float
    contribution_nm_kg: float

    def describe(self) -> str:
        return (f"the command reaches {self.command_nm_kg:.3g} N·m/kg at the {self.hip} hip over "
                f"the normative states ({self.where}), and this term gives "
                f"{self.contribution_nm_kg:.3g} N·m/kg of it (coefficient "
                f"{self.coefficient:.4g}); allowed: at most {COMMAND_MULTIPLE:g} × the normative "
                f"peak hip moment {self.peak_moment_nm_kg:.3g} = {self.limit_nm_kg:.3g} N·m/kg "
                "(docs/controller.md, the command bound)")


def envelope_from_document(doc: Mapping[str, Any]) -> Envelope:
    if doc.get("format") != FORMAT:
        raise ValueError(f"not a {FORMAT} document")
    columns: list[list[float]] = [[] for _ in VARIABLES]
    where: list[str] = []
    for c in doc["cycles"]:
        for k, v in enumerate(VARIABLES):
            columns[k] += c["states"][v]
        label = f"{c['source']} {c['task']} ({c['group']})"
        where += [f"{label} at {p:g} % of the stride" for p in c["phase_percent"]]
    states = tuple(np.asarray(col, dtype=np.float64) for col in columns)
    if len({s.shape for s in states}) != 1 or states[0].shape != (len(where),):
        raise ValueError("state columns of unequal length")
    peak = float(doc["peak_moment_nm_kg"])
    if not peak > 0:
        raise ValueError("peak_moment_nm_kg must be positive")
    return Envelope(states, tuple(where), peak)


@lru_cache(maxsize=1)
def shipped_envelope() -> Envelope:
    """The envelope shipped with the package (read once)."""
    return envelope_from_document(json.loads(ENVELOPE_FILE.read_text(encoding="utf-8")))


def command_excess(coefficients: Mapping[str, float], envelope: Envelope | None = None
                   ) -> Excess | None:
    """None if the controller's |command| stays within the bound over the normative states."""
    env = envelope or shipped_envelope()
    names = [k for k, v in coefficients.items() if v != 0.0]
    if not names:
        return None
    alpha = np.array([float(coefficients[k]) for k in names])
    worst: tuple[float, int, int, np.ndarray] | None = None
    with np.errstate(all="ignore"):
        for hip, phi in enumerate(basis.design_matrix(names, *env.states)):
            parts = phi * alpha  # (n states, terms): each term's share of the command
            u = np.abs(parts.sum(axis=1))
            u[~np.isfinite(u)] = np.inf  # an overflow is an excess, not a pass
            i = int(np.argmax(u))
            if worst is None or u[i] > worst[0]:
                worst = (float(u[i]), hip, i, parts[i])
    assert worst is not None
    value, hip, i, parts = worst
    if value <= env.limit_nm_kg:
        return None
    # the term pushing hardest in the command's own direction
    share = parts * (-1.0 if parts.sum() < 0 else 1.0)
    share[np.isnan(share)] = np.inf
    j = int(np.argmax(share))
    return Excess(value, env.limit_nm_kg, env.peak_moment_nm_kg, env.where[i],
                  "left" if hip == 0 else "right", names[j], float(alpha[j]), float(parts[j]))
