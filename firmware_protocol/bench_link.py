"""Round-trip latency bench: TORQUE_CMD sent -> matched JOINT_STATE_L/R pair received.

    python -m firmware_protocol.bench_link [--n 3000] [--rate 500] [--links virtual,uart,slcan]

Links: python-can ``virtual`` (sim thread in this process), UART over a pty with
``movex-sim stm32`` in another process, and python-can's ``slcan`` driver (as shipped, and with
chunked reads) against the sim's slcan adapter on a pty (another process). For the pty link the
client is measured both with its reader thread and driven by ``poll()`` from a select loop (what
``loop.add_reader`` does).
Prints p50/p99/p99.9/max in microseconds, the cost of ``send_torque()`` in the caller, and the
CPU of this (host) process per wall second (for ``virtual`` it includes the simulator thread).
Figures on a shared VM are noisy: compare p50/p99, rerun on the Pi.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

from .client import Stm32Client
from .codec import Param
from .transport.can import CanTransport
from .transport.uart import UartTransport

REPO = Path(__file__).resolve().parents[1]
SIM_EXTRA: list[str] = []  # extra movex-sim arguments (e.g. --rt-priority 50)


def _pct(xs: list[int], q: float) -> float:
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] / 1e3


def _spawn(*args: str) -> tuple[subprocess.Popen[str], str]:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([sys.executable, "-m", "movexd.simcli", "stm32", *args,
                          "--cmd-timeout-ms", "50", *SIM_EXTRA],
                         stdout=subprocess.PIPE, text=True, env=env)
    assert p.stdout is not None
    return p, p.stdout.readline().strip()


def _run(client: Stm32Client, n: int, rate_hz: float, threaded: bool) -> dict[str, object]:
    lat: list[int] = []
    client.on_joint_states = lambda js: lat.append(js.rx_ns - js.cmd_sent_ns)
    if threaded:
        client.start()
    client.handshake()
    client.set_config(Param.CMD_TIMEOUT_MS, 50)
    client.arm()
    period = int(1e9 / rate_hz)
    send_cost: list[int] = []
    cpu0 = time.process_time()
    t0 = time.monotonic_ns()
    for i in range(n):
        a = time.monotonic_ns()
        client.send_torque(0.5, -0.5)
        send_cost.append(time.monotonic_ns() - a)
        deadline = t0 + (i + 1) * period
        while (rem := deadline - time.monotonic_ns()) > 0:
            if threaded:
                time.sleep(min(rem, 1_000_000) * 1e-9)
            else:
                client.poll(rem * 1e-9)
    cpu_pct = 100.0 * (time.process_time() - cpu0) / ((time.monotonic_ns() - t0) * 1e-9)
    end = time.monotonic() + 0.5
    while client.health.awaiting_states and time.monotonic() < end:
        if threaded:
            time.sleep(0.002)
        else:
            client.poll(0.002)
    h = client.health
    st = client.status
    return {"n": n, "answered": len(lat), "missed": h.missed_joint_states,
            "decode_errors": h.decode_errors,
            "rtt_us": {"p50": _pct(lat, 0.5), "p99": _pct(lat, 0.99), "p999": _pct(lat, 0.999),
                       "max": _pct(lat, 1.0)},
            "send_us": {"p50": _pct(send_cost, 0.5), "p99": _pct(send_cost, 0.99)},
            "host_process_cpu_percent": round(cpu_pct, 1),
            "state_at_end": st.state.name if st else None}


def bench_virtual(n: int, rate: float) -> dict[str, object]:
    from .sim.stm32_runner import Stm32SimRunner

    ch = "bench-" + uuid.uuid4().hex[:8]
    runner = Stm32SimRunner(CanTransport(interface="virtual", channel=ch)).start()
    client = Stm32Client(CanTransport(interface="virtual", channel=ch))
    try:
        return _run(client, n, rate, threaded=True)
    finally:
        client.close()
        runner.stop()


def bench_uart(n: int, rate: float, threaded: bool) -> dict[str, object]:
    proc, path = _spawn("--uart", "pty")
    try:
        client = Stm32Client(UartTransport.open(path))
        try:
            return _run(client, n, rate, threaded=threaded)
        finally:
            client.close()
    finally:
        proc.terminate()
        proc.wait(5)


def bench_slcan(n: int, rate: float, chunked: bool = False) -> dict[str, object]:
    proc, path = _spawn("--slcan", "pty")
    try:
        client = Stm32Client(CanTransport(interface="slcan", channel=path,
                                          slcan_chunked=chunked))
        try:
            return _run(client, n, rate, threaded=True)
        finally:
            client.close()
    finally:
        proc.terminate()
        proc.wait(5)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m firmware_protocol.bench_link",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=3000, help="commands per link (default 3000)")
    ap.add_argument("--rate", type=float, default=500.0, help="command rate in Hz (default 500)")
    ap.add_argument("--links", default="virtual,uart,uart-poll,slcan,slcan-chunked",
                    help="comma list of virtual, uart, uart-poll, slcan, slcan-chunked")
    ap.add_argument("--json", action="store_true", help="print the results as JSON too")
    ap.add_argument("--sim-rt-priority", type=int, default=0,
                    help="run the simulator process under SCHED_FIFO N (if permitted)")
    args = ap.parse_args(argv)
    if args.sim_rt_priority:
        SIM_EXTRA[:] = ["--rt-priority", str(args.sim_rt_priority)]
    runs = {"virtual": lambda: bench_virtual(args.n, args.rate),
            "uart": lambda: bench_uart(args.n, args.rate, threaded=True),
            "uart-poll": lambda: bench_uart(args.n, args.rate, threaded=False),
            "slcan": lambda: bench_slcan(args.n, args.rate),
            "slcan-chunked": lambda: bench_slcan(args.n, args.rate, chunked=True)}
    results = {}
    print(f"round trip TORQUE_CMD -> JOINT_STATE L+R, {args.n} commands at {args.rate:g} Hz "
          f"(us)")
    print(f"{'link':28s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>9s} {'answered':>9s} "
          f"{'send p50/p99':>13s} {'cpu%':>5s}")
    labels = {"virtual": "virtual (thread, 1 proc)", "uart": "uart pty (reader thread)",
              "uart-poll": "uart pty (poll/select)", "slcan": "slcan pty (python-can)",
              "slcan-chunked": "slcan pty (chunked reads)"}
    for name in args.links.split(","):
        if name not in runs:
            print(f"unknown link {name!r}; choose from {', '.join(runs)}", file=sys.stderr)
            return 2
        r = runs[name]()
        results[name] = r
        rtt = r["rtt_us"]
        snd = r["send_us"]
        assert isinstance(rtt, dict) and isinstance(snd, dict)
        print(f"{labels[name]:28s} {rtt['p50']:8.0f} {rtt['p99']:8.0f} {rtt['p999']:8.0f} "
              f"{rtt['max']:9.0f} {r['answered']!s:>9s} {snd['p50']:6.1f}/{snd['p99']:<6.1f} "
              f"{r['host_process_cpu_percent']:5.1f}", flush=True)
    if args.json:
        print(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
