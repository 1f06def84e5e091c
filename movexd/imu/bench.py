"""IMU driver figures: ``python -m movexd.imu.bench [--seconds S] [--rate HZ]``.

1. Parse cost per packet: StreamParser.feed + sample_from_packet on the default 500 Hz filter
   packet (quaternion, compensated rate, status, timestamp), and phi_and_rate.
2. Latency from a sample leaving the simulated IMU (a separate process, over a pty) to its
   being the reader's latest(): the simulator stamps CLOCK_MONOTONIC into the shared reference
   timestamp field (0xD5) just before it writes the packet; the reader's on_sample hook, called
   right after the sample is published, takes the difference. The emulated wire time at the
   configured baud is not included (it is physics: bytes x 10 / baud).
"""

from __future__ import annotations

import argparse
import statistics
import struct
import subprocess
import sys
import time

from .attitude import MountingCalibration, phi_and_rate
from .fields import FILTER_SET
from .mip import StreamParser, build_field, build_packet
from .sample import ImuSample, sample_from_packet
from .session import DEFAULT_FILTER_FIELDS, ImuSession


def _pct(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p / 100 * len(xs)))]


def parse_cost(batches: int = 30, per_batch: int = 2000) -> dict[str, float]:
    pkt = build_packet(
        FILTER_SET,
        [
            build_field(0x03, struct.pack(">4fH", 0.99, 0.01, 0.1, 0.02, 1)),
            build_field(0x0E, struct.pack(">3fH", 0.1, -1.2, 0.05, 1)),
            build_field(0x10, struct.pack(">HHH", 2, 1, 0)),
            build_field(0x11, struct.pack(">dHH", 12.5, 0, 1)),
        ],
    )
    parser = StreamParser()
    parse_us, phi_us = [], []
    cal = MountingCalibration.from_axes("+x", "-z", "+y")
    for _ in range(batches):
        t0 = time.perf_counter_ns()
        for _ in range(per_batch):
            for p in parser.feed(pkt):
                s = sample_from_packet(p, 0)
        t1 = time.perf_counter_ns()
        assert s is not None
        for _ in range(per_batch):
            phi_and_rate(s, cal)
        t2 = time.perf_counter_ns()
        parse_us.append((t1 - t0) / per_batch / 1e3)
        phi_us.append((t2 - t1) / per_batch / 1e3)
    return {
        "packet_bytes": len(pkt),
        "parse_us_median": statistics.median(parse_us),
        "parse_us_p99_of_batches": _pct(parse_us, 99),
        "phi_us_median": statistics.median(phi_us),
    }


def latency(seconds: float, rate_hz: int, baud: int) -> dict[str, float]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "movexd.imu.sim", "--rate", "0"],
        stdout=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert proc.stdout is not None
        path = proc.stdout.readline().strip()
        lat_us: list[float] = []
        fields = (*DEFAULT_FILTER_FIELDS, "shared_reference_time_ns")

        def on_sample(s: ImuSample) -> None:
            lat_us.append((time.monotonic_ns() - s.fields["reference_time_ns"]) / 1e3)

        sess = ImuSession.open(
            path, 115200, rate_hz=rate_hz, filter_fields=fields, target_baud=baud
        )
        reader = sess.start_reader(on_sample=on_sample)
        time.sleep(0.5)
        lat_us.clear()  # drop start-up backlog
        time.sleep(seconds)
        c = reader.counters()
        sess.close()
    finally:
        proc.terminate()
        proc.wait(5)
    pkt_bytes = 6 + 20 + 16 + 8 + 14 + 10
    return {
        "samples": len(lat_us),
        "achieved_hz": len(lat_us) / seconds,
        "latency_us_p50": _pct(lat_us, 50),
        "latency_us_p99": _pct(lat_us, 99),
        "latency_us_max": max(lat_us),
        "wire_us_at_baud": pkt_bytes * 10 / baud * 1e6,
        "checksum_errors": c.checksum_errors,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m movexd.imu.bench", description=__doc__)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=int, default=500)
    ap.add_argument("--baud", type=int, default=921600)
    a = ap.parse_args(argv)
    pc = parse_cost()
    print(
        f"parse: {pc['packet_bytes']} B filter packet, {pc['parse_us_median']:.1f} us median "
        f"(p99 of batch means {pc['parse_us_p99_of_batches']:.1f}); phi_and_rate "
        f"{pc['phi_us_median']:.2f} us"
    )
    lt = latency(a.seconds, a.rate, a.baud)
    print(
        f"latency sim->latest over a pty, separate process, {a.rate} Hz at {a.baud} baud: "
        f"p50 {lt['latency_us_p50']:.0f} us, p99 {lt['latency_us_p99']:.0f} us, "
        f"max {lt['latency_us_max']:.0f} us over {lt['samples']} samples "
        f"({lt['achieved_hz']:.0f} Hz); + wire time {lt['wire_us_at_baud']:.0f} us on a real line"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
