"""Decode cost per frame / per IMU packet, before and after the in-place decode (issue 12 item 3).

"before" is this repository at the base revision (default: the merge base with main), exported
to a temporary directory with ``git archive``; "after" is the working tree. Each case runs in
its own worker process on one tree at a time, the trees alternating round by round, so both
see the same machine state. Every call is timed on its own (perf_counter_ns, the timer's own
cost subtracted); the table gives the median and p99 per frame (JOINT_STATE pair cases: per
call / 2) or per packet, and the after/before ratio of the medians.

    python bench/decode_bench.py [--rounds 5] [--n 20000] [--base REV] [--callgrind]
                                 [--json OUT]

``--callgrind`` also counts instructions under valgrind (deterministic, unlike the clock on a
shared machine): each case runs n calls once as measured and once with the call replaced by
the cheapest way to take its input off (nothing, a raw os.read, or a queue get); the
difference divided by n is the call's user-space instructions (system calls count only their
user-space side).

Cases (what one call does):
  uart_pair         2 UART frames (a JOINT_STATE pair) from a chunk in memory to decoded state
                    (before: FrameParser.feed -> Received -> Stm32Client._on_frame ->
                    JointStates; after: FrameParser.scan -> Stm32Client._on_body -> JointPair)
  uart_pair_io      the same through a pipe, with the system calls of one wake-up (before: the
                    reader thread's receive() loop; after: select + read_available())
  can_pair          a pair waiting on python-can's virtual bus to decoded state (before:
                    receive() loop; after: select on the wake-up eventfd + read_available())
  can_send          one virtual-bus send as the simulated board makes it (after: it also
                    signals the receiver's wake-up eventfd)
  imu_packet        one filter packet as the session streams it (before: 4 fields, 64 B, the
                    generic decoder -> ImuSample; after: 3 fields, 50 B, the precompiled
                    layout -> ImuState)
  imu_packet_4f     the 64 B 4-field packet both times: the precompiled layout alone
  imu_packet_io     one packet through a pipe (before: the reader thread's select + read +
                    feed; after: select + read_available())
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CASES = ("uart_pair", "uart_pair_io", "can_pair", "can_send", "imu_packet", "imu_packet_4f",
         "imu_packet_io")
PER_CALL = {"uart_pair": 2, "uart_pair_io": 2, "can_pair": 2}  # frames per call; else 1


# ------------------------------------------------------------------------------ worker side
# Runs inside a worker process whose sys.path starts with the tree under test. Each builder
# returns (prepare, call[, discard]): prepare() is untimed (puts input where the call finds
# it); discard() takes that input off at the least cost (for instruction counts).

def _has_cycle_api() -> bool:
    from firmware_protocol.client import Stm32Client

    return hasattr(Stm32Client, "read_available")


class _NullLink:
    name = "bench"
    crc8_verified = True  # as UartTransport: its parser checked the crc8
    stats: dict[str, int] = {}

    def send(self, can_id, data):
        pass

    def receive(self, timeout_s=None):
        return None

    def fileno(self):
        return None

    def close(self):
        pass


def _uart_chunks() -> list[bytes]:
    from firmware_protocol import codec, framing

    out = []
    for k in range(256):
        a = codec.encode_joint_state("L", 0.1 + k * 1e-4, -1.2, 0.5, k)
        b = codec.encode_joint_state("R", -0.2, 2.5, -0.25, k)
        out.append(framing.encode_frame((2 * k) & 0xFF, *a) +
                   framing.encode_frame((2 * k + 1) & 0xFF, *b))
    return out


def _client(transport, after: bool):
    from firmware_protocol.client import Stm32Client

    return Stm32Client(transport, snapshots=False) if after else Stm32Client(transport)


def build_uart_pair(after: bool):
    from firmware_protocol.framing import FrameParser

    chunks = _uart_chunks()
    parser = FrameParser()
    client = _client(_NullLink(), after)
    state = {"i": 0}

    def prepare():
        state["i"] = (state["i"] + 1) & 0xFF

    if after:
        sink = client._on_body

        def call():
            parser.scan(chunks[state["i"]], sink, 1)
    else:
        from firmware_protocol.transport.base import Received

        on_frame = client._on_frame

        def call():
            for _seq, cid, data in parser.feed(chunks[state["i"]]):
                on_frame(Received(cid, data, 1))
    return prepare, call


def build_uart_pair_io(after: bool):
    import select

    from firmware_protocol.transport.uart import UartTransport

    chunks = _uart_chunks()
    r, w = os.pipe()
    t = UartTransport(r, name="pipe")
    client = _client(t, after)
    state = {"i": 0}

    def prepare():
        state["i"] = (state["i"] + 1) & 0xFF
        os.write(w, chunks[state["i"]])

    if after:
        def call():
            select.select([r], [], [], 0.1)
            client.read_available()
    else:
        on_frame = client._on_frame

        def call():  # the old reader thread's loop body after its blocking wait
            rx = t.receive(0.1)
            while rx is not None:
                on_frame(rx)
                rx = t.receive(0.0)
    return prepare, call, lambda: os.read(r, 4096)


def _virtual_pair(after: bool):
    import uuid

    from firmware_protocol.transport.can import CanTransport

    ch = "bench-" + uuid.uuid4().hex[:8]
    board = CanTransport(interface="virtual", channel=ch)
    host = CanTransport(interface="virtual", channel=ch)
    fd = host.fileno() if after else None  # after: installs the delivery eventfd
    return board, host, fd


def build_can_pair(after: bool):
    import select

    from firmware_protocol import codec

    board, host, fd = _virtual_pair(after)
    client = _client(host, after)
    frames = [(codec.encode_joint_state("L", 0.1, -1.2, 0.5, k),
               codec.encode_joint_state("R", -0.2, 2.5, -0.25, k)) for k in range(256)]
    state = {"i": 0}

    def prepare():
        state["i"] = (state["i"] + 1) & 0xFF
        a, b = frames[state["i"]]
        board.send(*a)
        board.send(*b)

    if after:
        def call():
            select.select([fd], [], [], 0.1)
            client.read_available()
    else:
        on_frame = client._on_frame

        def call():
            rx = host.receive(0.1)
            while rx is not None:
                on_frame(rx)
                rx = host.receive(0.0)
    q = host.bus.queue

    def discard():
        q.get_nowait()
        q.get_nowait()
    return prepare, call, discard


def build_can_send(after: bool):
    from firmware_protocol import codec

    board, host, _fd = _virtual_pair(after)
    frame = codec.encode_joint_state("L", 0.1, -1.2, 0.5, 3)
    q = host.bus.queue

    def prepare():
        assert host.bus.queue is q  # (keeps the receiver alive: a collected bus leaves)
        while not q.empty():  # keep the receiver's queue short (untimed)
            q.get_nowait()

    def call():
        board.send(*frame)
    return prepare, call


def _imu_packet(descs: tuple[int, ...]) -> bytes:
    import struct

    from movexd.imu.mip import build_field, build_packet

    data = {0x03: struct.pack(">4fH", 0.9, 0.1, -0.3, 0.2, 1),
            0x0E: struct.pack(">3fH", 0.5, -1.5, 0.25, 1),
            0x10: struct.pack(">HHH", 2, 1, 0),
            0x11: struct.pack(">dHH", 1234.5, 2300, 1)}
    return build_packet(0x82, [build_field(d, data[d]) for d in descs])


CYCLE = (0x03, 0x0E, 0x10)
FOUR = (0x03, 0x0E, 0x10, 0x11)


def _imu_reader(descs: tuple[int, ...], after: bool, transport=None):
    from movexd.imu.reader import ImuReader

    if after:
        from movexd.imu.layout import PacketLayout

        return ImuReader(transport, primary_set=0x82, layout=PacketLayout(0x82, descs))
    return ImuReader(transport, primary_set=0x82)


def build_imu_packet(after: bool, descs: tuple[int, ...] | None = None):
    descs = descs or (CYCLE if after else FOUR)
    pkt = _imu_packet(descs)
    reader = _imu_reader(descs, after)
    feed = reader.feed

    def call():
        feed(pkt, 1)
    return (lambda: None), call


def build_imu_packet_4f(after: bool):
    return build_imu_packet(after, FOUR)


def build_imu_packet_io(after: bool):
    import select

    from movexd.imu.session import FdTransport

    descs = CYCLE if after else FOUR
    pkt = _imu_packet(descs)
    r, w = os.pipe()
    reader = _imu_reader(descs, after, FdTransport(r))

    def prepare():
        os.write(w, pkt)

    if after:
        def call():
            select.select([r], [], [], 0.1)
            reader.read_available()
    else:
        feed = reader.feed
        clock = time.monotonic_ns

        def call():  # the reader thread's loop body
            if select.select([r], [], [], 0.05)[0]:
                feed(os.read(r, 4096), clock())
    return prepare, call, lambda: os.read(r, 4096)


def worker(case: str, after: bool, n: int, mode: str) -> dict:
    """mode: "time" (per-call ns), "count" (n calls) or "discard" (n discards)."""
    built = globals()["build_" + case](after)
    prepare, call = built[0], built[1]
    discard = built[2] if len(built) > 2 else (lambda: None)
    for _ in range(500):  # warm up (caches, first-call paths), the same in every mode
        prepare()
        call()
    if mode != "time":
        fn = call if mode == "count" else discard
        for _ in range(n):
            prepare()
            fn()
        return {"case": case, "n": n}
    pc = time.perf_counter_ns
    empty = []
    for _ in range(2000):
        t0 = pc()
        empty.append(pc() - t0)
    overhead = statistics.median(empty)
    ts = []
    for _ in range(n):
        prepare()
        t0 = pc()
        call()
        ts.append(pc() - t0 - overhead)
    return {"case": case, "n": n, "ns": ts}


# ------------------------------------------------------------------------------ driver side

def _export_base(rev: str, dest: Path) -> None:
    archive = subprocess.run(["git", "-C", str(REPO), "archive", rev], check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)


def _run(tree: Path, args: list[str], valgrind: bool = False) -> subprocess.CompletedProcess:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", *args, "--tree",
           str(tree)]
    if valgrind:
        cmd = ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", *cmd]
    env = dict(os.environ, PYTHONPATH=str(tree))
    return subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)


def _pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def _instructions(tree: Path, case: str, n: int) -> float | None:
    counts = []
    for mode in ("discard", "count"):
        r = _run(tree, [case, "--n", str(n), "--mode", mode], valgrind=True)
        line = [x for x in r.stderr.splitlines() if "Collected :" in x]
        if r.returncode != 0 or not line:
            return None
        counts.append(int(line[-1].split("Collected :")[1].strip()))
    return (counts[1] - counts[0]) / n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--n", type=int, default=20000, help="timed calls per case and round")
    ap.add_argument("--base", default=None, help="git revision for 'before' (default: "
                    "merge-base HEAD main)")
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--callgrind", action="store_true")
    ap.add_argument("--callgrind-n", type=int, default=3000)
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument("--worker", nargs="?", const="", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--tree", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="time", help=argparse.SUPPRESS)
    args, rest = ap.parse_known_args(argv)
    if args.worker is not None:
        case = rest[0] if rest else args.worker
        after = _has_cycle_api()
        print(json.dumps(worker(case, after, args.n, args.mode)))
        return 0
    cases = [c for c in args.cases.split(",") if c]
    bad = [c for c in cases if c not in CASES]
    if bad:
        print(f"unknown case(s) {bad}; known: {', '.join(CASES)}", file=sys.stderr)
        return 2
    base = args.base or subprocess.run(["git", "-C", str(REPO), "merge-base", "HEAD", "main"],
                                       check=True, capture_output=True,
                                       text=True).stdout.strip()
    results: dict = {"base": base, "cases": {}}
    with tempfile.TemporaryDirectory(prefix="movex-decode-bench-") as tmp:
        before_tree = Path(tmp)
        _export_base(base, before_tree)
        trees = {"before": before_tree, "after": REPO}
        samples: dict[tuple[str, str], list[float]] = {}
        for _ in range(args.rounds):
            for case in cases:
                for label, tree in trees.items():
                    r = _run(tree, [case, "--n", str(args.n)])
                    if r.returncode != 0:
                        print(f"{case} {label} failed:\n{r.stderr}", file=sys.stderr)
                        return 1
                    per = PER_CALL.get(case, 1)
                    ns = json.loads(r.stdout)["ns"]
                    samples.setdefault((case, label), []).extend(x / per for x in ns)
        for case in cases:
            row: dict = {"per": "frame" if case in PER_CALL else
                         ("frame" if case == "can_send" else "packet")}
            for label in trees:
                xs = samples[(case, label)]
                row[label] = {"median_ns": round(statistics.median(xs)),
                              "p99_ns": round(_pct(xs, 0.99))}
            if args.callgrind:
                for label, tree in trees.items():
                    ir = _instructions(tree, case, args.callgrind_n)
                    row[label]["instructions"] = (None if ir is None else
                                                  round(ir / PER_CALL.get(case, 1)))
            row["ratio_median"] = round(row["after"]["median_ns"] /
                                        max(1, row["before"]["median_ns"]), 3)
            results["cases"][case] = row
    hdr = f"{'case':15s} {'per':6s} {'before p50/p99 ns':>20s} {'after p50/p99 ns':>20s} ratio"
    if args.callgrind:
        hdr += "   instructions before -> after"
    print(f"before = {base[:10]}, after = working tree; {args.rounds} rounds x {args.n} calls, "
          "trees alternating")
    print(hdr)
    for case, row in results["cases"].items():
        b, a = row["before"], row["after"]
        line = (f"{case:15s} {row['per']:6s} {b['median_ns']:>9d} /{b['p99_ns']:>9d} "
                f"{a['median_ns']:>9d} /{a['p99_ns']:>9d} {row['ratio_median']:5.2f}")
        if args.callgrind:
            line += f"   {b.get('instructions')} -> {a.get('instructions')}"
        print(line)
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
