"""Text views of the daemon's answers for movexctl: status, faults, the monitor frame.

For people, not parsers (``--json`` is for those): words and units, never a Python literal
(no True/None, no dict or list reprs). Keys the views do not know yet (a newer daemon) are still
shown, through the same plain formatting, with the unit their name ends in.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from typing import Any

__all__ = ["plain", "render_status", "render_faults", "render_monitor", "sparkline"]

# Key suffix -> unit shown after the value (longest suffixes first).
_UNITS = (("_percent", "%"), ("_nm", "N·m"), ("_kg", "kg"), ("_hz", "Hz"), ("_ms", "ms"),
          ("_mb", "MB"), ("_rad_s", "rad/s"), ("_rad", "rad"), ("_j", "J"), ("_s", "s"))


def _number(v: float, digits: int = 4) -> str:
    if not math.isfinite(v):
        return "n/a" if math.isnan(v) else ("+∞" if v > 0 else "-∞")
    text = f"{v:.{digits}g}"
    return "0" if text in ("-0", "0") or float(text) == 0 else text


def plain(value: Any, unit: str = "") -> str:
    """One value as words: yes/no, none, numbers with their unit, lists and maps spelt out."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        text = str(value)
    elif isinstance(value, float):
        text = _number(value)
    elif isinstance(value, str):
        return value if value else "(empty)"
    elif isinstance(value, Mapping):
        return "; ".join(f"{_label(k)} {plain(v, _unit(k))}" for k, v in value.items()) or "none"
    elif isinstance(value, Sequence):
        return ", ".join(plain(v, unit) for v in value) or "none"
    else:
        return str(value)
    return f"{text} {unit}" if unit else text


def _unit(key: Any) -> str:
    k = str(key)
    for suffix, unit in _UNITS:
        if k.endswith(suffix):
            return unit
    return ""


def _label(key: Any) -> str:
    k = str(key)
    for suffix, _ in _UNITS:
        if k.endswith(suffix) and len(k) > len(suffix):
            k = k[: -len(suffix)]
            break
    return k.replace("_", " ")


def _angle(rad: Any) -> str:
    if not isinstance(rad, (int, float)) or isinstance(rad, bool) or not math.isfinite(rad):
        return "not available"
    deg = f"{math.degrees(rad):+.1f}"
    return f"{_number(rad, 3)} rad ({'0.0' if float(deg) == 0 else deg}°)"


def _size(n: Any) -> str:
    if not isinstance(n, int) or isinstance(n, bool):
        return plain(n)
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n} bytes"


def _rest(d: Mapping[str, Any], used: Sequence[str]) -> list[str]:
    return [f"{_label(k)} {plain(v, _unit(k))}" for k, v in d.items() if k not in used]


def _mode_line(s: Mapping[str, Any]) -> str:
    text = f"{s.get('mode', 'unknown')}, " + ("armed" if s.get("armed") else "disarmed")
    if "mcu_armed" in s and bool(s["mcu_armed"]) != bool(s.get("armed")):
        text += " (the motor board reports " + ("armed" if s["mcu_armed"] else "disarmed") + ")"
    return text


def _loa_line(s: Mapping[str, Any]) -> str:
    text = plain(s.get("loa_percent"), "%")
    extra = []
    if "loa_target_percent" in s and s["loa_target_percent"] != s.get("loa_percent"):
        extra.append(f"ramping to {plain(s['loa_target_percent'], '%')}")
    if "loa_max_percent" in s:
        extra.append(f"at most {plain(s['loa_max_percent'], '%')}")
    return text + (f" ({', '.join(extra)})" if extra else "")


def _faults_line(f: Any) -> str:
    if not isinstance(f, Mapping):
        return plain(f)
    active = f.get("active")
    past = f.get("past")
    if not active:
        head = "none active"
    elif isinstance(active, Mapping):
        head = (f"ACTIVE {active.get('kind', '?')}: {plain(active.get('detail', ''))} "
                "(movexctl faults; movexctl clear)")
    else:
        head = f"ACTIVE {plain(active)}"
    tail = f"; {plain(past)} past" if isinstance(past, int) else ""
    return head + tail + "".join(f"; {x}" for x in _rest(f, ("active", "past")))


def _controller_line(c: Any) -> str:
    if not isinstance(c, Mapping):
        return plain(c)
    parts = [f"{m} {c[m]}" for m in ("wop", "phi") if m in c]
    # Provenance maps are long: `status --json` has them.
    rest = [x for x in _rest(c, ("wop", "phi"))
            if not any(x.startswith(f"{m} provenance") for m in ("wop", "phi"))]
    return "; ".join(parts + rest) or "none"


