"""A Lab Streaming Layer outlet of the tick records, fed from the telemetry writer's thread.

LabRecorder then records movexd beside EMG and motion capture, all on one time axis.

Time. liblsl's ``local_clock()`` is ``std::chrono::steady_clock``, which on Linux is
CLOCK_MONOTONIC: the clock of the ticks' ``time_ns``. So each sample's LSL timestamp is its
``time_ns / 1e9`` (no offset, no re-stamping at push time: the time the tick ran, not the time
the writer got to it). LSL's own clock synchronisation (the inlet's ``time_correction()``) then
maps it onto the recording computer's clock. Measured here: ``local_clock() −
CLOCK_MONOTONIC`` median 8 ns.

Streams: ``<stream_name>`` of type ``Exoskeleton``, double64, one channel per numeric tick
field (``mode`` as its index in ``off, zero, wop, phi``), at the loop rate; with ``markers``, a
``<stream_name>-markers`` stream of type ``Markers`` carrying each operator event and fault as
one JSON string. Channel labels and units are in the stream description.

This runs on the writer thread (see :class:`movexd.telemetry.writer.TelemetryTap`), never in the
tick: one ``push_chunk`` per chunk of at most 16 records. pylsl is optional: it is imported only
when the outlet is opened.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from movexd.config import MODES
from movexd.telemetry.record import FIELDS, REC_EVENT, REC_FAULT, UNITS

__all__ = ["LslOutlet", "LslUnavailable", "channel_names", "STREAM_TYPE"]

STREAM_TYPE = "Exoskeleton"
_MODE_CODE = {m: float(i) for i, m in enumerate(MODES)}


class LslUnavailable(RuntimeError):
    pass


def channel_names(fields: Sequence[str] = FIELDS) -> list[str]:
    """The LSL channels, in order: every tick field but time_ns (it is the timestamp)."""
    return [("mode_code" if f == "mode" else f) for f in fields if f != "time_ns"]


def _value(v: Any) -> float:
    if v is None:
        return math.nan
    if isinstance(v, str):
        return _MODE_CODE.get(v, math.nan)
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


class LslOutlet:
    """A :class:`~movexd.telemetry.writer.TelemetryTap` that streams to LSL."""

    def __init__(self, stream_name: str, *, rate_hz: float, fields: Sequence[str] = FIELDS,
                 markers: bool = True, source_id: str | None = None, pylsl: Any = None) -> None:
        if pylsl is None:
            try:
                import pylsl as lib  # optional extra
            except ImportError as e:
                raise LslUnavailable("lsl.enabled needs pylsl, which is not installed "
                                     "(pip install 'movexd[lsl]')") from e
            except (OSError, RuntimeError) as e:  # pylsl present, liblsl not found
                raise LslUnavailable(
                    "pylsl is installed but cannot load liblsl (on the Pi, pip's pylsl "
                    "brings none: install liblsl, or set PYLSL_LIB to its path; see "
                    f"docs/operating.md): {str(e).splitlines()[0]}") from e
            pylsl = lib
        self._lsl = pylsl
        self.fields = tuple(fields)
        self._cols = [i for i, f in enumerate(self.fields) if f != "time_ns"]
        self._t = self.fields.index("time_ns")
        self._mode = self.fields.index("mode") if "mode" in self.fields else -1
        names = channel_names(self.fields)
        sid = source_id or f"movexd-{stream_name}"
        info = pylsl.StreamInfo(stream_name, STREAM_TYPE, len(names), float(rate_hz),
                                pylsl.cf_double64, sid)
        chans = info.desc().append_child("channels")
        for name in names:
            ch = chans.append_child("channel")
            ch.append_child_value("label", name)
            ch.append_child_value("unit", "code (" + ", ".join(MODES) + ")"
                                  if name == "mode_code" else UNITS.get(name, ""))
        info.desc().append_child_value("clock", "CLOCK_MONOTONIC (liblsl local_clock)")
        self.outlet = pylsl.StreamOutlet(info, chunk_size=0, max_buffered=60)
        self.markers = None
        if markers:
            minfo = pylsl.StreamInfo(f"{stream_name}-markers", "Markers", 1, 0.0,
                                     pylsl.cf_string, sid + "-markers")
            self.markers = pylsl.StreamOutlet(minfo)
        self.pushed = 0

    def records(self, chunk: Sequence[Sequence[Any]]) -> None:
        # The Python side of this holds the GIL (the liblsl call releases it): one list
        # comprehension per record and one numpy conversion per chunk (bench/telemetry_bench.py)
        nan, n, mode_i, code = math.nan, len(self.fields), self._mode, _MODE_CODE
        rows = []
        for r in chunk:
            row = [nan if v is None else v for v in r]
            if len(row) != n:
                row = (row + [nan] * n)[:n]
            if mode_i >= 0:
                row[mode_i] = code.get(r[mode_i], nan) if mode_i < len(r) else nan
            rows.append(row)
        try:
            a = np.array(rows, dtype=np.float64)
        except (TypeError, ValueError):  # a field that is not a number: slow path, NaN for it
            a = np.array([[_value(v) for v in row] for row in rows], dtype=np.float64)
        self.outlet.push_chunk(a[:, self._cols], (a[:, self._t] * 1e-9).tolist())
        self.pushed += len(rows)

    def side(self, item: Mapping[str, Any]) -> None:
        if self.markers is None or item.get("type") not in (REC_EVENT, REC_FAULT):
            return
        text = json.dumps({k: v for k, v in item.items() if k != "time_ns"}, default=str)
        self.markers.push_sample([text], int(item["time_ns"]) / 1e9)

    def close(self) -> None:
        self.outlet = None  # liblsl closes the outlet when the object goes
        self.markers = None
