"""`make soak`: movexd in PHI at 500 Hz on the simulators for a long time, as deployed.

The daemon and both simulators run in their own processes (default link: UART on a pty), with
the simulators' walking gait. Every few seconds the LOA or the mode changes (PHI <-> WOP, with
their cross-fades); once a minute a fault is injected, cleared with `clear` and assistance
resumed. At the end it prints ticks, overruns, periods > 1.5 T, telemetry records written vs
expected, dropped, RSS and open file descriptors at start and end, and checks the floors:
0 telemetry records lost uncounted, RSS growth < 1 MB, no fd growth.

    python tools/soak/run.py [--seconds S] [--link uart|slcan|virtual|vcan0]

RSS and fds "at start" are taken after a warm-up (--warmup, default 20 s: imports, buffers and
the 2000-record recent-samples ring filling up), so growth measures the steady state.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

from movexd.control.client import ControlError  # noqa: E402
from movexd.telemetry.reader import read_logs  # noqa: E402
from tests.hil.faults import _summary_ticks  # noqa: E402
from tests.hil.harness import T_NS, Rig, available_links  # noqa: E402

LOAS = (25.0, 30.0, 35.0, 40.0)
FAULTS = (("encoder-stop", "encoder-resume"), ("crc-burst=40", None), ("imu", "resume"),
          ("reboot=IWDG", None))


def rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def _try(rig: Rig, op: str, **args: object) -> None:
    """A request the soak makes; a refusal (e.g. clear while a cause persists) is printed."""
    try:
        rig.call(op, **args)
    except ControlError as e:
        print(f"    {op} refused: {e}", flush=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=float(os.environ.get("SOAK_S", 600)))
    p.add_argument("--link", default="uart", choices=("uart", "slcan", "virtual", "vcan0"))
    p.add_argument("--warmup", type=float, default=20.0)
    p.add_argument("--every", type=float, default=4.0, help="seconds between LOA/mode changes")
    a = p.parse_args(argv)
    if a.link not in available_links():
        print(f"soak: link {a.link} is not available here")
        return 2
    with tempfile.TemporaryDirectory(prefix="movexd-soak-") as tmp:
        rig = Rig(a.link, Path(tmp)).start()
        assert rig.daemon is not None
        pid = rig.daemon.pid
        ok = False
        try:
            ok = soak(rig, pid, a)
        finally:
            if rig.daemon.poll() is None:
                rig.stop()
    return 0 if ok else 1


def soak(rig: Rig, pid: int, a: argparse.Namespace) -> bool:
    rig.assist("phi", 35.0)
    t_start = time.monotonic()
    t_end = t_start + a.seconds
    print(f"soak: {a.seconds:g} s on {a.link}, PHI at 500 Hz, LOA/mode change every "
          f"{a.every:g} s, a fault injected and cleared every 60 s", flush=True)
    rss0 = fd0 = None
    n_change = n_injected = 0
    spurious: list[str] = []
    mode = "phi"
    next_change = t_start + a.every
    next_fault = t_start + 60.0
    next_line = t_start + 30.0
    while time.monotonic() < t_end:
        time.sleep(0.05)
        now = time.monotonic()
        if rss0 is None and now - t_start >= min(a.warmup, a.seconds / 4):
            rss0, fd0 = rss_kb(pid), fds(pid)
        active = rig.status()["faults"]["active"]
        if active is not None:  # not injected by us: count it, clear it, assist again
            spurious.append(f"{active['kind']}: {active['detail']}")
            print(f"  [{now - t_start:6.0f} s] unexpected fault {spurious[-1]}", flush=True)
            time.sleep(0.2)
            _try(rig, "clear")
            _try(rig, "mode", mode=mode)
            continue
        if now >= next_fault:
            kind, undo = FAULTS[n_injected % len(FAULTS)]
            n_injected += 1
            if mode != "phi":  # inject while assisting in PHI
                mode = "phi"
                _try(rig, "mode", mode="phi")
                time.sleep(1.2)
            if kind == "imu":
                rig.inject_imu("stop")
            else:
                rig.inject_mcu(kind)
            f = rig.wait_fault(3.0)
            if undo == "resume":
                rig.inject_imu("resume")
            elif undo is not None:
                rig.inject_mcu(undo)
            time.sleep(0.3)
            _try(rig, "clear")
            _try(rig, "loa", percent=35.0)
            _try(rig, "mode", mode="phi")
            print(f"  [{now - t_start:6.0f} s] injected {kind}: "
                  f"{f['kind'] if f else 'NO FAULT'}; cleared, PHI again", flush=True)
            if f is None:
                spurious.append(f"injected {kind} latched nothing")
            next_fault += 60.0
            next_change = time.monotonic() + a.every
            continue
        if now >= next_change:
            n_change += 1
            if n_change % 3 == 0:
                mode = "wop" if mode == "phi" else "phi"
                _try(rig, "mode", mode=mode)
            else:
                _try(rig, "loa", percent=LOAS[n_change % len(LOAS)])
            next_change += a.every
        if now >= next_line:
            st = rig.status()
            print(f"  [{now - t_start:6.0f} s] mode {st['mode']} LOA {st['loa_percent']:.0f} % "
                  f"ticks {st['loop']['ticks']} overruns {st['loop']['overruns']} "
                  f"dropped {st['telemetry']['dropped_total']} RSS {rss_kb(pid) / 1024:.1f} MB "
                  f"fds {fds(pid)}", flush=True)
            next_line += 30.0
    rss1, fd1 = rss_kb(pid), fds(pid)
    if rss0 is None:
        rss0, fd0 = rss1, fd1
    tel = rig.status()["telemetry"]
    rc = rig.stop()
    ticks = _summary_ticks(rig.log_tail(5000))
    log = read_logs(sorted((rig.tmp / "telemetry").glob("*.msgpack")))
    stopped = [ln for ln in rig.log_tail(5000).splitlines() if "event=stopped" in ln]
    overruns = missed = None
    if stopped:
        s = stopped[-1]
        overruns = int(s.split(" overruns=")[1].split()[0])
        missed = int(s.split(" missed=")[1].split()[0])
    period = 2_000_000
    times = [r[T_NS] for r in log.records]
    late = sum(1 for x, y in zip(times, times[1:], strict=False) if y - x > 1.5 * period)
    written, dropped = len(log.records), log.dropped
    lost = None if ticks is None else ticks - written - dropped
    print(f"\nsoak figures ({a.seconds:g} s, link {a.link}, exit {rc}):")
    print(f"  ticks                    {ticks}")
    print(f"  overruns                 {overruns} (deadlines missed {missed})")
    print(f"  periods > 1.5 T          {late} of {max(0, written - 1)} "
          f"({100.0 * late / max(1, written - 1):.2f} %)")
    print(f"  telemetry written        {written} records (expected {ticks}: one per tick)")
    print(f"  telemetry dropped        {dropped} counted in the files "
          f"(daemon's count {tel['dropped_total']})")
    print(f"  lost uncounted           {lost}")
    print(f"  RSS start/end            {rss0 / 1024:.2f} / {rss1 / 1024:.2f} MB "
          f"(growth {(rss1 - rss0) / 1024:+.2f} MB; start = after {a.warmup:g} s warm-up)")
    print(f"  open fds start/end       {fd0} / {fd1}")
    print(f"  changes / faults         {n_change} LOA or mode changes, {n_injected} injected "
          f"and cleared, {len(spurious)} unexpected")
    for s in spurious[:10]:
        print(f"    unexpected: {s}")
    floors = {"0 lost uncounted": lost == 0, "RSS growth < 1 MB": rss1 - rss0 < 1024,
              "no fd growth": fd1 <= fd0, "clean exit": rc == 0}
    for k, v in floors.items():
        print(f"  floor {k:20s} {'ok' if v else 'FAILED'}")
    return all(floors.values())


if __name__ == "__main__":
    raise SystemExit(main())
