"""MIP codec against the verified packets of design/imu-mip.md and the GX5 DCP manuals."""

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from movexd.imu import commands as cmd
from movexd.imu.fields import FILTER_SET, SENSOR_SET, SPECS, DeviceInfo, decode_packet
from movexd.imu.mip import (
    MipFormatError,
    StreamParser,
    build_field,
    build_packet,
    checksum,
    checksum_range,
    parse_packet,
)
from movexd.imu.sample import sample_from_packet


def h(text: str) -> bytes:
    return bytes.fromhex(text.replace(" ", ""))


EXAMPLE_A = h("75 65 0C 0D 0D 08 01 03 04 0001 05 0001 07 0001 1F 14")
EXAMPLE_B = h(
    "75 65 80 2A 0E 04 00000000 00000000 BF800000 0E 05 3F000000 BE800000 3E000000 "
    "0E 12 40934A0000000000 08FC 0006 EA C7"
)
VERIFIED = [
    EXAMPLE_A,
    EXAMPLE_B,
    h("7565 0C02 0206 F0F7"),  # IMU base rate
    h("7565 0C07 0740 0100 01C2 00F8 DA"),  # baud 115200
    h("7565 0C04 04F1 4000 1F2A"),  # ACK of baud
    h("7565 0102 0202 E1C7"),  # idle
    h("7565 0C07 0740 0100 0E10 0053 9D"),  # baud 921600
    h("7565 0C02 020B F5FC"),  # filter base rate
    h("7565 0C0D 0D0A 0103 0500 010E 0001 1000 0134 86"),  # filter format
    h("7565 0C05 0511 0101 0104 1A"),  # enable IMU stream
    h("7565 0C05 0511 0103 0106 1E"),  # enable filter stream
    h("7565 0102 0206 E5CB"),  # resume
]


def test_checksum_trace_of_example_a():
    # The design note traces (a, b) byte by byte; the final pair is (1F, 14).
    a = b = 0
    trace = []
    for x in EXAMPLE_A[:-2]:
        a = (a + x) & 0xFF
        b = (b + a) & 0xFF
        trace.append((a, b))
    assert trace[:6] == [
        (0x75, 0x75),
        (0xDA, 0x4F),
        (0xE6, 0x35),
        (0xF3, 0x28),
        (0x00, 0x28),
        (0x08, 0x30),
    ]
    assert checksum(EXAMPLE_A[:-2]) == 0x1F14 == (a << 8 | b)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300), st.integers(0, 40))
def test_checksum_equals_the_byte_by_byte_definition(data, start):
    a = b = 0
    for x in data:
        a = (a + x) & 0xFF
        b = (b + a) & 0xFF
    assert checksum(data) == a << 8 | b
    assert checksum_range(b"\x00" * start + data + b"\xff", start, start + len(data)) == a << 8 | b


@pytest.mark.parametrize("raw", VERIFIED, ids=lambda r: r.hex()[:12])
def test_verified_packets_check_out_and_reject_any_one_bit_flip(raw):
    p = parse_packet(raw)
    assert p.raw == raw
    for i in range(len(raw)):
        for bit in range(8):
            bad = bytearray(raw)
            bad[i] ^= 1 << bit
            assert StreamParser().feed(bytes(bad)) == [], (i, bit)


def test_example_b_decodes_to_the_stated_values_and_round_trips():
    p = parse_packet(EXAMPLE_B)
    fields, unknown = decode_packet(p)
    assert unknown == []
    assert fields["scaled_accel_g"] == (0.0, 0.0, -1.0)
    assert fields["scaled_gyro_rad_s"] == (0.5, -0.25, 0.125)
    assert fields["gps_timestamp"] == {"tow_s": 1234.5, "week": 2300, "flags": 0x0006}
    rebuilt = build_packet(
        SENSOR_SET,
        [
            build_field(0x04, struct.pack(">3f", 0, 0, -1)),
            build_field(0x05, struct.pack(">3f", 0.5, -0.25, 0.125)),
            build_field(0x12, struct.pack(">dHH", 1234.5, 2300, 6)),
        ],
    )
    assert rebuilt == EXAMPLE_B and len(rebuilt) == 48


def test_commands_the_driver_sends_match_the_manual_bytes():
    assert cmd.idle().to_bytes() == h("7565 0102 0202 E1C7")
    assert cmd.resume().to_bytes() == h("7565 0102 0206 E5CB")
    assert cmd.base_rate(SENSOR_SET).to_bytes() == h("7565 0C02 0206 F0F7")
    assert cmd.base_rate(FILTER_SET).to_bytes() == h("7565 0C02 020B F5FC")
    assert cmd.uart_baud(921600).to_bytes() == h("7565 0C07 0740 0100 0E10 0053 9D")
    assert cmd.uart_baud(115200).to_bytes() == h("7565 0C07 0740 0100 01C2 00F8 DA")
    assert cmd.message_format(SENSOR_SET, [(4, 1), (5, 1), (7, 1)]).to_bytes() == EXAMPLE_A
    assert cmd.message_format(FILTER_SET, [(5, 1), (0x0E, 1), (0x10, 1)]).to_bytes() == h(
        "7565 0C0D 0D0A 0103 0500 010E 0001 1000 0134 86"
    )
    assert cmd.stream_enable(SENSOR_SET, True).to_bytes() == h("7565 0C05 0511 0101 0104 1A")
    assert cmd.stream_enable(FILTER_SET, True).to_bytes() == h("7565 0C05 0511 0103 0106 1E")
    # Commands without a manual example: the checksum must still verify.
    for c in (
        cmd.ping(),
        cmd.device_info(),
        cmd.save_settings(),
        cmd.stream_enable(FILTER_SET, False),
    ):
        assert parse_packet(c.to_bytes()).fields == ((c.descriptor, c.data),)


