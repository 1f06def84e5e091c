"""Timing references for `make bench`, one function per loop strategy, each returning one run.

Run one reference per process (``python tools/bench/refs.py NAME --rate HZ --seconds S`` prints
its run as JSON); ``tools/bench/run.py`` does that for all of them. Top-level imports are the
standard library only, so the opensourceleg reference can run in its own interpreter (its
package pins numpy < 2, which the project's tools environment cannot have).

Definitions (µs): period error = |(wake_k − wake_{k−1}) − T|; lateness = wake_k − the loop's
absolute deadline for tick k (start + k·T; for a loop that keeps no absolute deadline, such as
opensourceleg's default mode, that grid still defines when tick k was due, so its drift shows
as growing lateness); late periods = periods longer than 1.5 T.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from array import array
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


# --- statistics ----------------------------------------------------------------------------


def _pct(sorted_vals: list[float], q: float) -> float:
    """Nearest-rank percentile of an ascending list."""
    if not sorted_vals:
        return math.nan
    i = min(len(sorted_vals) - 1, max(0, math.ceil(q / 100.0 * len(sorted_vals)) - 1))
    return sorted_vals[i]


def summary(values_us: list[float], keys: tuple[str, ...] = ("p50", "p99", "p999", "max")
            ) -> dict[str, float]:
    v = sorted(values_us)
    table = {"p50": 50.0, "p99": 99.0, "p999": 99.9}
    out = {}
    for k in keys:
        out[k] = round(v[-1] if k == "max" else _pct(v, table[k]), 1) if v else None
    return out


def run_record(name: str, rate_hz: float, seconds: float, wakes_ns: array,
               deadlines_ns: array | None, cpu_s: float, wall_s: float,
               extra: dict | None = None) -> dict:
    """One run in the results.json layout from wake-up (and deadline) time stamps."""
    n = len(wakes_ns)
    period_ns = 1e9 / rate_hz
    periods = [(wakes_ns[i] - wakes_ns[i - 1]) for i in range(1, n)]
    perr = [abs(p - period_ns) / 1e3 for p in periods]
    late = sum(1 for p in periods if p > 1.5 * period_ns)
    if deadlines_ns is None:
        start = wakes_ns[0] if n else 0
        lateness = [(wakes_ns[i] - (start + i * period_ns)) / 1e3 for i in range(n)]
    else:
        lateness = [(wakes_ns[i] - deadlines_ns[i]) / 1e3 for i in range(n)]
    span = (wakes_ns[-1] - wakes_ns[0]) / 1e9 if n > 1 else math.nan
    rec = {
        "name": name,
        "rate_hz": rate_hz,
        "seconds": seconds,
        "achieved_hz": round((n - 1) / span, 2) if n > 1 else 0.0,
        "late_periods": late,
        "period_error_us": summary(perr),
        "lateness_us": summary(lateness),
        "tick_cost_us": None,
        "latency_us": None,
        "cpu_percent": round(100.0 * cpu_s / wall_s, 2),
        "rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
        "samples": n,
    }
    if extra:
        rec.update(extra)
    return rec


class _Meter:
    """CPU and wall time of this process over the measured part of a run."""

    def __enter__(self) -> _Meter:
        self.r0 = resource.getrusage(resource.RUSAGE_SELF)
        self.t0 = time.monotonic()
        return self

    def __exit__(self, *exc: object) -> None:
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        self.cpu_s = (r1.ru_utime - self.r0.ru_utime) + (r1.ru_stime - self.r0.ru_stime)
        self.wall_s = time.monotonic() - self.t0


def _buffers(rate_hz: float, seconds: float) -> tuple[array, array]:
    n = int(rate_hz * seconds * 1.1) + 16
    # preallocated so recording a tick never allocates or resizes
    return array("q", bytes(8 * n)), array("q", bytes(8 * n))


# --- references ----------------------------------------------------------------------------


def bench_asyncio_sleep(rate_hz: float, seconds: float) -> dict:
    """The obvious asyncio loop: absolute deadlines, `await asyncio.sleep(deadline − now)`."""
    import asyncio

    period = 1e9 / rate_hz
    wakes, deadlines = _buffers(rate_hz, seconds)
    count = 0

    async def main() -> None:
        nonlocal count
        mono = time.monotonic_ns
        start = mono() + period
        end = start + seconds * 1e9
        k = 0
        while True:
            d = start + k * period
            now = mono()
            if d > now:
                await asyncio.sleep((d - now) / 1e9)
            now = mono()
            if now >= end:
                return
            wakes[count] = now
            deadlines[count] = int(d)
            count += 1
            k += 1

    with _Meter() as m:
        asyncio.run(main())
    return run_record(f"asyncio-{rate_hz:g}", rate_hz, seconds, wakes[:count], deadlines[:count],
                      m.cpu_s, m.wall_s)


def bench_osl(rate_hz: float, seconds: float) -> dict:
    """opensourceleg's SoftRealtimeLoop (installed, used as a library), default mode."""
    from opensourceleg.utilities.softrealtimeloop import SoftRealtimeLoop

    try:
        from importlib.metadata import version
        osl_version = version("opensourceleg")
    except Exception:  # noqa: BLE001 - informational only
        osl_version = "?"
    wakes, _ = _buffers(rate_hz, seconds)
    count = 0
    loop = SoftRealtimeLoop(dt=1.0 / rate_hz, report=False)
    end = time.monotonic_ns() + int(seconds * 1e9)
    mono = time.monotonic_ns
    with _Meter() as m:
        for _t in loop:
            now = mono()
            if now >= end:
                loop.stop()
                break
            wakes[count] = now
            count += 1
    return run_record(f"osl-{rate_hz:g}", rate_hz, seconds, wakes[:count], None,
                      m.cpu_s, m.wall_s, {"osl_version": osl_version})


