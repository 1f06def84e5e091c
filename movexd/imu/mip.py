"""MIP packet codec (pure, no I/O): checksum, packet building and a streaming parser.

A packet is ``75 65 | descriptor set | payload length | fields | checksum MSB LSB`` where each
field is ``length descriptor data`` and the length counts its own two header bytes. The
checksum is a pair of 8-bit running sums over every byte from the first sync byte to the end of
the payload (see docs/imu.md).
"""

from __future__ import annotations

import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Protocol

SYNC1 = 0x75
SYNC2 = 0x65
SYNC = bytes((SYNC1, SYNC2))
HEADER_LEN = 4
CHECKSUM_LEN = 2
MAX_PAYLOAD_LEN = 255
MAX_PACKET_LEN = HEADER_LEN + MAX_PAYLOAD_LEN + CHECKSUM_LEN
FIELD_HEADER_LEN = 2


class MipFormatError(ValueError):
    """A packet or field cannot be built as asked (too long, bad descriptor)."""


# Adler-32 started from 0 computes exactly MIP's two sums (a = byte sum, b = sum of the running
# a) before its modulo 65521; over 22 bytes neither can reach 65521 (b <= 255 * 22 * 23 / 2), so
# per 22-byte piece zlib gives the true sums in C and the pieces are combined here.
_ADLER_SPAN = 22


def checksum_range(buf: bytes | bytearray | memoryview, start: int, end: int) -> int:
    """MIP checksum of buf[start:end] (sync bytes to end of payload), 16 bits, MSB first."""
    a = b = 0
    adler = zlib.adler32
    p = start
    while p < end:
        q = p + _ADLER_SPAN if p + _ADLER_SPAN < end else end
        v = adler(buf[p:q], 0)
        b += (v >> 16) + (q - p) * a
        a += v & 0xFFFF
        p = q
    return ((a & 0xFF) << 8) | (b & 0xFF)


def checksum(data: bytes | bytearray | memoryview) -> int:
    """MIP checksum of ``data``: ``a`` is the byte sum and ``b`` the sum of the running values
    of ``a``, each mod 256; returned as ``a << 8 | b``."""
    return checksum_range(data, 0, len(data))


def build_field(descriptor: int, data: bytes = b"") -> bytes:
    if not 0 <= descriptor <= 0xFF:
        raise MipFormatError(f"field descriptor must be 0..255, got {descriptor!r}")
    length = len(data) + FIELD_HEADER_LEN
    if length > MAX_PAYLOAD_LEN:
        raise MipFormatError(f"field 0x{descriptor:02X} is {length} B; a field is at most 255 B")
    return bytes((length, descriptor)) + data


def build_packet(descriptor_set: int, fields: Iterable[bytes] | bytes) -> bytes:
    """A complete packet from already-built fields (see build_field)."""
    if not 0 <= descriptor_set <= 0xFF:
        raise MipFormatError(f"descriptor set must be 0..255, got {descriptor_set!r}")
    payload = fields if isinstance(fields, bytes | bytearray) else b"".join(fields)
    if len(payload) > MAX_PAYLOAD_LEN:
        raise MipFormatError(
            f"payload is {len(payload)} B; a MIP payload is at most {MAX_PAYLOAD_LEN} B"
        )
    head = bytes((SYNC1, SYNC2, descriptor_set, len(payload))) + payload
    ck = checksum(head)
    return head + bytes((ck >> 8, ck & 0xFF))


def split_fields(payload: bytes | memoryview) -> list[tuple[int, bytes]] | None:
    """``[(descriptor, data), ...]`` if the fields tile the payload exactly, else None."""
    out: list[tuple[int, bytes]] = []
    i = 0
    n = len(payload)
    while i < n:
        if n - i < FIELD_HEADER_LEN:
            return None
        flen = payload[i]
        if flen < FIELD_HEADER_LEN or i + flen > n:
            return None
        out.append((payload[i + 1], bytes(payload[i + 2 : i + flen])))
        i += flen
    return out


@dataclass(frozen=True, slots=True)
class Packet:
    descriptor_set: int
    fields: tuple[tuple[int, bytes], ...]
    raw: bytes

    def field(self, descriptor: int) -> bytes | None:
        for d, data in self.fields:
            if d == descriptor:
                return data
        return None


def parse_packet(raw: bytes) -> Packet:
    """Parse one complete packet, raising MipFormatError naming what is wrong."""
    if len(raw) < HEADER_LEN + CHECKSUM_LEN:
        raise MipFormatError(f"packet is {len(raw)} B; the shortest packet is 6 B")
    if raw[0] != SYNC1 or raw[1] != SYNC2:
        raise MipFormatError(f"packet starts {raw[:2].hex()}, expected sync 7565")
    plen = raw[3]
    if len(raw) != HEADER_LEN + plen + CHECKSUM_LEN:
        raise MipFormatError(
            f"packet is {len(raw)} B but its payload length byte says {plen} (total {plen + 6} B)"
        )
    end = HEADER_LEN + plen
    got = (raw[end] << 8) | raw[end + 1]
    want = checksum(raw[:end])
    if got != want:
        raise MipFormatError(f"bad checksum: packet has {got:04X}, computed {want:04X}")
    fields = split_fields(raw[HEADER_LEN:end])
    if fields is None:
        raise MipFormatError("field lengths do not tile the payload")
    return Packet(raw[2], tuple(fields), bytes(raw))


