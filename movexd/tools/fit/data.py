"""Data sources for movex-fit: one mean gait cycle per subject and task, in controller units.

Every loader returns GaitCycle objects (rad, rad/s, flexion-positive hip moment in N*m/kg) on a
uniform phase grid (0 <= phase < 1), plus a SourceInfo with a content hash and the standing
reference it used. Missing samples (NaN, or an empty cell) stay NaN in the cycle and are masked
out of the fit and the scores (GaitCycle.valid_l / valid_r); anything else that is wrong (a
missing column, a non-number, inf, degrees instead of rad) raises DataError naming the source
and the row.

Angle zero. The daemon zeroes the encoders and the IMU with the wearer standing straight, so
theta_l = theta_r = phi = 0 there (movexctl calibrate). Every loader moves the source's angles to
that zero: from a static (standing) trial where the source has one, else from a documented
estimate; SourceInfo.reference records which, with the offsets.

    bovi2011:DIR   group means (Young, Adult) of Bovi et al. 2011 (see the README beside the data)
    locohub:FILE   LocoHub phase-indexed table: .parquet (needs pyarrow) or the same as .csv
    csv:FILE       generic CSV, documented in docs/controller.md
"""

from __future__ import annotations

import csv
import hashlib
import math
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

MAX_ANGLE_RAD = 3.2  # |angle| above this is almost certainly degrees
MAX_MOMENT_NM_KG = 5.0  # |moment| above this is almost certainly N*m, not N*m/kg
CLOSED_RAD = 0.1  # a cycle whose angles end within this of their start counts as closed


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
    reference: dict[str, Any] = field(default_factory=dict)  # the standing zero, see module doc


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
    y_l: np.ndarray  # normative hip moment, flexion positive, N*m/kg; NaN = missing
    y_r: np.ndarray
    # end minus start of (theta_l, theta_r, phi) over the stride, rad: how far the mean stride
    # is from closing (0 for a periodic source). Energy per closed cycle removes it linearly.
    drift: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # mean over the stride of the pelvis angle (phi - theta_r) as the source gives it, rad; NaN
    # if unknown. zero_at_standing() uses it to estimate the standing zero.
    pelvis_mean_rad: float = math.nan
    theta_offset_rad: float = 0.0  # added to the source's hip angles to zero them standing

    @property
    def n(self) -> int:
        return int(self.theta_r.shape[0])

    @property
    def closed(self) -> bool:
        """True if the stride closes within CLOSED_RAD (energy per cycle is then meaningful)."""
        return max(abs(d) for d in self.drift) <= CLOSED_RAD

    def inputs(self, need_phi: bool) -> tuple[np.ndarray, ...]:
        if self.phi is None or self.dphi is None:
            if need_phi:
                raise DataError(self.source, f"{self.subject}/{self.task}: no thigh angle "
                                "(phi) in this source; a PHI controller needs it")
            zeros = np.zeros_like(self.theta_r)
            return self.theta_l, self.theta_r, self.dtheta_l, self.dtheta_r, zeros, zeros
        return self.theta_l, self.theta_r, self.dtheta_l, self.dtheta_r, self.phi, self.dphi

    def _kinematics_ok(self) -> np.ndarray:
        ok = np.ones(self.n, dtype=bool)
        for x in (self.theta_l, self.theta_r, self.dtheta_l, self.dtheta_r, self.phi, self.dphi):
            if x is not None:
                ok &= np.isfinite(x)
        return ok

    @property
    def valid_l(self) -> np.ndarray:
        """Samples usable on the left side: moment and every kinematic input present."""
        return np.isfinite(self.y_l) & self._kinematics_ok()

    @property
    def valid_r(self) -> np.ndarray:
        return np.isfinite(self.y_r) & self._kinematics_ok()


def periodic_derivative(x: np.ndarray, period_s: float) -> np.ndarray:
    """d/dt of one periodic cycle sampled uniformly (4th-order central differences)."""
    h = period_s / x.shape[0]
    return (8.0 * (np.roll(x, -1) - np.roll(x, 1)) - (np.roll(x, -2) - np.roll(x, 2))) / (12.0 * h)


