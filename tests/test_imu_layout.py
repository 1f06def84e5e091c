"""The precompiled IMU decode (PacketLayout -> ImuState) against the generic decoder on the same
packets, incremental over split streams, its fallback, and the caller-driven reader."""

from __future__ import annotations

import math
import random
import select
import struct
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.sim.gait import FourierGait
from movexd.imu import (
    DEFAULT_FILTER_FIELDS,
    ImuSession,
    ImuState,
    MountingCalibration,
    PacketLayout,
    phi_and_rate,
)
from movexd.imu.fields import FILTER_SET, SENSOR_SET, SPECS
from movexd.imu.mip import StreamParser, build_field, build_packet, parse_packet
from movexd.imu.reader import ImuReader
from movexd.imu.sample import sample_from_packet
from movexd.imu.sim import SIM_FIELDS, SimulatedImu

ATTRS = ("descriptor_set", "recv_ns", "quaternion", "euler_rpy", "angular_rate",
         "attitude_valid", "rate_valid", "filter_state", "filter_flags", "device_time_s")


def _same(a: object, b: object) -> bool:
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b and type(a) is type(b)


def _field_data(dset: int, d: int, rng: random.Random) -> bytes:
    spec = SPECS[(dset, d)]
    values: list[float | int] = []
    for code in struct.Struct(">" + spec.fmt).format[1:]:
        if code == "f":
            values.append(rng.choice([rng.uniform(-1, 1), math.nan, 0.5, -0.0]))
        elif code == "d":
            values.append(rng.uniform(0, 604800))
        elif code == "H":
            values.append(rng.choice([0, 1, 2, 3, 0x0080, 0xFFFF]))
        elif code == "B":
            values.append(rng.randrange(256))
        else:  # I, Q
            values.append(rng.randrange(1 << 31))
    if spec.fmt[0].isdigit():  # e.g. "4fH": expand the count
        n = int(spec.fmt[0])
        floats = [rng.choice([rng.uniform(-1, 1), math.nan, 0.5]) for _ in range(n)]
        rest = [rng.choice([0, 1, 2]) for _ in spec.fmt[2:]]
        return struct.pack(">" + spec.fmt, *floats, *rest)
    return struct.pack(">" + spec.fmt, *values)


def _packet(dset: int, descs: tuple[int, ...], rng: random.Random) -> bytes:
    return build_packet(dset, [build_field(d, _field_data(dset, d, rng)) for d in descs])


def _decode_both(dset: int, descs: tuple[int, ...], raw: bytes, recv_ns: int):
    layout = PacketLayout(dset, descs)
    p = StreamParser(fast=layout)
    assert p.feed(raw, recv_ns) == []
    generic = sample_from_packet(parse_packet(raw), recv_ns)
    return layout, generic


@settings(max_examples=400, deadline=None)
@given(st.sampled_from([FILTER_SET, SENSOR_SET]), st.data(), st.integers(0, 2**32))
def test_precompiled_layout_decodes_what_the_generic_decoder_does(dset, data, seed):
    known = sorted(SIM_FIELDS[dset] | {d for s, d in SPECS if s == dset and d < 0xD0})
    descs = tuple(data.draw(st.lists(st.sampled_from(known), min_size=1, max_size=6,
                                     unique=True)))
    rng = random.Random(seed)
    try:
        raw = _packet(dset, descs, rng)
    except ValueError:  # over 255 B of payload: not a streamable configuration
        return
    layout, generic = _decode_both(dset, descs, raw, 1234)
    assert generic is not None
    assert layout.fast == 1 and layout.samples == 1 and layout.state.seq == 1
    for a in ATTRS:
        assert _same(getattr(layout.state, a), getattr(generic, a)), (a, descs)
    assert layout.state.invalid_reason() == generic.invalid_reason()


def test_default_cycle_fields_the_sim_streams():
    rng = random.Random(1)
    descs = (0x03, 0x0E, 0x10)
    for _ in range(50):
        raw = _packet(FILTER_SET, descs, rng)
        assert len(raw) == 50  # quaternion 20 + rate 16 + status 8 + 6
        layout, generic = _decode_both(FILTER_SET, descs, raw, 9)
        for a in ATTRS:
            assert _same(getattr(layout.state, a), getattr(generic, a)), a
        mount = MountingCalibration.from_axes("+x", "-z", "+y")
        got, want = phi_and_rate(layout.state, mount), phi_and_rate(generic, mount)
        assert all(_same(x, y) for x, y in zip(got, want, strict=True))


