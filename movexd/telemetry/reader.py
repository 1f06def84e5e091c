"""Reading telemetry files, including files cut short by a crash or a power loss.

The stream is decoded with ``msgpack.Unpacker``; whatever follows the last whole record (a
record cut mid-way) is reported as ``truncated_bytes``, never raised. Bytes that are not
msgpack at all stop the decoding there and are reported in ``error``.

Field names come from each file's header, so files of an older daemon (fewer fields) and of a
newer one (fields appended) read alike; a series whose files differ is read into the union of
their fields, in order of first appearance, missing values None.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack

from movexd.telemetry.record import (
    FIELDS,
    FORMAT,
    READABLE_VERSIONS,
    REC_CLOCK,
    REC_EVENT,
    REC_FAULT,
    REC_INPUT,
    REC_SYNC,
)
from movexd.telemetry.timebase import ClockPairs, pairs_from_items

__all__ = ["TelemetryLog", "read_log", "read_logs", "iter_items"]

_INT_FIELDS = ("time_ns", "flags", "overruns")
_TEXT_FIELDS = ("mode",)


def iter_items(path: str | os.PathLike[str], state: dict[str, Any] | None = None
               ) -> Iterator[Any]:
    """Yield every whole msgpack item of ``path``; ``state`` receives offset/size/error."""
    size = os.path.getsize(path)
    st = state if state is not None else {}
    st.update(offset=0, size=size, error=None)
    with open(path, "rb") as f:
        unpacker = msgpack.Unpacker(f, raw=False, strict_map_key=False,
                                    max_buffer_size=64 * 1024 * 1024)
        while True:
            try:
                item = next(unpacker)
            except StopIteration:
                break
            except Exception as exc:  # corrupt bytes: stop at the last good offset
                st["error"] = f"undecodable data at byte {st['offset']}: {type(exc).__name__}"
                break
            st["offset"] = unpacker.tell()
            yield item


@dataclass
class TelemetryLog:
    paths: list[str]
    header: dict[str, Any] | None
    fields: tuple[str, ...]
    records: list[Sequence[Any]] = field(default_factory=list)
    markers: list[dict[str, Any]] = field(default_factory=list)  # dropped, unknown types
    ends: list[dict[str, Any]] = field(default_factory=list)
    headers: list[tuple[dict[str, Any], str]] = field(default_factory=list)
    clocks: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    faults: list[dict[str, Any]] = field(default_factory=list)
    sync_edges: list[dict[str, Any]] = field(default_factory=list)
    inputs: list[dict[str, Any]] = field(default_factory=list)  # what the cycle applied
    truncated_bytes: int = 0
    errors: list[str] = field(default_factory=list)
    _cols: dict[str, Any] | None = field(default=None, repr=False)

    @property
    def dropped(self) -> int:
        """Tick records the daemon counted as dropped, from the markers in the file(s)."""
        return sum(int(m.get("count", 0)) for m in self.markers
                   if m.get("type") == "dropped" and m.get("reason") != "side_queue_full")

    @property
    def clean_end(self) -> bool:
        return bool(self.ends) and self.truncated_bytes == 0 and not self.errors

    def columns(self) -> dict[str, Any]:
        """Each field as a numpy array: int64 for times and counters, object for text,
        float for the rest (None → NaN); a field whose values are not numbers stays object."""
        if self._cols is not None:
            return self._cols
        import numpy as np
        out: dict[str, Any] = {}
        for i, name in enumerate(self.fields):
            col = [r[i] if i < len(r) else None for r in self.records]
            if name in _TEXT_FIELDS:
                out[name] = np.array(col, dtype=object)
            elif name in _INT_FIELDS:
                out[name] = np.array([0 if v is None else v for v in col], dtype=np.int64)
            else:
                try:
                    out[name] = np.array([np.nan if v is None else v for v in col], dtype=float)
                except (TypeError, ValueError):
                    out[name] = np.array(col, dtype=object)
        self._cols = out
        return out

    def clock_pairs(self) -> ClockPairs:
        return pairs_from_items(self.headers, self.clocks)

    def utc_ns(self, time_ns: Any = None) -> Any:
        """UTC ns for ``time_ns`` (default: every record), None if the file has no pair."""
        pairs = self.clock_pairs()
        if not len(pairs):
            return None
        if time_ns is None:
            time_ns = self.columns()["time_ns"]
        return pairs.utc_ns(time_ns)


def _accepts(item: dict[str, Any]) -> str | None:
    if item.get("format") != FORMAT:
        return f"not a movexd telemetry file (format {item.get('format')!r})"
    v = item.get("format_version", 1)
    if v not in READABLE_VERSIONS:
        return (f"telemetry format version {v!r} is newer than this reader "
                f"(reads {', '.join(map(str, READABLE_VERSIONS))}): update movexd")
    return None


def read_logs(paths: Sequence[str | os.PathLike[str]]) -> TelemetryLog:
    """Read one or more files (e.g. a rotated series, in order) into one log."""
    log = TelemetryLog(paths=[os.fspath(p) for p in paths], header=None, fields=FIELDS)
    sinks = {REC_CLOCK: log.clocks, REC_EVENT: log.events, REC_FAULT: log.faults,
             REC_SYNC: log.sync_edges, REC_INPUT: log.inputs, "end": log.ends}
    union: list[str] | None = None
    for path in log.paths:
        state: dict[str, Any] = {}
        remap: list[int] | None = None
        for item in iter_items(path, state):
            if isinstance(item, (list, tuple)):
                if remap is not None:
                    item = [item[k] if 0 <= k < len(item) else None for k in remap]
                log.records.append(item)
            elif isinstance(item, dict):
                kind = item.get("type")
                if kind == "header":
                    why = _accepts(item)
                    if why is not None:
                        log.errors.append(f"{path}: {why}")
                        break
                    log.headers.append((item, path))
                    fields = list(item.get("fields") or FIELDS)
                    if union is None:
                        union = list(fields)
                        log.header = item
                    else:
                        union += [f for f in fields if f not in union]
                    pos = {f: k for k, f in enumerate(fields)}
                    order = [pos.get(f, -1) for f in union]
                    remap = None if order == list(range(len(fields))) else order
                else:
                    sinks.get(str(kind), log.markers).append(item)
        if state.get("error"):
            log.errors.append(f"{path}: {state['error']}")
        log.truncated_bytes += state["size"] - state["offset"] if not state.get("error") else 0
    if union is not None:
        log.fields = tuple(union)
        n = len(union)
        # records of files read before a later file added fields: pad to the union's width
        log.records = [r if len(r) >= n else list(r) + [None] * (n - len(r))
                       for r in log.records]
    return log


def read_log(path: str | os.PathLike[str]) -> TelemetryLog:
    return read_logs([path])
