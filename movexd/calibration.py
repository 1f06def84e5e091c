"""The standing calibration and its file: encoder zeros and the refined IMU mounting.

``movexctl calibrate`` measures it (Daemon.calibrate) and keeps it in ``calibration.file``, so
that a restarted daemon uses it. The file is JSON:

    {"theta_zero_l_rad": 0.02, "theta_zero_r_rad": -0.01,
     "r_thigh_from_sensor": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "source": "standing ..."}

A stored calibration is held to the limits ``calibrate`` itself applies: encoder zeros within
±MAX_ENCODER_ZERO_RAD, a mounting matrix that is a rotation (finite, orthonormal, right-handed)
within MAX_MOUNTING_CORRECTION_RAD of the configured mounting. The file is bounded before it is
parsed (safeio.CALIBRATION_JSON) and replaced atomically, never through a symbolic link.
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .imu.attitude import (
    MAX_MOUNTING_CORRECTION_RAD,
    CalibrationError,
    MountingCalibration,
    matmul,
    rotation_angle,
    transpose,
)
from .safeio import CALIBRATION_JSON, FileRefused, brief, load_json, read_bounded, write_atomic

# The largest encoder zero (rad; ±20°): a standing posture beyond it is not upright. The one
# home of the limit for `calibrate` and for the stored file.
MAX_ENCODER_ZERO_RAD = 0.35
MAX_SOURCE_CHARS = 200
KEYS = ("theta_zero_l_rad", "theta_zero_r_rad", "r_thigh_from_sensor", "source")


@dataclass
class Calibration:
    """Standing calibration: encoder zeros (rad) and the refined IMU mounting."""

    theta_zero_l: float = 0.0
    theta_zero_r: float = 0.0
    mounting: MountingCalibration = field(default_factory=MountingCalibration)
    source: str = "configured mounting, no standing calibration"

    def to_json(self) -> dict[str, Any]:
        return {"theta_zero_l_rad": self.theta_zero_l, "theta_zero_r_rad": self.theta_zero_r,
                "r_thigh_from_sensor": [list(r) for r in self.mounting.r_thigh_from_sensor],
                "source": self.source}

    @classmethod
    def from_json(cls, d: Any, configured: MountingCalibration | None = None) -> Calibration:
        """Validate a decoded file; CalibrationError names the key and what is allowed."""
        if not isinstance(d, dict):
            raise CalibrationError(f"got {brief(d)}; allowed: a JSON object with keys "
                                   f"{', '.join(KEYS)}")
        unknown = sorted(k for k in d if k not in KEYS)
        if unknown:
            raise CalibrationError(f"{brief(unknown[0])}: unknown key; allowed: {', '.join(KEYS)}")
        for k in KEYS[:3]:
            if k not in d:
                raise CalibrationError(f"{k}: missing")
        zeros = [_zero(k, d[k]) for k in KEYS[:2]]
        source = d.get("source", "file")
        if not isinstance(source, str) or len(source) > MAX_SOURCE_CHARS:
            raise CalibrationError(f"source: got {brief(source)}; allowed: a string of at most "
                                   f"{MAX_SOURCE_CHARS} characters")
        mounting = _mounting(d["r_thigh_from_sensor"], configured)
        return cls(zeros[0], zeros[1], mounting, source)


def _zero(key: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
            or abs(v) > MAX_ENCODER_ZERO_RAD:
        raise CalibrationError(
            f"{key}: got {brief(v)}; allowed: a number within ±{MAX_ENCODER_ZERO_RAD} rad "
            f"(±{math.degrees(MAX_ENCODER_ZERO_RAD):.0f}°, the limit of movexctl calibrate)")
    return float(v)


def _mounting(m: Any, configured: MountingCalibration | None) -> MountingCalibration:
    allowed = ("allowed: a rotation matrix, 3 rows of 3 finite numbers, orthonormal and "
               "right-handed")
    if not (isinstance(m, list) and len(m) == 3 and all(
            isinstance(r, list) and len(r) == 3 and all(
                isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                for v in r) for r in m)):
        raise CalibrationError(f"r_thigh_from_sensor: got {brief(m)}; {allowed}")
    rows = tuple(tuple(float(v) for v in r) for r in m)
    try:
        mounting = MountingCalibration(rows)  # type: ignore[arg-type]
    except CalibrationError as e:
        raise CalibrationError(f"r_thigh_from_sensor: {e}") from None
    if configured is not None:
        turn = rotation_angle(matmul(mounting.r_thigh_from_sensor,
                                     transpose(configured.r_thigh_from_sensor)))
        if turn > MAX_MOUNTING_CORRECTION_RAD:
            raise CalibrationError(
                f"r_thigh_from_sensor: {math.degrees(turn):.0f}° from the configured mounting "
                f"(imu.mounting); allowed: at most "
                f"{math.degrees(MAX_MOUNTING_CORRECTION_RAD):.0f}°, the limit of movexctl "
                "calibrate (was imu.mounting changed since? calibrate again)")
    return mounting


def load_calibration(path: Path, configured: MountingCalibration) -> tuple[Calibration, str]:
    """The stored calibration, or the configured mounting with a note why."""
    if not os.path.lexists(path):
        return Calibration(mounting=configured), f"no calibration file at {path}"
    try:
        cal = Calibration.from_json(load_json(path, CALIBRATION_JSON), configured)
    except FileRefused as e:
        return Calibration(mounting=configured), f"ignored calibration file {e}"
    except CalibrationError as e:
        return Calibration(mounting=configured), f"ignored calibration file {path}: {e}"
    return cal, f"loaded {path}"


HISTORY_MAX_BYTES = 1 << 20  # then the history moves to <name>.1 and starts again


def history_path(path: Path) -> Path:
    """Where every calibration ever saved at ``path`` is kept, one JSON object a line."""
    return path.with_name(path.name + ".history.jsonl")


def save_calibration(path: Path, cal: Calibration, *, utc_ns: int | None = None) -> str:
    """Write the calibration file at once, and append it to its history; what ``calibrate``
    reports as ``saved``.

    The path when written, else "not saved (why); applies until restart": a symbolic link at
    the path is refused (safeio.write_atomic), and a failure never leaves a partial file. The
    history (:func:`history_path`) gets the same record with its UTC time; it is appended
    without following links and rotated once at ``HISTORY_MAX_BYTES``. A failing history never
    fails the calibration: the result says so.
    """
    doc = cal.to_json()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, json.dumps(doc, indent=1).encode(), mode=0o640)
    except OSError as e:
        return f"not saved ({e}); applies until restart"
    try:
        _append_history(history_path(path),
                        {"utc_ns": time.time_ns() if utc_ns is None else utc_ns, **doc})
    except OSError as e:
        return f"{path} (its history not kept: {e})"
    return str(path)


def _append_history(hist: Path, record: dict[str, Any]) -> None:
    line = (json.dumps(record, separators=(",", ":")) + "\n").encode()
    try:
        if os.lstat(hist).st_size + len(line) > HISTORY_MAX_BYTES:
            os.replace(hist, hist.with_name(hist.name + ".1"))
    except FileNotFoundError:
        pass
    fd = os.open(hist, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC,
                 0o640)
    try:
        os.write(fd, line)
        os.fsync(fd)
    finally:
        os.close(fd)


def read_history(path: Path) -> list[dict[str, Any]]:
    """The calibrations saved at ``path``, oldest first (the rotated part included)."""
    out: list[dict[str, Any]] = []
    hist = history_path(path)
    for f in (hist.with_name(hist.name + ".1"), hist):
        try:
            text = read_bounded(f, 2 * HISTORY_MAX_BYTES).decode("utf-8", "replace")
        except (OSError, FileRefused):
            continue
        for ln in text.splitlines():
            try:
                rec = json.loads(ln)
            except ValueError:
                continue  # a line cut by a power loss
            if isinstance(rec, dict):
                out.append(rec)
    return out
