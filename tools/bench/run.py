"""Run the timing references, each in its own process, one after another; print a table and
write bench/results.json as {"machine": {...}, "runs": [...], "ratios": {...}}.

    python tools/bench/run.py [--seconds S] [--only tick-500,osl-500,...] [--out PATH]
    python tools/bench/run.py --setup-osl     # create .venv/osl with opensourceleg (PyPI)

opensourceleg pins numpy < 2, so it lives in its own venv (.venv/osl by default, or
$MOVEX_BENCH_OSL_PYTHON); if it is missing, the osl run records the error and the rest go on.
Other parts of `make bench` (the full daemon pipeline, "movexd-500"/"movexd-1000") can append
their runs to the same file with :func:`merge_runs`.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
REFS = HERE / "refs.py"
OSL_VENV = REPO / ".venv" / "osl"

DEFAULT_RUNS = ("movexd-500", "movexd-live-500", "movexd-lsl-500", "movexd-1000", "osl-500",
                "asyncio-500", "cyclictest-500")
# What a consumer costs the daemon: movex-live attached at this many requests a second, or the
# LSL outlet on with an inlet pulling in another process (as LabRecorder does).
LIVE_RATE_HZ = 10.0
LSL_INLET = """
import sys, pylsl
s = pylsl.resolve_byprop("name", sys.argv[1], timeout=10)
if not s:
    sys.exit("no LSL stream named " + sys.argv[1])
i = pylsl.StreamInlet(s[0])
n = 0
while True:
    d, _ = i.pull_chunk(timeout=0.5)
    n += len(d)