def _loop_line(loop: Any) -> str:
    if not isinstance(loop, Mapping):
        return plain(loop)
    used = ("rate_hz", "ticks", "overruns", "missed", "consecutive_overruns",
            "max_consecutive_overruns")
    parts = [plain(loop.get("rate_hz"), "Hz")]
    for key, word in (("ticks", "ticks"), ("overruns", "overruns"), ("missed", "missed")):
        if key in loop:
            parts.append(f"{plain(loop[key])} {word}")
    if "max_consecutive_overruns" in loop:
        parts.append(f"longest overrun run {plain(loop['max_consecutive_overruns'])}")
    return ", ".join(parts + _rest(loop, used))


def _sensors_line(s: Any) -> str:
    if not isinstance(s, Mapping):
        return plain(s)
    parts = []
    if "joint_age_ms" in s:
        age = s["joint_age_ms"]
        parts.append("joint state " + ("never received" if age is None else
                                       f"{plain(age, 'ms')} old"))
    if s.get("imu_error"):
        parts.append(f"IMU error: {s['imu_error']}")
    elif s.get("imu") is False:
        parts.append("no IMU")
    elif "imu_age_ms" in s:
        age = s["imu_age_ms"]
        parts.append("IMU " + ("no sample yet" if age is None else f"{plain(age, 'ms')} old"))
    return ", ".join(parts + _rest(s, ("joint_age_ms", "imu_age_ms", "imu", "imu_error")))


def _telemetry_line(t: Any) -> str:
    if not isinstance(t, Mapping):
        return plain(t)
    if t.get("enabled") is False:
        return "off" + "".join(f", {x}" for x in _rest(t, ("enabled",)))
    parts = [str(t.get("file") or t.get("directory") or "no file open")]
    if "records_written" in t:
        parts.append(f"{plain(t['records_written'])} records")
    if "bytes_written" in t:
        parts.append(_size(t["bytes_written"]) + " written")
    if "dropped_total" in t:
        parts.append(f"{plain(t['dropped_total'])} dropped")
    if t.get("last_error"):
        parts.append(f"last error {t['last_error']}")
    quiet = ("file", "directory", "records_written", "bytes_written", "dropped_total",
             "last_error", "files_opened", "buffered", "buffer_capacity", "dropped_buffer_full",
             "dropped_write_error")
    return ", ".join(parts + _rest(t, quiet))


def _versions_line(v: Any) -> str:
    if not isinstance(v, Mapping):
        return plain(v)
    parts = []
    if "daemon" in v:
        parts.append(f"daemon {v['daemon']}")
    if "protocol" in v:
        parts.append(f"protocol {v['protocol']}"
                     + (f" (schema {v['schema_crc32']})" if v.get("schema_crc32") else ""))
    if "firmware" in v:
        fw = v["firmware"]
        parts.append("firmware " + ("not connected" if fw is None else str(fw))
                     + (f" (protocol {v['firmware_protocol']})" if v.get("firmware_protocol")
                        else "")
                     + (f", reset cause {v['reset_cause']}" if v.get("reset_cause") else ""))
    if "imu" in v:
        parts.append("IMU " + ("not configured" if v["imu"] is None else str(v["imu"])))
    used = ("daemon", "protocol", "schema_crc32", "firmware", "firmware_protocol",
            "reset_cause", "imu")
    return ", ".join(parts + _rest(v, used))


_LINES: tuple[tuple[str, tuple[str, ...], Any], ...] = (
    ("mode", ("mode", "armed", "mcu_armed"), _mode_line),
    ("LOA", ("loa_percent", "loa_target_percent", "loa_max_percent"), _loa_line),
    ("body mass", ("mass_kg",), lambda s: plain(s.get("mass_kg"), "kg")),
    ("faults", ("faults",), lambda s: _faults_line(s.get("faults"))),
    ("hip angles", ("theta_l", "theta_r"),
     lambda s: f"left {_angle(s.get('theta_l'))}, right {_angle(s.get('theta_r'))}"),
    ("thigh angle", ("phi",), lambda s: f"φ {_angle(s.get('phi'))}"),
    ("torque", ("tau_l", "tau_r"),
     lambda s: f"left {plain(s.get('tau_l'), 'N·m')}, right {plain(s.get('tau_r'), 'N·m')}"),
    ("controllers", ("controller",), lambda s: _controller_line(s.get("controller"))),
    ("loop", ("loop",), lambda s: _loop_line(s.get("loop"))),
    ("sensors", ("sensors",), lambda s: _sensors_line(s.get("sensors"))),
    ("calibration", ("calibration",), lambda s: plain(s.get("calibration"))),
    ("telemetry", ("telemetry",), lambda s: _telemetry_line(s.get("telemetry"))),
    ("versions", ("versions",), lambda s: _versions_line(s.get("versions"))),
)


