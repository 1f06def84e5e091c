"""Precompiled decoding of the configured IMU stream into one preallocated record.

The session knows exactly which fields the device streams, in which order, so every data
packet of the primary set has one fixed layout: ``PacketLayout`` compiles it once into a
``struct.Struct`` over the whole packet (fields the record does not use are skipped as pad
bytes) and a generated function that checks the packet's field headers and writes the values
into an ``ImuState``. A packet of the set that does not match (the device was reconfigured, a
field length differs) goes through the generic decoder (``sample_from_packet``) into the same
record, so the record is always the newest sample whichever path it took.

``ImuState`` has the attribute names of ``ImuSample``, so ``invalid_reason()`` and
``phi_and_rate()`` apply to either. Which field feeds which attribute follows
``sample_from_packet``; tests hold the two paths equal on the same packets.
"""

from __future__ import annotations

import struct
from typing import Any

from .fields import FILTER_SET, SENSOR_SET, SPECS, DecodeCounters
from .mip import CHECKSUM_LEN, FIELD_HEADER_LEN, HEADER_LEN, Packet
from .sample import ImuSample, Quat, Vec3, sample_from_packet, sample_invalid_reason

# (set, descriptor) -> what the record takes from the field (see sample_from_packet)
_ROLES: dict[tuple[int, int], str] = {
    (FILTER_SET, 0x03): "quaternion+valid",
    (FILTER_SET, 0x05): "euler+valid",
    (FILTER_SET, 0x0E): "rate+valid",
    (FILTER_SET, 0x10): "status",
    (FILTER_SET, 0x11): "tow",
    (SENSOR_SET, 0x0A): "quaternion",
    (SENSOR_SET, 0x0C): "euler",
    (SENSOR_SET, 0x05): "rate",
    (SENSOR_SET, 0x12): "tow",
    (FILTER_SET, 0xD5): "reference_ns",
    (SENSOR_SET, 0xD5): "reference_ns",
}


class ImuState:
    """The latest IMU sample, preallocated and overwritten in place; ``seq`` counts samples.
    Read it in the thread that feeds the reader."""

    __slots__ = ("descriptor_set", "recv_ns", "quaternion", "euler_rpy", "angular_rate",
                 "attitude_valid", "rate_valid", "filter_state", "filter_flags",
                 "device_time_s", "seq")

    def __init__(self) -> None:
        self.descriptor_set = 0
        self.recv_ns = 0
        self.quaternion: Quat | None = None
        self.euler_rpy: Vec3 | None = None
        self.angular_rate: Vec3 | None = None
        self.attitude_valid = False
        self.rate_valid = False
        self.filter_state: int | None = None
        self.filter_flags: int | None = None
        self.device_time_s: float | None = None
        self.seq = 0

    def invalid_reason(self) -> str | None:
        return sample_invalid_reason(self)

    @property
    def valid(self) -> bool:
        return sample_invalid_reason(self) is None

    def load(self, s: ImuSample) -> None:
        """Take a generically decoded sample."""
        self.descriptor_set = s.descriptor_set
        self.recv_ns = s.recv_ns
        self.quaternion = s.quaternion
        self.euler_rpy = s.euler_rpy
        self.angular_rate = s.angular_rate
        self.attitude_valid = s.attitude_valid
        self.rate_valid = s.rate_valid
        self.filter_state = s.filter_state
        self.filter_flags = s.filter_flags
        self.device_time_s = s.device_time_s
        self.seq += 1

    def snapshot(self) -> ImuSample:
        """A frozen copy (e.g. to keep for a standing calibration); ``fields`` is empty."""
        return ImuSample(self.descriptor_set, self.recv_ns, self.quaternion, self.euler_rpy,
                         self.angular_rate, self.attitude_valid, self.rate_valid,
                         self.filter_state, self.filter_flags, self.device_time_s, {})


