"""CRC parameters and check values (the firmware and the docs quote the same numbers)."""

import random

from firmware_protocol import crc


def _bitwise(data: bytes, width: int, poly: int, init: int, xorout: int) -> int:
    """Reference CRC without tables (MSB first, no reflection)."""
    top = 1 << (width - 1)
    mask = (1 << width) - 1
    c = init
    for b in data:
        c ^= b << (width - 8)
        for _ in range(8):
            c = ((c << 1) ^ poly) & mask if c & top else (c << 1) & mask
    return c ^ xorout


def test_check_values():
    assert crc.crc8(b"123456789") == 0x4B == crc.CRC8_CHECK
    assert crc.crc16(b"123456789") == 0x29B1 == crc.CRC16_CHECK


def test_empty_input_gives_init_xor_out():
    assert crc.crc8(b"") == 0xFF ^ 0xFF
    assert crc.crc16(b"") == 0xFFFF


def test_tables_agree_with_bitwise_reference():
    rng = random.Random(7)
    for n in range(200):
        data = bytes(rng.randrange(256) for _ in range(n % 17))
        assert crc.crc8(data) == _bitwise(data, 8, 0x1D, 0xFF, 0xFF)
        assert crc.crc16(data) == _bitwise(data, 16, 0x1021, 0xFFFF, 0x0000)


def test_crc16_chains():
    data = b"hello, exoskeleton"
    raw = crc.crc16(data[:5]) ^ crc.CRC16_XOROUT
    assert crc.crc16(data[5:], init=raw) == crc.crc16(data)


def test_can_crc8_covers_id_little_endian_then_body():
    body = bytes(range(7))
    for can_id in (0x011, 0x021, 0x031, 0x7FF):
        assert crc.can_crc8(can_id, body) == crc.crc8(can_id.to_bytes(2, "little") + body)
    assert crc.can_crc8(0x031, body) != crc.can_crc8(0x032, body)


def test_stdlib_crc_hqx_used_by_the_framing_is_crc16_ccitt_false():
    import binascii

    rng = random.Random(11)
    for n in range(100):
        data = rng.randbytes(n)
        assert binascii.crc_hqx(data, 0xFFFF) == crc.crc16(data)