@dataclass(slots=True)
class ParserCounters:
    packets: int = 0
    checksum_errors: int = 0
    malformed_packets: int = 0  # checksum passed but the fields do not tile the payload
    truncated_packets: int = 0  # a header cut short by a complete packet after it
    bytes_skipped: int = 0  # every byte not part of a yielded packet
    bytes_in: int = 0


class FastPath(Protocol):
    """Takes the packets of one descriptor set in place (see movexd.imu.layout)."""

    descriptor_set: int

    def take(self, buf: bytearray, pos: int, recv_ns: int) -> bool: ...
    def take_packet(self, packet: Packet, recv_ns: int) -> None: ...


class StreamParser:
    """Turns arbitrary byte chunks into packets, resyncing after garbage or bad checksums.

    ``feed(chunk)`` returns the complete packets found so far (possibly none). A bad candidate
    advances the search by one byte, so a real packet hidden inside a misframed one is still
    found. Nothing that fails the checksum or the field structure is ever returned.

    With a ``fast`` path, packets of its descriptor set are not returned: each one whose
    checksum passed goes to ``fast.take(buf, pos, recv_ns)``, which decodes it in place when it
    has the expected layout, else (field structure checked) to ``fast.take_packet``.
    """

    __slots__ = ("_buf", "counters", "fast")

    def __init__(self, fast: FastPath | None = None) -> None:
        self._buf = bytearray()
        self.counters = ParserCounters()
        self.fast = fast

    @property
    def pending(self) -> int:
        """Bytes held waiting for the rest of a packet."""
        return len(self._buf)

    def reset(self) -> None:
        self.counters.bytes_skipped += len(self._buf)
        self._buf.clear()

    def feed(self, chunk: bytes | bytearray | memoryview, recv_ns: int = 0) -> list[Packet]:
        buf = self._buf
        c = self.counters
        fast = self.fast
        fast_set = fast.descriptor_set if fast is not None else -1
        c.bytes_in += len(chunk)
        buf += chunk
        out: list[Packet] = []
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                # Keep a trailing 0x75: it may be the first half of the next sync.
                keep = n - 1 if n > pos and buf[n - 1] == SYNC1 else n
                c.bytes_skipped += keep - pos
                pos = keep
                break
            c.bytes_skipped += start - pos
            pos = start
            if n - pos < HEADER_LEN:
                break
            end = pos + HEADER_LEN + buf[pos + 3]
            if n < end + CHECKSUM_LEN:
                # Incomplete. If a complete valid packet already starts after this header, the
                # header is a fragment (e.g. a corrupt length byte): drop it now rather than
                # hold good packets back until up to 261 bytes have arrived.
                if _valid_packet_follows(buf, pos + 1, n):
                    c.truncated_packets += 1
                    c.bytes_skipped += 1
                    pos += 1
                    continue
                break
            if ((buf[end] << 8) | buf[end + 1]) != checksum_range(buf, pos, end):
                c.checksum_errors += 1
                c.bytes_skipped += 1
                pos += 1
                continue
            stop = end + CHECKSUM_LEN
            if buf[pos + 2] == fast_set and fast.take(buf, pos, recv_ns):  # type: ignore[union-attr]
                c.packets += 1
                pos = stop
                continue
            head = buf[pos:end]
            fields = split_fields(memoryview(head)[HEADER_LEN:])
            if fields is None:
                c.malformed_packets += 1
                c.bytes_skipped += 1
                pos += 1
                continue
            packet = Packet(buf[pos + 2], tuple(fields), bytes(buf[pos:stop]))
            c.packets += 1
            pos = stop
            if packet.descriptor_set == fast_set:
                fast.take_packet(packet, recv_ns)  # type: ignore[union-attr]
            else:
                out.append(packet)
        if pos:
            del buf[:pos]
        return out


def _valid_packet_follows(buf: bytearray, start: int, n: int) -> bool:
    """Whether a complete packet with a good checksum and field structure starts in buf[start:n]."""
    q = buf.find(SYNC, start)
    while 0 <= q <= n - HEADER_LEN - CHECKSUM_LEN:
        end = q + HEADER_LEN + buf[q + 3]
        if end + CHECKSUM_LEN <= n:
            if ((buf[end] << 8) | buf[end + 1]) == checksum_range(buf, q, end) and (
                split_fields(memoryview(buf[q:end])[HEADER_LEN:]) is not None
            ):
                return True
        q = buf.find(SYNC, q + 1)
    return False
