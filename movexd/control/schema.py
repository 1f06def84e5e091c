"""Validation of control requests: one schema per op, applied by the server on every request.

The client (movexctl) runs the same checks before sending, but the daemon never trusts it:
a raw msgpack client gets exactly the same refusals. Limits here are the hardware/physiology
bounds; the daemon then applies its configured limits (e.g. the LOA maximum) and refuses
with :class:`movexd.control.Refused`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from movexd.config import TEST_TORQUE_MAX_NM, TEST_TORQUE_MAX_S
from movexd.units import shown

__all__ = ["MODES", "OPS", "ArgSpec", "SchemaError", "validate_args", "validate_request",
           "LOA_MIN_PERCENT", "LOA_MAX_PERCENT", "MASS_MIN_KG", "MASS_MAX_KG",
           "TELEMETRY_MAX_SAMPLES", "JOINTS", "TEST_TORQUE_MAX_NM", "TEST_TORQUE_MAX_S"]

MODES = ("off", "zero", "wop", "phi")
LOA_MIN_PERCENT, LOA_MAX_PERCENT = 0.0, 100.0
MASS_MIN_KG, MASS_MAX_KG = 20.0, 150.0
JOINTS = ("left", "right")
TELEMETRY_MAX_SAMPLES = 2000
MAX_ARGS = 8


class SchemaError(ValueError):
    """A request that does not fit the schema. ``code`` is the wire error code."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


def _number(name: str, lo: float, hi: float, unit: str) -> Callable[[Any], float]:
    def check(value: Any) -> float:
        # bool is an int subclass: "loa true" must not mean 1 %.
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SchemaError("invalid_argument",
                              f"{name} must be a number ({unit}), got {type(value).__name__}")
        try:
            v = float(value)
        except OverflowError:  # an int beyond float range: out of range, not a crash
            raise SchemaError("invalid_argument",
                              f"{name} (an integer of {value.bit_length()} bits) is out of "
                              f"range: allowed {lo:g}..{hi:g} {unit}") from None
        if not math.isfinite(v):
            raise SchemaError("invalid_argument", f"{name} must be finite, got {v}")
        if not lo <= v <= hi:
            raise SchemaError("invalid_argument",
                              f"{name} {shown(v, unit)} is out of range: allowed "
                              f"{shown(lo)}..{shown(hi, unit)}")
        return v
    return check


def _choice(name: str, choices: tuple[str, ...]) -> Callable[[Any], str]:
    def check(value: Any) -> str:
        if not isinstance(value, str) or value not in choices:
            shown = value if isinstance(value, str) else type(value).__name__
            raise SchemaError("invalid_argument",
                              f"{name} {shown!r} is unknown: allowed {', '.join(choices)}")
        return value
    return check


def _test_torque(value: Any) -> float:
    v = _number("torque_nm", -TEST_TORQUE_MAX_NM, TEST_TORQUE_MAX_NM, "N·m")(value)
    if v == 0:
        raise SchemaError("invalid_argument",
                          "torque_nm 0 N·m would show nothing: allowed a nonzero torque from "
                          f"-{TEST_TORQUE_MAX_NM:g} to {TEST_TORQUE_MAX_NM:g} N·m")
    return v


def _test_seconds(value: Any) -> float:
    v = _number("seconds", 0.0, TEST_TORQUE_MAX_S, "s")(value)
    if v == 0:
        raise SchemaError("invalid_argument",
                          f"seconds 0 s is out of range: allowed more than 0 and up to "
                          f"{TEST_TORQUE_MAX_S:g} s")
    return v


