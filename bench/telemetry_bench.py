"""Cost of telemetry on the control tick: `python bench/telemetry_bench.py [SECONDS]`.

1. Tick side: µs per `record()` call (timer overhead subtracted), vs encoding in the tick.
2. Interference: a 500 Hz loop (sleep to an absolute deadline, the simplest honest loop) run
   with no telemetry, then recording every tick with the writer thread draining to disk, then
   (with pylsl installed) the same with the LSL outlet fed from the writer thread.
   Lateness = wake − deadline; the writer's effect is the difference between the runs.
3. The LSL outlet's work per 16-record chunk on the writer thread (GIL held), p50/p99.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import msgpack  # noqa: E402

from movexd.telemetry.writer import TelemetryWriter  # noqa: E402


def pct(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def rec(i):
    s = math.sin(i * 0.01)
    return (time.monotonic_ns(), s, -s, 0.1, -0.1, 0.3, 0.01, 0.2, -0.2, 5.0 * s, -5.0 * s,
            None, None, "phi", 0.35, 0, 0)


def tick_cost(n=200_000):
    d = tempfile.mkdtemp()
    w = TelemetryWriter(d, {"bench": True}, buffer_records=n + 10, flush_interval_s=3600)
    w.start()
    r = rec(1)
    pc = time.perf_counter_ns
    empty, cost, enc = [], [], []
    for _ in range(n):
        t0 = pc()
        t1 = pc()
        empty.append(t1 - t0)
    for _ in range(n):
        t0 = pc()
        w.record(r)
        t1 = pc()
        cost.append(t1 - t0)
    packer = msgpack.Packer(use_single_float=True)
    for _ in range(n):
        t0 = pc()
        packer.pack(r)
        t1 = pc()
        enc.append(t1 - t0)
    base = statistics.median(empty)
    w.close()
    out = {}
    for name, xs in (("record() (append to buffer)", cost), ("packb in the tick (rejected)", enc)):
        out[name] = ((statistics.median(xs) - base) / 1e3, (pct(xs, 0.99) - base) / 1e3)
        print(f"tick side, {name}: p50 {out[name][0]:.3f} µs, p99 {out[name][1]:.3f} µs "
              f"(timer overhead {base / 1e3:.3f} µs subtracted)")
    return out


def loop(seconds, writer):
    period = 2_000_000
    n = int(seconds * 500)
    late = []
    deadline = time.monotonic_ns() + period
    for i in range(n):
        now = time.monotonic_ns()
        if deadline > now:
            time.sleep((deadline - now) / 1e9)
        woke = time.monotonic_ns()
        late.append((woke - deadline) / 1e3)
        if writer is not None:
            writer.record(rec(i))
        deadline += period
        while deadline < time.monotonic_ns():  # no catch-up bursts
            deadline += period
    return late


def lsl_outlet():
    try:
        from movexd.telemetry.lsl import LslOutlet, LslUnavailable
        return LslOutlet(f"movexd-bench-{os.getpid()}", rate_hz=500)
    except (ImportError, LslUnavailable) as e:
        print(f"LSL outlet: not measured ({e})")
        return None


def lsl_chunk_cost(outlet, n=2000):
    chunk = [rec(i) for i in range(16)]
    xs = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        outlet.records(chunk)
        xs.append((time.perf_counter_ns() - t0) / 1e3)
    print(f"LSL outlet: one 16-record chunk on the writer thread: p50 "
          f"{statistics.median(xs):.0f} µs, p99 {pct(xs, 0.99):.0f} µs")


def main():
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 10.0
    tick_cost()
    packer = msgpack.Packer(use_single_float=True)
    batch = [rec(i) for i in range(16)]
    chunk = []
    for _ in range(2000):
        t0 = time.perf_counter_ns()
        b"".join([packer.pack(r) for r in batch])
        chunk.append((time.perf_counter_ns() - t0) / 1e3)
    print("writer: one 16-record chunk (default chunk_records; the longest the writer holds "
          f"the GIL): p50 "
          f"{statistics.median(chunk):.0f} µs, p99 {pct(chunk, 0.99):.0f} µs")
    d = tempfile.mkdtemp()
    runs = {"no telemetry": [], "writer thread, every tick": []}
    lsl = lsl_outlet()
    if lsl is not None:
        runs["writer thread + LSL outlet"] = []
        lsl_chunk_cost(lsl)
    st = None
    for _ in range(3):  # alternate, so VM noise hits all alike
        runs["no telemetry"] += loop(seconds / 3, None)
        w = TelemetryWriter(d, {"bench": True}).start()
        runs["writer thread, every tick"] += loop(seconds / 3, w)
        w.close()
        st = w.stats()
        if lsl is not None:
            w = TelemetryWriter(d, {"bench": True}, taps=[lsl]).start()
            runs["writer thread + LSL outlet"] += loop(seconds / 3, w)
            w.close()
    for name, xs in runs.items():
        print(f"500 Hz loop lateness, {name}: p50 {statistics.median(xs):.0f} µs, "
              f"p99 {pct(xs, 0.99):.0f} µs, p99.9 {pct(xs, 0.999):.0f} µs, "
              f"> 1 ms late: {sum(x > 1000 for x in xs)}/{len(xs)}")
    per = st["bytes_written"] / st["records_written"]
    print(f"writer (last run): {st['records_written']} records, {per:.1f}"
          f" B/record, dropped {st['dropped_total']}")


if __name__ == "__main__":
    main()
