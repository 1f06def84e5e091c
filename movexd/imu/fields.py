"""MIP field layouts and decoding: data sets 0x80 (sensor) and 0x82 (filter), shared fields
0xD0-0xD8, and the command replies the driver uses.

Names carry the unit the device sends (``scaled_accel_g``). Fields of set 0x82 that end with a
valid flag decode to two names: ``<name>`` and ``<name>_valid`` (1 = valid). Layouts follow the
public MIP documentation and mip_sdk; all big-endian.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .mip import Packet

SENSOR_SET = 0x80
FILTER_SET = 0x82
BASE_CMD_SET = 0x01
DM3_CMD_SET = 0x0C
FILTER_CMD_SET = 0x0D
SHARED_FIRST, SHARED_LAST = 0xD0, 0xD8

ACK_NACK_DESC = 0xF1
NACK_MEANING = {
    0x00: "ACK",
    0x01: "unknown command",
    0x02: "bad checksum",
    0x03: "bad parameter",
    0x04: "failed",
    0x05: "device timeout",
}

FILTER_STATE_MEANING = {0: "startup", 1: "init", 2: "running, valid", 3: "running, error"}
FILTER_FLAG_MEANING = {
    0x0001: "IMU unavailable",
    0x0040: "attitude covariance",
    0x0080: "NaN in solution",
    0x0100: "high gyro bias",
    0x1000: "no attitude at init",
}
FILTER_STATE_RUNNING_VALID = 2
FILTER_FLAG_NAN = 0x0080


@dataclass(frozen=True, slots=True)
class FieldSpec:
    descriptor_set: int
    descriptor: int
    name: str
    fmt: str  # struct format without the byte-order prefix
    kind: str  # "vec": tuple of floats; "vec_valid": tuple + trailing u16 valid; "rec": dict
    keys: tuple[str, ...] = ()  # for kind "rec"
    scalar: bool = False  # kind "vec" of a single value decodes to that value

    @property
    def size(self) -> int:
        return struct.calcsize(">" + self.fmt)


_SPECS: tuple[FieldSpec, ...] = (
    # sensor set 0x80
    FieldSpec(SENSOR_SET, 0x04, "scaled_accel_g", "3f", "vec"),
    FieldSpec(SENSOR_SET, 0x05, "scaled_gyro_rad_s", "3f", "vec"),
    FieldSpec(SENSOR_SET, 0x06, "scaled_mag_gauss", "3f", "vec"),
    FieldSpec(SENSOR_SET, 0x07, "delta_theta_rad", "3f", "vec"),
    FieldSpec(SENSOR_SET, 0x08, "delta_velocity_g_s", "3f", "vec"),
    FieldSpec(SENSOR_SET, 0x09, "comp_orientation_matrix", "9f", "vec"),
    FieldSpec(SENSOR_SET, 0x0A, "comp_quaternion", "4f", "vec"),
    FieldSpec(SENSOR_SET, 0x0C, "comp_euler_rad", "3f", "vec"),
    FieldSpec(SENSOR_SET, 0x0E, "internal_timestamp_ticks", "I", "vec", scalar=True),
    FieldSpec(SENSOR_SET, 0x12, "gps_timestamp", "dHH", "rec", ("tow_s", "week", "flags")),
    FieldSpec(SENSOR_SET, 0x17, "scaled_pressure_mbar", "f", "vec", scalar=True),
    # filter set 0x82
    FieldSpec(FILTER_SET, 0x03, "filter_quaternion", "4fH", "vec_valid"),
    FieldSpec(FILTER_SET, 0x04, "filter_orientation_matrix", "9fH", "vec_valid"),
    FieldSpec(FILTER_SET, 0x05, "filter_euler_rad", "3fH", "vec_valid"),
    FieldSpec(FILTER_SET, 0x06, "gyro_bias_rad_s", "3fH", "vec_valid"),
    FieldSpec(FILTER_SET, 0x0A, "euler_uncertainty_rad", "3fH", "vec_valid"),
    FieldSpec(FILTER_SET, 0x0D, "linear_accel_m_s2", "3fH", "vec_valid"),
    FieldSpec(FILTER_SET, 0x0E, "comp_angular_rate_rad_s", "3fH", "vec_valid"),
    FieldSpec(FILTER_SET, 0x10, "filter_status", "HHH", "rec", ("state", "dynamics_mode", "flags")),
    FieldSpec(FILTER_SET, 0x11, "filter_timestamp", "dHH", "rec", ("tow_s", "week", "valid")),
    FieldSpec(FILTER_SET, 0x13, "gravity_vector_m_s2", "3fH", "vec_valid"),
    FieldSpec(FILTER_SET, 0x1C, "comp_accel_m_s2", "3fH", "vec_valid"),
)

# Shared fields (0xD0-0xD8) may appear in any data set; same layout everywhere.
_SHARED: tuple[tuple[int, str, str, str, tuple[str, ...]], ...] = (
    (0xD0, "event_source_trigger_id", "B", "vec", ()),
    (0xD1, "ticks", "I", "vec", ()),
    (0xD2, "delta_ticks", "I", "vec", ()),
    (0xD3, "gps_time", "dHH", "rec", ("tow_s", "week", "valid")),
    (0xD4, "delta_time_s", "d", "vec", ()),
    (0xD5, "reference_time_ns", "Q", "vec", ()),
    (0xD6, "reference_time_delta_ns", "Q", "vec", ()),
    (0xD7, "external_time", "QH", "rec", ("ns", "valid")),
    (0xD8, "external_time_delta", "QH", "rec", ("ns", "valid")),
)

SPECS: dict[tuple[int, int], FieldSpec] = {(s.descriptor_set, s.descriptor): s for s in _SPECS}
for _set in (SENSOR_SET, FILTER_SET):
    for _d, _n, _f, _k, _keys in _SHARED:
        SPECS[(_set, _d)] = FieldSpec(_set, _d, _n, _f, _k, _keys, scalar=(_k == "vec"))
BY_NAME: dict[str, FieldSpec] = {s.name: s for s in SPECS.values() if s.descriptor < SHARED_FIRST}

# One precompiled decoder per (set, descriptor): writes its names into the output dict.
_Decoder = Callable[[bytes, dict[str, Any]], None]


def _make_decoder(spec: FieldSpec) -> tuple[int, _Decoder]:
    unpack = struct.Struct(">" + spec.fmt).unpack
    name = spec.name
    if spec.kind == "vec_valid":
        vname = name + "_valid"

        def dec(data: bytes, out: dict[str, Any]) -> None:
            v = unpack(data)
            out[name] = v[:-1]
            out[vname] = v[-1]
    elif spec.kind == "rec":
        keys = spec.keys

        def dec(data: bytes, out: dict[str, Any]) -> None:
            out[name] = dict(zip(keys, unpack(data), strict=True))
    elif spec.scalar:

        def dec(data: bytes, out: dict[str, Any]) -> None:
            out[name] = unpack(data)[0]
    else:

        def dec(data: bytes, out: dict[str, Any]) -> None:
            out[name] = unpack(data)

    return struct.calcsize(">" + spec.fmt), dec


_DECODERS: dict[tuple[int, int], tuple[int, _Decoder]] = {
    k: _make_decoder(s) for k, s in SPECS.items()
}


_DECODERS_BY_SET: dict[int, dict[int, tuple[int, _Decoder]]] = {}
for (_s, _d), _entry in _DECODERS.items():
    _DECODERS_BY_SET.setdefault(_s, {})[_d] = _entry


@dataclass(slots=True)
class DecodeCounters:
    unknown_fields: int = 0
    malformed_fields: int = 0  # a known descriptor with the wrong data length
    unknown_sets: int = 0


def decode_data_fields(
    packet: Packet, counters: DecodeCounters | None = None
) -> tuple[dict[str, Any], list[tuple[int, bytes]]]:
    """Decode the fields of a data packet: (``{name: value}``, unknown ``[(desc, data)]``).

    Unknown or wrong-length fields are skipped and counted, never fatal.
    """
    out: dict[str, Any] = {}
    unknown: list[tuple[int, bytes]] = []
    dset = packet.descriptor_set
    decoders = _DECODERS_BY_SET.get(dset, {})
    for desc, data in packet.fields:
        entry = decoders.get(desc)
        if entry is None:
            unknown.append((desc, data))
            if counters is not None:
                counters.unknown_fields += 1
            continue
        size, dec = entry
        if len(data) != size:
            unknown.append((desc, data))
            if counters is not None:
                counters.malformed_fields += 1
            continue
        dec(data, out)
    return out, unknown


# --- command replies ---------------------------------------------------------------------

REPLY_DEVICE_INFO = 0x81
REPLY_IMU_BASE_RATE = 0x83
REPLY_FILTER_BASE_RATE = 0x8A
REPLY_IMU_FORMAT = 0x80
REPLY_FILTER_FORMAT = 0x82
REPLY_STREAM_ENABLE = 0x85
REPLY_BAUD = 0x87

_DEVICE_INFO = struct.Struct(">H16s16s16s16s16s")


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    firmware_version: int
    model_name: str
    model_number: str
    serial_number: str
    lot_number: str
    device_options: str

    def to_bytes(self) -> bytes:
        def s16(s: str) -> bytes:
            return s.encode("ascii", "replace")[:16].ljust(16, b" ")

        return _DEVICE_INFO.pack(
            self.firmware_version,
            s16(self.model_name),
            s16(self.model_number),
            s16(self.serial_number),
            s16(self.lot_number),
            s16(self.device_options),
        )

    @classmethod
    def from_bytes(cls, data: bytes) -> DeviceInfo:
        fw, *strs = _DEVICE_INFO.unpack(data)
        txt = [s.decode("ascii", "replace").strip(" \x00") for s in strs]
        return cls(fw, *txt)


def _decode_format(data: bytes) -> dict[str, Any]:
    n = data[0]
    entries = [
        {"descriptor": data[1 + 3 * i], "decimation": int.from_bytes(data[2 + 3 * i : 4 + 3 * i])}
        for i in range(n)
    ]
    if len(data) != 1 + 3 * n:
        raise ValueError("length")
    return {"entries": entries}


_REPLY_DECODERS: dict[tuple[int, int], tuple[str, Callable[[bytes], Any]]] = {
    (DM3_CMD_SET, REPLY_IMU_BASE_RATE): ("imu_base_rate_hz", lambda d: struct.unpack(">H", d)[0]),
    (DM3_CMD_SET, REPLY_FILTER_BASE_RATE): (
        "filter_base_rate_hz",
        lambda d: struct.unpack(">H", d)[0],
    ),
    (DM3_CMD_SET, REPLY_IMU_FORMAT): ("imu_message_format", _decode_format),
    (DM3_CMD_SET, REPLY_FILTER_FORMAT): ("filter_message_format", _decode_format),
    (DM3_CMD_SET, REPLY_STREAM_ENABLE): (
        "stream_enable",
        lambda d: {"selector": d[0], "enabled": d[1]} if len(d) == 2 else _bad(),
    ),
    (DM3_CMD_SET, REPLY_BAUD): ("baud_rate", lambda d: struct.unpack(">I", d)[0]),
}


def _bad() -> Any:
    raise ValueError("length")


def _device_info_dict(data: bytes) -> dict[str, Any]:
    i = DeviceInfo.from_bytes(data)
    return {k: getattr(i, k) for k in DeviceInfo.__slots__}


_REPLY_DECODERS[(BASE_CMD_SET, REPLY_DEVICE_INFO)] = ("device_info", _device_info_dict)


def decode_reply_fields(packet: Packet) -> tuple[dict[str, Any], list[tuple[int, bytes]]]:
    """Decode a command-set packet: ACK/NACK fields and the reply data the driver knows."""
    out: dict[str, Any] = {}
    unknown: list[tuple[int, bytes]] = []
    acks: list[dict[str, Any]] = []
    for desc, data in packet.fields:
        if desc == ACK_NACK_DESC and len(data) == 2:
            acks.append(
                {"command": data[0], "code": data[1], "meaning": NACK_MEANING.get(data[1], "?")}
            )
            continue
        entry = _REPLY_DECODERS.get((packet.descriptor_set, desc))
        if entry is None:
            unknown.append((desc, data))
            continue
        name, dec = entry
        try:
            out[name] = dec(data)
        except (ValueError, IndexError, struct.error, UnicodeError):
            unknown.append((desc, data))
    if acks:
        out["ack_nack"] = acks if len(acks) > 1 else acks[0]
    return out, unknown


def decode_packet(
    packet: Packet, counters: DecodeCounters | None = None
) -> tuple[dict[str, Any], list[tuple[int, bytes]]]:
    """Decode any packet: data sets by their field tables, command sets as replies."""
    if packet.descriptor_set in (SENSOR_SET, FILTER_SET):
        return decode_data_fields(packet, counters)
    if packet.descriptor_set < 0x80:
        return decode_reply_fields(packet)
    if counters is not None:
        counters.unknown_sets += 1
    return {}, list(packet.fields)


def filter_status_text(state: int, flags: int) -> str:
    bits = [m for b, m in FILTER_FLAG_MEANING.items() if flags & b]
    text = f"filter state {state} ({FILTER_STATE_MEANING.get(state, 'unknown')})"
    if flags:
        text += f", flags 0x{flags:04X}" + (f" ({', '.join(bits)})" if bits else "")
    return text


def all_finite(values: tuple[float, ...]) -> bool:
    return all(math.isfinite(v) for v in values)
