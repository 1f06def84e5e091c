"""A telemetry recording as MCAP, one JSON-schema channel per kind of data (Foxglove,
PlotJuggler and the ``mcap`` tools open it directly).

Channels (topic: content), each tick record giving one message on each of the first four:

- ``/movexd/joints``: θl, θr (rad), θ̇l, θ̇r (rad/s)
- ``/movexd/thigh``: φ (rad), φ̇ (rad/s)
- ``/movexd/torque``: controller output u (N·m/kg), commanded and measured τ (N·m)
- ``/movexd/state``: mode, LOA (%), flags (bits and names), overruns, and any field a newer
  daemon appended to the tick record (e.g. body_mass_kg)
- ``/movexd/events``: operator commands, trial marks, subject records
- ``/movexd/faults``: latched faults
- ``/movexd/clock``: the (monotonic, UTC) clock pairs; ``/movexd/sync``: sync-pulse edges

Every message's ``log_time`` is its UTC in ns (from the clock pairs; see
:mod:`movexd.telemetry.timebase`), ``publish_time`` its monotonic time, and the message body
carries both as ``time_ns`` and ``utc_ns``. NaN (no IMU sample) becomes null.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from typing import Any

from movexd.daemon import (
    FLAG_CROSSFADE,
    FLAG_FAULT,
    FLAG_IMU_VALID,
    FLAG_MCU_ARMED,
    FLAG_SATURATED,
    FLAG_SLEWED,
)
from movexd.config import MODES
from movexd.telemetry.reader import TelemetryLog
from movexd.telemetry.record import UNITS

__all__ = ["export_mcap", "TICK_TOPICS", "FLAG_NAMES", "flag_names"]

FLAG_NAMES = {FLAG_SATURATED: "saturated", FLAG_SLEWED: "slewed", FLAG_FAULT: "fault",
              FLAG_IMU_VALID: "imu_valid", FLAG_MCU_ARMED: "mcu_armed",
              FLAG_CROSSFADE: "crossfade"}

# topic -> tick fields it carries
TICK_TOPICS: dict[str, tuple[str, ...]] = {
    "/movexd/joints": ("theta_l", "theta_r", "dtheta_l", "dtheta_r"),
    "/movexd/thigh": ("phi", "dphi"),
    "/movexd/torque": ("u_l", "u_r", "tau_cmd_l", "tau_cmd_r", "tau_meas_l", "tau_meas_r"),
    "/movexd/state": ("mode", "loa", "flags", "overruns"),
}
_NUM = {"type": ["number", "null"]}
_INT = {"type": "integer"}
_TIMES = {"time_ns": {**_INT, "description": "monotonic ns"},
          "utc_ns": {**_INT, "description": "UTC ns since the Unix epoch"}}


def flag_names(bits: int) -> list[str]:
    return [name for bit, name in FLAG_NAMES.items() if bits & bit]


def _schema(title: str, props: dict[str, Any]) -> bytes:
    return json.dumps({"title": title, "type": "object",
                       "properties": {**_TIMES, **props}}).encode()


def _num(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _tick_schemas(extra: Iterable[str]) -> dict[str, bytes]:
    def unit(f: str) -> dict[str, Any]:
        return {**_NUM, "description": UNITS.get(f, "")}
    out = {t: _schema(f"movexd.{t.rsplit('/', 1)[1]}", {f: unit(f) for f in fs})
           for t, fs in TICK_TOPICS.items() if t != "/movexd/state"}
    state = {"mode": {"type": "string", "enum": list(MODES)},
             "loa_percent": {**_NUM, "description": "%"},
             "flags": {**_INT, "description": "bits: " + ", ".join(
                 f"{b}={n}" for b, n in FLAG_NAMES.items())},
             "flag_names": {"type": "array", "items": {"type": "string"}},
             "overruns": _INT}
    state.update({f: unit(f) for f in extra})
    out["/movexd/state"] = _schema("movexd.state", state)
    return out


_SIDE_SCHEMAS = {
    "/movexd/events": _schema("movexd.event", {
        "uid": {"type": ["integer", "null"]}, "op": {"type": "string"},
        "args": {"type": "object"}, "result": {"type": "string", "enum": ["ok", "refused",
                                                                          "error"]},
        "message": {"type": ["string", "null"]}}),
    "/movexd/faults": _schema("movexd.fault", {
        "kind": {"type": "string"}, "detail": {"type": "string"}, "values": {"type": "object"}}),
    "/movexd/clock": _schema("movexd.clock", {
        "spread_ns": _INT, "step": {"type": "boolean"}}),
    "/movexd/sync": _schema("movexd.sync_edge", {"level": _INT, "seq": _INT,
                                                 "line": {"type": ["string", "null"]}}),
}


def export_mcap(log: TelemetryLog, out_path: str) -> dict[str, int]:
    """Write ``log`` to ``out_path``; the number of messages per topic."""
    try:
        from mcap.writer import Writer
    except ImportError:
        raise SystemExit("movex-log: --format mcap needs the mcap library, which is not "
                         "installed (pip install 'movexd[mcap]')") from None
    cols = log.columns()
    n = len(log.records)
    known = {f for fs in TICK_TOPICS.values() for f in fs} | {"time_ns"}
    extra = [f for f in log.fields if f not in known]
    mono = cols["time_ns"]
    utc = log.utc_ns()
    utc_l = [int(v) for v in utc] if utc is not None else [int(v) for v in mono]
    counts: dict[str, int] = {}
    with open(out_path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="movexd")
        ids = {}
        for topic, data in {**_tick_schemas(extra), **_SIDE_SCHEMAS}.items():
            sid = w.register_schema(json.loads(data)["title"], "jsonschema", data)
            ids[topic] = w.register_channel(topic, "json", sid)
            counts[topic] = 0
        lists = {f: cols[f].tolist() for f in log.fields}
        for i in range(n):
            t, u = int(mono[i]), utc_l[i]
            for topic, fs in TICK_TOPICS.items():
                msg: dict[str, Any] = {"time_ns": t, "utc_ns": u}
                if topic == "/movexd/state":
                    loa = _num(lists["loa"][i])
                    bits = int(lists["flags"][i])
                    msg.update(mode=lists["mode"][i], loa_percent=None if loa is None
                               else loa * 100, flags=bits, flag_names=flag_names(bits),
                               overruns=int(lists["overruns"][i]))
                    msg.update({e: _num(lists[e][i]) for e in extra})
                else:
                    msg.update({k: _num(lists[k][i]) for k in fs})
                w.add_message(ids[topic], log_time=u, publish_time=t, sequence=i,
                              data=json.dumps(msg).encode())
                counts[topic] += 1
        side = [("/movexd/events", e) for e in log.events] + \
               [("/movexd/faults", e) for e in log.faults] + \
               [("/movexd/sync", e) for e in log.sync_edges]
        for topic, item in side:
            msg = {k: v for k, v in item.items() if k != "type"}
            w.add_message(ids[topic], log_time=int(item["utc_ns"]),
                          publish_time=int(item["time_ns"]), sequence=counts[topic],
                          data=json.dumps(msg, default=str).encode())
            counts[topic] += 1
        for c in log.clocks:
            msg = {"time_ns": c["mono_ns"], "utc_ns": c["utc_ns"],
                   "spread_ns": c.get("spread_ns", 0), "step": bool(c.get("step"))}
            w.add_message(ids["/movexd/clock"], log_time=int(c["utc_ns"]),
                          publish_time=int(c["mono_ns"]), sequence=counts["/movexd/clock"],
                          data=json.dumps(msg).encode())
            counts["/movexd/clock"] += 1
        w.finish()
    return counts
