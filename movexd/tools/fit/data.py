"""Data sources for movex-fit: one mean gait cycle per subject and task, in controller units.

Every loader returns GaitCycle objects (rad, rad/s, flexion-positive hip moment in N*m/kg) on a
uniform periodic phase grid (0 <= phase < 1), plus a SourceInfo with a content hash. Bad data
raises DataError naming the source and the row.

    bovi2011:DIR   group means (Young, Adult) of Bovi et al. 2011 (see the README beside the data)
    locohub:FILE   LocoHub phase-indexed parquet (needs pyarrow: pip install 'movexd[parquet]')
    csv:FILE       generic CSV, documented in docs/controller.md
"""

from __future__ import annotations

import csv
import hashlib
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MAX_ANGLE_RAD = 3.2  # |angle| above this is almost certainly degrees
MAX_MOMENT_NM_KG = 5.0  # |moment| above this is almost certainly N*m, not N*m/kg


class DataError(ValueError):
    def __init__(self, source: str, message: str, row: int | None = None) -> None:
        self.source, self.row, self.message = source, row, message
        where = f"{source}: row {row}" if row is not None else source
        super().__init__(f"{where}: {message}")


@dataclass(frozen=True)
class SourceInfo:
    spec: str  # kind:name as given (directory part reduced to its last component)
    kind: str
    sha256: str
    n_cycles: int


@dataclass
class GaitCycle:
    source: str
    subject: str
    group: str
    task: str
    family: str  # LG, RA, RD, SA, SD, TOE, HEEL or the task itself
    stride_time_s: float
    theta_l: np.ndarray
    theta_r: np.ndarray
    dtheta_l: np.ndarray
    dtheta_r: np.ndarray
    phi: np.ndarray | None  # None if the source has no thigh angle (WOP only)
    dphi: np.ndarray | None
    y_l: np.ndarray  # normative hip moment, flexion positive, N*m/kg
    y_r: np.ndarray

    @property
    def n(self) -> int:
        return int(self.theta_r.shape[0])

    def inputs(self, need_phi: bool) -> tuple[np.ndarray, ...]:
        if self.phi is None or self.dphi is None:
            if need_phi:
                raise DataError(self.source, f"{self.subject}/{self.task}: no thigh angle "
                                "(phi) in this source; a PHI controller needs it")
            zeros = np.zeros_like(self.theta_r)
            return self.theta_l, self.theta_r, self.dtheta_l, self.dtheta_r, zeros, zeros
        return self.theta_l, self.theta_r, self.dtheta_l, self.dtheta_r, self.phi, self.dphi


def periodic_derivative(x: np.ndarray, period_s: float) -> np.ndarray:
    """d/dt of one periodic cycle sampled uniformly (4th-order central differences)."""
    h = period_s / x.shape[0]
    return (8.0 * (np.roll(x, -1) - np.roll(x, 1)) - (np.roll(x, -2) - np.roll(x, 2))) / (12.0 * h)


