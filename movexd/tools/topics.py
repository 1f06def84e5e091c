"""The channels movexd data are published on (MCAP export, the Foxglove live view): topics,
their JSON schemas and the messages built from tick records.

- ``/movexd/joints``: θl, θr (rad), θ̇l, θ̇r (rad/s)
- ``/movexd/thigh``: φ (rad), φ̇ (rad/s)
- ``/movexd/torque``: controller output u (N·m/kg), commanded and measured τ (N·m)
- ``/movexd/state``: mode, LOA (%), flags (bits and names), overruns, and any field a newer
  daemon appended to the tick record (e.g. body_mass_kg)
- ``/movexd/events``: operator commands, trial marks, subject records
- ``/movexd/faults``: latched faults
- ``/movexd/clock``: the (monotonic, UTC) clock pairs; ``/movexd/sync``: sync-pulse edges

Every message carries ``time_ns`` (monotonic) and ``utc_ns``; NaN becomes null.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from typing import Any

from movexd.config import MODES
from movexd.telemetry.record import FLAG_NAMES, UNITS

__all__ = ["TICK_TOPICS", "SIDE_SCHEMAS", "FLAG_NAMES", "flag_names", "tick_schemas",
           "tick_message_builder", "EVENTS", "FAULTS", "CLOCK", "SYNC"]


STATE = "/movexd/state"
EVENTS, FAULTS, CLOCK, SYNC = "/movexd/events", "/movexd/faults", "/movexd/clock", "/movexd/sync"
# topic -> tick fields it carries
TICK_TOPICS: dict[str, tuple[str, ...]] = {
    "/movexd/joints": ("theta_l", "theta_r", "dtheta_l", "dtheta_r"),
    "/movexd/thigh": ("phi", "dphi"),
    "/movexd/torque": ("u_l", "u_r", "tau_cmd_l", "tau_cmd_r", "tau_meas_l", "tau_meas_r"),
    STATE: ("mode", "loa", "flags", "overruns"),
}
_NUM = {"type": ["number", "null"]}
_INT = {"type": "integer"}
_TIMES = {"time_ns": {**_INT, "description": "monotonic ns"},
          "utc_ns": {**_INT, "description": "UTC ns since the Unix epoch"}}


def flag_names(bits: int) -> list[str]:
    return [name for bit, name in FLAG_NAMES.items() if bits & bit]


def _schema(title: str, props: dict[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": {**_TIMES, **props}}


def _num(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def extra_fields(fields: Sequence[str]) -> list[str]:
    """Tick fields no topic names (appended by a newer daemon): they go on /movexd/state."""
    known = {f for fs in TICK_TOPICS.values() for f in fs} | {"time_ns"}
    return [f for f in fields if f not in known]


def tick_schemas(fields: Sequence[str]) -> dict[str, dict[str, Any]]:
    def unit(f: str) -> dict[str, Any]:
        return {**_NUM, "description": UNITS.get(f, "")}
    out = {t: _schema(f"movexd.{t.rsplit('/', 1)[1]}", {f: unit(f) for f in fs})
           for t, fs in TICK_TOPICS.items() if t != STATE}
    state = {"mode": {"type": "string", "enum": list(MODES)},
             "loa_percent": {**_NUM, "description": "%"},
             "flags": {**_INT, "description": "bits: " + ", ".join(
                 f"{b}={n}" for b, n in FLAG_NAMES.items())},
             "flag_names": {"type": "array", "items": {"type": "string"}},
             "overruns": _INT}
    state.update({f: unit(f) for f in extra_fields(fields)})
    out[STATE] = _schema("movexd.state", state)
    return out


SIDE_SCHEMAS: dict[str, dict[str, Any]] = {
    EVENTS: _schema("movexd.event", {
        "uid": {"type": ["integer", "null"]}, "op": {"type": "string"},
        "args": {"type": "object"},
        "result": {"type": "string", "enum": ["ok", "refused", "error"]},
        "message": {"type": ["string", "null"]}}),
    FAULTS: _schema("movexd.fault", {
        "kind": {"type": "string"}, "detail": {"type": "string"}, "values": {"type": "object"}}),
    CLOCK: _schema("movexd.clock", {"spread_ns": _INT, "step": {"type": "boolean"}}),
    SYNC: _schema("movexd.sync_edge", {"level": _INT, "seq": _INT,
                                       "line": {"type": ["string", "null"]}}),
}


def tick_message_builder(fields: Sequence[str]
                         ) -> Callable[[Sequence[Any], int], list[tuple[str, dict[str, Any]]]]:
    """A function (record, utc_ns) -> [(topic, message)] for records in ``fields`` order."""
    pos = {f: i for i, f in enumerate(fields)}
    t_i = pos["time_ns"]
    plain = [(t, [(f, pos.get(f, -1)) for f in fs]) for t, fs in TICK_TOPICS.items()
             if t != STATE]
    extra = [(f, pos[f]) for f in extra_fields(fields)]
    mode_i, loa_i = pos.get("mode", -1), pos.get("loa", -1)
    flags_i, over_i = pos.get("flags", -1), pos.get("overruns", -1)

    def get(r: Sequence[Any], i: int) -> Any:
        return _num(r[i]) if 0 <= i < len(r) else None

    def build(r: Sequence[Any], utc_ns: int) -> list[tuple[str, dict[str, Any]]]:
        t = int(r[t_i])
        out = [(topic, {"time_ns": t, "utc_ns": utc_ns, **{f: get(r, i) for f, i in fs}})
               for topic, fs in plain]
        loa = get(r, loa_i)
        bits = int(get(r, flags_i) or 0)
        state = {"time_ns": t, "utc_ns": utc_ns, "mode": get(r, mode_i),
                 "loa_percent": None if loa is None else loa * 100, "flags": bits,
                 "flag_names": flag_names(bits), "overruns": int(get(r, over_i) or 0)}
        state.update({f: get(r, i) for f, i in extra})
        out.append((STATE, state))
        return out
    return build


def encode(msg: dict[str, Any]) -> bytes:
    return json.dumps(msg, default=str).encode()
