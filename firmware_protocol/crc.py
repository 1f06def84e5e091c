"""Table-driven CRCs of the wire protocol.

CRC-8/SAE-J1850 (CAN byte 7): width 8, poly 0x1D, init 0xFF, refin/refout false, xorout 0xFF,
check("123456789") = 0x4B.
CRC-16/CCITT-FALSE (UART frames, a.k.a. CRC-16/IBM-3740): width 16, poly 0x1021, init 0xFFFF,
refin/refout false, xorout 0x0000, check("123456789") = 0x29B1.
"""

from __future__ import annotations

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF
CRC8_CHECK = 0x4B

CRC16_POLY = 0x1021
CRC16_INIT = 0xFFFF
CRC16_XOROUT = 0x0000
CRC16_CHECK = 0x29B1

CHECK_INPUT = b"123456789"


def _table8(poly: int) -> tuple[int, ...]:
    out = []
    for byte in range(256):
        c = byte
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFF if c & 0x80 else (c << 1) & 0xFF
        out.append(c)
    return tuple(out)


def _table16(poly: int) -> tuple[int, ...]:
    out = []
    for byte in range(256):
        c = byte << 8
        for _ in range(8):
            c = ((c << 1) ^ poly) & 0xFFFF if c & 0x8000 else (c << 1) & 0xFFFF
        out.append(c)
    return tuple(out)


CRC8_TABLE = _table8(CRC8_POLY)
CRC16_TABLE = _table16(CRC16_POLY)


def crc8_update(state: int, data: bytes | bytearray | memoryview) -> int:
    """Advance a raw (not yet xor-ed out) CRC-8 register over data."""
    t = CRC8_TABLE
    for b in data:
        state = t[state ^ b]
    return state


def crc8(data: bytes | bytearray | memoryview) -> int:
    """CRC-8/SAE-J1850 of data."""
    t = CRC8_TABLE
    c = CRC8_INIT
    for b in data:
        c = t[c ^ b]
    return c ^ CRC8_XOROUT


def crc16(data: bytes | bytearray | memoryview, init: int = CRC16_INIT) -> int:
    """CRC-16/CCITT-FALSE of data (init may chain a previous raw register)."""
    t = CRC16_TABLE
    c = init
    for b in data:
        c = ((c << 8) & 0xFF00) ^ t[(c >> 8) ^ b]
    return c ^ CRC16_XOROUT


def can_crc8(can_id: int, body7: bytes | bytearray | memoryview) -> int:
    """End-to-end check of a CAN frame: CRC-8 over the id as u16 LE, then bytes 0..6."""
    t = CRC8_TABLE
    c = t[t[CRC8_INIT ^ (can_id & 0xFF)] ^ ((can_id >> 8) & 0xFF)]
    for b in body7:
        c = t[c ^ b]
    return c ^ CRC8_XOROUT


def can_crc8_seed(can_id: int) -> int:
    """Raw CRC-8 register after the two id bytes; lets hot paths skip them per frame."""
    t = CRC8_TABLE
    return t[t[CRC8_INIT ^ (can_id & 0xFF)] ^ ((can_id >> 8) & 0xFF)]
