"""A telemetry recording as MCAP, one JSON-schema channel per kind of data (Foxglove,
PlotJuggler and the ``mcap`` tools open it directly). Topics and schemas:
:mod:`movexd.tools.topics`; each tick record gives one message on each tick topic.

Every message's ``log_time`` is its UTC in ns (from the clock pairs; see
:mod:`movexd.telemetry.timebase`) and ``publish_time`` its monotonic time.
"""

from __future__ import annotations

import json
from typing import Any

from movexd.telemetry.reader import TelemetryLog
from movexd.tools.topics import (
    CLOCK,
    EVENTS,
    FAULTS,
    SIDE_SCHEMAS,
    SYNC,
    encode,
    tick_message_builder,
    tick_schemas,
)

__all__ = ["export_mcap"]


def export_mcap(log: TelemetryLog, out_path: str) -> dict[str, int]:
    """Write ``log`` to ``out_path``; the number of messages per topic."""
    try:
        from mcap.writer import Writer
    except ImportError:
        raise SystemExit("movex-log: --format mcap needs the mcap library, which is not "
                         "installed (pip install 'movexd[mcap]')") from None
    utc = log.utc_ns()
    mono = log.columns()["time_ns"]
    utc_l = [int(v) for v in (utc if utc is not None else mono)]
    build = tick_message_builder(log.fields)
    counts: dict[str, int] = {}
    with open(out_path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="movexd")
        ids = {}
        for topic, schema in {**tick_schemas(log.fields), **SIDE_SCHEMAS}.items():
            sid = w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            ids[topic] = w.register_channel(topic, "json", sid)
            counts[topic] = 0

        def add(topic: str, msg: dict[str, Any]) -> None:
            w.add_message(ids[topic], log_time=int(msg["utc_ns"]),
                          publish_time=int(msg["time_ns"]), sequence=counts[topic],
                          data=encode(msg))
            counts[topic] += 1

        for r, u in zip(log.records, utc_l, strict=True):
            for topic, msg in build(r, u):
                add(topic, msg)
        for topic, items in ((EVENTS, log.events), (FAULTS, log.faults),
                             (SYNC, log.sync_edges)):
            for item in items:
                add(topic, {k: v for k, v in item.items() if k != "type"})
        for c in log.clocks:
            add(CLOCK, {"time_ns": c["mono_ns"], "utc_ns": c["utc_ns"],
                        "spread_ns": c.get("spread_ns", 0), "step": bool(c.get("step"))})
        w.finish()
    return counts
