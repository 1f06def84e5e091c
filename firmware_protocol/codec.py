"""CAN message codec generated at import from ``movex.dbc`` (no cantools at run time).

Every message is 8 bytes; bytes 0..6 are packed with a precompiled ``struct.Struct`` built from
the DBC's signal layout, byte 7 is the CRC-8/SAE-J1850 end-to-end check over the id (u16 LE) and
bytes 0..6. At import a specialised encoder and decoder is generated per message from its layout
(unrolled CRC, constants inlined); anything unusual falls back to a general path that raises
the precise error. Physical <-> raw follows the DBC: raw = round((phys - offset) / scale)
(round half to even, as cantools does), phys = raw * scale + offset; signals with scale 1 and
offset 0 stay ints.

Deviations from PROTOCOL-CONTRACT.md (P2 please note):
- Message 0x071 is named ``VERSION_INFO`` in the DBC and in ``decode()`` output, because
  ``VERSION`` is a DBC keyword (cantools and SavvyCAN reject it as a message name).
  ``MSG.VERSION`` is an alias of ``MSG.VERSION_INFO`` and ``encode("VERSION", ...)`` is accepted.
- ``decode_joint_state(can_id, data)`` takes the id (the CRC covers it; L and R share a layout).
- ``decode()`` returns every DBC signal except ``crc8`` (which it has verified); ``encode()``
  needs every signal except ``crc8`` (a missing, unknown or crc8 key is an EncodeError).
- ``encode(..., strict=False)`` skips the DBC min/max check (the raw field width is always
  enforced) so tests can put out-of-contract values such as mode=7 on the wire.
- Enum-typed signals also accept their value-table label, e.g. ``{"state": "ARMED"}``.
- Hot-path counters must be 0..255 (the caller wraps); torque/angle values outside the DBC range
  raise EncodeError, they are never saturated here (limits live in one place, the safety layer).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any

from .crc import CRC8_TABLE, CRC8_XOROUT, can_crc8_seed
from .schema import (
    CMD_TIMEOUT_MS_DEFAULT,
    CMD_TIMEOUT_MS_MAX,
    CMD_TIMEOUT_MS_MIN,
    LINK_LOST_MISSED_FRAMES,
    PROTOCOL_VERSION,
    SCHEMA,
    SCHEMA_CRC32,
    STREAM_PERIOD_US_MAX,
    STREAM_PERIOD_US_MIN,
    STREAM_PERIOD_US_NOMINAL,
    MessageSpec,
    SchemaError,
    SignalSpec,
)

__all__ = [
    "CMD_TIMEOUT_MS_DEFAULT", "CMD_TIMEOUT_MS_MAX", "CMD_TIMEOUT_MS_MIN", "LINK_LOST_MISSED_FRAMES",
    "STREAM_PERIOD_US_MAX", "STREAM_PERIOD_US_MIN", "STREAM_PERIOD_US_NOMINAL",
    "PROTOCOL_VERSION", "SCHEMA_CRC32", "MSG", "State", "Fault", "Op", "Result", "ResetCause",
    "Mode", "Param", "EstopReason", "Joint", "LimitFlag", "EncodeError", "DecodeError", "encode",
    "decode", "encode_torque_cmd", "decode_torque_cmd", "encode_joint_state",
    "decode_joint_state", "fault_mask", "faults_from_mask", "u32_to_i32", "i32_to_u32", "LAYOUTS",
    "label",
]


class EncodeError(ValueError):
    """A value cannot be put on the wire (unknown message/signal, out of range, not a number)."""


class DecodeError(ValueError):
    """Received bytes are not a valid frame of this protocol (unknown id, length, crc8)."""


class MSG(IntEnum):
    """CAN ids (class<<4 | node 1). Checked against the DBC at import."""

    ESTOP = 0x011
    TORQUE_CMD = 0x021
    JOINT_STATE_L = 0x031
    JOINT_STATE_R = 0x032
    STATUS = 0x041
    TIME_SYNC = 0x051
    REQUEST = 0x061
    REPLY = 0x062
    VERSION_INFO = 0x071
    VERSION = 0x071  # alias: "VERSION" is a DBC keyword, the DBC name is VERSION_INFO
    SCHEMA_ID = 0x072
    FAULT_EVENT = 0x081


class State(IntEnum):
    BOOT = 0
    IDLE = 1
    ARMED = 2
    FAULT = 3


class Fault(IntEnum):
    NONE = 0
    CMD_TIMEOUT = 1
    ESTOP = 2
    OVERCURRENT = 3
    ROM_LIMIT = 4
    ENCODER = 5
    OVERTEMP = 6
    UNDERVOLTAGE = 7
    RX_ERRORS = 8
    RESET = 9
    HOST = 10
    SCHEMA_MISMATCH = 11


class Op(IntEnum):
    HELLO = 1
    ARM = 2
    DISARM = 3
    CLEAR = 4
    SET_CONFIG = 5
    GET_CONFIG = 6


class Result(IntEnum):
    OK = 0
    REFUSED_STATE = 1
    BAD_PARAM = 2
    SCHEMA_MISMATCH = 3
    FAULT_ACTIVE = 4
    UNKNOWN_OP = 5
    VERSION_MISMATCH = 6


class ResetCause(IntEnum):
    POWER_ON = 0
    PIN = 1
    IWDG = 2
    SOFTWARE = 3
    BROWNOUT = 4


class Mode(IntEnum):
    IDLE = 0
    TORQUE = 1


class Param(IntEnum):
    NONE = 0
    CMD_TIMEOUT_MS = 1
    TORQUE_LIMIT_MNM = 2
    SLEW_LIMIT_MNM_PER_MS = 3
    STREAM_PERIOD_US = 4


class EstopReason(IntEnum):
    UNSPECIFIED = 0
    OPERATOR = 1
    HOST_FAULT = 2
    LINK_LOST = 3


class Joint(IntEnum):
    NONE = 0
    LEFT = 1
    RIGHT = 2


class LimitFlag(IntFlag):
    """STATUS.limit_flags bits (limits active this tick; not faults)."""

    CLAMP_L = 1
    CLAMP_R = 2
    SLEW_L = 4
    SLEW_R = 8


_ENUM_TABLES: dict[str, type[IntEnum]] = {
    "mcu_state": State, "fault_code": Fault, "request_op": Op, "reply_result": Result,
    "reset_cause": ResetCause, "torque_mode": Mode, "config_param": Param,
    "estop_reason": EstopReason, "fault_joint": Joint,
}


def _check_enums() -> None:
    for table, enum in _ENUM_TABLES.items():
        want = SCHEMA.value_tables.get(table)
        have = {int(e): e.name for e in enum}
        if want != have:
            raise SchemaError(f"codec enum {enum.__name__} {have} != DBC VAL_TABLE_ {table} {want}")
    have_ids = {m.name: int(m) for m in MSG if m.name != "VERSION"}
    want_ids = {m.name: m.frame_id for m in SCHEMA.messages}
    if have_ids != want_ids:
        raise SchemaError(f"codec.MSG {have_ids} != DBC messages {want_ids}")


_check_enums()

_STRUCT_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
                 (32, False): "I", (32, True): "i"}


@dataclass(frozen=True)
class Layout:
    """Precompiled layout of one message: struct for bytes 0..6 and the signals in pack order."""

    spec: MessageSpec
    struct: struct.Struct
    signals: tuple[SignalSpec, ...]  # without crc8, in byte order
    names: frozenset[str]
    crc_seed: int  # raw CRC-8 register after the two id bytes

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def frame_id(self) -> int:
        return self.spec.frame_id


def _compile(spec: MessageSpec) -> Layout:
    sigs = sorted((s for s in spec.signals if s.name != "crc8"), key=lambda s: s.start_bit)
    fmt = "<"
    pos = 0
    for s in sigs:
        byte = s.start_bit // 8
        fmt += "x" * (byte - pos) + _STRUCT_CODES[(s.length, s.signed)]
        pos = byte + s.length // 8
    fmt += "x" * (7 - pos)
    st = struct.Struct(fmt)
    if st.size != 7:
        raise SchemaError(f"{spec.name}: bytes 0..6 layout {fmt!r} is {st.size} bytes, not 7")
    return Layout(spec, st, tuple(sigs), frozenset(s.name for s in sigs),
                  can_crc8_seed(spec.frame_id))


LAYOUTS: dict[str, Layout] = {m.name: _compile(m) for m in SCHEMA.messages}
_BY_ID: dict[int, Layout] = {lay.frame_id: lay for lay in LAYOUTS.values()}
_ALIASES = {"VERSION": "VERSION_INFO"}
_T = CRC8_TABLE
_B1 = tuple(bytes((i,)) for i in range(256))


def _fmt_range(sig: SignalSpec) -> str:
    unit = f" {sig.unit}" if sig.unit else ""
    return f"[{sig.minimum}, {sig.maximum}]{unit}"


def _to_raw(msg: str, sig: SignalSpec, value: object, strict: bool) -> int:
    if isinstance(value, str):
        for k, lab in sig.choices.items():
            if lab == value:
                return k
        allowed = ", ".join(sig.choices.values()) or "numbers only"
        raise EncodeError(f"{msg}.{sig.name}: unknown label {value!r} (allowed: {allowed})")
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise EncodeError(f"{msg}.{sig.name}: value {value!r} is not a number")
    if isinstance(value, float) and not math.isfinite(value):
        raise EncodeError(f"{msg}.{sig.name}: value {value!r} is not finite; allowed "
                          f"{_fmt_range(sig)}")
    if strict and not sig.minimum <= value <= sig.maximum:
        raise EncodeError(f"{msg}.{sig.name}: value {value!r} out of range {_fmt_range(sig)}")
    if sig.is_integer:
        if isinstance(value, float) and not value.is_integer():
            raise EncodeError(f"{msg}.{sig.name}: value {value!r} must be an integer")
        raw = int(value)
    else:
        raw = round((value - sig.offset) / sig.scale)
    if not sig.raw_min <= raw <= sig.raw_max:
        raise EncodeError(f"{msg}.{sig.name}: value {value!r} does not fit {sig.length} bits "
                          f"(raw {raw} outside [{sig.raw_min}, {sig.raw_max}])")
    return raw


def _check_frame(lay_name: str, seed: int, data: bytes | bytearray | memoryview) -> None:
    if len(data) != 8:
        raise DecodeError(f"{lay_name}: data length {len(data)}, expected 8")
    c = seed
    for i in range(7):
        c = _T[c ^ data[i]]
    c ^= CRC8_XOROUT
    if c != data[7]:
        raise DecodeError(f"{lay_name}: bad crc8 0x{data[7]:02X}, expected 0x{c:02X}")


def _crc_expr(seed: str, buf: str) -> str:
    """Unrolled CRC-8 over buf[0..6] starting from the raw register seed (generated code)."""
    expr = seed
    for i in range(7):
        expr = f"T[{expr} ^ {buf}[{i}]]"
    return f"({expr} ^ 0xFF)"


def _gen_fast(lay: Layout) -> tuple[Callable[[Mapping[str, object]], bytes | None],
                                     Callable[[bytes | bytearray | memoryview],
                                              dict[str, float | int]]]:
    """Specialised encoder/decoder for one message, compiled from its layout.

    The encoder returns None whenever anything is unusual (missing/extra keys, a label, a non
    int/float value, out of range); encode() then takes the general path, which raises the
    precise error. The decoder raises DecodeError itself.
    """
    ns: dict[str, Any] = {"T": _T, "B1": _B1, "PACK": lay.struct.pack,
                          "UNPACK": lay.struct.unpack_from, "SEED": lay.crc_seed,
                          "struct": struct, "check": _check_frame, "NAME": lay.name,
                          "INTS": frozenset((int, LimitFlag, *_ENUM_TABLES.values()))}
    enc = ["def enc(signals):", f"    if len(signals) != {len(lay.signals)}:",
           "        return None", "    try:"]
    enc += [f"        v{i} = signals[{s.name!r}]" for i, s in enumerate(lay.signals)]
    enc += ["    except KeyError:", "        return None"]
    dec_fields = []
    for i, s in enumerate(lay.signals):
        ns[f"MIN{i}"], ns[f"MAX{i}"] = s.minimum, s.maximum
        ns[f"SC{i}"], ns[f"OFF{i}"] = s.scale, s.offset
        if s.is_integer:
            enc.append(f"    if v{i}.__class__ not in INTS or not MIN{i} <= v{i} <= MAX{i}:")
            enc.append("        return None")
            enc.append(f"    r{i} = v{i}")
            dec_fields.append(f"{s.name!r}: r[{i}]")
        else:
            enc.append(f"    c{i} = v{i}.__class__")
            enc.append(f"    if (c{i} is not float and c{i} is not int) "
                       f"or not MIN{i} <= v{i} <= MAX{i}:")
            enc.append("        return None")
            enc.append(f"    r{i} = round((v{i} - OFF{i}) / SC{i})")
            dec_fields.append(f"{s.name!r}: r[{i}] * SC{i} + OFF{i}")
    raws = ", ".join(f"r{i}" for i in range(len(lay.signals)))
    enc += ["    try:", f"        body = PACK({raws})", "    except struct.error:",
            "        return None", f"    return body + B1[{_crc_expr('SEED', 'body')}]"]
    dec = ["def dec(data):",
           f"    if len(data) != 8 or {_crc_expr('SEED', 'data')} != data[7]:",
           "        check(NAME, SEED, data)",
           "    r = UNPACK(data)",
           "    return {" + ", ".join(dec_fields) + "}"]
    exec("\n".join(enc) + "\n\n" + "\n".join(dec), ns)  # noqa: S102 - our own generated code
    return ns["enc"], ns["dec"]


_FAST = {name: _gen_fast(lay) for name, lay in LAYOUTS.items()}
_FAST_BY_ID = {lay.frame_id: (lay.name, _FAST[lay.name][1]) for lay in LAYOUTS.values()}


def encode(name: str, signals: Mapping[str, float | int | str], *,
           strict: bool = True) -> tuple[int, bytes]:
    """Physical signal values -> (can_id, 8 data bytes) with crc8 computed."""
    fast = _FAST.get(name)
    if fast is not None and strict:
        data = fast[0](signals)
        if data is not None:
            return LAYOUTS[name].frame_id, data
    return _encode_general(name, signals, strict)


def _encode_general(name: str, signals: Mapping[str, float | int | str],
                    strict: bool) -> tuple[int, bytes]:
    lay = LAYOUTS.get(_ALIASES.get(name, name))
    if lay is None:
        raise EncodeError(f"unknown message {name!r}; known: {', '.join(LAYOUTS)}")
    keys = signals.keys()
    if keys != lay.names:
        missing = sorted(lay.names - set(keys))
        extra = sorted(set(keys) - lay.names)
        why = []
        if missing:
            why.append(f"missing {missing}")
        if extra:
            why.append(f"unknown {extra}" + (" (crc8 is computed by the codec)"
                                             if "crc8" in extra else ""))
        raise EncodeError(f"{lay.name}: signals {'; '.join(why)}; expected {sorted(lay.names)}")
    raws = [_to_raw(lay.name, s, signals[s.name], strict) for s in lay.signals]
    body = lay.struct.pack(*raws)
    c = lay.crc_seed
    for b in body:
        c = _T[c ^ b]
    return lay.frame_id, body + _B1[c ^ CRC8_XOROUT]


def decode(can_id: int, data: bytes | bytearray | memoryview) -> tuple[str, dict[str, float | int]]:
    """(can_id, 8 bytes) -> (message name, physical signal values without crc8)."""
    entry = _FAST_BY_ID.get(can_id)
    if entry is None:
        raise DecodeError(f"unknown CAN id 0x{can_id:03X}")
    return entry[0], entry[1](data)


def label(message: str, signal: str, value: int) -> str:
    """Value-table label of an enum signal value, or str(value) when it has none."""
    sig = LAYOUTS[_ALIASES.get(message, message)].spec.signal(signal)
    return sig.choices.get(int(value), str(value))


# --- hot paths -------------------------------------------------------------------------------
# Specialised for the 500 Hz stream; their assumptions about the DBC are checked right here.

def _expect(name: str, fmt: str, order: tuple[str, ...]) -> Layout:
    lay = LAYOUTS[name]
    got = tuple(s.name for s in lay.signals)
    if lay.struct.format != fmt or got != order:
        raise SchemaError(f"hot path for {name} expects {fmt} {order}, DBC gives "
                          f"{lay.struct.format} {got}")
    return lay


_TQ = _expect("TORQUE_CMD", "<hhBBB", ("tau_l", "tau_r", "mode", "flags", "counter"))
_TQ_SCALE = _TQ.spec.signal("tau_l").scale
_TQ_MIN = _TQ.spec.signal("tau_l").minimum
_TQ_MAX = _TQ.spec.signal("tau_l").maximum
_TQ_MODE_MAX = _TQ.spec.signal("mode").maximum
_TQ_SEED = _TQ.crc_seed
_TQ_PACK = struct.Struct("<hhBBB").pack
_TQ_UNPACK = struct.Struct("<hhBBBB").unpack
_JS_L = _expect("JOINT_STATE_L", "<hhhB", ("position", "velocity", "torque", "sample_counter"))
_JS_R = _expect("JOINT_STATE_R", "<hhhB", ("position", "velocity", "torque", "sample_counter"))
_JS_POS, _JS_VEL, _JS_TAU = (_JS_L.spec.signal(n) for n in ("position", "velocity", "torque"))


def _numeric(sig: SignalSpec) -> tuple[object, ...]:
    return (sig.start_bit % 16, sig.length, sig.signed, sig.scale, sig.offset, sig.minimum,
            sig.maximum)


if ([_numeric(s) for s in _JS_L.signals] != [_numeric(s) for s in _JS_R.signals]
        or _numeric(_TQ.spec.signal("tau_l")) != _numeric(_TQ.spec.signal("tau_r"))
        or any(s.offset != 0 for s in (_JS_POS, _JS_VEL, _JS_TAU, _TQ.spec.signal("tau_l")))):
    raise SchemaError("hot paths expect L/R symmetric layouts with zero offsets")
_JS_POS_SCALE, _JS_VEL_SCALE, _JS_TAU_SCALE = _JS_POS.scale, _JS_VEL.scale, _JS_TAU.scale
JOINT_STATE_SCALES: tuple[float, float, float] = (_JS_POS_SCALE, _JS_VEL_SCALE, _JS_TAU_SCALE)
"""(position, velocity, torque) per raw unit of JOINT_STATE_L/R (hot paths decoding in place)."""
_JS_SEED = {"L": _JS_L.crc_seed, "R": _JS_R.crc_seed}
_JS_ID = {"L": _JS_L.frame_id, "R": _JS_R.frame_id}
_JS_SEED_BY_ID = {_JS_L.frame_id: _JS_L.crc_seed, _JS_R.frame_id: _JS_R.crc_seed}
_JS_PACK = struct.Struct("<hhhB").pack
_JS_UNPACK = struct.Struct("<hhhBB").unpack


def _range_error(msg: str, sig: SignalSpec, value: float) -> EncodeError:
    return EncodeError(f"{msg}.{sig.name}: value {value!r} out of range {_fmt_range(sig)}")


def encode_torque_cmd(tau_l_nm: float, tau_r_nm: float, mode: int, counter: int) -> bytes:
    """TORQUE_CMD data bytes (id MSG.TORQUE_CMD); flags are 0. Raises EncodeError."""
    if not (_TQ_MIN <= tau_l_nm <= _TQ_MAX):
        raise _range_error("TORQUE_CMD", _TQ.spec.signal("tau_l"), tau_l_nm)
    if not (_TQ_MIN <= tau_r_nm <= _TQ_MAX):
        raise _range_error("TORQUE_CMD", _TQ.spec.signal("tau_r"), tau_r_nm)
    if not isinstance(mode, int) or not 0 <= mode <= _TQ_MODE_MAX:
        raise EncodeError(f"TORQUE_CMD.mode: value {mode!r} out of range [0, {_TQ_MODE_MAX}]")
    try:
        body = _TQ_PACK(round(tau_l_nm / _TQ_SCALE), round(tau_r_nm / _TQ_SCALE), mode, 0, counter)
    except struct.error as e:
        raise EncodeError(f"TORQUE_CMD.counter: value {counter!r} not an integer in [0, 255] "
                          f"({e})") from None
    t = _T
    return body + _B1[t[t[t[t[t[t[t[_TQ_SEED ^ body[0]] ^ body[1]] ^ body[2]] ^ body[3]]
                                   ^ body[4]] ^ body[5]] ^ body[6]] ^ 0xFF]


def decode_torque_cmd(data: bytes | bytearray | memoryview) -> tuple[float, float, int, int]:
    """TORQUE_CMD bytes -> (tau_l_nm, tau_r_nm, mode, counter). Raises DecodeError."""
    t = _T
    if len(data) != 8 or (t[t[t[t[t[t[t[_TQ_SEED ^ data[0]] ^ data[1]] ^ data[2]] ^ data[3]]
                                ^ data[4]] ^ data[5]] ^ data[6]] ^ 0xFF) != data[7]:
        _check_frame("TORQUE_CMD", _TQ_SEED, data)
    tl, tr, mode, _flags, counter, _crc = _TQ_UNPACK(data)
    return tl * _TQ_SCALE, tr * _TQ_SCALE, mode, counter


def encode_joint_state(joint: str, position_rad: float, velocity_rad_s: float, torque_nm: float,
                       sample_counter: int) -> tuple[int, bytes]:
    """JOINT_STATE_L/R -> (can_id, data). joint is 'L' or 'R'. Raises EncodeError."""
    seed = _JS_SEED.get(joint)
    if seed is None:
        raise EncodeError(f"JOINT_STATE: joint {joint!r}, allowed 'L' or 'R'")
    name = "JOINT_STATE_" + joint
    for sig, v in ((_JS_POS, position_rad), (_JS_VEL, velocity_rad_s), (_JS_TAU, torque_nm)):
        if not (sig.minimum <= v <= sig.maximum):
            raise _range_error(name, sig, v)
    try:
        body = _JS_PACK(round(position_rad / _JS_POS.scale), round(velocity_rad_s / _JS_VEL.scale),
                        round(torque_nm / _JS_TAU.scale), sample_counter)
    except struct.error as e:
        raise EncodeError(f"{name}.sample_counter: value {sample_counter!r} not an integer in "
                          f"[0, 255] ({e})") from None
    t = _T
    return _JS_ID[joint], body + _B1[t[t[t[t[t[t[t[seed ^ body[0]] ^ body[1]] ^ body[2]]
                                                  ^ body[3]] ^ body[4]] ^ body[5]] ^ body[6]]
                                     ^ 0xFF]


def decode_joint_state(can_id: int,
                       data: bytes | bytearray | memoryview) -> tuple[float, float, float, int]:
    """JOINT_STATE_L/R -> (position_rad, velocity_rad_s, torque_nm, sample_counter)."""
    seed = _JS_SEED_BY_ID.get(can_id)
    if seed is None:
        raise DecodeError(f"CAN id 0x{can_id:03X} is not JOINT_STATE_L/R")
    t = _T
    if len(data) != 8 or (t[t[t[t[t[t[t[seed ^ data[0]] ^ data[1]] ^ data[2]] ^ data[3]]
                                ^ data[4]] ^ data[5]] ^ data[6]] ^ 0xFF) != data[7]:
        _check_frame(_BY_ID[can_id].name, seed, data)
    p, v, tau, counter, _crc = _JS_UNPACK(data)
    return p * _JS_POS_SCALE, v * _JS_VEL_SCALE, tau * _JS_TAU_SCALE, counter


# --- small helpers -----------------------------------------------------------------------------

def fault_mask(codes: object) -> int:
    """STATUS.active_faults mask: bit (code-1) per fault code (NONE contributes nothing)."""
    mask = 0
    for c in codes:  # type: ignore[attr-defined]
        if int(c):
            mask |= 1 << (int(c) - 1)
    return mask


def faults_from_mask(mask: int) -> list[Fault]:
    """Fault codes set in an active_faults mask, ascending (unknown bits are ignored)."""
    return [f for f in Fault if f and mask & (1 << (f - 1))]


def u32_to_i32(x: int) -> int:
    """Two's-complement view of a u32, e.g. SCHEMA_CRC32 as the ARM value."""
    x &= 0xFFFFFFFF
    return x - (1 << 32) if x & 0x80000000 else x


def i32_to_u32(x: int) -> int:
    return x & 0xFFFFFFFF
