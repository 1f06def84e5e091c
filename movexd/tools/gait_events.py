"""Heel strikes from a hip flexion angle alone (no foot sensors), for cycle overlays.

Method. In walking the hip flexes through swing, stays near its peak around heel strike and
extends steadily through stance. The peak is a plateau (in Camargo et al. 2021 it falls
anywhere from 16 % before to 5 % after heel strike), so it dates heel strike poorly. The
descending crossing of the stride's mid-range, halfway from that peak to the following
extension trough, is on the steepest part of the curve and falls at a steady phase: 25.6 %
of the stride (SD 1.2 %, range 23.3–26.9 %) after heel strike over the 10 subjects' level
walking in Camargo et al. 2021 (Bovi et al. 2011, adults and children at five speeds:
22.6–26.9 %). So:

1. extrema: alternate maxima and minima of θ with a hysteresis of a quarter of the angle's
   5–95 % range (at least 3°), so that noise and small wiggles are not extrema;
2. for each maximum and the minimum after it, the time θ falls through their midpoint
   (linear interpolation between samples);
3. heel strike = that time − ``HS_LAG_FRACTION`` × the stride period (the mean of the
   intervals between neighbouring crossings).

Error on the normative mean strides (tiled): within 2.4 % of the stride (24 ms at 1 s
strides) for every subject; tests/test_gait_events.py checks it against the shared data.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["HS_LAG_FRACTION", "heel_strikes", "cycles_from_strikes"]

HS_LAG_FRACTION = 0.256  # mid-range crossing after heel strike, fraction of the stride
MIN_HYSTERESIS_RAD = 0.05


def _extrema(x: np.ndarray, h: float) -> list[tuple[int, int]]:
    """(index, +1 for a maximum / -1 for a minimum), alternating, with hysteresis ``h``.
    An extremum is confirmed once the signal has moved ``h`` away from it."""
    out: list[tuple[int, int]] = []
    imax = imin = 0
    state = 0  # 0: not known yet; 1: rising (tracking a maximum); -1: falling
    for i in range(1, len(x)):
        v = x[i]
        if state >= 0 and v > x[imax]:
            imax = i
        if state <= 0 and v < x[imin]:
            imin = i
        if state >= 0 and x[imax] - v > h:
            out.append((imax, 1))
            state, imin = -1, i
        elif state <= 0 and v - x[imin] > h:
            out.append((imin, -1))
            state, imax = 1, i
    # the first sample is no extremum: the recording merely started there
    return [e for e in out if e[0] > 0]


def heel_strikes(t_s: Any, theta: Any, *, min_period_s: float = 0.5,
                 max_period_s: float = 3.0) -> np.ndarray:
    """Heel-strike times (s) of the side whose hip angle ``theta`` (rad, flexion +) is given."""
    t = np.asarray(t_s, dtype=float)
    x = np.asarray(theta, dtype=float)
    ok = np.isfinite(x)
    if ok.sum() < 20:
        return np.array([])
    t, x = t[ok], x[ok]
    lo, hi = np.percentile(x, [5, 95])
    h = max(MIN_HYSTERESIS_RAD, 0.25 * (hi - lo))
    ext = _extrema(x, h)
    crossings = []
    for (i, kind), (j, kind2) in zip(ext, ext[1:], strict=False):
        if kind != 1 or kind2 != -1:
            continue
        level = 0.5 * (x[i] + x[j])
        seg = x[i:j + 1]
        k = int(np.argmax(seg < level))  # first sample below the level
        if k == 0:
            continue
        a, b = i + k - 1, i + k
        frac = (x[a] - level) / (x[a] - x[b])
        crossings.append(t[a] + frac * (t[b] - t[a]))
    c = np.array(crossings)
    if len(c) < 2:
        return np.array([])
    gaps = np.diff(c)
    # each crossing's stride: the mean of its neighbouring intervals that look like strides
    good = (gaps >= min_period_s) & (gaps <= max_period_s)
    strikes = []
    for k in range(len(c)):
        around = [gaps[m] for m in (k - 1, k) if 0 <= m < len(gaps) and good[m]]
        if around:
            strikes.append(c[k] - HS_LAG_FRACTION * float(np.mean(around)))
    return np.array(strikes)


def cycles_from_strikes(t_s: Any, strikes: Any, *, min_period_s: float = 0.5,
                        max_period_s: float = 3.0) -> list[tuple[int, int]]:
    """(start, end) sample indices of the strides between consecutive heel strikes."""
    t = np.asarray(t_s, dtype=float)
    s = np.asarray(strikes, dtype=float)
    out = []
    for a, b in zip(s, s[1:], strict=False):
        if not min_period_s <= b - a <= max_period_s:
            continue
        i0 = int(np.searchsorted(t, a))
        i1 = int(np.searchsorted(t, b))
        if i0 < len(t) and i1 < len(t) and i1 - i0 >= 10:
            out.append((i0, i1))
    return out
