"""Fuzz the MIP streaming parser and decoders: ``python -m movexd.imu.fuzz --n 1000000``.

Two campaigns, each of ``n`` chunks fed to one StreamParser:
  random     chunks of random bytes (with sync pairs sprinkled in to provoke framing);
  corrupted  a stream of real packets (data, commands, replies) with garbage between them and
             corruptions (bit flips, inserted, deleted and repeated bytes, truncation), cut at
             random points into chunks.
Every yielded packet is decoded (decode_packet, sample_from_packet). Failures: an exception,
a packet from the random campaign, or a packet in the corrupted campaign that is not byte-for-
byte one of the packets built (a corruption can leave its original intact, e.g. an inserted
sync pair in front of it; yielding that original is right).
Also reported: intact packets that were not recovered.
"""

from __future__ import annotations

import argparse
import random
import sys
import time
from dataclasses import dataclass

from . import commands as cmd
from .fields import FILTER_SET, SENSOR_SET, SPECS, decode_packet
from .mip import SYNC, StreamParser, build_field, build_packet
from .sample import sample_from_packet


@dataclass
class FuzzResult:
    campaign: str
    chunks: int
    bytes: int
    packets_yielded: int
    intact_sent: int
    intact_recovered: int
    corrupted_sent: int
    bad_accepted: int  # yielded but not an intact original: must be 0
    exceptions: int
    checksum_errors: int
    bytes_skipped: int
    seconds: float

    def line(self) -> str:
        return (
            f"{self.campaign}: {self.chunks} chunks, {self.bytes} B, {self.packets_yielded} "
            f"packets yielded, intact {self.intact_recovered}/{self.intact_sent} recovered, "
            f"{self.corrupted_sent} corrupted sent, {self.bad_accepted} bad accepted, "
            f"{self.exceptions} exceptions, {self.checksum_errors} checksum errors, "
            f"{self.bytes_skipped} B skipped, {self.seconds:.1f} s"
        )


def random_packet(rng: random.Random) -> bytes:
    """A valid packet: data set with random known/unknown fields, or a command/reply."""
    kind = rng.random()
    if kind < 0.7:
        dset = rng.choice((SENSOR_SET, FILTER_SET))
        keys = [k for k in SPECS if k[0] == dset]
        fields = []
        size = 0
        for _ in range(rng.randint(1, 6)):
            if rng.random() < 0.1:
                d, data = rng.randrange(256), rng.randbytes(rng.randint(0, 20))
            else:
                k = rng.choice(keys)
                d, data = k[1], rng.randbytes(SPECS[k].size)
            if size + len(data) + 2 > 255:
                break
            fields.append(build_field(d, data))
            size += len(data) + 2
        return build_packet(dset, fields)
    if kind < 0.85:
        c = rng.choice(
            [
                cmd.ping(),
                cmd.idle(),
                cmd.resume(),
                cmd.device_info(),
                cmd.base_rate(FILTER_SET),
                cmd.message_format(FILTER_SET, [(3, 1), (0x0E, 1)]),
                cmd.stream_enable(SENSOR_SET, True),
                cmd.uart_baud(921600),
            ]
        )
        return c.to_bytes()
    dset = rng.choice((0x01, 0x0C, 0x0D, 0x83, 0xFF))
    fields = [build_field(0xF1, bytes((rng.randrange(256), rng.randrange(6))))]
    if rng.random() < 0.5:
        fields.append(
            build_field(
                rng.choice((0x81, 0x83, 0x8A, 0x80, 0x85, 0x87)),
                rng.randbytes(rng.choice((2, 4, 82, 7))),
            )
        )
    return build_packet(dset, fields)


FLIP_OPS = ("flip", "substitute")
FRAMING_OPS = ("insert", "delete", "truncate", "sync")


def corrupt(
    rng: random.Random, pkt: bytes, mutations: int = 1, ops: tuple[str, ...] = FLIP_OPS
) -> bytes:
    """``pkt`` with ``mutations`` random errors drawn from ``ops``."""
    b = bytearray(pkt)
    for _ in range(mutations):
        op = rng.choice(ops)
        i = rng.randrange(len(b)) if b else 0
        if op == "flip" and b:
            b[i] ^= 1 << rng.randrange(8)
        elif op == "substitute" and b:
            b[i] = (b[i] + rng.randrange(1, 256)) & 0xFF
        elif op == "insert":
            b.insert(i, rng.randrange(256))
        elif op == "delete" and len(b) > 1:
            del b[i]
        elif op == "truncate" and b:
            del b[i:]
        else:
            b[i:i] = SYNC
    return bytes(b)


def _check(packets: list, ok: set[bytes] | None, res: FuzzResult, recovered: list[bytes]) -> None:
    for p in packets:
        res.packets_yielded += 1
        try:
            decode_packet(p)
            sample_from_packet(p, 0)
        except Exception:  # noqa: BLE001 - counting is the point
            res.exceptions += 1
        if ok is None or p.raw not in ok:
            res.bad_accepted += 1
        else:
            recovered.append(p.raw)


def run_random(n: int, seed: int = 1) -> FuzzResult:
    rng = random.Random(seed)
    parser = StreamParser()
    res = FuzzResult("random", n, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.0)
    t0 = time.perf_counter()
    for _ in range(n):
        chunk = bytearray(rng.randbytes(rng.randint(1, 300)))
        for _ in range(rng.randint(0, 3)):
            i = rng.randrange(len(chunk) + 1)
            chunk[i:i] = SYNC + bytes((rng.randrange(256), rng.randrange(256)))
        res.bytes += len(chunk)
        try:
            _check(parser.feed(bytes(chunk)), None, res, [])
        except Exception:  # noqa: BLE001
            res.exceptions += 1
    res.seconds = time.perf_counter() - t0
    res.checksum_errors = parser.counters.checksum_errors
    res.bytes_skipped = parser.counters.bytes_skipped
    return res


