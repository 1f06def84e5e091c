"""What movex-live costs the daemon: `python bench/live_bench.py [--seconds S] [--rounds N]`.

Runs the real `movexd --sim` (PHI, the sim config) with per-tick timings (--bench-json), once
alone and once with `movex-live` attached at --rate requests a second, alternating for
--rounds rounds so that host noise hits both alike. Prints, per case: the daemon process's
CPU (s per s, from /proc/PID/stat, over the steady middle of the run), tick cost p50/p99
(µs, the daemon's own per-tick measurement) and wake lateness p99, and the difference.
Prints one JSON line at the end for `make bench` to fold in.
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
sys.path.insert(0, str(REPO))

from tests.realdaemon import write_config  # noqa: E402

TICKS_S = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICKS_S  # utime, stime


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


def one_run(seconds: float, live_rate: float | None) -> dict:
    work = Path(tempfile.mkdtemp(prefix="movex-livebench-"))
    cfg = write_config(work / "movexd.yaml", work)
    bench = work / "bench.json"
    sock = work / "control.sock"
    d = subprocess.Popen([sys.executable, "-m", "movexd.cli", "--sim", "--config", str(cfg),
                          "--socket", str(sock), "--duration", str(seconds), "--sim-mode", "phi",
                          "--status-interval", "0", "--bench-json", str(bench)],
                         cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 20
    while not sock.exists() and time.monotonic() < end:
        time.sleep(0.05)
    live = None
    if live_rate is not None:
        live = subprocess.Popen([sys.executable, "-m", "movexd.tools.live", "--socket",
                                 str(sock), "--port", "0", "--rate", str(live_rate)],
                                cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(2.0)  # startup and the PHI cross-fade
    c0, t0 = cpu_s(d.pid), time.monotonic()
    time.sleep(max(1.0, seconds - 4.0))
    c1, t1 = cpu_s(d.pid), time.monotonic()
    d.wait(seconds + 30)
    if live is not None:
        live.terminate()
        live.wait(10)
    data = json.loads(bench.read_text())
    n = data["n"]
    cost = [c / 1e3 for c in data["cost_ns"][:n]]
    late = [(w - dl) / 1e3 for w, dl in zip(data["wake_ns"][:n], data["deadline_ns"][:n],
                                            strict=True)]
    skip = int(2.5 * 1e9 / data["period_ns"])  # the same steady window as the CPU reading
    return {"cpu_s_per_s": (c1 - c0) / (t1 - t0), "cost": cost[skip:], "late": late[skip:]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--rate", type=float, default=10.0, help="movex-live requests per second")
    a = ap.parse_args()
    cases = {"daemon alone": None, f"with movex-live at {a.rate:g}/s": a.rate}
    acc: dict[str, dict] = {k: {"cpu": [], "cost": [], "late": []} for k in cases}
    for _ in range(a.rounds):
        for name, rate in cases.items():
            r = one_run(a.seconds, rate)
            acc[name]["cpu"].append(r["cpu_s_per_s"])
            acc[name]["cost"] += r["cost"]
            acc[name]["late"] += r["late"]
    out = {}
    for name, v in acc.items():
        row = {"daemon_cpu_s_per_s": round(statistics.median(v["cpu"]), 4),
               "tick_cost_p50_us": round(statistics.median(v["cost"]), 1),
               "tick_cost_p99_us": round(pct(v["cost"], 0.99), 1),
               "wake_late_p99_us": round(pct(v["late"], 0.99), 1), "ticks": len(v["cost"])}
        out[name] = row
        print(f"{name:<28} daemon CPU {row['daemon_cpu_s_per_s']:.3f} s/s, tick cost p50 "
              f"{row['tick_cost_p50_us']:.0f} µs p99 {row['tick_cost_p99_us']:.0f} µs, wake "
              f"late p99 {row['wake_late_p99_us']:.0f} µs ({row['ticks']} ticks)")
    base, live = out.values()
    d_cpu = live["daemon_cpu_s_per_s"] - base["daemon_cpu_s_per_s"]
    d_p99 = live["tick_cost_p99_us"] - base["tick_cost_p99_us"]
    print(f"movex-live costs the daemon {d_cpu:+.3f} CPU s/s; tick cost p99 {d_p99:+.0f} µs")
    print(json.dumps({"bench": "live", **out}))


if __name__ == "__main__":
    main()