def _tick_source_run(kind: str, rate_hz: float, seconds: float, realtime: bool) -> dict:
    sys.path.insert(0, str(REPO))
    from movexd.loop import AsyncioTickSource, ThreadTickSource, apply_realtime

    period_ns = round(1e9 / rate_hz)
    wakes, deadlines = _buffers(rate_hz, seconds)
    count = 0
    grant = None
    cap = len(wakes)

    def on_tick(tick) -> None:  # the empty tick: record and return
        nonlocal count
        if count < cap:
            wakes[count] = tick.now_ns
            # lateness against the deadline the loop was waiting for (the first one missed),
            # as cyclictest measures it, not against the deadline it skipped forward to
            deadlines[count] = tick.deadline_ns - tick.missed * period_ns
            count += 1

    if kind == "asyncio":
        import asyncio

        if realtime:
            grant = apply_realtime(fifo_priority=80, cpu=None, mlockall=True, whole_process=True)

        async def main() -> dict:
            src = AsyncioTickSource(period_ns, on_tick, overrun_fault_count=10**9)
            sched = src.start()
            await asyncio.sleep(seconds)
            src.stop()
            return sched.stats()

        with _Meter() as m:
            stats = asyncio.run(main())
    else:
        locked = apply_realtime(fifo_priority=None, cpu=None, mlockall=True) if realtime else None
        src = ThreadTickSource(period_ns, on_tick, overrun_fault_count=10**9,
                               fifo_priority=80 if realtime else None)
        with _Meter() as m:
            sched = src.start()
            time.sleep(seconds)
            src.stop()
        stats = sched.stats()
        grant = src.grant
        if grant is not None and locked is not None:
            grant.mlockall = locked.mlockall
            grant.notes += locked.notes
    name = f"tick-{rate_hz:g}" if kind == "asyncio" else f"tick-thread-{rate_hz:g}"
    return run_record(name, rate_hz, seconds, wakes[:count], deadlines[:count], m.cpu_s,
                      m.wall_s, {"realtime": grant.as_dict() if grant else None,
                                 "scheduler": stats})


def bench_tick_asyncio(rate_hz: float, seconds: float, realtime: bool = True) -> dict:
    """movexd.loop.AsyncioTickSource (timerfd on the asyncio loop) with an empty tick."""
    return _tick_source_run("asyncio", rate_hz, seconds, realtime)


def bench_tick_thread(rate_hz: float, seconds: float, realtime: bool = True) -> dict:
    """movexd.loop.ThreadTickSource (timerfd in a dedicated thread) with an empty tick."""
    return _tick_source_run("thread", rate_hz, seconds, realtime)


