"""UTC for monotonic tick times, from the (monotonic, UTC) clock pairs of a recording.

The offset UTC − monotonic is known exactly at each pair. Between two pairs it is interpolated
linearly, which follows the slow corrections NTP/chrony make by slewing (the offset changes
by at most a few hundred µs per second). A step of the system clock (chrony's ``makestep``,
typical on a Pi that boots without an RTC) is different: the writer marks the first pair after
it (``step``) and writes the reading before it as well, so the two pairs bracket the step
within one writer wake (≤ 20 ms). Across a step segment the earlier offset is held up to the
step pair, so the step shows in UTC as a step at that pair, not as a stretch of the time axis.
Before the first pair and after the last, the nearest pair's offset holds.

Pure functions on arrays; no I/O.
"""

from __future__ import annotations

import calendar
import os
import re
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["ClockPairs", "pairs_from_items", "name_utc_ns"]

_NAME = re.compile(r"-(\d{8}T\d{6})-\d+\.msgpack$")


@dataclass(frozen=True)
class ClockPairs:
    mono_ns: np.ndarray   # int64, strictly increasing
    offset_ns: np.ndarray  # int64, UTC − monotonic at each pair
    step: np.ndarray      # bool: the offset stepped just before this pair
    source: str           # "clock pairs", "header", "file name (±0.5 s)", ...

    def __len__(self) -> int:
        return len(self.mono_ns)

    def utc_ns(self, time_ns: Any) -> np.ndarray:
        """UTC ns (int64) for monotonic ns ``time_ns`` (array-like)."""
        t = np.asarray(time_ns, dtype=np.int64)
        m, o = self.mono_ns, self.offset_ns
        if len(m) == 0:
            raise ValueError("no clock pairs: UTC unknown")
        if len(m) == 1:
            return t + o[0]
        j = np.clip(np.searchsorted(m, t, side="right") - 1, 0, len(m) - 2)
        m0, m1, o0, o1 = m[j], m[j + 1], o[j], o[j + 1]
        frac = np.clip((t - m0).astype(float) / (m1 - m0).astype(float), 0.0, 1.0)
        off = o0 + np.rint((o1 - o0).astype(float) * frac).astype(np.int64)
        # across a step segment: no interpolation, the offset changes at the step pair
        off = np.where(self.step[j + 1], np.where(t < m1, o0, o1), off)
        return t + off


def name_utc_ns(path: str) -> int | None:
    """The UTC second a writer put in the file name (movexd-YYYYmmddTHHMMSS-N.msgpack)."""
    m = _NAME.search(os.path.basename(path))
    if not m:
        return None
    try:
        return calendar.timegm(time.strptime(m.group(1), "%Y%m%dT%H%M%S")) * 1_000_000_000
    except ValueError:
        return None


def header_pair(header: dict[str, Any], path: str) -> tuple[int, int, str] | None:
    """(mono, utc, source) of a file's header; format 1 headers held only a float32 time."""
    mono = header.get("created_monotonic_ns")
    if not isinstance(mono, int):
        return None
    utc = header.get("created_utc_ns")
    if isinstance(utc, int):
        return mono, utc, "clock pairs"
    named = name_utc_ns(path)
    unix_s = header.get("created_unix_s")
    if named is not None and (not isinstance(unix_s, (int, float))
                              or abs(unix_s * 1e9 - named) < 130e9):
        # opened within the second named: its middle is at most 0.5 s off
        return mono, named + 500_000_000, "file name (±0.5 s; format 1 file)"
    if isinstance(unix_s, (int, float)):
        return mono, int(unix_s * 1e9), "header float32 time (±64 s; format 1 file)"
    return None


def pairs_from_items(headers: Sequence[tuple[dict[str, Any], str]],
                     clocks: Sequence[dict[str, Any]]) -> ClockPairs:
    """The pairs of a recording: each file header's, then its clock records."""
    rows: dict[int, tuple[int, bool]] = {}
    sources = []
    for header, path in headers:
        hp = header_pair(header, path)
        if hp is not None:
            rows.setdefault(hp[0], (hp[1] - hp[0], False))
            sources.append(hp[2])
    for c in clocks:
        mono, utc = c.get("mono_ns"), c.get("utc_ns")
        if isinstance(mono, int) and isinstance(utc, int):
            rows[mono] = (utc - mono, bool(c.get("step")) or rows.get(mono, (0, False))[1])
            sources.append("clock pairs")
    keys = sorted(rows)
    source = "none"
    if sources:
        # the weakest source decides what the UTC column is worth
        source = next((s for s in sources if s != "clock pairs"), "clock pairs")
    return ClockPairs(np.array(keys, dtype=np.int64),
                      np.array([rows[k][0] for k in keys], dtype=np.int64),
                      np.array([rows[k][1] for k in keys], dtype=bool), source)