def run_corrupted(
    n: int,
    seed: int = 2,
    max_mutations: int = 1,
    ops: tuple[str, ...] = FLIP_OPS,
    name: str = "corrupted",
) -> FuzzResult:
    """Packets with 1..max_mutations errors each, from ``ops``, between intact ones.

    One changed byte always changes the first checksum sum, so FLIP_OPS with one mutation must
    never get through. Framing errors (bytes inserted or lost) make the parser check a window
    that is not the packet, which a 16-bit checksum passes with probability about 2**-16;
    several errors per packet can cancel (two flips of bit 7 an even distance apart leave both
    sums unchanged). Those campaigns measure the residual of the device's checksum.
    """
    rng = random.Random(seed)
    parser = StreamParser()
    res = FuzzResult(name, n, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0.0)
    genuine: set[bytes] = set()  # every packet built, whether sent intact or corrupted
    sent_intact: list[bytes] = []
    recovered: list[bytes] = []
    pending = bytearray()
    t0 = time.perf_counter()
    chunks = 0
    while chunks < n:
        # Build a stretch of stream, then cut it into chunks.
        for _ in range(rng.randint(1, 8)):
            pkt = random_packet(rng)
            genuine.add(pkt)
            r = rng.random()
            if r < 0.5:
                sent_intact.append(pkt)
                pending += pkt
            elif r < 0.9:
                res.corrupted_sent += 1
                pending += corrupt(rng, pkt, rng.randint(1, max_mutations), ops)
            else:
                pending += rng.randbytes(rng.randint(1, 40))
        while pending and chunks < n:
            k = min(len(pending), rng.randint(1, 120))
            chunk = bytes(pending[:k])
            del pending[:k]
            chunks += 1
            res.bytes += len(chunk)
            try:
                _check(parser.feed(chunk), genuine, res, recovered)
            except Exception:  # noqa: BLE001
                res.exceptions += 1
    # Drain: a corrupted length byte may hold back the packets behind it until more bytes come.
    _check(parser.feed(bytes(pending) + bytes(MAX_DRAIN)), genuine, res, recovered)
    res.seconds = time.perf_counter() - t0
    # Count recovered intact packets as a multiset match against those sent.
    sent_counts: dict[bytes, int] = {}
    for p in sent_intact:
        sent_counts[p] = sent_counts.get(p, 0) + 1
    got = 0
    for p in recovered:
        if sent_counts.get(p, 0) > 0:
            sent_counts[p] -= 1
            got += 1
    res.intact_sent = len(sent_intact)
    res.intact_recovered = got
    res.checksum_errors = parser.counters.checksum_errors
    res.bytes_skipped = parser.counters.bytes_skipped
    return res


MAX_DRAIN = 262  # zero bytes to flush a parser waiting on a long (corrupt) payload length


def fuzz_field_decoders(n: int, seed: int = 3) -> int:
    """Decode random data of random length for every known field; returns exceptions."""
    rng = random.Random(seed)
    errors = 0
    keys = list(SPECS)
    for _ in range(n):
        dset, d = rng.choice(keys)
        size = SPECS[(dset, d)].size
        data = rng.randbytes(size if rng.random() < 0.8 else rng.randint(0, 40))
        pkt = build_packet(dset, build_field(d, data))
        try:
            p = StreamParser().feed(pkt)[0]
            decode_packet(p)
            sample_from_packet(p, 0)
        except Exception:  # noqa: BLE001
            errors += 1
    return errors


RESIDUAL_LIMIT = 1e-4  # per corrupted packet; 2**-16 = 1.5e-5 is the checksum's own figure


def run_all(n: int, seed: int = 1) -> tuple[list[FuzzResult], list[FuzzResult]]:
    """(must-pass campaigns, residual campaigns)."""
    strict = [run_random(n, seed), run_corrupted(n, seed + 1, 1, FLIP_OPS, "corrupted-flip")]
    residual = [
        run_corrupted(n, seed + 2, 1, FRAMING_OPS, "corrupted-framing"),
        run_corrupted(n, seed + 3, 3, FLIP_OPS + FRAMING_OPS, "corrupted-multi"),
    ]
    return strict, residual


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m movexd.imu.fuzz", description=__doc__)
    ap.add_argument("--n", type=int, default=100_000, help="chunks per campaign")
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args(argv)
    if a.n < 1:
        ap.error("--n must be >= 1")
    strict, residual = run_all(a.n, a.seed)
    failures = 0
    for r in strict:
        print(r.line())
        failures += r.bad_accepted + r.exceptions
    for r in residual:
        rate = r.bad_accepted / max(1, r.corrupted_sent)
        print(r.line())
        print(f"  checksum residual: {rate:.1e} per corrupted packet (limit {RESIDUAL_LIMIT:g})")
        failures += r.exceptions + (rate > RESIDUAL_LIMIT)
    field_errors = fuzz_field_decoders(a.n // 10, a.seed + 4)
    print(f"field decoders: {a.n // 10} random fields, {field_errors} exceptions")
    failures += field_errors
    print("fuzz: PASS" if failures == 0 else f"fuzz: FAIL ({failures} failures)")
    return 0 if failures == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