def half_cycle(x: np.ndarray) -> np.ndarray:
    """The contralateral curve: the same cycle half a stride later."""
    n = x.shape[0]
    if n % 2:
        # odd grid: interpolate periodically at the half-sample
        k = np.fft.rfftfreq(n, 1.0 / n)
        return np.fft.irfft(np.fft.rfft(x) * np.exp(1j * np.pi * k), n)
    return np.roll(x, -n // 2)


def _sha256_files(paths: Iterable[Path]) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode() + b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()


def _finite(source: str, row: int, name: str, text: str) -> float:
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise DataError(source, f"column {name!r}: {text!r} is not a number", row) from None
    if not math.isfinite(v):
        raise DataError(source, f"column {name!r}: {text!r} is not finite", row)
    return v


def _check_units(source: str, row: int, angles: dict[str, float], moments: dict[str, float]):
    for k, v in angles.items():
        if abs(v) > MAX_ANGLE_RAD:
            raise DataError(source, f"column {k!r}: {v:g} is outside +-{MAX_ANGLE_RAD} rad; "
                            "angles must be in rad (degrees given?)", row)
    for k, v in moments.items():
        if abs(v) > MAX_MOMENT_NM_KG:
            raise DataError(source, f"column {k!r}: {v:g} is outside +-{MAX_MOMENT_NM_KG} N*m/kg;"
                            " moments must be normalised by body mass", row)


def _cycle_from_right(source, subject, group, task, family, stride_s, theta_r, phi, y_r,
                      theta_l=None, y_l=None, vel=None) -> GaitCycle:
    theta_l = half_cycle(theta_r) if theta_l is None else theta_l
    y_l = half_cycle(y_r) if y_l is None else y_l
    if vel is None:
        dtheta_l = periodic_derivative(theta_l, stride_s)
        dtheta_r = periodic_derivative(theta_r, stride_s)
        dphi = None if phi is None else periodic_derivative(phi, stride_s)
    else:
        dtheta_l, dtheta_r, dphi = vel
        if dphi is None and phi is not None:
            dphi = periodic_derivative(phi, stride_s)
    return GaitCycle(source, subject, group, task, family, stride_s, theta_l, theta_r,
                     dtheta_l, dtheta_r, phi, dphi, y_l, y_r)


# --------------------------------------------------------------------------- bovi2011

BOVI_TASKS = {"Natural": "LG-N", "XS": "LG-XS", "S": "LG-S", "M": "LG-M", "L": "LG-L",
              "Toe": "TOE", "Heel": "HEEL", "Ascending": "SA", "Descending": "SD"}
BOVI_SUBSET = "bovi2011_hip_exo_subset.csv"
BOVI_PARAMS = "bovi2011_parameters.csv"


def family_of(task: str) -> str:
    return task.split("-")[0]


def _bovi_stride_times(path: Path, source: str) -> dict[tuple[str, str], float]:
    """Mean stride time per (group, task) from the exported parameter sheet."""
    with path.open(newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if len(rows) < 3:
        raise DataError(source, f"{path.name}: too short to hold the parameter sheet")
    groups = rows[0]
    header = rows[2]
    mean_cols = {}
    current = None
    for i, g in enumerate(groups):
        current = g.strip() or current
        if i < len(header) and header[i].strip() == "Mean" and current:
            mean_cols[current] = i
    if set(mean_cols) != {"Young", "Adult"}:
        raise DataError(source, f"{path.name}: expected Mean columns for Young and Adult, "
                        f"found {sorted(mean_cols)}", 3)
    out: dict[tuple[str, str], float] = {}
    param = ""
    for lineno, row in enumerate(rows[3:], start=4):
        if not row:
            continue
        param = row[0].strip() or param
        if param != "Stride time [s]" or len(row) < 2:
            continue
        task = row[1].strip()
        for group, col in mean_cols.items():
            v = _finite(f"{source}/{path.name}", lineno, f"{group} Mean", row[col])
            if not 0.2 < v < 5.0:
                raise DataError(f"{source}/{path.name}", f"stride time {v} s is implausible",
                                lineno)
            out[(group, task)] = v
    return out


def load_bovi2011(directory: str) -> tuple[list[GaitCycle], SourceInfo]:
    d = Path(directory)
    source = f"bovi2011:{d.name or directory}"
    subset, params = d / BOVI_SUBSET, d / BOVI_PARAMS
    for p in (subset, params):
        if not p.is_file():
            raise DataError(source, f"missing file {p.name} in {directory}")
    strides = _bovi_stride_times(params, source)
    src = f"{source}/{subset.name}"
    need = ["group", "task", "pct", "hip_flex_deg_mean", "hip_moment_Nm_kg_mean",
            "pelvis_tilt_deg_mean"]
    series: dict[tuple[str, str], dict[int, tuple[float, ...]]] = {}
    with subset.open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        missing = [c for c in need if c not in (reader.fieldnames or [])]
        if missing:
            raise DataError(src, f"missing columns {missing}; have {reader.fieldnames}", 1)
        for lineno, row in enumerate(reader, start=2):
            key = (row["group"], row["task"])
            if row["task"] not in BOVI_TASKS:
                raise DataError(src, f"unknown task {row['task']!r}; known: {list(BOVI_TASKS)}",
                                lineno)
            pct = _finite(src, lineno, "pct", row["pct"])
            vals = [_finite(src, lineno, c, row[c]) for c in need[3:]]
            series.setdefault(key, {})[int(round(pct))] = (lineno, *vals)
    cycles = []
    for (group, task), by_pct in series.items():
        if sorted(by_pct) != list(range(101)):
            first = int(min(v[0] for v in by_pct.values()))
            raise DataError(src, f"{group}/{task}: expected pct 0..100, got {len(by_pct)} "
                            "samples", first)
        if (group, task) not in strides:
            raise DataError(f"{source}/{params.name}", f"no stride time for {group}/{task}")
        arr = np.array([by_pct[p][1:] for p in range(101)])
        stride_s = strides[(group, task)]
        hip = np.deg2rad(arr[:, 0])
        phi = hip + np.deg2rad(arr[:, 2])  # thigh = hip flexion + pelvis tilt (README)
        y = -arr[:, 1]  # extensor-positive in the source
        # The group-mean curves are not periodic (stair ascent: 67 deg at 0 %, 19 deg at 100 %:
        # the stair strides end on the landing/floor, see docs/controller.md), so differentiate
        # without wrapping, over all 101 samples, then keep 0..99 % so that
        # the half-cycle shift for the other leg is exactly 50 samples.
        dt = stride_s / 100.0
        dhip = np.gradient(hip, dt, edge_order=2)[:100]
        dphi = np.gradient(phi, dt, edge_order=2)[:100]
        cycles.append(_cycle_from_right(source, group, group, BOVI_TASKS[task],
                                        family_of(BOVI_TASKS[task]), stride_s,
                                        hip[:100], phi[:100], y[:100],
                                        vel=(half_cycle(dhip), dhip, dphi)))
    if not cycles:
        raise DataError(src, "no samples")
    info = SourceInfo(source, "bovi2011", _sha256_files([subset, params]), len(cycles))
    return cycles, info


# --------------------------------------------------------------------------- generic CSV

CSV_REQUIRED = ("subject", "task", "stride_time_s", "phase", "hip_flexion_l_rad",
                "hip_flexion_r_rad", "thigh_angle_r_rad", "hip_moment_l_nm_kg",
                "hip_moment_r_nm_kg")
CSV_VELOCITIES = ("hip_velocity_l_rad_s", "hip_velocity_r_rad_s", "thigh_velocity_r_rad_s")


def load_csv(path: str) -> tuple[list[GaitCycle], SourceInfo]:
    p = Path(path)
    source = f"csv:{p.name}"
    if not p.is_file():
        raise DataError(source, f"no such file: {path}")
    with p.open(newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        cols = reader.fieldnames or []
        missing = [c for c in CSV_REQUIRED if c not in cols]
        if missing:
            raise DataError(source, f"missing columns {missing}; required: {list(CSV_REQUIRED)}",
                            1)
        vel_cols = [c for c in CSV_VELOCITIES if c in cols]
        if vel_cols and len(vel_cols) != len(CSV_VELOCITIES):
            raise DataError(source, f"velocity columns must come together: have {vel_cols}, "
                            f"need all of {list(CSV_VELOCITIES)}", 1)
        groups: dict[tuple[str, str], list[tuple[int, dict[str, str]]]] = {}
        for lineno, row in enumerate(reader, start=2):
            if not row.get("subject") or not row.get("task"):
                raise DataError(source, "empty subject or task", lineno)
            groups.setdefault((row["subject"], row["task"]), []).append((lineno, row))
    if not groups:
        raise DataError(source, "no data rows")
    numeric = [c for c in CSV_REQUIRED[2:]] + vel_cols
    cycles = []
    for (subject, task), rows in groups.items():
        vals = []
        for lineno, row in rows:
            v = {c: _finite(source, lineno, c, row[c]) for c in numeric}
            _check_units(source, lineno,
                         {c: v[c] for c in ("hip_flexion_l_rad", "hip_flexion_r_rad",
                                            "thigh_angle_r_rad")},
                         {c: v[c] for c in ("hip_moment_l_nm_kg", "hip_moment_r_nm_kg")})
            if not 0.0 <= v["phase"] < 1.0:
                raise DataError(source, f"phase {v['phase']} outside 0 <= phase < 1", lineno)
            vals.append((v["phase"], lineno, v, row.get("group") or subject))
        vals.sort(key=lambda t: t[0])
        n = len(vals)
        first_row = min(t[1] for t in vals)
        if n < 8:
            raise DataError(source, f"{subject}/{task}: {n} samples; need at least 8", first_row)
        for i, (ph, lineno, _, _) in enumerate(vals):
            if abs(ph - i / n) > 1e-6:
                raise DataError(source, f"{subject}/{task}: phase {ph} breaks the uniform grid "
                                f"i/{n} (expected {i / n:.6f})", lineno)
        stride = vals[0][2]["stride_time_s"]
        for _, lineno, v, _ in vals:
            if v["stride_time_s"] != stride:
                raise DataError(source, f"{subject}/{task}: stride_time_s changes within a cycle",
                                lineno)
        if not 0.2 < stride < 10.0:
            raise DataError(source, f"stride_time_s {stride} s is implausible", first_row)
        col = {c: np.array([t[2][c] for t in vals]) for c in numeric}
        vel = None
        if vel_cols:
            vel = (col["hip_velocity_l_rad_s"], col["hip_velocity_r_rad_s"],
                   col["thigh_velocity_r_rad_s"])
        cycles.append(_cycle_from_right(
            source, subject, vals[0][3], task, _family_from_name(task), stride,
            col["hip_flexion_r_rad"], col["thigh_angle_r_rad"], col["hip_moment_r_nm_kg"],
            theta_l=col["hip_flexion_l_rad"], y_l=col["hip_moment_l_nm_kg"], vel=vel))
    return cycles, SourceInfo(source, "csv", _sha256_files([p]), len(cycles))


def _family_from_name(task: str) -> str:
    t = task.lower()
    for key, fam in (("stair_ascent", "SA"), ("stair_descent", "SD"), ("incline", "RA"),
                     ("decline", "RD"), ("level", "LG")):
        if key in t:
            return fam
    return family_of(task).upper()


# --------------------------------------------------------------------------- LocoHub parquet

LOCOHUB_REQUIRED = ("subject", "task", "task_id", "step", "phase_ipsi",
                    "hip_flexion_angle_ipsi_rad", "hip_flexion_moment_ipsi_Nm_kg")
LOCOHUB_FAMILY = {"level_walking": "LG", "incline_walking": "RA", "decline_walking": "RD",
                  "stair_ascent": "SA", "stair_descent": "SD"}


def load_locohub(path: str) -> tuple[list[GaitCycle], SourceInfo]:
    """Mean cycle per (subject, task_id) from a LocoHub phase-indexed parquet file.

    ipsi is taken as the right (IMU) leg, contra as the left; missing contra columns are built
    by a half-cycle shift. phi = thigh_sagittal_angle_ipsi_rad, or pelvis_sagittal_angle_rad +
    hip flexion (LocoHub's chain identity) if only the pelvis is given. Rates come from the
    *_velocity_* columns if present, else from a per-stride `stride_duration_s` column.
    """
    p = Path(path)
    source = f"locohub:{p.name}"
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise DataError(source, "reading parquet needs pyarrow: pip install 'movexd[parquet]'") \
            from None
    if not p.is_file():
        raise DataError(source, f"no such file: {path}")
    try:
        table = pq.read_table(p)
    except Exception as e:  # pyarrow raises several types for corrupt files
        raise DataError(source, f"cannot read parquet: {e}") from None
    cols = set(table.column_names)
    missing = [c for c in LOCOHUB_REQUIRED if c not in cols]
    if missing:
        raise DataError(source, f"missing columns {missing}; required: {list(LOCOHUB_REQUIRED)}")
    data = {c: table.column(c).to_numpy(zero_copy_only=False) for c in table.column_names}
    n_rows = table.num_rows
    if n_rows == 0:
        raise DataError(source, "no rows")

    def arr(name: str) -> np.ndarray | None:
        if name not in data:
            return None
        try:
            a = np.asarray(data[name], dtype=np.float64)
        except (TypeError, ValueError):
            raise DataError(source, f"column {name!r} is not numeric") from None
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise DataError(source, f"column {name!r}: {a[bad[0]]} is not finite", int(bad[0]))
        return a

    def req(name: str) -> np.ndarray:
        a = arr(name)
        assert a is not None  # checked in LOCOHUB_REQUIRED above
        return a

    hip_r = req("hip_flexion_angle_ipsi_rad")
    hip_l = arr("hip_flexion_angle_contra_rad")
    mom_r = req("hip_flexion_moment_ipsi_Nm_kg")
    mom_l = arr("hip_flexion_moment_contra_Nm_kg")
    thigh = arr("thigh_sagittal_angle_ipsi_rad")
    if thigh is None and "pelvis_sagittal_angle_rad" in data:
        thigh = req("pelvis_sagittal_angle_rad") + hip_r
    vel = {k: arr(k) for k in ("hip_flexion_velocity_ipsi_rad_s",
                               "hip_flexion_velocity_contra_rad_s",
                               "thigh_sagittal_velocity_ipsi_rad_s")}
    stride = arr("stride_duration_s")
    phase = req("phase_ipsi")
    for name, a in (("hip_flexion_angle_ipsi_rad", hip_r), ("hip_flexion_angle_contra_rad", hip_l),
                    ("thigh_sagittal_angle_ipsi_rad", thigh)):
        if a is not None:
            i = int(np.argmax(np.abs(a)))
            if abs(a[i]) > MAX_ANGLE_RAD:
                raise DataError(source, f"column {name!r}: {a[i]:g} outside +-{MAX_ANGLE_RAD} rad"
                                " (degrees?)", i)
    for name, a in (("hip_flexion_moment_ipsi_Nm_kg", mom_r),
                    ("hip_flexion_moment_contra_Nm_kg", mom_l)):
        if a is not None:
            i = int(np.argmax(np.abs(a)))
            if abs(a[i]) > MAX_MOMENT_NM_KG:
                raise DataError(source, f"column {name!r}: {a[i]:g} outside "
                                f"+-{MAX_MOMENT_NM_KG} N*m/kg", i)
    subj = [str(x) for x in data["subject"]]
    task = [str(x) for x in data["task"]]
    task_id = [str(x) for x in data["task_id"]]
    step = [str(x) for x in data["step"]]
    strides: dict[tuple[str, str, str], list[int]] = {}
    for i in range(n_rows):
        strides.setdefault((subj[i], task_id[i], step[i]), []).append(i)
    per_task: dict[tuple[str, str], list[dict[str, np.ndarray]]] = {}
    fam: dict[tuple[str, str], str] = {}
    for (s, tid, st), rows in strides.items():
        idx = np.array(rows)
        idx = idx[np.argsort(phase[idx], kind="stable")]
        ph = phase[idx]
        ends_ok = (abs(ph[-1] - 100.0) <= 1e-6
                   or abs(ph[-1] - 100.0 * (1 - 1 / len(ph))) <= 1e-6)
        if ph[0] != 0.0 or not ends_ok:
            raise DataError(source, f"{s}/{tid} step {st}: phase_ipsi must run 0..100 %",
                            int(idx[0]))
        if abs(ph[-1] - 100.0) <= 1e-6:
            idx = idx[:-1]  # endpoint repeats the start
            ph = ph[:-1]
        n = len(idx)
        if n < 8:
            raise DataError(source, f"{s}/{tid} step {st}: only {n} samples", int(idx[0]))
        dev = np.abs(ph - 100.0 * np.arange(n) / n)
        if dev.max() > 1e-3 * 100.0 / n:
            raise DataError(source, f"{s}/{tid} step {st}: phase_ipsi is not uniform",
                            int(idx[int(np.argmax(dev))]))
        rec = {"hip_r": hip_r[idx], "mom_r": mom_r[idx]}
        for k, a in (("hip_l", hip_l), ("mom_l", mom_l), ("thigh", thigh)):
            if a is not None:
                rec[k] = a[idx]
        for k, a in vel.items():
            if a is not None:
                rec[k] = a[idx]
        if stride is not None:
            rec["stride"] = np.array([stride[idx].mean()])
        per_task.setdefault((s, tid), []).append(rec)
        fam[(s, tid)] = LOCOHUB_FAMILY.get(task[idx[0]], task[idx[0]])
    cycles = []
    for (s, tid), recs in per_task.items():
        ns = {len(r["hip_r"]) for r in recs}
        if len(ns) != 1:
            raise DataError(source, f"{s}/{tid}: strides have different sample counts {ns}")
        mean = {k: np.mean([r[k] for r in recs], axis=0) for k in recs[0]}
        have_vel = all(k in mean for k in vel)
        if "stride" in mean:
            stride_s = float(mean["stride"][0])
        elif have_vel:
            stride_s = float("nan")
        else:
            raise DataError(source, f"{s}/{tid}: no velocity columns {list(vel)} and no "
                            "stride_duration_s column to differentiate over")
        vel_t = None
        if have_vel:
            vel_t = (mean["hip_flexion_velocity_contra_rad_s"],
                     mean["hip_flexion_velocity_ipsi_rad_s"],
                     mean["thigh_sagittal_velocity_ipsi_rad_s"])
        phi = mean.get("thigh")
        cyc = _cycle_from_right(source, s, s, tid, fam[(s, tid)], stride_s, mean["hip_r"], phi,
                                mean["mom_r"], theta_l=mean.get("hip_l"), y_l=mean.get("mom_l"),
                                vel=vel_t)
        cycles.append(cyc)
    return cycles, SourceInfo(source, "locohub", _sha256_files([p]), len(cycles))


LOADERS = {"bovi2011": load_bovi2011, "locohub": load_locohub, "csv": load_csv}


def load_source(spec: str) -> tuple[list[GaitCycle], SourceInfo]:
    kind, sep, where = spec.partition(":")
    if not sep or kind not in LOADERS or not where:
        raise DataError(spec, f"expected KIND:PATH with KIND one of {', '.join(LOADERS)}")
    return LOADERS[kind](where)


def load_sources(specs: Sequence[str]) -> tuple[list[GaitCycle], list[SourceInfo]]:
    cycles: list[GaitCycle] = []
    infos: list[SourceInfo] = []
    for s in specs:
        c, i = load_source(s)
        cycles += c
        infos.append(i)
    return cycles, infos
