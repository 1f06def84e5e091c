"""Deterministic fuzz of the UART frame parser: corrupted and truncated frames among good ones.

The stream interleaves, per trial, one intact frame (which must be received), one corrupted
frame and sometimes a run of garbage rich in 0x7E. Every accepted frame must be one that was
sent: an intact frame, or (rarely) a corrupted frame whose bytes still spell the original, e.g.
a 0x7E inserted before its sync, or its last byte 0x7E cut and supplied by the next sync byte.
An accepted frame that was never sent counts as accepted_corrupted and must be 0.
"""

from __future__ import annotations

import random
import time
from collections import Counter
from typing import Any

from .codec import LAYOUTS
from .crc import can_crc8
from .framing import FrameParser, encode_frame

_IDS = sorted(lay.frame_id for lay in LAYOUTS.values())
KINDS = ("bitflip1", "bitflip_multi", "burst", "truncate", "delete", "insert", "swap", "length",
         "random_body")


def _protocol_frame(rng: random.Random, seq: int) -> bytes:
    can_id = rng.choice(_IDS)
    body = rng.randbytes(7)
    return encode_frame(seq, can_id, body + bytes((can_crc8(can_id, body),)))


def _corrupt(rng: random.Random, frame: bytes, kind: str) -> bytes:
    b = bytearray(frame)
    n = len(b)
    if kind == "bitflip1":
        i = rng.randrange(n * 8)
        b[i // 8] ^= 1 << (i % 8)
    elif kind == "bitflip_multi":
        for i in rng.sample(range(n * 8), rng.randint(2, 6)):
            b[i // 8] ^= 1 << (i % 8)
    elif kind == "burst":
        k = rng.randint(1, 4)
        i = rng.randrange(n - k + 1)
        b[i:i + k] = rng.randbytes(k)
    elif kind == "truncate":
        del b[rng.randint(1, n - 1):]
    elif kind == "delete":
        for _ in range(rng.randint(1, 3)):
            del b[rng.randrange(len(b))]
    elif kind == "insert":
        for _ in range(rng.randint(1, 3)):
            b.insert(rng.randint(1, len(b) - 1), rng.randrange(256))
    elif kind == "swap":
        i = rng.randrange(n - 1)
        b[i], b[i + 1] = b[i + 1], b[i]
    elif kind == "length":
        b[1] = rng.randrange(256)
    elif kind == "random_body":
        b[2:] = rng.randbytes(n - 2)
    return bytes(b)


def _garbage(rng: random.Random) -> bytes:
    return bytes(0x7E if rng.random() < 0.2 else rng.randrange(256)
                 for _ in range(rng.randint(1, 20)))


def run_fuzz(n: int = 100_000, seed: int = 20240601, *, verify_can_crc8: bool = True,
             max_chunk: int = 64) -> dict[str, Any]:
    """Build the stream, feed it in random chunks, return the figures."""
    rng = random.Random(seed)
    parts: list[bytes] = []
    sent: Counter[tuple[int, int, bytes]] = Counter()
    victims: Counter[tuple[int, int, bytes]] = Counter()
    kinds: Counter[str] = Counter()
    seq = 0
    for _ in range(n):
        if rng.random() < 0.05:  # a short (non-protocol) frame now and then: LEN 0..7
            can_id = rng.randrange(0x800)
            good = encode_frame(seq, can_id, rng.randbytes(rng.randint(0, 7)))
        else:
            good = _protocol_frame(rng, seq)
        sent[(good[2], good[3] | good[4] << 8, good[5:-2])] += 1
        parts.append(good)
        seq = (seq + 1) & 0xFF
        victim = _protocol_frame(rng, rng.randrange(256))
        while True:
            kind = rng.choice(KINDS)
            bad = _corrupt(rng, victim, kind)
            if bad != victim:
                break
        kinds[kind] += 1
        victims[(victim[2], victim[3] | victim[4] << 8, victim[5:-2])] += 1
        parts.append(bad)
        if rng.random() < 0.2:
            parts.append(_garbage(rng))
    stream = b"".join(parts)
    parser = FrameParser(verify_can_crc8=verify_can_crc8)
    got: list[tuple[int, int, bytes]] = []
    t0 = time.perf_counter()
    pos = 0
    while pos < len(stream):
        k = rng.randint(1, max_chunk)
        got.extend(parser.feed(stream[pos:pos + k]))
        pos += k
    got.extend(parser.idle())
    elapsed = time.perf_counter() - t0
    remaining = Counter(sent)
    accepted_corrupted = 0
    reconstructed = 0
    for f in got:
        if remaining[f] > 0:
            remaining[f] -= 1
        elif victims[f] > 0:
            victims[f] -= 1
            reconstructed += 1
        else:
            accepted_corrupted += 1
    return {
        "seed": seed,
        "corrupted_frames": n,
        "corruption_kinds": dict(sorted(kinds.items())),
        "intact_frames_sent": n,
        "intact_frames_received": n - sum(remaining.values()),
        "intact_frames_lost": sum(remaining.values()),
        "corrupted_but_bytes_intact_accepted": reconstructed,
        "accepted_corrupted": accepted_corrupted,
        "stream_bytes": len(stream),
        "parser": parser.stats,
        "verify_can_crc8": verify_can_crc8,
        "parse_seconds": round(elapsed, 3),
        "parse_mb_per_s": round(len(stream) / elapsed / 1e6, 2),
    }
