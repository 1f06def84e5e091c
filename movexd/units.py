"""Numbers as people read them in messages: the shortest text that means the value given."""

from __future__ import annotations

import math


def shown(v: float, unit: str = "") -> str:
    """``60`` not ``60.0``, ``0.6000000000010001`` as it is (no rounding that hides why a value
    was refused), ``0`` for -0, ``nan``/``inf`` spelled out; then the unit, if any."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        text = repr(v)[:40]
    elif isinstance(v, int):
        text = str(v)
    elif not math.isfinite(v):
        text = str(v)
    else:
        v = v + 0.0  # -0.0 -> 0.0
        short = f"{v:g}"
        text = short if float(short) == v else repr(v)
    return f"{text} {unit}" if unit else text
