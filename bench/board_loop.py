"""The link half of the coming cycle thread, alone: board-clocked, one selector, answer each pair.

Starts ``movex-sim stm32`` on a UART pty (its own process, a drifting clock), switches it to
board-clocked streaming, then for --seconds selects on the link fd, decodes with
read_available() and answers every pair at once with a heartbeat TORQUE_CMD. Prints one JSON
object: the board's own figures (board_latency_us, cycles_without_command, max_gap_ms, from
its stdin 'stats' over the steady part) and this process's (latency from the pair's last byte
read to the command written, CPU per cycle split into user and system time: on a pty most of
it is the kernel's tty layer, which a real UART does not have).

    python bench/board_loop.py [--seconds 10] [--period-us 2000] [--drift-ppm 100]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import selectors
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from firmware_protocol.client import Stm32Client  # noqa: E402
from firmware_protocol.codec import Param  # noqa: E402
from firmware_protocol.transport.uart import UartTransport  # noqa: E402


def _pct(xs: list[float], q: float) -> float | None:
    if not xs:
        return None
    xs = sorted(xs)
    return round(xs[min(len(xs) - 1, int(q * len(xs)))], 1)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--period-us", type=int, default=2000)
    ap.add_argument("--drift-ppm", type=float, default=100.0)
    ap.add_argument("--warmup-s", type=float, default=1.0)
    args = ap.parse_args(argv)
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    sim = subprocess.Popen([sys.executable, "-m", "movexd.simcli", "stm32", "--uart", "pty",
                            "--clock-drift-ppm", str(args.drift_ppm)], stdin=subprocess.PIPE,
                           stdout=subprocess.PIPE, text=True, env=env)
    assert sim.stdin is not None and sim.stdout is not None

    def ask(line: str) -> dict:
        sim.stdin.write(line + "\n")
        sim.stdin.flush()
        return json.loads(sim.stdout.readline())

    try:
        path = sim.stdout.readline().strip()
        client = Stm32Client(UartTransport.open(path), snapshots=False)
        client.handshake()
        client.set_config(Param.STREAM_PERIOD_US, args.period_us)
        sel = selectors.DefaultSelector()
        fd = client.fileno()
        assert fd is not None
        sel.register(fd, selectors.EVENT_READ)
        pair = client.pair
        lat_us: list[float] = []
        t_end_warm = time.monotonic() + args.warmup_s
        warm = True
        cycles = 0
        ru0 = resource.getrusage(resource.RUSAGE_SELF)
        t_end = t_end_warm + args.seconds
        while time.monotonic() < t_end:
            if not sel.select(0.05):
                continue
            if client.read_available():
                client.send_torque(0.0, 0.0, 0)
                if not warm:
                    lat_us.append((time.monotonic_ns() - pair.rx_ns) / 1e3)
                    cycles += 1
            if warm and time.monotonic() >= t_end_warm:
                warm = False
                ask("stats reset")
                ru0 = resource.getrusage(resource.RUSAGE_SELF)
        ru = resource.getrusage(resource.RUSAGE_SELF)
        board = ask("stats")
        client.close()
    finally:
        sim.terminate()
        sim.wait(5)
    print(json.dumps({
        "period_us": args.period_us, "drift_ppm": args.drift_ppm, "cycles": cycles,
        "board": {k: board[k] for k in ("samples", "cycles_without_command", "stale_commands",
                                        "samples_skipped", "board_latency_us", "max_gap_ms",
                                        "sample_emit_late_us")},
        "host_latency_us": {"p50": _pct(lat_us, 0.5), "p99": _pct(lat_us, 0.99)},
        "host_cpu_us_per_cycle": {
            "user": round((ru.ru_utime - ru0.ru_utime) / max(1, cycles) * 1e6, 1),
            "system": round((ru.ru_stime - ru0.ru_stime) / max(1, cycles) * 1e6, 1)},
    }, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