def test_ack_nack_reply_is_matched_to_its_command_with_code_decoded():
    ack = h("7565 0C04 04F1 4000 1F2A")
    reply = cmd.match_reply(parse_packet(ack), cmd.uart_baud(921600))
    assert reply is not None and reply.ok and reply.meaning == "ACK"
    assert cmd.match_reply(parse_packet(ack), cmd.stream_enable(FILTER_SET, True)) is None
    nack = build_packet(0x0C, [build_field(0xF1, bytes((0x08, 0x03)))])
    r = cmd.match_reply(parse_packet(nack), cmd.message_format(SENSOR_SET, [(4, 1)]))
    assert r is not None and not r.ok and r.meaning == "bad parameter"
    rate = build_packet(0x0C, [build_field(0xF1, b"\x0b\x00"), build_field(0x8A, b"\x01\xf4")])
    r = cmd.match_reply(parse_packet(rate), cmd.base_rate(FILTER_SET))
    assert r is not None and dict(r.fields)[0x8A] == b"\x01\xf4"
    fields, _ = decode_packet(parse_packet(rate))
    assert fields["filter_base_rate_hz"] == 500


def test_device_info_round_trips():
    info = DeviceInfo(1234, "3DM-CX5-25", "6294-4220", "12345", "lot7", "opts")
    assert DeviceInfo.from_bytes(info.to_bytes()) == info


def test_stream_parser_handles_every_split_point_and_garbage():
    stream = b"\x00\x75garbage\x75" + EXAMPLE_B + b"\x75\x65\x80" + EXAMPLE_A + EXAMPLE_B
    for cut in range(len(stream) + 1):
        p = StreamParser()
        got = p.feed(stream[:cut]) + p.feed(stream[cut:])
        assert [x.raw for x in got] == [EXAMPLE_B, EXAMPLE_A, EXAMPLE_B]
        assert p.counters.packets == 3
        assert p.counters.bytes_skipped == len(stream) - 2 * len(EXAMPLE_B) - len(EXAMPLE_A)
    one_by_one = StreamParser()
    got = [pk for b in stream for pk in one_by_one.feed(bytes((b,)))]
    assert len(got) == 3


def test_bad_checksum_is_counted_and_the_next_packet_still_found():
    bad = bytearray(EXAMPLE_B)
    bad[10] ^= 0x40
    p = StreamParser()
    got = p.feed(bytes(bad) + EXAMPLE_A)
    assert [x.raw for x in got] == [EXAMPLE_A]
    assert p.counters.checksum_errors >= 1 and p.counters.bytes_skipped == len(bad)


def test_a_long_length_byte_does_not_hide_the_packets_behind_it():
    # A corrupt header claims 255 payload bytes; the real packets after it must come out.
    fake = b"\x75\x65\x80\xff\x01\x02"
    p = StreamParser()
    assert [x.raw for x in p.feed(fake + EXAMPLE_A)] == [EXAMPLE_A]
    assert [x.raw for x in p.feed(EXAMPLE_B)] == [EXAMPLE_B]
    assert p.counters.truncated_packets == 1 and p.pending == 0


def test_unknown_fields_and_sets_are_skipped_and_counted_not_fatal():
    pkt = build_packet(
        FILTER_SET, [build_field(0x99, b"\x01\x02"), build_field(0x10, b"\x00\x02\x00\x01\x00\x00")]
    )
    s = sample_from_packet(parse_packet(pkt), 5)
    assert s is not None and s.filter_state == 2 and s.fields["filter_status"]["dynamics_mode"] == 1
    from movexd.imu.fields import DecodeCounters

    c = DecodeCounters()
    decode_packet(parse_packet(pkt), c)
    decode_packet(parse_packet(build_packet(0xA5, [build_field(1, b"")])), c)
    assert (c.unknown_fields, c.unknown_sets) == (1, 1)


def test_known_field_with_wrong_length_makes_the_sample_unusable():
    pkt = build_packet(FILTER_SET, [build_field(0x03, bytes(17))])  # quaternion is 18 B
    from movexd.imu.fields import DecodeCounters

    c = DecodeCounters()
    assert sample_from_packet(parse_packet(pkt), 0, c) is None and c.malformed_fields == 1


def test_shared_reference_timestamp_decodes():
    pkt = build_packet(FILTER_SET, [build_field(0xD5, struct.pack(">Q", 123_456_789_000))])
    s = sample_from_packet(parse_packet(pkt), 0)
    assert s is not None and s.fields["reference_time_ns"] == 123_456_789_000
    assert s.device_time_s == pytest.approx(123.456789)


def test_building_an_oversized_packet_is_refused_with_the_size():
    with pytest.raises(MipFormatError, match="256 B"):
        build_packet(0x80, bytes(256))


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.tuples(st.sampled_from(sorted(SPECS)), st.randoms(use_true_random=False)),
        min_size=1,
        max_size=8,
    ),
    st.binary(max_size=30),
    st.integers(1, 50),
)
def test_property_built_packets_survive_garbage_and_any_chunking(items, garbage, chunk):
    packets = []
    for (dset, d), rnd in items:
        data = bytes(rnd.randrange(256) for _ in range(SPECS[(dset, d)].size))
        packets.append(build_packet(dset, [build_field(d, data)]))
    stream = garbage.replace(b"\x75", b"\x00") + b"".join(packets)
    p = StreamParser()
    got = []
    for i in range(0, len(stream), chunk):
        got += p.feed(stream[i : i + chunk])
    assert [x.raw for x in got] == packets
    for x in got:
        decode_packet(x)
