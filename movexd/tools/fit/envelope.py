"""``movex-fit envelope``: the normative state envelope controller files are judged against.

    movex-fit envelope --data camargo2021:DIR bovi2011:DIR --out movexd/controller/envelope.json

The envelope is derived data, shipped in the package (never the data itself):

- ``cycles``: the normative states (theta_l, theta_r, dtheta_l, dtheta_r, phi, dphi) of each
  task at ``POINTS`` phase points: for Camargo 2021 the mean over its 10 subjects of each task
  (level walking, stair ascent and descent, incline and decline), for Bovi 2011 its group means
  (Adult and Young; level walking at five speeds, toe, heel, stairs);
- ``peak_moment_nm_kg``: the largest |hip moment| (flexion positive, N·m/kg) of those same mean
  cycles, either hip, where it is;
- ``ranges`` (for the record): each state variable's extremes over every subject's stride.

Rates: Camargo gives the ipsilateral hip rate; the other hip and the thigh rates are
d(angle)/dt over the stride time (non-periodic differences: stair strides do not close). Bovi's
come from movex-fit's own loader. Angles are as each source gives them.
"""

from __future__ import annotations

import csv
import datetime as _dt
import hashlib
import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from movexd import __version__
from movexd.controller.envelope import FORMAT, VARIABLES
from movexd.safeio import write_atomic
from movexd.tools.fit.data import BOVI_PARAMS, BOVI_SUBSET, DataError, load_bovi2011

POINTS = 40  # phase points per cycle: 2.5 % of a stride apart
CAMARGO_TASKS = ("level_walking", "stair_ascent", "stair_descent", "incline_walking",
                 "decline_walking")
_DECIMALS = 4
_INNER_LIST = re.compile(r"\[\s+([^\[\]{}\"]*?)\s+\]")


def _camargo(directory: Path) -> tuple[list[dict[str, Any]], list[Path]]:
    """Per task: every subject's stride as arrays (rows: VARIABLES + moments l, r)."""
    source = f"camargo2021:{directory.name}"
    out, files = [], []
    for task in CAMARGO_TASKS:
        path = directory / f"gt21_{task}.csv"
        if not path.is_file():
            raise DataError(source, f"missing file {path.name} in {directory}")
        files.append(path)
        by_subject: dict[str, list[dict[str, str]]] = {}
        with path.open(newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f):
                by_subject.setdefault(row["subject"], []).append(row)
        strides = []
        for subject, rows in sorted(by_subject.items()):
            rows.sort(key=lambda r: float(r["phase_ipsi"]))

            def col(name: str, rows: list[dict[str, str]] = rows) -> np.ndarray:
                return np.array([float(r[name]) if r[name] else np.nan for r in rows])

            t = col("phase_ipsi") / 100.0 * float(rows[0]["stride_duration_s"])
            theta_l = col("hip_flexion_angle_contra_rad")
            theta_r = col("hip_flexion_angle_ipsi_rad")
            phi = col("thigh_sagittal_angle_ipsi_rad")
            states = np.stack([theta_l, theta_r, np.gradient(theta_l, t, edge_order=2),
                               col("hip_flexion_velocity_ipsi_rad_s"), phi,
                               np.gradient(phi, t, edge_order=2),
                               col("hip_flexion_moment_contra_Nm_kg"),
                               col("hip_flexion_moment_ipsi_Nm_kg")])
            if not np.isfinite(states[:6]).all():
                raise DataError(source, f"{path.name}: {subject}: a missing angle or rate")
            strides.append(states[:, :-1])  # the last phase point repeats the first
        out.append({"source": "camargo2021", "task": task,
                    "group": f"mean of {len(strides)} subjects", "strides": np.array(strides)})
    return out, files


def _bovi(directory: Path) -> tuple[list[dict[str, Any]], list[Path]]:
    cycles, _ = load_bovi2011(str(directory))
    out = []
    for c in cycles:
        stride = np.stack([*c.inputs(need_phi=True), c.y_l, c.y_r])
        out.append({"source": "bovi2011", "task": c.task, "group": f"{c.group} group mean",
                    "strides": stride[None]})
    return out, [directory / BOVI_SUBSET, directory / BOVI_PARAMS]