class PacketLayout:
    """Decoder for data packets of ``descriptor_set`` carrying ``descriptors`` in this order.

    The StreamParser calls ``take(buf, pos, recv_ns)`` for every packet of the set whose
    checksum passed; it returns False (and decodes nothing) when the packet has another layout,
    and the parser then hands the parsed packet to ``take_packet``.
    """

    def __init__(self, descriptor_set: int, descriptors: tuple[int, ...],
                 state: ImuState | None = None) -> None:
        if descriptor_set not in (FILTER_SET, SENSOR_SET):
            raise ValueError(f"descriptor set 0x{descriptor_set:02X} is not a data set")
        for d in descriptors:
            if (descriptor_set, d) not in SPECS:
                raise ValueError(f"field 0x{d:02X} is not a known field of set "
                                 f"0x{descriptor_set:02X}")
        self.descriptor_set = descriptor_set
        self.descriptors = tuple(descriptors)
        self.state = state if state is not None else ImuState()
        self.counters = DecodeCounters()
        self.samples = 0  # packets written into the state, either path
        self.fast = 0  # of which through the precompiled layout
        self.payload_len = sum(FIELD_HEADER_LEN + SPECS[(descriptor_set, d)].size
                               for d in descriptors)
        if self.payload_len > 255:
            raise ValueError(f"fields make a {self.payload_len} B payload; a MIP payload is at "
                             "most 255 B")
        self.packet_len = HEADER_LEN + self.payload_len + CHECKSUM_LEN
        self.take = self._compile()

    def _compile(self) -> Any:
        dset = self.descriptor_set
        fmt = ">" + f"{HEADER_LEN}x"
        checks = [f"buf[pos + 3] == {self.payload_len}"]
        off = HEADER_LEN
        idx = 0
        got: dict[str, tuple[int, int]] = {}  # role -> (first value index, value count)
        for d in self.descriptors:
            spec = SPECS[(dset, d)]
            checks.append(f"buf[pos + {off}] == {FIELD_HEADER_LEN + spec.size}")
            checks.append(f"buf[pos + {off + 1}] == {d}")
            role = _ROLES.get((dset, d))
            if role is None or role in got:
                fmt += f"{FIELD_HEADER_LEN + spec.size}x"
            else:
                n = len(struct.unpack(">" + spec.fmt, bytes(spec.size)))
                fmt += f"{FIELD_HEADER_LEN}x" + spec.fmt
                got[role] = (idx, n)
                idx += n
            off += FIELD_HEADER_LEN + spec.size
        unpack_from = struct.Struct(fmt).unpack_from

        def vec(role: str, valid: bool) -> tuple[str, str]:
            i, n = got[role]
            if valid:
                return f"v[{i}:{i + n - 1}]", f"v[{i + n - 1}] != 0"
            return (f"v[{i}]" if n == 1 else f"v[{i}:{i + n}]"), "True"

        quat = euler = rate = "None"
        att_ok = rate_ok = "False"
        state = flags = tow = "None"
        for role in got:
            base, _, has_valid = role.partition("+")
            if base == "quaternion":
                quat, ok = vec(role, bool(has_valid))
                att_ok = ok
            elif base == "euler":
                euler, ok = vec(role, bool(has_valid))
                if "quaternion+valid" not in got and "quaternion" not in got:
                    att_ok = ok
            elif base == "rate":
                rate, rate_ok = vec(role, bool(has_valid))
            elif base == "status":
                i, _n = got[role]
                state, flags = f"v[{i}]", f"v[{i + 2}]"  # state, dynamics mode, flags
            elif base == "tow":
                tow = f"v[{got[role][0]}]"
        if tow == "None" and "reference_ns" in got:
            tow = f"v[{got['reference_ns'][0]}] * 1e-9"
        body = [
            "def take(buf, pos, recv_ns):",
            "    if not (" + " and ".join(checks) + "):",
            "        return False",
            "    v = UNPACK_FROM(buf, pos)",
            "    s = STATE",
            f"    s.descriptor_set = {dset}",
            "    s.recv_ns = recv_ns",
            f"    s.quaternion = {quat}",
            f"    s.euler_rpy = {euler}",
            f"    s.angular_rate = {rate}",
            f"    s.attitude_valid = {att_ok}",
            f"    s.rate_valid = {rate_ok}",
            f"    s.filter_state = {state}",
            f"    s.filter_flags = {flags}",
            f"    s.device_time_s = {tow}",
            "    s.seq += 1",
            "    L.samples += 1",
            "    L.fast += 1",
            "    return True",
        ]
        ns: dict[str, Any] = {"UNPACK_FROM": unpack_from, "STATE": self.state, "L": self}
        exec("\n".join(body), ns)  # noqa: S102 - our own generated code, from the field table
        return ns["take"]

    def take_packet(self, packet: Packet, recv_ns: int) -> None:
        """A packet of the set with another layout: decode it generically into the state."""
        s = sample_from_packet(packet, recv_ns, self.counters)
        if s is not None:
            self.state.load(s)
            self.samples += 1