def render_status(status: Mapping[str, Any]) -> str:
    rows = [(label, fn(status)) for label, keys, fn in _LINES if keys[0] in status]
    known = {k for _, keys, _ in _LINES for k in keys}
    rows += [(_label(k), plain(v, _unit(k))) for k, v in status.items() if k not in known]
    width = max((len(label) for label, _ in rows), default=0) + 1
    return "\n".join(f"{label + ':':<{width}} {text}" for label, text in rows)


def _when(f: Mapping[str, Any]) -> str:
    utc = f.get("utc_ns")
    if isinstance(utc, int) and not isinstance(utc, bool):
        t = datetime.fromtimestamp(utc // 1_000_000_000, UTC)
        return t.strftime("%Y-%m-%d %H:%M:%S") + f".{utc // 1_000_000 % 1000:03d} UTC"
    t_ns = f.get("t_ns")
    if isinstance(t_ns, int) and not isinstance(t_ns, bool):
        return f"monotonic {t_ns / 1e9:.3f} s"
    return ""


def render_faults(result: Mapping[str, Any]) -> str:
    out = []
    for title, key in (("active", "active"), ("past", "past")):
        items = result.get(key) or []
        out.append(f"{title} faults: {len(items)}")
        for f in items:
            if not isinstance(f, Mapping):
                out.append(f"  {plain(f)}")
                continue
            name = f.get("kind", f.get("code", "fault"))
            when = _when(f)
            text = f"  {name}" + (f" at {when}" if when else "")
            if f.get("detail"):
                text += f": {f['detail']}"
            rest = _rest(f, ("kind", "code", "detail", "t_ns", "utc_ns"))
            out.append(text + (f" ({', '.join(rest)})" if rest else ""))
    return "\n".join(out)


_BLOCKS = " ▁▂▃▄▅▆▇█"
_TRACES = (("theta_l", "θl", "rad"), ("theta_r", "θr", "rad"), ("phi", "φ", "rad"),
           ("tau_cmd_l", "τl", "N·m"), ("tau_cmd_r", "τr", "N·m"),
           ("tank_j", "E", "J"), ("tank_fade", "fd", ""))


def sparkline(values: Sequence[Any], width: int) -> tuple[str, float, float]:
    """The most recent ``width`` columns of ``values`` as block characters, and their range."""
    vals = [v for v in values if isinstance(v, (int, float)) and math.isfinite(v)]
    if not vals:
        return " " * width, math.nan, math.nan
    lo, hi = min(vals), max(vals)
    if len(vals) > width:  # decimate to the width, always ending at the newest sample
        step = (len(vals) - 1) / (width - 1) if width > 1 else 0.0
        vals = [vals[round(i * step)] for i in range(width)] if width > 1 else vals[-1:]
    span = hi - lo or 1.0
    chars = "".join(_BLOCKS[1 + int((v - lo) / span * (len(_BLOCKS) - 2))] for v in vals)
    return chars.rjust(width), lo, hi


def render_monitor(data: Mapping[str, Any], status: Mapping[str, Any] | None,
                   width: int) -> str:
    fields = list(data.get("fields") or [])
    samples = data.get("samples") or []
    cols = {name: [row[i] for row in samples if i < len(row)] for i, name in enumerate(fields)}
    head = "movexd monitor"
    if status:
        head += f"  mode {_mode_line(status)}, LOA {plain(status.get('loa_percent'), '%')}"
    lines = [head, f"{len(samples)} samples"]
    for key, label, unit in _TRACES:
        series = cols.get(key, [])
        trace, lo, hi = sparkline(series, width)
        now = series[-1] if series else math.nan
        now_f = now if isinstance(now, (int, float)) else math.nan
        lines.append(f"{label:>2} {trace} {_number(now_f):>8} {unit}  "
                     f"[{_number(lo)}, {_number(hi)}]")
    return "\n".join(lines)
