"""UART framing of CAN-layout messages, and a resynchronising stream parser.

Frame (7 + LEN bytes, at most 15)::

    0x7E | LEN | SEQ | ID lo | ID hi | DATA[0..LEN-1] | CRC hi | CRC lo

- ``LEN`` counts the DATA bytes only: 0..8 (protocol messages all use 8).
- ``SEQ`` is the sender's frame counter (+1 mod 256 per frame; gaps are counted, never retried).
- ``ID`` is the 11-bit CAN id as u16 little-endian; values above 0x7FF are invalid.
- ``CRC`` is CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0, check
  0x29B1) over LEN, SEQ, ID and DATA (everything after the sync byte, before the CRC). It is the
  one big-endian field: sent high byte first, so the CRC over LEN..CRC-lo is 0.
- No byte stuffing: 0x7E may occur inside a frame. The parser treats every 0x7E as a candidate
  start; a candidate with LEN > 8, ID > 0x7FF, a CRC-16 mismatch, or (when LEN == 8 and
  ``verify_can_crc8``) a wrong CAN crc8 in byte 7 is rejected and the search restarts at the
  byte after that 0x7E, so a good frame hidden behind garbage or a truncated frame is found.
  Checking the CAN crc8 too makes a misframed candidate pass with probability 2^-24, not 2^-16.

``FrameParser.scan`` hands each frame to a sink as (can_id, buffer, offset, length, rx_ns),
without copying it (the link's non-blocking read path decodes it in place); ``feed`` returns
copies and is what tools and tests use.
"""

from __future__ import annotations

from binascii import crc_hqx
from collections.abc import Callable

from .crc import CRC8_TABLE

SYNC = 0x7E
HEADER_LEN = 5  # sync, len, seq, id lo, id hi
OVERHEAD = 7  # header + 2 CRC bytes
MAX_DATA = 8
MAX_FRAME = OVERHEAD + MAX_DATA


class FramingError(ValueError):
    """A frame cannot be built from the given seq / id / data."""


# binascii.crc_hqx(data, 0xFFFF) is CRC-16/CCITT-FALSE computed in C; tests check it against
# the table-driven crc.crc16 that the firmware's generated code mirrors.
def encode_frame(seq: int, can_id: int, data: bytes | bytearray) -> bytes:
    """One UART frame carrying (can_id, data). Raises FramingError on bad arguments."""
    if not 0 <= seq <= 0xFF:
        raise FramingError(f"seq {seq!r} outside [0, 255]")
    if not 0 <= can_id <= 0x7FF:
        raise FramingError(f"can_id 0x{can_id:X} is not an 11-bit id [0, 0x7FF]")
    n = len(data)
    if n > MAX_DATA:
        raise FramingError(f"data length {n}, allowed 0..{MAX_DATA}")
    frame = bytearray((SYNC, n, seq, can_id & 0xFF, can_id >> 8))
    frame += data
    c = crc_hqx(frame[1:], 0xFFFF)
    frame.append(c >> 8)
    frame.append(c & 0xFF)
    return bytes(frame)


