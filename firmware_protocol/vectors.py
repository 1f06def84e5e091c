"""Golden vectors: physical signal values with their CAN bytes and UART frame, every message.

Values lie on the DBC grid (raw * scale + offset) so they survive JSON and float32 exactly
enough for the C codec; extremes (all-min, all-max, zero) are included for every message.
"""

from __future__ import annotations

import math
import random
from typing import Any

from . import codec
from .framing import encode_frame
from .schema import SignalSpec


def raw_bounds(sig: SignalSpec) -> tuple[int, int]:
    """Raw values whose physical value lies within the DBC [min, max]."""
    lo = math.ceil((sig.minimum - sig.offset) / sig.scale - 1e-9)
    hi = math.floor((sig.maximum - sig.offset) / sig.scale + 1e-9)
    return max(lo, sig.raw_min), min(hi, sig.raw_max)


def _phys(sig: SignalSpec, raw: int) -> int | float:
    return raw if sig.is_integer else raw * sig.scale + sig.offset


_SPECIAL: dict[str, list[dict[str, Any]]] = {
    "TORQUE_CMD": [
        {"tau_l": 12.8, "tau_r": -12.8, "mode": 1, "flags": 0, "counter": 1},
        {"tau_l": 0.0, "tau_r": 0.0, "mode": 0, "flags": 0, "counter": 255},
    ],
    "JOINT_STATE_L": [{"position": 3.1416, "velocity": 20.0, "torque": -12.8,
                       "sample_counter": 42}],
    "JOINT_STATE_R": [{"position": -3.1416, "velocity": -20.0, "torque": 12.8,
                       "sample_counter": 43}],
    "TIME_SYNC": [{"mcu_time_us": 123_456_789, "sample_counter": 42, "counter": 3}],
    "REQUEST": [
        {"op": int(codec.Op.HELLO), "token": 1, "param": 0,
         "value": codec.PROTOCOL_VERSION[0] << 8 | codec.PROTOCOL_VERSION[1]},
        {"op": int(codec.Op.ARM), "token": 2, "param": 0,
         "value": codec.u32_to_i32(codec.SCHEMA_CRC32)},
        {"op": int(codec.Op.SET_CONFIG), "token": 3, "param": int(codec.Param.CMD_TIMEOUT_MS),
         "value": codec.CMD_TIMEOUT_MS_DEFAULT},
        {"op": int(codec.Op.SET_CONFIG), "token": 4, "param": int(codec.Param.STREAM_PERIOD_US),
         "value": codec.STREAM_PERIOD_US_NOMINAL},
    ],
    "SCHEMA_ID": [{"schema_crc32": codec.SCHEMA_CRC32, "build_id": 1, "counter": 0}],
    "STATUS": [{"state": int(codec.State.FAULT), "first_fault": int(codec.Fault.CMD_TIMEOUT),
                "active_faults": codec.fault_mask([codec.Fault.CMD_TIMEOUT, codec.Fault.ESTOP]),
                "limit_flags": int(codec.LimitFlag.CLAMP_L | codec.LimitFlag.SLEW_R),
                "rx_errors": 255, "counter": 7}],
}


def golden_vectors(seed: int = 2, random_per_message: int = 3) -> list[dict[str, Any]]:
    """Deterministic list of {"message", "signals", "can_id", "data_hex", "uart_frame_hex"}."""
    rng = random.Random(seed)
    out: list[dict[str, Any]] = []
    for name in sorted(codec.LAYOUTS, key=lambda n: codec.LAYOUTS[n].frame_id):
        sigs = codec.LAYOUTS[name].signals
        cases = [
            {s.name: _phys(s, min(max(0, raw_bounds(s)[0]), raw_bounds(s)[1])) for s in sigs},
            {s.name: _phys(s, raw_bounds(s)[0]) for s in sigs},
            {s.name: _phys(s, raw_bounds(s)[1]) for s in sigs},
        ]
        cases += _SPECIAL.get(name, [])
        for _ in range(random_per_message):
            cases.append({s.name: _phys(s, rng.randint(*raw_bounds(s))) for s in sigs})
        seen: set[bytes] = set()
        for values in cases:
            can_id, data = codec.encode(name, values)
            if data in seen:
                continue
            seen.add(data)
            _, decoded = codec.decode(can_id, data)  # canonical (grid) physical values
            seq = len(out) & 0xFF
            out.append({
                "message": name,
                "signals": decoded,
                "can_id": can_id,
                "data_hex": data.hex(),
                "uart_frame_hex": encode_frame(seq, can_id, data).hex(),
            })
    return out
