"""ImuSample: one decoded data packet, with what the controller needs pulled out and typed."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

from .fields import (
    FILTER_FLAG_NAN,
    FILTER_SET,
    FILTER_STATE_RUNNING_VALID,
    SENSOR_SET,
    DecodeCounters,
    decode_data_fields,
    filter_status_text,
)
from .mip import Packet

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class AttitudeSample(Protocol):
    """What phi/dphi and the validity checks read: an ImuSample or the reader's ImuState."""

    @property
    def quaternion(self) -> Quat | None: ...
    @property
    def euler_rpy(self) -> Vec3 | None: ...
    @property
    def angular_rate(self) -> Vec3 | None: ...
    @property
    def attitude_valid(self) -> bool: ...
    @property
    def rate_valid(self) -> bool: ...
    @property
    def filter_state(self) -> int | None: ...
    @property
    def filter_flags(self) -> int | None: ...


def sample_invalid_reason(s: AttitudeSample) -> str | None:
    """Why a sample must not be used for phi/dphi, or None if it is usable."""
    if s.quaternion is not None:
        att: tuple[float, ...] = s.quaternion
        att_name = "quaternion"
    elif s.euler_rpy is not None:
        att, att_name = s.euler_rpy, "Euler angles"
    else:
        return "no attitude field (quaternion or Euler) in the IMU stream"
    if not s.attitude_valid:
        return f"IMU {att_name} valid flag is 0"
    if not all(math.isfinite(v) for v in att):
        return f"IMU {att_name} is not finite: {att}"
    if s.quaternion is not None and not 0.5 < sum(v * v for v in att) < 1.5:
        return f"IMU quaternion norm is {math.sqrt(sum(v * v for v in att)):.3g}, not 1"
    if s.angular_rate is None:
        return "no angular-rate field in the IMU stream"
    if not s.rate_valid:
        return "IMU angular-rate valid flag is 0"
    if not all(math.isfinite(v) for v in s.angular_rate):
        return f"IMU angular rate is not finite: {s.angular_rate}"
    if s.filter_state is not None and (
        s.filter_state != FILTER_STATE_RUNNING_VALID
        or (s.filter_flags or 0) & FILTER_FLAG_NAN
    ):
        return filter_status_text(s.filter_state, s.filter_flags or 0)
    return None


@dataclass(frozen=True, slots=True)
class ImuSample:
    """Attitude and rate from one packet of set 0x82 (filter) or 0x80 (sensor).

    ``quaternion`` is (w, x, y, z), sensor frame to NED; ``euler_rpy`` is roll, pitch, yaw (rad,
    3-2-1); ``angular_rate`` is rad/s in the sensor frame (filter: compensated rate; sensor set:
    scaled gyro). Missing fields are None. ``*_valid`` are the device's valid flags (the sensor
    set has none, so they are True when the field is present). ``recv_ns`` is the host's
    time.monotonic_ns() when the packet's last byte was read; ``device_time_s`` the device
    timestamp (filter or GPS time of week, or the shared reference time), if streamed.
    """

    descriptor_set: int
    recv_ns: int
    quaternion: Quat | None
    euler_rpy: Vec3 | None
    angular_rate: Vec3 | None
    attitude_valid: bool
    rate_valid: bool
    filter_state: int | None
    filter_flags: int | None
    device_time_s: float | None
    fields: Mapping[str, Any]

    def invalid_reason(self) -> str | None:
        """Why this sample must not be used for phi/dphi, or None if it is usable."""
        return sample_invalid_reason(self)

    @property
    def valid(self) -> bool:
        return self.invalid_reason() is None

    def age_ns(self, now_ns: int) -> int:
        return now_ns - self.recv_ns


def sample_from_packet(
    packet: Packet, recv_ns: int, counters: DecodeCounters | None = None
) -> ImuSample | None:
    """ImuSample from a data packet (sets 0x80/0x82); None for any other set, or if a known
    field has the wrong length (counted in ``counters.malformed_fields``)."""
    dset = packet.descriptor_set
    if dset != FILTER_SET and dset != SENSOR_SET:
        if counters is not None:
            counters.unknown_sets += 1
        return None
    dc = counters if counters is not None else DecodeCounters()
    malformed_before = dc.malformed_fields
    f, _unknown = decode_data_fields(packet, dc)
    if dc.malformed_fields != malformed_before:
        # A device never sends a known field at another length: treat the packet as corrupt.
        return None
    g = f.get
    state = flags = None
    if dset == FILTER_SET:
        quat = g("filter_quaternion")
        euler = g("filter_euler_rad")
        rate = g("comp_angular_rate_rad_s")
        att_ok = g("filter_quaternion_valid") if quat is not None else g("filter_euler_rad_valid")
        rate_ok = g("comp_angular_rate_rad_s_valid")
        status = g("filter_status")
        if status is not None:
            state, flags = status["state"], status["flags"]
        ts = g("filter_timestamp")
    else:
        quat = g("comp_quaternion")
        euler = g("comp_euler_rad")
        rate = g("scaled_gyro_rad_s")
        att_ok = 1 if (quat is not None or euler is not None) else 0
        rate_ok = 1 if rate is not None else 0
        ts = g("gps_timestamp")
    if ts is not None:
        device_time_s: float | None = ts["tow_s"]
    elif "reference_time_ns" in f:
        device_time_s = f["reference_time_ns"] * 1e-9
    else:
        device_time_s = None
    return ImuSample(
        descriptor_set=dset,
        recv_ns=recv_ns,
        quaternion=quat,
        euler_rpy=euler,
        angular_rate=rate,
        attitude_valid=bool(att_ok),
        rate_valid=bool(rate_ok),
        filter_state=state,
        filter_flags=flags,
        device_time_s=device_time_s,
        fields=f,
    )
