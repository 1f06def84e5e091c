"""Codec micro-benchmarks: µs per call, median (and max) over repeats of timed loops."""

from __future__ import annotations

import functools
import statistics
import timeit
from collections.abc import Callable
from typing import Any

from . import codec
from .framing import FrameParser, encode_frame
from .vectors import golden_vectors


def _time_us(fn: Callable[[], object], number: int, repeat: int) -> dict[str, float]:
    runs = [t / number * 1e6 for t in timeit.repeat(fn, number=number, repeat=repeat)]
    return {"median_us": round(statistics.median(runs), 3), "max_us": round(max(runs), 3)}


def run_bench(number: int = 2000, repeat: int = 15) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    first: dict[str, dict[str, Any]] = {}
    for v in golden_vectors():
        first.setdefault(v["message"], v)
    for name, v in first.items():
        sig = v["signals"]
        data = bytes.fromhex(v["data_hex"])
        can_id = v["can_id"]
        enc = functools.partial(codec.encode, name, sig)
        dec = functools.partial(codec.decode, can_id, data)
        rows.append({"message": name, "function": "encode", **_time_us(enc, number, repeat)})
        rows.append({"message": name, "function": "decode", **_time_us(dec, number, repeat)})
    tq = codec.encode_torque_cmd(1.234, -5.678, 1, 17)
    js_id, js = codec.encode_joint_state("L", 0.5, -1.5, 3.25, 17)
    hot: dict[tuple[str, str], Callable[[], object]] = {
        ("TORQUE_CMD", "encode_torque_cmd"): lambda: codec.encode_torque_cmd(1.234, -5.678, 1, 17),
        ("TORQUE_CMD", "decode_torque_cmd"): lambda: codec.decode_torque_cmd(tq),
        ("JOINT_STATE_L", "encode_joint_state"):
            lambda: codec.encode_joint_state("L", 0.5, -1.5, 3.25, 17),
        ("JOINT_STATE_L", "decode_joint_state"): lambda: codec.decode_joint_state(js_id, js),
        ("TORQUE_CMD", "framing.encode_frame"): lambda: encode_frame(5, 0x021, tq),
    }
    frame = encode_frame(5, 0x021, tq)
    parser = FrameParser()
    hot[("TORQUE_CMD", "FrameParser.feed(1 frame)")] = lambda: parser.feed(frame)
    import struct

    pack = struct.Struct("<hhBBB").pack
    hot[("(baseline)", "struct.pack 5 fields")] = lambda: pack(1, 2, 3, 4, 5)
    for (name, fn_name), fn in hot.items():
        rows.append({"message": name, "function": fn_name, **_time_us(fn, number, repeat)})
    return rows


def format_rows(rows: list[dict[str, Any]]) -> str:
    lines = [f"{'message':<14} {'function':<28} {'median µs':>10} {'max µs':>8}"]
    for r in rows:
        lines.append(f"{r['message']:<14} {r['function']:<28} {r['median_us']:>10.3f} "
                     f"{r['max_us']:>8.3f}")
    return "\n".join(lines)