def open_derivative(x_with_end: np.ndarray, period_s: float) -> np.ndarray:
    """d/dt of a cycle given with its end sample (n + 1 points), for the first n samples.

    Not periodic: a mean stride rarely closes exactly, and wrapping would put a spike at the
    seam. Missing samples make only their neighbours missing.
    """
    n = x_with_end.shape[0] - 1
    if abs(x_with_end[-1] - x_with_end[0]) <= 1e-9 * max(1.0, float(np.nanmax(np.abs(x_with_end)))):
        return periodic_derivative(x_with_end[:n], period_s)  # it closes: periodic is exact-er
    return np.gradient(x_with_end, period_s / n, edge_order=2)[:n]


def half_cycle(x: np.ndarray) -> np.ndarray:
    """The contralateral curve: the same cycle half a stride later."""
    n = x.shape[0]
    if n % 2 == 0:
        return np.roll(x, -n // 2)
    if np.all(np.isfinite(x)):
        # odd grid: interpolate periodically at the half-sample
        k = np.fft.rfftfreq(n, 1.0 / n)
        return np.fft.irfft(np.fft.rfft(x) * np.exp(1j * np.pi * k), n)
    # with missing samples: mean of the two neighbours (a gap stays a gap)
    return 0.5 * (np.roll(x, -(n // 2)) + np.roll(x, -(n // 2) - 1))


def _sha256_files(paths: Iterable[Path]) -> str:
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode() + b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()


def _number(source: str, row: int, name: str, text: str | None) -> float:
    """A numeric cell: an empty cell or NaN is a missing sample (NaN); inf or text is an error."""
    if text is None or text.strip() == "":
        return math.nan
    try:
        v = float(text)
    except (TypeError, ValueError):
        raise DataError(source, f"column {name!r}: {text!r} is not a number", row) from None
    if math.isinf(v):
        raise DataError(source, f"column {name!r}: {text!r} is not finite (a missing sample "
                        "is an empty cell or NaN)", row)
    return v


def _required(source: str, row: int, name: str, text: str | None) -> float:
    v = _number(source, row, name, text)
    if math.isnan(v):
        raise DataError(source, f"column {name!r}: missing; this column may not have gaps", row)
    return v


def _check_units(source: str, row: int, angles: Mapping[str, float],
                 moments: Mapping[str, float]) -> None:
    for k, v in angles.items():
        if abs(v) > MAX_ANGLE_RAD:
            raise DataError(source, f"column {k!r}: {v:g} is outside +-{MAX_ANGLE_RAD} rad; "
                            "angles must be in rad (degrees given?)", row)
    for k, v in moments.items():
        if abs(v) > MAX_MOMENT_NM_KG:
            raise DataError(source, f"column {k!r}: {v:g} is outside +-{MAX_MOMENT_NM_KG} N*m/kg;"
                            " moments must be normalised by body mass", row)


def _drift(with_end: Sequence[np.ndarray | None]) -> tuple[float, float, float]:
    out = []
    for x in with_end:
        d = 0.0 if x is None else float(x[-1] - x[0])
        out.append(d if math.isfinite(d) else math.inf)
    return out[0], out[1], out[2]


def _reference(method: str, offsets: Mapping[str, float], note: str) -> dict[str, Any]:
    """Provenance of a standing zero: method, per-subject theta offset (deg), and why."""
    vals = list(offsets.values())
    return {"method": method, "note": note,
            "theta_offset_deg": {k: round(math.degrees(v), 3) for k, v in offsets.items()},
            "theta_offset_deg_mean": round(math.degrees(float(np.mean(vals))), 3) if vals else 0.0}


# --------------------------------------------------------------------------- bovi2011

BOVI_TASKS = {"Natural": "LG-N", "XS": "LG-XS", "S": "LG-S", "M": "LG-M", "L": "LG-L",
              "Toe": "TOE", "Heel": "HEEL", "Ascending": "SA", "Descending": "SD"}
BOVI_SUBSET = "bovi2011_hip_exo_subset.csv"
BOVI_PARAMS = "bovi2011_parameters.csv"
BOVI_STANDING_TASK = "Natural"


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
            v = _required(f"{source}/{path.name}", lineno, f"{group} Mean", row[col])
            if not 0.2 < v < 5.0:
                raise DataError(f"{source}/{path.name}", f"stride time {v} s is implausible",
                                lineno)
            out[(group, task)] = v
    return out


def load_bovi2011(directory: str) -> tuple[list[GaitCycle], SourceInfo]:
    """Group means; zero: the group's mean pelvic tilt in natural walking (no static trial).

    Standing straight the thigh is taken as vertical (phi = 0) and the pelvis at the group's
    mean tilt while walking naturally, p0 (about -9 deg, anterior, for the adults). Then the
    standing hip angle is -p0, and theta is shifted by +p0; phi (the thigh to the vertical)
    keeps its zero.
    """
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
            pct = _required(src, lineno, "pct", row["pct"])
            vals = [_number(src, lineno, c, row[c]) for c in need[3:]]
            series.setdefault(key, {})[int(round(pct))] = (lineno, *vals)
    arrays: dict[tuple[str, str], np.ndarray] = {}
    for (group, task), by_pct in series.items():
        if sorted(by_pct) != list(range(101)):
            first = int(min(v[0] for v in by_pct.values()))
            raise DataError(src, f"{group}/{task}: expected pct 0..100, got {len(by_pct)} "
                            "samples", first)
        if (group, task) not in strides:
            raise DataError(f"{source}/{params.name}", f"no stride time for {group}/{task}")
        arrays[(group, task)] = np.array([by_pct[p][1:] for p in range(101)])
    cycles = []
    for (group, task), arr in arrays.items():
        stride_s = strides[(group, task)]
        hip = np.deg2rad(arr[:, 0])
        phi = np.deg2rad(arr[:, 0] + arr[:, 2])  # thigh = hip flexion + pelvis tilt (README)
        y = -arr[:, 1]  # extensor-positive in the source
        # The group-mean curves are not periodic (stair ascent: 67 deg at 0 %, 19 deg at 100 %:
        # the stair strides end on the landing/floor, see docs/controller.md), so differentiate
        # without wrapping, over all 101 samples, then keep 0..99 % so that the half-cycle shift
        # for the other leg is exactly 50 samples.
        dhip = open_derivative(hip, stride_s)
        dphi = open_derivative(phi, stride_s)
        drift = _drift((hip, hip, phi))
        cycles.append(GaitCycle(source, group, group, BOVI_TASKS[task],
                                family_of(BOVI_TASKS[task]), stride_s,
                                half_cycle(hip[:100]), hip[:100], half_cycle(dhip), dhip,
                                phi[:100], dphi, half_cycle(y[:100]), y[:100], drift,
                                pelvis_mean_rad=math.radians(float(np.nanmean(arr[:100, 2])))))
    if not cycles:
        raise DataError(src, "no samples")
    info = SourceInfo(source, "bovi2011", _sha256_files([subset, params]), len(cycles))
    return cycles, info


# --------------------------------------------------------------------------- generic CSV

CSV_REQUIRED = ("subject", "task", "stride_time_s", "phase", "hip_flexion_l_rad",
                "hip_flexion_r_rad", "thigh_angle_r_rad", "hip_moment_l_nm_kg",
                "hip_moment_r_nm_kg")
CSV_VELOCITIES = ("hip_velocity_l_rad_s", "hip_velocity_r_rad_s", "thigh_velocity_r_rad_s")
CSV_STATIC_TASK = "static"  # rows of this task are the subject's standing trial


def load_csv(path: str) -> tuple[list[GaitCycle], SourceInfo]:
    """Generic CSV; zero: each subject's `static` rows (mean angles standing), else as given."""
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
    angle_cols = ("hip_flexion_l_rad", "hip_flexion_r_rad", "thigh_angle_r_rad")
    numeric = [c for c in CSV_REQUIRED[4:]] + vel_cols
    static: dict[str, np.ndarray] = {}
    for (subject, task), rows in groups.items():
        if task == CSV_STATIC_TASK:
            a = np.array([[_required(source, n, c, r[c]) for c in angle_cols] for n, r in rows])
            static[subject] = a.mean(axis=0)
    cycles = []
    for (subject, task), rows in groups.items():
        if task == CSV_STATIC_TASK:
            continue
        vals = []
        for lineno, row in rows:
            v = {c: _number(source, lineno, c, row[c]) for c in numeric}
            v["phase"] = _required(source, lineno, "phase", row["phase"])
            v["stride_time_s"] = _required(source, lineno, "stride_time_s", row["stride_time_s"])
            _check_units(source, lineno, {c: v[c] for c in angle_cols},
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
        z = static.get(subject, np.zeros(3))
        th_l = col["hip_flexion_l_rad"] - z[0]
        th_r = col["hip_flexion_r_rad"] - z[1]
        phi = col["thigh_angle_r_rad"] - z[2]
        if vel_cols:
            dl, dr, dp = (col["hip_velocity_l_rad_s"], col["hip_velocity_r_rad_s"],
                          col["thigh_velocity_r_rad_s"])
        else:
            dl, dr, dp = (periodic_derivative(x, stride) for x in (th_l, th_r, phi))
        cycles.append(GaitCycle(source, subject, vals[0][3], task, _family_from_name(task),
                                stride, th_l, th_r, dl, dr, phi, dp, col["hip_moment_l_nm_kg"],
                                col["hip_moment_r_nm_kg"]))
    if not cycles:
        raise DataError(source, "only static rows; no gait cycles")
    if static:
        ref = _reference("static trial", {s: float(z[1]) for s, z in static.items()},
                         f"each subject's '{CSV_STATIC_TASK}' rows: mean angles subtracted")
        without = sorted({c.subject for c in cycles} - set(static))
        if without:
            ref["as_given"] = without
    else:
        ref = _reference("as given", {}, "no static rows: the file's angles are taken as zero "
                         "standing straight (the format requires it)")
    return cycles, SourceInfo(source, "csv", _sha256_files([p]), len(cycles), ref)


def _family_from_name(task: str) -> str:
    t = task.lower()
    for key, fam in (("stair_ascent", "SA"), ("stair_descent", "SD"), ("incline", "RA"),
                     ("decline", "RD"), ("level", "LG")):
        if key in t:
            return fam
    return family_of(task).upper()


# --------------------------------------------------------------------------- LocoHub

LOCOHUB_REQUIRED = ("subject", "task", "task_id", "step", "phase_ipsi",
                    "hip_flexion_angle_ipsi_rad", "hip_flexion_moment_ipsi_Nm_kg")
LOCOHUB_FAMILY = {"level_walking": "LG", "incline_walking": "RA", "decline_walking": "RD",
                  "stair_ascent": "SA", "stair_descent": "SD"}
LOCOHUB_TEXT = ("subject", "task", "task_id", "step")
_LH_HIP_R, _LH_HIP_L = "hip_flexion_angle_ipsi_rad", "hip_flexion_angle_contra_rad"
_LH_MOM_R, _LH_MOM_L = "hip_flexion_moment_ipsi_Nm_kg", "hip_flexion_moment_contra_Nm_kg"
_LH_THIGH, _LH_PELVIS = "thigh_sagittal_angle_ipsi_rad", "pelvis_sagittal_angle_rad"
_LH_VEL = {"hip_r": "hip_flexion_velocity_ipsi_rad_s", "hip_l": "hip_flexion_velocity_contra_rad_s",
           "thigh": "thigh_sagittal_velocity_ipsi_rad_s"}
_LH_STRIDE = "stride_duration_s"


def _read_locohub_table(p: Path, source: str) -> dict[str, list[Any]]:
    if p.suffix.lower() == ".csv":
        with p.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            names = list(reader.fieldnames or [])
            out: dict[str, list[Any]] = {k: [] for k in names}
            for row in reader:
                for k in names:
                    out[k].append(row[k])
        return out
    try:
        import pyarrow.parquet as pq
    except ImportError:
        raise DataError(source, "reading parquet needs pyarrow: pip install 'movexd[parquet]' "
                        "(or give the same table as .csv)") from None
    try:
        table = pq.read_table(p)
    except Exception as e:  # pyarrow raises several types for corrupt files
        raise DataError(source, f"cannot read parquet: {e}") from None
    return {c: table.column(c).to_pylist() for c in table.column_names}


def load_locohub(path: str) -> tuple[list[GaitCycle], SourceInfo]:
    """Mean cycle per (subject, task_id) from a LocoHub phase-indexed table (parquet or csv).

    ipsi is taken as the right (IMU) leg, contra as the left; missing contra columns are built
    by a half-cycle shift. phi = thigh_sagittal_angle_ipsi_rad, or pelvis_sagittal_angle_rad +
    hip flexion (LocoHub's chain identity). Rates from the *_velocity_* columns where present,
    else differentiated over `stride_duration_s`. Missing samples (NaN / empty) are kept as NaN
    and masked; several strides of one subject and task are averaged sample by sample over
    those present.

    Zero: no static trial in LocoHub's tables, so standing straight is estimated per subject as
    the thigh vertical (phi = 0) with the pelvis at its mean angle in level walking, p0 (all the
    subject's tasks if it has no level walking). The standing hip angle is then -p0: theta is
    shifted by +p0 and phi keeps its zero. Without a pelvis or thigh column, angles stay as given.
    """
    p = Path(path)
    source = f"locohub:{p.name}"
    if not p.is_file():
        raise DataError(source, f"no such file: {path}")
    data = _read_locohub_table(p, source)
    missing = [c for c in LOCOHUB_REQUIRED if c not in data]
    if missing:
        raise DataError(source, f"missing columns {missing}; required: {list(LOCOHUB_REQUIRED)}")
    n_rows = len(data["subject"])
    if n_rows == 0:
        raise DataError(source, "no rows")
    # parquet has no header row, the csv form does: report 0-based data rows for parquet and
    # file lines for csv
    row0 = 2 if p.suffix.lower() == ".csv" else 0

    def arr(name: str) -> np.ndarray | None:
        if name not in data:
            return None
        out = np.empty(n_rows)
        for i, v in enumerate(data[name]):
            if v is None or v == "":
                out[i] = math.nan
                continue
            try:
                out[i] = float(v)
            except (TypeError, ValueError):
                raise DataError(source, f"column {name!r}: {v!r} is not a number",
                                i + row0) from None
        bad = np.flatnonzero(np.isinf(out))
        if bad.size:
            raise DataError(source, f"column {name!r}: {out[bad[0]]} is not finite (a missing "
                            "sample is NaN or empty)", int(bad[0]) + row0)
        return out

    cols = {k: arr(c) for k, c in (("hip_r", _LH_HIP_R), ("hip_l", _LH_HIP_L), ("mom_r", _LH_MOM_R),
                                   ("mom_l", _LH_MOM_L), ("thigh", _LH_THIGH),
                                   ("pelvis", _LH_PELVIS), ("stride", _LH_STRIDE))}
    for k, c in _LH_VEL.items():
        cols["v_" + k] = arr(c)
    phase = arr("phase_ipsi")
    assert phase is not None
    bad = np.flatnonzero(np.isnan(phase))
    if bad.size:
        raise DataError(source, "column 'phase_ipsi': missing; the phase may not have gaps",
                        int(bad[0]) + row0)
    for name, key, lim, what in ((_LH_HIP_R, "hip_r", MAX_ANGLE_RAD, "rad (degrees?)"),
                                 (_LH_HIP_L, "hip_l", MAX_ANGLE_RAD, "rad (degrees?)"),
                                 (_LH_THIGH, "thigh", MAX_ANGLE_RAD, "rad (degrees?)"),
                                 (_LH_PELVIS, "pelvis", MAX_ANGLE_RAD, "rad (degrees?)"),
                                 (_LH_MOM_R, "mom_r", MAX_MOMENT_NM_KG, "N*m/kg"),
                                 (_LH_MOM_L, "mom_l", MAX_MOMENT_NM_KG, "N*m/kg")):
        a = cols[key]
        if a is not None and np.any(np.isfinite(a)):
            i = int(np.nanargmax(np.abs(a)))
            if abs(a[i]) > lim:
                raise DataError(source, f"column {name!r}: {a[i]:g} outside +-{lim:g} {what}",
                                i + row0)
    text = {k: [str(x) for x in data[k]] for k in LOCOHUB_TEXT}
    strides: dict[tuple[str, str, str], list[int]] = {}
    for i in range(n_rows):
        strides.setdefault((text["subject"][i], text["task_id"][i], text["step"][i]),
                           []).append(i)
    per_task: dict[tuple[str, str], list[dict[str, np.ndarray]]] = {}
    fam: dict[tuple[str, str], str] = {}
    has_end: dict[tuple[str, str], bool] = {}
    for (s, tid, st), rows in strides.items():
        idx = np.array(rows)
        idx = idx[np.argsort(phase[idx], kind="stable")]
        ph = phase[idx]
        end = abs(ph[-1] - 100.0) <= 1e-6
        n = len(idx) - 1 if end else len(idx)
        if ph[0] != 0.0 or not (end or abs(ph[-1] - 100.0 * (1 - 1 / n)) <= 1e-6):
            raise DataError(source, f"{s}/{tid} step {st}: phase_ipsi must run 0..100 %",
                            int(idx[0]) + row0)
        if n < 8:
            raise DataError(source, f"{s}/{tid} step {st}: only {n} samples", int(idx[0]) + row0)
        dev = np.abs(ph[:n] - 100.0 * np.arange(n) / n)
        if dev.max() > 1e-3 * 100.0 / n:
            raise DataError(source, f"{s}/{tid} step {st}: phase_ipsi is not uniform",
                            int(idx[int(np.argmax(dev))]) + row0)
        rec = {k: a[idx] for k, a in cols.items() if a is not None}
        if has_end.setdefault((s, tid), end) != end:
            raise DataError(source, f"{s}/{tid}: strides disagree on whether 100 % is given",
                            int(idx[0]) + row0)
        per_task.setdefault((s, tid), []).append(rec)
        fam[(s, tid)] = LOCOHUB_FAMILY.get(text["task"][int(idx[0])], text["task"][int(idx[0])])
    means: dict[tuple[str, str], dict[str, np.ndarray]] = {}
    for st_key, recs in per_task.items():
        ns = {len(r["hip_r"]) for r in recs}
        if len(ns) != 1:
            raise DataError(source, f"{st_key[0]}/{st_key[1]}: strides have different sample "
                            f"counts {ns}")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an all-missing sample stays NaN
            means[st_key] = {k: np.nanmean([r[k] for r in recs], axis=0) for k in recs[0]}
    cycles = []
    for (s, tid), m in means.items():
        end = has_end[(s, tid)]
        n = len(m["hip_r"]) - (1 if end else 0)
        hip_r = m["hip_r"]
        hip_l = m.get("hip_l")
        thigh = m.get("thigh")
        if thigh is None and "pelvis" in m:
            thigh = m["pelvis"] + m["hip_r"]
        pelvis = m.get("pelvis")
        if pelvis is None and thigh is not None:
            pelvis = thigh - hip_r
        stride_s = float(np.nanmean(m["stride"])) if "stride" in m else math.nan

        def rate(angle: np.ndarray, key: str, name: str, m=m, n=n, end=end,
                 stride_s=stride_s, where=f"{s}/{tid}") -> np.ndarray:
            if "v_" + key in m:
                return m["v_" + key][:n]
            if not (math.isfinite(stride_s) and stride_s > 0):
                raise DataError(source, f"{where}: no velocity column {_LH_VEL[key]!r} and no "
                                f"{_LH_STRIDE!r} to differentiate {name} over")
            if end:
                return open_derivative(angle, stride_s)
            return periodic_derivative(angle, stride_s)

        dhip_r = rate(hip_r, "hip_r", "the hip angle")
        if hip_l is not None:
            dhip_l = rate(hip_l, "hip_l", "the contralateral hip angle")
            theta_l = hip_l[:n]
        else:
            theta_l, dhip_l = half_cycle(hip_r[:n]), half_cycle(dhip_r)
        phi = dphi = None
        if thigh is not None:
            dphi = rate(thigh, "thigh", "the thigh angle")
            phi = thigh[:n]
        y_r = m["mom_r"][:n]
        y_l = m["mom_l"][:n] if "mom_l" in m else half_cycle(y_r)
        drift = _drift((hip_l if hip_l is not None else None, hip_r, thigh)) if end else \
            (0.0, 0.0, 0.0)
        if end and hip_l is None:
            drift = (drift[1], drift[1], drift[2])
        cycles.append(GaitCycle(
            source, s, s, tid, fam[(s, tid)], stride_s, theta_l, hip_r[:n], dhip_l, dhip_r, phi,
            dphi, y_l, y_r, drift,
            pelvis_mean_rad=math.nan if pelvis is None else float(np.nanmean(pelvis[:n]))))
    return cycles, SourceInfo(source, "locohub", _sha256_files([p]), len(cycles))


# ------------------------------------------------------------------------- standing zero

STANDING_ESTIMATE = {
    "bovi2011": ("mean pelvic tilt in natural walking",
                 "no static trial: the standing thigh is taken vertical (phi = 0) and the pelvis "
                 "at the group's mean tilt in natural walking (LG-N), p0; the standing hip angle "
                 "is then -p0, so theta += p0 and phi keeps its zero"),
    "locohub": ("mean pelvis angle in level walking",
                "no static trial: the standing thigh is taken vertical (phi = 0) and the pelvis "
                "at the subject's mean angle over its level-walking stride (over all its tasks "
                "if it has none), p0; the standing hip angle is then -p0, so theta += p0 and "
                "phi keeps its zero"),
}
_STANDING_FAMILY = {"bovi2011": "LG-N", "locohub": "LG"}


def zero_at_standing(cycles: Sequence[GaitCycle], kind: str) -> dict[str, Any]:
    """Shift the hip angles of one kind of source to the standing zero; its provenance.

    Subjects are matched by name over every file of that kind (Camargo comes as one file per
    task; the estimate comes from level walking). Cycles without a pelvis estimate stay as given.
    """
    if kind not in STANDING_ESTIMATE:
        raise ValueError(f"no standing estimate for {kind!r}")
    method, note = STANDING_ESTIMATE[kind]
    want = _STANDING_FAMILY[kind]
    level: dict[str, list[float]] = {}
    every: dict[str, list[float]] = {}
    for c in cycles:
        if math.isfinite(c.pelvis_mean_rad):
            every.setdefault(c.subject, []).append(c.pelvis_mean_rad)
            if want in (c.family, c.task):
                level.setdefault(c.subject, []).append(c.pelvis_mean_rad)
    offsets = {s: float(np.mean(level.get(s, v))) for s, v in every.items()}
    for c in cycles:
        z = offsets.get(c.subject)
        if z is None or c.theta_offset_rad != 0.0:
            continue
        c.theta_l = c.theta_l + z
        c.theta_r = c.theta_r + z
        c.theta_offset_rad = z
    if not offsets:
        return _reference("as given", {}, "no pelvis or thigh angle: angles as given")
    ref = _reference(method, offsets, note)
    fallback = sorted(set(every) - set(level))
    if fallback:
        ref["no_level_walking"] = fallback
    as_given = sorted({c.subject for c in cycles} - set(offsets))
    if as_given:
        ref["as_given"] = as_given
    return ref


LOADERS = {"bovi2011": load_bovi2011, "locohub": load_locohub, "csv": load_csv}


def _load_raw(spec: str) -> tuple[list[GaitCycle], SourceInfo]:
    kind, sep, where = spec.partition(":")
    if not sep or kind not in LOADERS or not where:
        raise DataError(spec, f"expected KIND:PATH with KIND one of {', '.join(LOADERS)}")
    return LOADERS[kind](where)


def load_source(spec: str) -> tuple[list[GaitCycle], SourceInfo]:
    cycles, infos = load_sources([spec])
    return cycles, infos[0]


def load_sources(specs: Sequence[str]) -> tuple[list[GaitCycle], list[SourceInfo]]:
    """Load every source, then zero each kind's angles at standing over all its files."""
    loaded = [_load_raw(s) for s in specs]
    refs: dict[str, dict[str, Any]] = {}
    for kind in STANDING_ESTIMATE:
        same = [c for cs, i in loaded if i.kind == kind for c in cs]
        if same:
            refs[kind] = zero_at_standing(same, kind)
    cycles: list[GaitCycle] = []
    infos: list[SourceInfo] = []
    for cs, info in loaded:
        cycles += cs
        infos.append(replace(info, reference=refs[info.kind]) if info.kind in refs else info)
    return cycles, infos
