"""Control socket round trip, two processes: `python bench/control_rtt.py [N]`.

Starts the fake handler's server (tests/fake_daemon.py) in its own process, then times N
`status` requests over one persistent connection and N fresh connections. Prints µs p50/p99.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from movexd.control.client import ControlClient  # noqa: E402


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 5000
    d = tempfile.mkdtemp()
    path = os.path.join(d, "c.sock")
    srv = subprocess.Popen([sys.executable, os.path.join(ROOT, "tests", "fake_daemon.py"), path,
                            "--group", "root", "--rate", "1e6"], stdout=subprocess.PIPE, text=True)
    try:
        assert srv.stdout is not None
        while srv.stdout.readline().strip() != "ready":  # skip the server's log lines
            pass
        with ControlClient(path) as c:
            for _ in range(200):
                c.call("status")
            persistent = []
            for _ in range(n):
                t0 = time.perf_counter_ns()
                c.call("status")
                persistent.append((time.perf_counter_ns() - t0) / 1e3)
        fresh = []
        for _ in range(min(n, 300)):
            t0 = time.perf_counter_ns()
            with ControlClient(path) as c:
                c.call("status")
            fresh.append((time.perf_counter_ns() - t0) / 1e3)
            time.sleep(0.004)  # stay under the server's global rate
        for name, xs in (("persistent connection", persistent), ("connect per request", fresh)):
            print(f"control round trip, {name}: n={len(xs)} p50={statistics.median(xs):.0f} µs "
                  f"p99={pct(xs, 0.99):.0f} µs max={max(xs):.0f} µs")
        print("(server started with --rate 1e6 so the token bucket does not pace the "
              "persistent run; the fresh-connection run is paced at ~250/s)")
    finally:
        srv.terminate()
        srv.wait(5)


if __name__ == "__main__":
    main()