"""


def split_name(run: str) -> tuple[str, float]:
    ref, _, rate = run.rpartition("-")
    if not ref or not rate.replace(".", "", 1).isdigit():
        raise ValueError(f"run name {run!r}: expected REFERENCE-RATE, e.g. tick-500")
    return ref, float(rate)


def osl_python() -> str:
    env = os.environ.get("MOVEX_BENCH_OSL_PYTHON")
    if env:
        return env
    cand = OSL_VENV / "bin" / "python"
    return str(cand) if cand.exists() else sys.executable


def setup_osl() -> int:
    if not (OSL_VENV / "bin" / "python").exists():
        subprocess.run([sys.executable, "-m", "venv", str(OSL_VENV)], check=True)
    r = subprocess.run([str(OSL_VENV / "bin" / "python"), "-m", "pip", "install", "--quiet",
                        "opensourceleg"])
    return r.returncode


def machine_info() -> dict:
    info: dict = {
        "hostname": platform.node(),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
        info["preempt"] = Path("/sys/kernel/debug/sched/preempt").read_text().strip() \
            if Path("/sys/kernel/debug/sched/preempt").exists() else None
        info["loadavg_before"] = Path("/proc/loadavg").read_text().split()[:3]
    except OSError:
        pass
    info["cyclictest"] = shutil.which("cyclictest")
    return info


def _start_sim(args: list[str]) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen([sys.executable, "-m", "movexd.simcli", *args], stdout=subprocess.PIPE,
                         stdin=subprocess.PIPE, text=True)
    assert p.stdout is not None
    return p, p.stdout.readline().strip()


BOARD_DRIFT_PPM = 100.0  # the simulated board's clock runs this much fast against the host's
WARMUP_S = 2.0  # arming, the cross-fade into PHI and the LOA ramp: not the steady part


def _sim_command(p: subprocess.Popen, line: str) -> dict:
    assert p.stdin is not None and p.stdout is not None
    p.stdin.write(line + "\n")
    p.stdin.flush()
    return json.loads(p.stdout.readline())


def _steady_cpu(samples: list, t0: int, t1: int) -> tuple[dict, dict]:
    """From the daemon's per-second CPU samples (t, process cpu ns, cycles, {thread: ns}): the
    first and last inside [t0, t1]."""
    inside = [x for x in samples if t0 <= x[0] <= t1]
    if len(inside) < 2:
        raise ValueError("fewer than two CPU samples in the steady part")
    return inside[0], inside[-1]


def run_movexd(run: str, rate: float, seconds: float, consumer: str | None = None) -> dict:
    """The whole daemon in PHI at the sim config's LOA, telemetry on, as deployed: the simulated
    STM32 on a UART pty, streaming on its own clock (+100 ppm against the host), and the
    simulated IMU on another pty, each in its own process, one gait. ``consumer`` "live"
    attaches movex-live; "lsl" turns the LSL outlet on and pulls it from another process."""
    import tempfile

    import yaml

    sys.path.insert(0, str(HERE))
    from refs import summary  # noqa: E402 - the same percentile code as the references

    from movexd.control.client import ControlClient

    base = yaml.safe_load((REPO / "config" / "sim.yaml").read_text())
    base["loop"]["rate_hz"] = int(rate)
    base["loop"]["spin_us"] = int(os.environ.get("MOVEX_BENCH_SPIN_US", "0"))
    t0_ns = time.monotonic_ns()
    mcu, mcu_port = _start_sim(["stm32", "--uart", "pty", "--gait-t0-ns", str(t0_ns),
                                "--cmd-timeout-ms", "50",
                                "--clock-drift-ppm", f"{BOARD_DRIFT_PPM:g}"])
    imu, imu_port = _start_sim(["imu", "--baud", str(base["imu"]["baud"]),
                                "--epoch-ns", str(t0_ns)])
    board: dict = {}
    others: list[subprocess.Popen] = []
    try:
        with tempfile.TemporaryDirectory(prefix="movexd-bench-") as tmp:
            t = Path(tmp)
            base["link"] = {"kind": "uart", "uart": {"port": mcu_port, "baud": 1000000},
                            "command_timeout_ms": 50, "clock": "board"}
            base["imu"]["port"] = imu_port
            base["controllers"] = {k: str(REPO / "config" / "controllers" / f"{k}.yaml")
                                   for k in ("wop", "phi")}
            base["control"]["socket"] = str(t / "control.sock")
            base["telemetry"]["dir"] = str(t / "telemetry")
            base["calibration"] = {"file": str(t / "calibration.json")}
            stream = f"movexd-bench-{os.getpid()}"
            if consumer == "lsl":
                base["lsl"] = {"enabled": True, "stream_name": stream}
            cfg = t / "movexd.yaml"
            cfg.write_text(yaml.safe_dump(base))
            out = t / "bench.json"
            cmd = [sys.executable, "-m", "movexd.cli", "--config", str(cfg), "--duration",
                   f"{seconds + WARMUP_S + 1:g}", "--bench-json", str(out),
                   *os.environ.get("MOVEX_BENCH_DAEMON_ARGS", "").split()]
            t_start = time.monotonic()
            p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                 text=True)
            sock = t / "control.sock"
            while not sock.exists() and p.poll() is None and time.monotonic() - t_start < 10:
                time.sleep(0.01)
            try:
                with ControlClient(str(sock)) as c:
                    c.call("mode", mode="zero")
                    c.call("mode", mode="phi")
            except Exception as e:  # noqa: BLE001 - reported in the row
                p.kill()
                return {"name": run, "rate_hz": rate, "seconds": seconds,
                        "error": f"could not enter PHI: {e}"}
            if consumer == "live":
                others.append(subprocess.Popen(
                    [sys.executable, "-m", "movexd.tools.live", "--socket", str(sock),
                     "--port", "0", "--rate", f"{LIVE_RATE_HZ:g}"],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            elif consumer == "lsl":
                others.append(subprocess.Popen([sys.executable, "-c", LSL_INLET, stream],
                                               stdout=subprocess.DEVNULL,
                                               stderr=subprocess.PIPE, text=True))
            time.sleep(WARMUP_S)
            steady0 = time.monotonic_ns()
            _sim_command(mcu, "stats reset")  # the board's figures over the steady part only
            time.sleep(seconds)
            board = _sim_command(mcu, "stats")
            steady1 = time.monotonic_ns()
            for q in others:
                if q.poll() is not None:  # a consumer that died measured nothing
                    err = (q.stderr.read().strip() if q.stderr else "") or f"exit {q.returncode}"
                    p.kill()
                    return {"name": run, "rate_hz": rate, "seconds": seconds,
                            "error": f"the {consumer} consumer stopped: {err[-200:]}"}
            log, _ = p.communicate(timeout=seconds + 60)
            if p.returncode != 0 or not out.exists():
                tail = (log.strip().splitlines() or ["?"])[-1]
                return {"name": run, "rate_hz": rate, "seconds": seconds, "error": tail}
            d = json.loads(out.read_text())
    finally:
        for q in (mcu, imu, *others):
            q.terminate()
            q.wait(5)
    faults = None
    for line in log.splitlines():
        if "event=stopped" in line and "faults=" in line:
            faults = line.split("faults=")[1].split("]")[0] + "]"
    period = d["period_ns"]
    keep = [i for i, w in enumerate(d["wake_ns"]) if steady0 <= w <= steady1]
    wake = [d["wake_ns"][i] for i in keep]
    ref = [d["ref_ns"][i] for i in keep]
    cost = [d["cost_ns"][i] / 1e3 for i in keep]
    lat = [d["latency_ns"][i] / 1e3 for i in keep if d["latency_ns"][i] >= 0]
    periods = [wake[i] - wake[i - 1] for i in range(1, len(wake))]
    span = (wake[-1] - wake[0]) / 1e9
    a, b = _steady_cpu(d["process_cpu"], steady0, steady1)
    cycles = b[2] - a[2]
    dt_s = (b[0] - a[0]) / 1e9
    threads = {name: round(100.0 * (b[3].get(name, 0) - a[3].get(name, 0)) / 1e9 / dt_s, 2)
               for name in b[3]}
    board_rate = board.get("samples", 0) / board["window_s"] if board.get("window_s") else None
    answered = [w for w, x in zip(wake, ref, strict=True) if x]  # cycles that answered a pair
    achieved = (len(answered) - 1) / ((answered[-1] - answered[0]) / 1e9)
    return {
        "name": run, "rate_hz": rate, "seconds": round(span, 2), "clock": d.get("clock"),
        "achieved_hz": round(achieved, 2),
        "board_hz": None if board_rate is None else round(board_rate, 3),
        "rate_error_percent": None if not board_rate else
        round(100.0 * (achieved - board_rate) / board_rate, 3),
        "late_periods": sum(1 for x in periods if x > 1.5 * period),
        "period_error_us": summary([abs(x - period) / 1e3 for x in periods]),
        # board-clocked: from the pair's last byte to the cycle's start (our own lateness);
        # cycles the supervision deadline started (no pair: ref 0) have none
        "lateness_us": summary([(w - x) / 1e3 for w, x in zip(wake, ref, strict=True) if x]),
        "supervision_cycles": sum(1 for x in ref if not x),
        "tick_cost_us": summary(cost, ("p50", "p99")),
        "latency_us": summary(lat, ("p50", "p99")),
        "cpu_us_per_cycle": round((b[1] - a[1]) / 1e3 / max(1, cycles), 1),
        "threads": threads,
        "board_latency_us": {k: board.get("board_latency_us", {}).get(k) for k in ("p50", "p99")},
        "cycles_without_command": board.get("cycles_without_command"),
        "board_samples": board.get("samples"),
        "max_gap_ms": board.get("max_gap_ms"),
        "cpu_percent": round(100.0 * d["cpu_s"] / d["seconds"], 2),
        "rss_mb": round(d["rss_mb"], 1),
        "ready_ms": d.get("ready_ms"), "faults": faults, "samples": len(wake),
    }


def run_one(run: str, seconds: float) -> dict:
    ref, rate = split_name(run)
    if ref == "movexd":
        return run_movexd(run, rate, seconds)
    if ref in ("movexd-live", "movexd-lsl"):
        return run_movexd(run, rate, seconds, consumer=ref.split("-")[1])
    exe = osl_python() if ref == "osl" else sys.executable
    cmd = [exe, str(REFS), ref, "--rate", f"{rate:g}", "--seconds", f"{seconds:g}"]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 60)
    except subprocess.TimeoutExpired:
        return {"name": run, "rate_hz": rate, "seconds": seconds, "error": "timed out"}
    if p.returncode != 0:
        tail = (p.stderr.strip().splitlines() or ["?"])[-1]
        hint = " (python tools/bench/run.py --setup-osl)" if ref == "osl" else ""
        return {"name": run, "rate_hz": rate, "seconds": seconds, "error": tail + hint}
    return json.loads(p.stdout.strip().splitlines()[-1])


def ratios(runs: list[dict]) -> dict:
    """Ours against the references at the same rate (None where a figure is missing)."""
    by = {r["name"]: r for r in runs if "error" not in r}
    out: dict = {}

    def get(name: str, metric: str, key: str = "p99"):
        r = by.get(name)
        return None if r is None or r.get(metric) is None else r[metric].get(key)

    for ours in [n for n in by if n.startswith("tick") or n.startswith("movexd")]:
        rate = split_name(ours)[1]
        lat, cyc = get(ours, "lateness_us"), get(f"cyclictest-{rate:g}", "lateness_us")
        pe, osl = get(ours, "period_error_us"), get(f"osl-{rate:g}", "period_error_us")
        gap = by[ours].get("max_gap_ms")
        cmax = get(f"cyclictest-{rate:g}", "lateness_us", "max")
        out[ours] = {
            "lateness_p99_over_cyclictest": round(lat / cyc, 2) if lat and cyc else None,
            "osl_period_error_p99_over_ours": round(osl / pe, 1) if pe and osl else None,
            # the largest gap between commands at the board against the largest wake-up
            # lateness of C in the same run (floor: at most 2x)
            "max_gap_over_cyclictest_max": round(gap * 1e3 / cmax, 2) if gap and cmax else None,
        }
        ref = split_name(ours)[0]
        base = by.get(f"movexd-{rate:g}")
        if ref in ("movexd-live", "movexd-lsl") and base is not None:
            r = by[ours]
            out[ours]["cpu_per_cycle_over_movexd"] = round(
                r["cpu_us_per_cycle"] / base["cpu_us_per_cycle"], 3)
            out[ours]["tick_cost_p99_minus_movexd_us"] = round(
                r["tick_cost_us"]["p99"] - base["tick_cost_us"]["p99"], 1)
            out[ours]["latency_p99_minus_movexd_us"] = round(
                r["latency_us"]["p99"] - base["latency_us"]["p99"], 1)
    return out


def _fmt(d: dict | None, key: str) -> str:
    if not d or d.get(key) is None:
        return "-"
    v = d[key]
    return f"{v:.0f}" if v >= 100 else f"{v:.1f}"


def table(runs: list[dict]) -> str:
    head = (f"{'run':<18}{'Hz':>8}{'late>1.5T':>10}  {'period err p50/p99/p999/max':<28}"
            f"{'lateness p50/p99/p999/max':<28}{'CPU%':>6}{'RSS MB':>8}")
    lines = [head, "-" * len(head)]
    for r in runs:
        if "error" in r:
            lines.append(f"{r['name']:<18}  error: {r['error']}")
            continue
        pe = "/".join(_fmt(r.get("period_error_us"), k) for k in ("p50", "p99", "p999", "max"))
        la = "/".join(_fmt(r.get("lateness_us"), k) for k in ("p50", "p99", "p999", "max"))
        lp = "-" if r.get("late_periods") is None else str(r["late_periods"])
        lines.append(f"{r['name']:<18}{r['achieved_hz']:>8.1f}{lp:>10}  {pe:<28}{la:<28}"
                     f"{r['cpu_percent']:>6.1f}{r['rss_mb']:>8.1f}")
    pipe = [r for r in runs if "error" not in r and r.get("cpu_us_per_cycle") is not None]
    if pipe:
        head2 = (f"{'run':<18}{'CPU us/cycle':>13}{'tick cost p50/p99':>19}"
                 f"{'latency p50/p99':>17}{'board lat p50/p99':>19}{'no-cmd':>8}"
                 f"{'max gap ms':>11}{'rate err %':>11}  threads (% of a core)")
        lines += ["", head2, "-" * len(head2)]
        for r in pipe:
            tc, la, bl = r["tick_cost_us"], r["latency_us"], r["board_latency_us"]
            th = ", ".join(f"{k} {v:.1f}" for k, v in sorted(r.get("threads", {}).items(),
                                                           key=lambda kv: -kv[1]))
            lines.append(f"{r['name']:<18}{r['cpu_us_per_cycle']:>13.1f}"
                         f"{_fmt(tc, 'p50') + '/' + _fmt(tc, 'p99'):>19}"
                         f"{_fmt(la, 'p50') + '/' + _fmt(la, 'p99'):>17}"
                         f"{_fmt(bl, 'p50') + '/' + _fmt(bl, 'p99'):>19}"
                         f"{r.get('cycles_without_command', '-')!s:>8}"
                         f"{r.get('max_gap_ms') or 0:>11.2f}"
                         f"{r.get('rate_error_percent') or 0:>11.3f}  {th}")
    return "\n".join(lines)


def merge_runs(path: Path, runs: list[dict], machine: dict | None = None) -> dict:
    """Add or replace runs (by name) in a results file, recomputing the ratios."""
    doc = {"machine": machine or {}, "runs": []}
    if path.exists():
        doc = json.loads(path.read_text())
    names = {r["name"] for r in runs}
    doc["runs"] = [r for r in doc.get("runs", []) if r["name"] not in names] + runs
    if machine:
        doc["machine"] = machine
    doc["ratios"] = ratios(doc["runs"])
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="per run (default 20)")
    ap.add_argument("--only", default=",".join(DEFAULT_RUNS),
                    help="comma-separated runs, REFERENCE-RATE with REFERENCE one of movexd, "
                         "movexd-live, movexd-lsl, tick, tick-thread, asyncio, osl, cyclictest "
                         "(default: %(default)s)")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results.json")
    ap.add_argument("--setup-osl", action="store_true",
                    help="create .venv/osl and install opensourceleg into it, then exit")
    a = ap.parse_args(argv)
    if a.setup_osl:
        return setup_osl()
    names = [n.strip() for n in a.only.split(",") if n.strip()]
    try:
        for n in names:
            split_name(n)
    except ValueError as e:
        ap.error(str(e))
    machine = machine_info()
    runs = []
    for n in names:
        print(f"running {n} for {a.seconds:g} s ...", file=sys.stderr, flush=True)
        runs.append(run_one(n, a.seconds))
    doc = merge_runs(a.out, runs, machine)
    print(table(doc["runs"]))
    for name, rt in doc["ratios"].items():
        print(f"{name}: lateness p99 / cyclictest p99 = {rt['lateness_p99_over_cyclictest']}; "
              f"osl period error p99 / ours = {rt['osl_period_error_p99_over_ours']}; "
              f"max command gap / cyclictest max = {rt['max_gap_over_cyclictest_max']}")
        if "cpu_per_cycle_over_movexd" in rt:
            print(f"{name}: CPU per cycle / movexd alone = {rt['cpu_per_cycle_over_movexd']}; "
                  f"tick cost p99 {rt['tick_cost_p99_minus_movexd_us']:+} µs, latency p99 "
                  f"{rt['latency_p99_minus_movexd_us']:+} µs against movexd alone")
    print(f"wrote {a.out}")
    return 0 if all("error" not in r for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