READERS = {"camargo2021": _camargo, "bovi2011": _bovi}


def _sha256(paths: list[Path]) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def build(specs: list[str], points: int = POINTS) -> dict[str, Any]:
    """The envelope document from ``kind:DIR`` sources (kinds: camargo2021, bovi2011)."""
    groups, data = [], []
    for spec in specs:
        kind, _, where = spec.partition(":")
        if kind not in READERS or not where:
            raise DataError(spec, f"expected KIND:DIR with KIND one of {', '.join(READERS)}")
        found, files = READERS[kind](Path(where))
        groups += found
        data.append({"source": f"{kind}:{Path(where).name}", "sha256": _sha256(files),
                     "files": [p.name for p in files]})
    cycles, lo, hi = [], np.full(6, np.inf), np.full(6, -np.inf)
    peak: dict[str, Any] = {"value": 0.0}
    for g in groups:
        strides = g["strides"]
        lo = np.minimum(lo, strides[:, :6].min(axis=(0, 2)))
        hi = np.maximum(hi, strides[:, :6].max(axis=(0, 2)))
        # the mean over subjects; a sample counts where at least half of them have it
        finite = np.isfinite(strides)
        count = finite.sum(axis=0)
        total = np.where(finite, strides, 0.0).sum(axis=0)
        mean = np.where(count >= strides.shape[0] / 2, total / np.maximum(count, 1), np.nan)
        n = mean.shape[1]
        idx = np.round(np.linspace(0, n, points, endpoint=False)).astype(int)
        moments = np.abs(mean[6:])
        if np.isfinite(moments).any():
            hip, at = np.unravel_index(np.nanargmax(moments), moments.shape)
            if moments[hip, at] > peak["value"]:
                peak = {"value": float(moments[hip, at]), "source": g["source"], "task": g["task"],
                        "group": g["group"], "hip": "left" if hip == 0 else "right",
                        "phase_percent": round(100.0 * at / n, 1)}
        cycles.append({"source": g["source"], "task": g["task"], "group": g["group"],
                       "phase_percent": [round(100.0 * i / n, 2) for i in idx],
                       "states": {v: np.round(mean[k, idx], _DECIMALS).tolist()
                                  for k, v in enumerate(VARIABLES)}})
    value = peak.pop("value")
    return {
        "format": FORMAT,
        "variables": list(VARIABLES),
        "units": {"angle": "rad", "rate": "rad/s", "moment": "N*m/kg, flexion positive"},
        "peak_moment_nm_kg": round(value, _DECIMALS),
        "peak_at": peak,
        "ranges": {v: [round(float(lo[k]), 3), round(float(hi[k]), 3)]
                   for k, v in enumerate(VARIABLES)},
        "cycles": cycles,
        "provenance": {
            "tool": f"movex-fit {__version__}",
            "created": _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat(),
            "command": "movex-fit envelope --data " + " ".join(
                f"{s.partition(':')[0]}:<{Path(s.partition(':')[2]).name}>" for s in specs),
            "data": data,
            "method": (f"per task, the mean stride (Camargo: over subjects; Bovi: the group "
                       f"means) at {points} phase points; peak = largest |mean hip moment|; "
                       "ranges over every subject's stride"),
        },
    }


def cmd_envelope(args: Any) -> int:
    doc = build(args.data)
    text = json.dumps(doc, indent=1)
    # one line per list of numbers: readable, and a diff shows which cycle changed
    text = _INNER_LIST.sub(lambda m: "[" + " ".join(m.group(1).split()) + "]", text)
    write_atomic(args.out, (text + "\n").encode())
    n = sum(len(c["phase_percent"]) for c in doc["cycles"])
    at = doc["peak_at"]
    print(f"wrote {args.out}: {len(doc['cycles'])} cycles, {n} states; normative peak "
          f"{doc['peak_moment_nm_kg']:.3f} N·m/kg ({at['source']} {at['task']}, {at['hip']} "
          f"hip at {at['phase_percent']} %)")
    return 0
