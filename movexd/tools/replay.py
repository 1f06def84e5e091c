"""``movex-log replay``: run the daemon's own step again over a recorded session, and say where it
decides differently.

The telemetry holds what the step read each tick (the raw wire positions, the board's velocity,
when the pair was taken, phi and dphi, which samples were new or invalid) and, as ``input``
records stamped with the tick that applied them, every request (mode, LOA, mass, arm, the
calibration, clear, reload) and every fault found outside the step (the MCU session, the
overrun supervisor). The header holds the configuration's text, the controllers' coefficients
and the calibration the daemon started with. So the step (movexd/step.py) can be fed the same
inputs, tick for tick, with the recording's configuration and controllers or with others
(``--config``, ``--controller``), and every tick where the torque (beyond ``--tolerance-nm``,
default 1e-3 N·m: the file keeps 32-bit floats), the fault state or the mode differs is
reported. With the recording's own configuration and controllers nothing differs: that is how
a user checks a new controller or safety setting against a real walk before anyone wears it.

Give every file of a session, in order: a replay starts from the daemon's start.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from movexd.calibration import Calibration
from movexd.config import Config, parse_config
from movexd.controller import ControllerSpec, load_controller
from movexd.imu.attitude import MountingCalibration
from movexd.safeio import CONFIG_YAML, parse_yaml
from movexd.safety import FaultKind, Refused
from movexd.step import StepInputs, Stepper
from movexd.telemetry.reader import TelemetryLog
from movexd.telemetry.record import (
    FLAG_FAULT,
    FLAG_IMU_INVALID,
    FLAG_IMU_NEW,
    FLAG_JOINT_NEW,
    FLAG_MCU_ARMED,
)


class ReplayError(Exception):
    """The recording cannot be replayed (what is missing, and how to supply it)."""


@dataclass
class Difference:
    tick: int
    time_ns: int
    tau_recorded: tuple[float, float]
    tau_replayed: tuple[float, float]
    mode: tuple[str, str]
    fault: tuple[bool, bool]

    def as_dict(self) -> dict[str, Any]:
        return {"tick": self.tick, "time_ns": self.time_ns,
                "tau_recorded_nm": list(self.tau_recorded),
                "tau_replayed_nm": list(self.tau_replayed),
                "torque_diff_nm": max(abs(a - b) for a, b in zip(self.tau_recorded,
                                                                 self.tau_replayed,
                                                                 strict=True)),
                "mode_recorded": self.mode[0], "mode_replayed": self.mode[1],
                "fault_recorded": self.fault[0], "fault_replayed": self.fault[1]}


@dataclass
class ReplayResult:
    ticks: int = 0
    differing: int = 0
    max_abs_torque_diff_nm: float = 0.0
    first: list[Difference] = field(default_factory=list)  # the first differences, in order
    faults_recorded: list[str] = field(default_factory=list)
    faults_replayed: list[str] = field(default_factory=list)
    requests: int = 0
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return {"ticks": self.ticks, "differing": self.differing,
                "max_abs_torque_diff_nm": self.max_abs_torque_diff_nm,
                "requests_applied": self.requests,
                "faults_recorded": self.faults_recorded,
                "faults_replayed": self.faults_replayed,
                "first_differences": [d.as_dict() for d in self.first], "notes": self.notes}


def recorded_config(log: TelemetryLog) -> Config:
    h = log.header or {}
    text = (h.get("meta") or h).get("config_yaml")
    if not isinstance(text, str):
        raise ReplayError("the recording has no configuration text (a daemon older than "
                          "`movex-log replay`): give it with --config FILE")
    return parse_config(parse_yaml(text, "<recorded config>", CONFIG_YAML),
                        source="<recorded config>")


def recorded_controllers(log: TelemetryLog) -> dict[str, ControllerSpec]:
    h = log.header or {}
    ctrl = (h.get("meta") or h).get("controllers") or {}
    out = {}
    for mode in ("wop", "phi"):
        c = ctrl.get(mode) or {}
        terms = c.get("terms")
        if not isinstance(terms, dict):
            raise ReplayError(f"the recording does not hold the {mode} controller's "
                              "coefficients: give it with --controller FILE")
        out[mode] = ControllerSpec(mode, {str(k): float(v) for k, v in terms.items()},
                                   dict(c.get("provenance") or {}), c.get("path"))
    return out


def recorded_calibration(log: TelemetryLog, cfg: Config) -> Calibration:
    h = log.header or {}
    doc = (h.get("meta") or h).get("calibration")
    m = cfg.imu.mounting
    configured = MountingCalibration.from_axes(m.forward, m.right, m.distal)
    if doc is None:
        return Calibration(mounting=configured)
    return Calibration.from_json(doc, configured)


def replay(log: TelemetryLog, *, config: Config | None = None,
           controllers: dict[str, ControllerSpec] | None = None,
           tolerance_nm: float = 1e-3, keep: int = 20) -> ReplayResult:
    """Run the step over the recording; see the module docstring."""
    cfg = config or recorded_config(log)
    specs = controllers or recorded_controllers(log)
    cal = recorded_calibration(log, cfg)
    idx = {n: i for i, n in enumerate(log.fields)}
    need = ("time_ns", "flags", "raw_l", "raw_r", "sample_ns", "dtheta_l", "dtheta_r", "phi",
            "dphi", "tau_cmd_l", "tau_cmd_r", "mode", "overruns")
    missing = [n for n in need if n not in idx]
    if missing:
        raise ReplayError(f"the recording lacks the fields {missing}: it was made by a daemon "
                          "older than `movex-log replay`")
    inputs_at: dict[int, list[dict[str, Any]]] = {}
    for item in getattr(log, "inputs", []):
        inputs_at.setdefault(int(item["time_ns"]), []).append(item)
    imu_available = bool((log.header or {}).get("meta", {}).get("imu", True))
    st = Stepper(cfg, specs, imu_available=imu_available, calibration=cal)
    inp = StepInputs()
    res = ReplayResult()
    i_t, i_f = idx["time_ns"], idx["flags"]
    i_rl, i_rr, i_s = idx["raw_l"], idx["raw_r"], idx["sample_ns"]
    i_wl, i_wr, i_p, i_dp = idx["dtheta_l"], idx["dtheta_r"], idx["phi"], idx["dphi"]
    i_tl, i_tr, i_m, i_o = idx["tau_cmd_l"], idx["tau_cmd_r"], idx["mode"], idx["overruns"]
    i_ml, i_mr = idx.get("tau_meas_l"), idx.get("tau_meas_r")
    for k, r in enumerate(log.records):
        t = int(r[i_t])
        for item in inputs_at.get(t, ()):
            _apply_input(st, inp, item, res, specs)
        flags = int(r[i_f] or 0)
        inp.now_ns = t
        inp.joint_new = bool(flags & FLAG_JOINT_NEW)
        if inp.joint_new:
            inp.raw_l, inp.raw_r = _f(r[i_rl]), _f(r[i_rr])
            inp.vel_l, inp.vel_r = _f(r[i_wl]), _f(r[i_wr])
            inp.sample_ns = inp.rx_ns = int(r[i_s] or 0)
            inp.tau_meas_l = _f(r[i_ml]) if i_ml is not None else 0.0
            inp.tau_meas_r = _f(r[i_mr]) if i_mr is not None else 0.0
        inp.imu_new = bool(flags & FLAG_IMU_NEW)
        if inp.imu_new:
            inp.imu_invalid = "recorded invalid" if flags & FLAG_IMU_INVALID else None
            inp.phi, inp.dphi = _f(r[i_p]), _f(r[i_dp])
        inp.mcu_armed = bool(flags & FLAG_MCU_ARMED)
        inp.overruns = int(r[i_o] or 0)
        st.step(inp)
        inp.faults.clear()
        for rec in st.new_faults:
            res.faults_replayed.append(rec["kind"])
        st.new_faults.clear()
        res.ticks += 1
        rec_tau = (_f(r[i_tl]), _f(r[i_tr]))
        got = (st.tau_l, st.tau_r)
        d = max(abs(rec_tau[0] - got[0]), abs(rec_tau[1] - got[1]))
        if math.isfinite(d) and d > res.max_abs_torque_diff_nm:
            res.max_abs_torque_diff_nm = d
        rec_fault = bool(flags & FLAG_FAULT)
        rep_fault = st.safety.fault is not None
        mode = (str(r[i_m]), st.safety.target_mode.value)
        if not d <= tolerance_nm or rec_fault != rep_fault or mode[0] != mode[1]:
            res.differing += 1
            if len(res.first) < keep:
                res.first.append(Difference(k, t, rec_tau, got, mode, (rec_fault, rep_fault)))
    res.faults_recorded = [str(f.get("kind")) for f in log.faults]
    return res


def _f(v: Any) -> float:
    return math.nan if v is None else float(v)


def _apply_input(st: Stepper, inp: StepInputs, item: dict[str, Any], res: ReplayResult,
                 specs: dict[str, ControllerSpec]) -> None:
    what = item.get("what")
    if what == "fault":
        try:
            inp.faults.append((FaultKind(item["kind"]), str(item.get("detail", ""))))
        except ValueError:
            res.notes.append(f"unknown fault kind {item.get('kind')!r} at {item['time_ns']}")
        return
    if what != "request":
        return
    op, args = str(item["op"]), dict(item.get("args") or {})
    if op == "calibration":
        args = {"calibration": Calibration.from_json(args, st.cal.mounting)}
    elif op == "reload":
        try:
            args = {"controllers": {m: _reloaded(m, args[m]) for m in ("wop", "phi")}}
        except Exception as e:  # noqa: BLE001 - reported, the replay goes on without it
            res.notes.append(f"reload at {item['time_ns']}: the controllers cannot be rebuilt "
                             f"({e}); kept the ones in use")
            return
    res.requests += 1
    try:
        st.apply(op, args)
    except Refused:
        if item.get("ok", True):
            res.notes.append(f"{op} at {item['time_ns']} was accepted live, refused here")
        return
    if not item.get("ok", True):
        res.notes.append(f"{op} at {item['time_ns']} was refused live, accepted here")


def _reloaded(mode: str, rec: Any) -> ControllerSpec:
    """A reloaded controller from its input record: the coefficients it held (or its file)."""
    if isinstance(rec, dict) and isinstance(rec.get("terms"), dict):
        return ControllerSpec(mode, {str(k): float(v) for k, v in rec["terms"].items()}, {},
                              rec.get("path"))
    return load_controller(Path(str(rec)))


def render(res: ReplayResult) -> str:
    lines = [f"{res.ticks} ticks replayed, {res.requests} requests applied: {res.differing} "
             f"decided differently (largest torque difference "
             f"{res.max_abs_torque_diff_nm:.6g} N·m)"]
    for d in res.first:
        x = d.as_dict()
        lines.append(f"  tick {d.tick}: τ recorded ({d.tau_recorded[0]:+.3f}, "
                     f"{d.tau_recorded[1]:+.3f}) replayed ({d.tau_replayed[0]:+.3f}, "
                     f"{d.tau_replayed[1]:+.3f}) N·m (Δ {x['torque_diff_nm']:.3g})"
                     + (f"; mode {d.mode[0]} -> {d.mode[1]}" if d.mode[0] != d.mode[1] else "")
                     + (f"; fault {d.fault[0]} -> {d.fault[1]}" if d.fault[0] != d.fault[1]
                        else ""))
    if res.faults_recorded or res.faults_replayed:
        lines.append(f"faults: recorded {res.faults_recorded or 'none'}, replayed "
                     f"{res.faults_replayed or 'none'}")
    lines += [f"note: {n}" for n in res.notes]
    return "\n".join(lines)


def write_json(res: ReplayResult, path: str) -> None:
    Path(path).write_text(json.dumps(res.as_dict(), indent=2) + "\n")


def controllers_from_args(paths: Sequence[str] | None,
                          base: dict[str, ControllerSpec]) -> dict[str, ControllerSpec]:
    """``--controller FILE`` (each file says its mode) over the recording's controllers."""
    out = dict(base)
    for p in paths or ():
        spec = load_controller(Path(p))
        out[spec.mode] = spec
    return out
