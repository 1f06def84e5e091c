"""Operating figures against the real daemon (`movexd --sim`, started as systemd starts it).

Prints: control-socket round trips (status: asyncio only; loa: through the tick thread) p50/p99
over one persistent connection at 50 requests/s (the server throttles a connection above
100/s by design, so back-to-back calls would measure the throttle), a whole
`movexctl status` subprocess, and the WATCHDOG=1 ping
period observed on a NOTIFY_SOCKET this script binds (WATCHDOG_USEC=1 s, so 0.5 s expected).

    .venv/bin/python tools/bench/ops_bench.py [--seconds 6] [--n 500]
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from movexd.control.client import ControlClient  # noqa: E402


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=6.0, help="watchdog observation time")
    ap.add_argument("--n", type=int, default=200, help="round trips per op")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="movexd-bench-"))
    sock, nsock_path = str(work / "c.sock"), str(work / "notify.sock")
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(nsock_path)
    ns.settimeout(0.1)
    notes: list[tuple[float, bytes]] = []
    stop = threading.Event()

    def collect() -> None:
        while not stop.is_set():
            try:
                notes.append((time.monotonic(), ns.recv(4096)))
            except TimeoutError:
                pass
    threading.Thread(target=collect, daemon=True).start()
    env = dict(os.environ, NOTIFY_SOCKET=nsock_path, WATCHDOG_USEC="1000000")
    p = subprocess.Popen([sys.executable, "-m", "movexd.cli", "--sim", "--sim-still",
                          "--socket", sock, "--telemetry-dir", str(work / "tel"),
                          "--status-interval", "0"], env=env, cwd=REPO,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while not any(b"READY=1" in n for _, n in notes):
            if time.monotonic() - t0 > 30 or p.poll() is not None:
                print("movexd did not become ready", file=sys.stderr)
                return 1
            time.sleep(0.02)
        print(f"READY after {time.monotonic() - t0:.2f} s (process start to READY=1)")
        t_watch = time.monotonic()
        with ControlClient(sock) as c:
            for op, args in (("status", {}), ("loa", {"percent": 30.0})):
                rtt = []
                for _ in range(a.n):
                    t = time.perf_counter()
                    c.call(op, **args)
                    rtt.append((time.perf_counter() - t) * 1e3)
                    time.sleep(0.02)  # 50/s: under the server's 100/s per-connection rate
                print(f"{op:>6} round trip: p50 {statistics.median(rtt):.3f} ms, "
                      f"p99 {pct(rtt, 0.99):.3f} ms, max {max(rtt):.3f} ms (n={a.n})")
        walls = []
        for _ in range(10):
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "movexd.ctl", "--socket", sock, "status"],
                           capture_output=True, check=True)
            walls.append((time.perf_counter() - t) * 1e3)
        print(f"movexctl status (whole process): p50 {statistics.median(walls):.0f} ms, "
              f"max {max(walls):.0f} ms (n=10)")
        time.sleep(max(0.0, a.seconds - (time.monotonic() - t_watch)))
        pings = [t for t, n in notes if b"WATCHDOG=1" in n and t > t_watch]
        gaps = [b - x for x, b in zip(pings, pings[1:], strict=False)]
        if gaps:
            print(f"WATCHDOG=1 period: median {statistics.median(gaps):.3f} s, min "
                  f"{min(gaps):.3f}, max {max(gaps):.3f} (n={len(gaps)}; WATCHDOG_USEC=1 s)")
    finally:
        p.send_signal(signal.SIGTERM)
        p.wait(10)
        stop.set()
        subprocess.run(["rm", "-rf", str(work)], check=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
