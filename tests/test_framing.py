"""UART framing: layout, resync after garbage, bad CRC never accepted, counters, fuzz."""

import random

import pytest

from firmware_protocol import codec
from firmware_protocol.crc import crc16
from firmware_protocol.framing import FrameParser, FramingError, encode_frame
from firmware_protocol.fuzz import run_fuzz


def _tq(counter: int) -> bytes:
    return codec.encode_torque_cmd(1.0, -1.0, 1, counter)


def test_frame_layout_and_crc_coverage():
    data = _tq(5)
    f = encode_frame(9, codec.MSG.TORQUE_CMD, data)
    assert len(f) == 15
    assert f[0] == 0x7E and f[1] == 8 and f[2] == 9 and f[3:5] == b"\x21\x00" and f[5:13] == data
    assert int.from_bytes(f[13:], "big") == crc16(f[1:13])
    assert crc16(f[1:]) == 0  # CRC sent high byte first: residue 0 over LEN..CRC
    assert encode_frame(0, 0x7FF, b"") == bytes((0x7E, 0, 0, 0xFF, 0x07)) + \
        crc16(bytes((0, 0, 0xFF, 0x07))).to_bytes(2, "big")


@pytest.mark.parametrize("args, pattern", [
    ((256, 0x21, b""), r"seq 256 outside \[0, 255\]"),
    ((0, 0x800, b""), r"can_id 0x800 is not an 11-bit id"),
    ((0, 0x21, bytes(9)), r"data length 9, allowed 0..8"),
])
def test_encode_frame_rejects_bad_arguments(args, pattern):
    with pytest.raises(FramingError, match=pattern):
        encode_frame(*args)


def test_round_trip_all_lengths_and_byte_by_byte_feeding():
    frames = [encode_frame(i, 0x100 + i, bytes(range(0x7A, 0x7A + i))) for i in range(9)]
    stream = b"".join(frames)
    p = FrameParser(verify_can_crc8=False)  # payloads here are not CAN frames with a crc8
    got = []
    for b in stream:
        got += p.feed(bytes((b,)))
    assert got == [(i, 0x100 + i, bytes(range(0x7A, 0x7A + i))) for i in range(9)]
    assert p.stats["frames"] == 9 and p.stats["bytes_dropped"] == 0 and p.stats["pending"] == 0


def test_resyncs_after_garbage_full_of_sync_bytes():
    good = encode_frame(1, codec.MSG.TORQUE_CMD, _tq(1))
    garbage = bytes([0x7E, 0x7E, 0x09, 0x7E, 0x08, 0x00, 0xFF, 0xFF, 0x7E, 0x01]) + b"noise"
    p = FrameParser()
    assert p.feed(garbage + good + garbage + good + garbage) == [(1, 0x21, _tq(1))] * 2
    s = p.stats
    assert s["bad_lengths"] >= 1 and s["bytes_dropped"] >= len(garbage)
    assert s["pending"] == len(garbage) - 3  # from its 3rd 0x7E it may still start a frame
    assert p.idle() == [] and p.stats["pending"] == 0
    assert p.stats["bytes_dropped"] == 3 * len(garbage)


def test_bad_crc_is_never_accepted_and_is_counted():
    good = encode_frame(3, codec.MSG.TORQUE_CMD, _tq(3))
    p = FrameParser()
    for i in range(1, len(good)):  # every single-bit error after the sync byte
        for bit in range(8):
            bad = bytearray(good)
            bad[i] ^= 1 << bit
            assert p.feed(bytes(bad)) == []
            p.idle()
    s = p.stats
    assert s["frames"] == 0
    assert s["crc_errors"] + s["bad_lengths"] + s["bad_ids"] + s["truncated"] >= 14 * 8


def test_crc8_mismatch_under_a_good_crc16_is_a_misframe():
    data = bytearray(_tq(7))
    data[7] ^= 0x55
    frame = encode_frame(7, codec.MSG.TORQUE_CMD, bytes(data))
    assert FrameParser().feed(frame) == []
    p = FrameParser(verify_can_crc8=False)  # raw transport, crc8 left to codec.decode
    assert p.feed(frame) == [(7, 0x21, bytes(data))]


def test_truncated_frame_then_good_frame():
    good = encode_frame(4, codec.MSG.TORQUE_CMD, _tq(4))
    short = encode_frame(5, 0x041, b"\x01\x02")
    p = FrameParser()
    assert p.feed(good[:9] + good) == [(4, 0x21, _tq(4))]
    # A short frame behind a truncated one waits for more bytes, or for idle():
    assert p.feed(good[:5] + short) == []
    assert p.idle() == [(5, 0x041, b"\x01\x02")]
    assert p.stats["truncated"] == 1


def test_sequence_gaps_are_counted():
    p = FrameParser()
    for seq in (250, 251, 254, 255, 0, 3):
        p.feed(encode_frame(seq, 0x21, _tq(seq)))
    assert p.stats["frames"] == 6 and p.stats["seq_gaps"] == 2 + 2


def test_random_chunking_does_not_change_the_result():
    rng = random.Random(3)
    frames = [encode_frame(i & 0xFF, codec.MSG.TORQUE_CMD, _tq(i & 0xFF)) for i in range(300)]
    stream = b"".join(f + rng.randbytes(rng.randint(0, 5)) for f in frames)
    whole = FrameParser().feed(stream)
    p = FrameParser()
    parts, pos = [], 0
    while pos < len(stream):
        k = rng.randint(1, 40)
        parts += p.feed(stream[pos:pos + k])
        pos += k
    assert parts == whole and len(whole) >= 299


def test_fuzz_100k_corrupted_and_truncated_frames():
    r = run_fuzz(100_000, seed=20240601)
    assert r["corrupted_frames"] >= 100_000
    assert r["corruption_kinds"]["truncate"] > 5_000
    assert r["accepted_corrupted"] == 0
    # Unstuffed framing: a frame cut right before a final 0x7E byte is completed by the next
    # frame's sync and that next frame is lost; that is the only way to lose an intact frame.
    assert r["intact_frames_lost"] <= r["corrupted_but_bytes_intact_accepted"] <= 20
    s = r["parser"]
    assert s["crc_errors"] > 10_000 and s["bad_lengths"] > 10_000 and s["bytes_dropped"] > 1e6