def test_other_layouts_fall_back_to_the_generic_decoder_in_stream_order():
    rng = random.Random(2)
    layout = PacketLayout(FILTER_SET, (0x03, 0x0E, 0x10))
    p = StreamParser(fast=layout)
    reordered = _packet(FILTER_SET, (0x0E, 0x03, 0x10), rng)  # the device was reconfigured
    normal = _packet(FILTER_SET, (0x03, 0x0E, 0x10), rng)
    reply = build_packet(0x01, [build_field(0xF1, b"\x01\x00")])  # a command ACK
    sensor = _packet(SENSOR_SET, (0x05,), rng)
    out = p.feed(normal + reordered + reply + sensor, 77)
    assert [x.descriptor_set for x in out] == [0x01, SENSOR_SET]  # others still returned
    assert (layout.samples, layout.fast, layout.state.seq) == (2, 1, 2)
    want = sample_from_packet(parse_packet(reordered), 77)
    assert want is not None
    for a in ATTRS:  # the newest packet in the stream wins, whichever path it took
        assert _same(getattr(layout.state, a), getattr(want, a)), a
    malformed = build_packet(FILTER_SET, [build_field(0x03, bytes(17))])
    p.feed(malformed, 78)
    assert layout.samples == 2 and layout.counters.malformed_fields == 1


def test_stream_split_at_every_position_decodes_once_at_the_last_byte():
    rng = random.Random(3)
    pkts = [_packet(FILTER_SET, (0x03, 0x0E, 0x10), rng) for _ in range(2)]
    stream = b"\x75\x65\x82garbage" + pkts[0] + pkts[1]
    end0 = len(stream) - len(pkts[1])
    for cut in range(len(stream) + 1):
        layout = PacketLayout(FILTER_SET, (0x03, 0x0E, 0x10))
        reader = ImuReader(None, primary_set=FILTER_SET, layout=layout)  # type: ignore[arg-type]
        n1 = reader.feed(stream[:cut], 1)
        n2 = reader.feed(stream[cut:], 2)
        assert (n1, n2) == ((0, 2) if cut < end0 else (1, 1) if cut < len(stream) else (2, 0))
        assert reader.state.seq == 2 and reader.state.recv_ns == (1 if cut == len(stream) else 2)
        want = sample_from_packet(parse_packet(pkts[1]), reader.state.recv_ns)
        assert _same(reader.state.quaternion, want.quaternion)
        c = reader.counters()
        assert c.samples == 2 and c.bytes_skipped == len(b"\x75\x65\x82garbage")


def test_layout_rejects_what_cannot_be_streamed():
    with pytest.raises(ValueError, match="not a data set"):
        PacketLayout(0x0C, (0x03,))
    with pytest.raises(ValueError, match="0x77 is not a known field"):
        PacketLayout(FILTER_SET, (0x77,))


def test_state_snapshot_and_load_round_trip():
    rng = random.Random(4)
    raw = _packet(FILTER_SET, (0x03, 0x0E, 0x10, 0x11), rng)
    s = sample_from_packet(parse_packet(raw), 5)
    st_ = ImuState()
    st_.load(s)
    snap = st_.snapshot()
    for a in ATTRS:
        assert _same(getattr(snap, a), getattr(s, a)), a
    assert st_.seq == 1


def test_cycle_reader_over_a_pty_without_a_thread():
    sim = SimulatedImu(FourierGait(stride_s=1.1), seed=7)
    sim.mounting = MountingCalibration.from_axes("+x", "-z", "+y")
    sim.start_pty()
    try:
        sess = ImuSession.open(sim.path, 115200, rate_hz=500, target_baud=921600)
        try:
            assert sess.plan is not None and sess.plan.fields[FILTER_SET] == (0x03, 0x0E, 0x10)
            assert sess.plan.packet_bytes(FILTER_SET) == 50
            reader = sess.cycle_reader()
            fd = reader.fileno()
            assert fd is not None and not reader.running
            assert reader.read_available() >= 0  # nothing waiting is not an error
            n = 0
            errs = []
            end = time.monotonic() + 5.0
            while n < 300 and time.monotonic() < end:
                if select.select([fd], [], [], 0.05)[0]:
                    got = reader.read_available()
                    n += got
                    if got:
                        s = reader.state
                        assert s.valid, s.invalid_reason()
                        phi, _ = phi_and_rate(s, sim.mounting)
                        errs.append(abs(phi - sim.gait.sample(sim.gait_time_s(s.recv_ns)).phi))
            assert n >= 300 and reader.state.seq == n
            assert reader.counters().samples == n and reader.counters().checksum_errors == 0
            assert reader.latest() is not None and reader.age_ns() is not None
            # against the host receive time: off by the transport latency times dphi
            assert sorted(errs)[len(errs) // 2] < 0.05
        finally:
            sess.close()
    finally:
        sim.stop()


def test_default_fields_are_what_the_cycle_reads():
    assert DEFAULT_FILTER_FIELDS == ("filter_quaternion", "comp_angular_rate_rad_s",
                                     "filter_status")