def parse_cyclictest_histogram(text: str) -> tuple[list[tuple[int, int]], dict[str, int]]:
    """(bucket µs, count) pairs and the '# Key: value' summary lines of a --histfile."""
    buckets: list[tuple[int, int]] = []
    info: dict[str, int] = {}
    for line in text.splitlines():
        if line.startswith("#"):
            key, _, val = line[1:].partition(":")
            val = val.strip().split()
            if val and val[0].isdigit():
                info[key.strip()] = int(val[0])
            continue
        parts = line.split()
        if len(parts) >= 2 and parts[0].isdigit():
            c = int(parts[1])
            if c:
                buckets.append((int(parts[0]), c))
    return buckets, info


def histogram_summary(buckets: list[tuple[int, int]], overflows: int, max_us: int
                      ) -> dict[str, float]:
    """Percentiles from a 1 µs histogram; overflowed samples count as the reported maximum."""
    total = sum(c for _, c in buckets) + overflows
    out: dict[str, float] = {}
    for key, q in (("p50", 50.0), ("p99", 99.0), ("p999", 99.9)):
        rank = max(1, math.ceil(q / 100.0 * total))
        seen = 0
        val: float = float(max_us)
        for b, c in buckets:
            seen += c
            if seen >= rank:
                val = float(b)
                break
        out[key] = val
    out["max"] = float(max_us)
    return out


def bench_cyclictest(rate_hz: float, seconds: float, priority: int = 80) -> dict:
    """C cyclictest (rt-tests): clock_nanosleep on absolute deadlines, SCHED_FIFO, mlockall."""
    import shutil

    exe = shutil.which("cyclictest")
    if exe is None:
        raise RuntimeError("cyclictest not found: apt-get install rt-tests")
    interval_us = round(1e6 / rate_hz)
    hist_max_us = 50_000
    with tempfile.TemporaryDirectory() as tmp:
        hist = Path(tmp) / "hist.txt"
        cmd = [exe, "-q", "-m", "-t", "1", "-p", str(priority), "-i", str(interval_us),
               "-D", f"{max(1, round(seconds))}", "-h", str(hist_max_us), f"--histfile={hist}"]
        r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.monotonic()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 30)
        wall = time.monotonic() - t0
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0 or not hist.exists():
            raise RuntimeError(f"cyclictest failed ({proc.returncode}): {proc.stderr.strip()}")
        buckets, info = parse_cyclictest_histogram(hist.read_text())
    total = info.get("Total", sum(c for _, c in buckets))
    lat = histogram_summary(buckets, info.get("Histogram Overflows", 0),
                            info.get("Max Latencies", 0))
    cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return {
        "name": f"cyclictest-{rate_hz:g}",
        "rate_hz": rate_hz,
        "seconds": seconds,
        "achieved_hz": round(total / seconds, 2),
        # cyclictest reports latency only; a late period needs per-sample times it does not give
        "late_periods": None,
        "period_error_us": None,
        "lateness_us": lat,
        "tick_cost_us": None,
        "latency_us": None,
        "cpu_percent": round(100.0 * cpu / wall, 2),
        "rss_mb": round(r1.ru_maxrss / 1024.0, 1),
        "samples": total,
        "command": " ".join(cmd[1:]),
    }


REFERENCES: dict[str, Callable[..., dict]] = {
    "tick": bench_tick_asyncio,
    "tick-thread": bench_tick_thread,
    "asyncio": bench_asyncio_sleep,
    "osl": bench_osl,
    "cyclictest": bench_cyclictest,
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Run one timing reference; print its run as JSON.")
    ap.add_argument("name", choices=sorted(REFERENCES))
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--no-rt", action="store_true", help="tick sources: skip SCHED_FIFO/mlock")
    a = ap.parse_args(argv)
    fn = REFERENCES[a.name]
    kwargs = {"realtime": not a.no_rt} if a.name.startswith("tick") else {}
    rec = fn(a.rate, a.seconds, **kwargs)
    rec["pid"] = os.getpid()
    print(json.dumps(rec))
    return 0


if __name__ == "__main__":
    sys.exit(main())
