"""Reading telemetry files, including files cut short by a crash or a power loss.

The stream is decoded with ``msgpack.Unpacker``; whatever follows the last whole record (a
record cut mid-way) is reported as ``truncated_bytes``, never raised. Bytes that are not
msgpack at all stop the decoding there and are reported in ``error``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import msgpack

from movexd.telemetry.record import FIELDS, FORMAT

__all__ = ["TelemetryLog", "read_log", "read_logs", "iter_items"]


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
    markers: list[dict[str, Any]] = field(default_factory=list)
    ends: list[dict[str, Any]] = field(default_factory=list)
    truncated_bytes: int = 0
    errors: list[str] = field(default_factory=list)

    @property
    def dropped(self) -> int:
        """Records the daemon counted as dropped, from the markers in the file(s)."""
        return sum(int(m.get("count", 0)) for m in self.markers if m.get("type") == "dropped")

    @property
    def clean_end(self) -> bool:
        return bool(self.ends) and self.truncated_bytes == 0 and not self.errors

    def columns(self) -> dict[str, Any]:
        """Each field as a numpy array (float where numeric, object for mode)."""
        import numpy as np
        out: dict[str, Any] = {}
        for i, name in enumerate(self.fields):
            col = [r[i] if i < len(r) else None for r in self.records]
            if name == "mode":
                out[name] = np.array(col, dtype=object)
            elif name in ("time_ns", "flags", "overruns"):
                out[name] = np.array([0 if v is None else v for v in col], dtype=np.int64)
            else:
                out[name] = np.array([np.nan if v is None else v for v in col], dtype=float)
        return out


def read_logs(paths: Sequence[str | os.PathLike[str]]) -> TelemetryLog:
    """Read one or more files (e.g. a rotated series, in order) into one log."""
    log = TelemetryLog(paths=[os.fspath(p) for p in paths], header=None, fields=FIELDS)
    for path in log.paths:
        state: dict[str, Any] = {}
        fields = log.fields
        for item in iter_items(path, state):
            if isinstance(item, (list, tuple)):
                log.records.append(item)
            elif isinstance(item, dict):
                kind = item.get("type")
                if kind == "header":
                    if item.get("format") != FORMAT:
                        log.errors.append(f"{path}: not a movexd telemetry file "
                                          f"(format {item.get('format')!r})")
                        break
                    if log.header is None:
                        log.header = item
                        fields = tuple(item.get("fields") or FIELDS)
                        log.fields = fields
                elif kind == "end":
                    log.ends.append(item)
                else:
                    log.markers.append(item)
        if state.get("error"):
            log.errors.append(f"{path}: {state['error']}")
        log.truncated_bytes += state["size"] - state["offset"] if not state.get("error") else 0
    return log


def read_log(path: str | os.PathLike[str]) -> TelemetryLog:
    return read_logs([path])