def _count(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise SchemaError("invalid_argument", f"max must be an integer, got {type(value).__name__}")
    if not 1 <= value <= TELEMETRY_MAX_SAMPLES:
        raise SchemaError("invalid_argument",
                          f"max {value} is out of range: allowed 1..{TELEMETRY_MAX_SAMPLES}")
    return value


def _since(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise SchemaError("invalid_argument", "since_ns must be a non-negative integer (ns)")
    return value


MARK_MAX_CHARS = 200
SUBJECT_ID_MAX_CHARS = 64


def _text(name: str, limit: int, example: str) -> Callable[[Any], str]:
    def check(value: Any) -> str:
        if not isinstance(value, str) or not 0 < len(value.strip()) <= limit \
                or not value.isprintable():
            raise SchemaError("invalid_argument",
                              f"{name} must be printable text of 1..{limit} characters, such as "
                              f"{example!r}")
        return value.strip()
    return check


def _injection(value: Any) -> str:
    # The daemon checks the kind against its simulators; here only the shape is bounded.
    if not isinstance(value, str) or not 0 < len(value) <= 64 or not value.isprintable():
        raise SchemaError("invalid_argument",
                          "kind must be a short text such as 'encoder-stop' or 'imu-stop'")
    return value


@dataclass(frozen=True)
class ArgSpec:
    check: Callable[[Any], Any]
    required: bool = True


OPS: dict[str, dict[str, ArgSpec]] = {
    "status": {},
    "mode": {"mode": ArgSpec(_choice("mode", MODES))},
    "loa": {"percent": ArgSpec(_number("loa", LOA_MIN_PERCENT, LOA_MAX_PERCENT, "%"))},
    "mass": {"kg": ArgSpec(_number("mass", MASS_MIN_KG, MASS_MAX_KG, "kg"))},
    "arm": {},
    "disarm": {},
    "clear": {},
    "faults": {},
    "calibrate": {},
    "telemetry": {"max": ArgSpec(_count, required=False),
                  "since_ns": ArgSpec(_since, required=False)},
    # a short, small torque on one hip, flexion positive; the daemon refuses it unless its
    # configuration says nobody wears the device (docs/operating.md, "Torque direction")
    "test_torque": {"joint": ArgSpec(_choice("joint", JOINTS)), "torque_nm": ArgSpec(_test_torque),
                    "seconds": ArgSpec(_test_seconds)},
    # the operator record (telemetry and log): a trial label, and who wears the device
    "mark": {"text": ArgSpec(_text("text", MARK_MAX_CHARS, "trial 3: stairs, LOA 35"))},
    "subject": {"id": ArgSpec(_text("id", SUBJECT_ID_MAX_CHARS, "S07")),
                "mass_kg": ArgSpec(_number("mass", MASS_MIN_KG, MASS_MAX_KG, "kg"),
                                   required=False)},
    # read the controller files again; swapped in at a cycle boundary with the cross-fade
    "reload": {},
    # fault injection into the simulators; refused unless the daemon runs with --sim
    "sim_inject": {"kind": ArgSpec(_injection)},
}


def validate_args(op: Any, args: Any) -> tuple[str, dict[str, Any]]:
    """Check ``op`` and its ``args``; return them normalised (numbers as float) or raise."""
    if not isinstance(op, str):
        raise SchemaError("bad_request", f"op must be a string, got {type(op).__name__}")
    spec = OPS.get(op)
    if spec is None:
        raise SchemaError("unknown_op", f"unknown op {op[:40]!r}: allowed {', '.join(OPS)}")
    if args is None:
        args = {}
    if not isinstance(args, Mapping):
        raise SchemaError("bad_request", f"args must be a map, got {type(args).__name__}")
    if len(args) > MAX_ARGS:
        raise SchemaError("invalid_argument", f"too many args for {op}")
    out: dict[str, Any] = {}
    for key in args:
        if key not in spec:
            allowed = ", ".join(spec) or "none"
            raise SchemaError("invalid_argument",
                              f"{op}: unexpected argument {str(key)[:40]!r} (allowed: {allowed})")
    for key, arg in spec.items():
        if key in args:
            out[key] = arg.check(args[key])
        elif arg.required:
            raise SchemaError("invalid_argument", f"{op}: missing argument {key!r}")
    return op, out


def validate_request(request: Any) -> tuple[str, dict[str, Any]]:
    """Validate a decoded request map ``{"op": str, "args": {...}, "id": optional}``."""
    if not isinstance(request, Mapping):
        raise SchemaError("bad_request",
                          f"request must be a map with 'op', got {type(request).__name__}")
    extra = set(request) - {"op", "args", "id"}
    if extra:
        shown = sorted(map(str, extra))[:5]
        raise SchemaError("bad_request", f"unexpected request keys {shown}: allowed op, args, id")
    if "op" not in request:
        raise SchemaError("bad_request", "request has no 'op'")
    return validate_args(request["op"], request.get("args"))