class FrameParser:
    """Incremental parser: feed arbitrary chunks, get the valid frames back.

    ``stats`` counts: frames (accepted), crc_errors (CRC-16 mismatch), crc8_errors (CRC-16 fine
    but CAN crc8 wrong), bad_lengths (LEN > 8), bad_ids (ID > 0x7FF), bytes_dropped (bytes not
    part of an accepted frame), seq_gaps (frames missing according to SEQ), truncated
    (candidates abandoned by ``idle()``), pending (bytes held for an incomplete candidate).

    Without byte stuffing a truncated frame holds the parser until enough later bytes arrive to
    fail its CRC; a transport that sees the line idle (e.g. no byte for 2 frame times) calls
    ``idle()`` so a good frame queued behind a truncated one is not delayed.
    """

    def __init__(self, *, verify_can_crc8: bool = True) -> None:
        self.verify_can_crc8 = verify_can_crc8
        self._buf = bytearray()
        self._last_seq: int | None = None
        self.frames = 0
        self.crc_errors = 0
        self.crc8_errors = 0
        self.bad_lengths = 0
        self.bad_ids = 0
        self.bytes_dropped = 0
        self.seq_gaps = 0
        self.truncated = 0

    @property
    def stats(self) -> dict[str, int]:
        return {
            "frames": self.frames, "crc_errors": self.crc_errors, "crc8_errors": self.crc8_errors,
            "bad_lengths": self.bad_lengths, "bad_ids": self.bad_ids,
            "bytes_dropped": self.bytes_dropped, "seq_gaps": self.seq_gaps,
            "truncated": self.truncated, "pending": len(self._buf),
        }

    def reset(self) -> None:
        """Forget buffered bytes and the sequence history (counters are kept)."""
        self.bytes_dropped += len(self._buf)
        self._buf.clear()
        self._last_seq = None

    def idle(self) -> list[tuple[int, int, bytes]]:
        """The line went quiet: abandon incomplete candidates, return frames found behind them."""
        out: list[tuple[int, int, bytes]] = []
        while self._buf:
            self.truncated += 1
            self.bytes_dropped += 1
            del self._buf[:1]
            out.extend(self.feed(b""))
        return out

    def feed(self, chunk: bytes | bytearray | memoryview) -> list[tuple[int, int, bytes]]:
        """Add received bytes; return the frames completed by them as (seq, can_id, data)."""
        out: list[tuple[int, int, bytes]] = []

        def collect(can_id: int, buf: bytearray, off: int, n: int, _rx: int) -> None:
            out.append((buf[off - 3], can_id, bytes(buf[off:off + n])))

        self.scan(chunk, collect, 0)
        return out

    def scan(self, chunk: bytes | bytearray | memoryview, sink: FrameSink, rx_ns: int) -> int:
        """Add received bytes and call ``sink(can_id, buf, off, length, rx_ns)`` for every frame
        they complete, its data being ``buf[off:off + length]`` (valid during the call only: no
        copy is made). Returns the number of frames delivered."""
        buf = self._buf
        buf += chunk
        p = 0
        n_buf = len(buf)
        t8 = CRC8_TABLE
        check8 = self.verify_can_crc8
        delivered = 0
        try:
            while True:
                i = buf.find(SYNC, p)
                if i < 0:
                    self.bytes_dropped += n_buf - p
                    p = n_buf
                    break
                self.bytes_dropped += i - p
                p = i
                if n_buf - p < 2:
                    break
                n = buf[p + 1]
                if n > MAX_DATA:
                    self.bad_lengths += 1
                    self.bytes_dropped += 1
                    p += 1
                    continue
                end = p + OVERHEAD + n
                if end > n_buf:
                    break
                lo = buf[p + 3]
                hi = buf[p + 4]
                if hi > 7:  # id > 0x7FF
                    self.bad_ids += 1
                    self.bytes_dropped += 1
                    p += 1
                    continue
                if crc_hqx(buf[p + 1:end], 0xFFFF):  # residue 0 over LEN..CRC lo
                    self.crc_errors += 1
                    self.bytes_dropped += 1
                    p += 1
                    continue
                d0 = p + HEADER_LEN
                if n == 8 and check8 and (t8[t8[t8[t8[t8[t8[t8[t8[t8[0xFF ^ lo] ^ hi] ^ buf[d0]]
                                          ^ buf[d0 + 1]] ^ buf[d0 + 2]] ^ buf[d0 + 3]]
                                          ^ buf[d0 + 4]] ^ buf[d0 + 5]] ^ buf[d0 + 6]]
                                          ^ 0xFF) != buf[d0 + 7]:
                    self.crc8_errors += 1
                    self.bytes_dropped += 1
                    p += 1
                    continue
                seq = buf[p + 2]
                last = self._last_seq
                if last is not None:
                    gap = (seq - last - 1) & 0xFF
                    if gap != 0xFF:  # 0xFF means a repeated SEQ (sender restart), not 255 losses
                        self.seq_gaps += gap
                self._last_seq = seq
                self.frames += 1
                p = end
                delivered += 1
                sink(lo | hi << 8, buf, d0, n, rx_ns)
        finally:
            if p:
                del buf[:p]
        return delivered


FrameSink = Callable[[int, bytearray, int, int, int], None]
"""Receives one frame: (can_id, buffer, offset of its data, data length, rx_ns)."""
