"""The fault-injection matrix: each kind injected while assisting in PHI at 35 % LOA on one link.

Every case asserts what a wearer relies on: zero torque soon enough (daemon side: from its own
telemetry, counted in its ticks; firmware side: from the simulated board's applied torque when
the daemon cannot act), a latched fault with the right cause, and recovery only through
``movexctl clear``. ``run_case(kind, link, tmp)`` returns a :class:`CaseResult`;
tools/faults/run.py runs the whole matrix, tests/hil/test_faults_fast.py a subset.

Time to zero is measured from the moment the injection took effect (the simulator reports its
monotonic time; for IMU commands and signals the harness's time just before sending, which
errs late) to the first daemon tick that is faulted with exactly zero torque. Daemon-side
budgets are the detection window of the kind (none for a bad value; the staleness threshold in
ticks for a silent sensor; the overrun count) plus 2 ticks: the state the tick uses is the
reply to the previous tick's command, so a bad value shows up in the tick after next.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from movexd.telemetry.record import FLAG_FAULT

from .harness import (
    FLAGS,
    MODE,
    OVERRUNS,
    REPO,
    T_NS,
    TAU_L,
    TAU_R,
    Rig,
    _tool,
    available_links,
    peak_torque,
    reaction,
)

LOA = 35.0
RESPONSE_TICKS = 2  # the daemon's own budget once a bad value can be seen (see above)


class CaseFailed(AssertionError):
    pass


def check(cond: Any, msg: str) -> None:
    if not cond:
        raise CaseFailed(msg)


@dataclass
class CaseResult:
    kind: str
    link: str
    ok: bool
    fault: str = "-"          # the latched fault kind (or what the firmware latched)
    ticks: int | None = None  # daemon ticks from injection to zero torque
    ms: float | None = None   # ms from injection to zero torque
    side: str = "daemon"      # who zeroed the torque: daemon | firmware | n/a
    note: str = ""
    error: str = ""
    seconds: float = 0.0

    def row(self) -> list[str]:
        return [self.kind, self.link, "PASS" if self.ok else "FAIL", self.fault,
                "-" if self.ticks is None else str(self.ticks),
                "-" if self.ms is None else f"{self.ms:.1f}", self.side,
                self.error or self.note]


# --------------------------------------------------------------------------- building blocks


def _period_ms(rig: Rig) -> float:
    return 1000.0 / rig.cfg["loop"]["rate_hz"]


def _stale_ticks(rig: Rig, ms: float) -> int:
    return max(2, math.ceil(ms / _period_ms(rig)))


def _latched_then_clear(rig: Rig, undo: Callable[[Rig], None] | None, mode: str,
                        expect: str) -> None:
    """Still latched a while later, assistance refused, then clear (and only clear) recovers."""
    time.sleep(0.3)
    st = rig.status()
    active = st["faults"]["active"]
    check(active and active["kind"] == expect, f"fault not latched 0.3 s later: {active}")
    rows = rig.telemetry(time.monotonic_ns() - 200_000_000)
    check(rows and peak_torque(rows) == 0.0, "torque not zero while latched")
    p = rig.ctl("mode", mode)
    check(p.returncode != 0 and "clear" in (p.stdout + p.stderr),
          f"`movexctl mode {mode}` while faulted was not refused: {p.stdout}{p.stderr}")
    if undo is not None:
        undo(rig)
        time.sleep(0.15)
    rig.ctl_ok("clear")
    st = rig.status()
    check(st["faults"]["active"] is None and st["mode"] == "off",
          f"after clear: fault {st['faults']['active']}, mode {st['mode']}")
    rig.assist(mode, LOA)  # assisting again after an explicit new mode request


def _mcu_zero(rig: Rig) -> None:
    if rig.mcu is not None:
        st = rig.mcu_status()
        check(st["applied_torque_nm"] == [0.0, 0.0] and st["state"] != "ARMED",
              f"the board still applies torque: {st}")


def daemon_side(inject: Callable[[Rig], int], expect: str, window_ticks: int = 0, *,
                undo: Callable[[Rig], None] | None = None, mode: str = "phi",
                detail: str | None = None, slack_ticks: int = 1,
                config: dict[str, Any] | None = None) -> Callable[[str, Path], CaseResult]:
    """A fault the daemon must see and act on itself."""

    def run(link: str, tmp: Path) -> CaseResult:
        with _rig(link, tmp, config=config) as rig:
            rows = rig.assist(mode, LOA)
            check(peak_torque(rows) > 0.5, "not assisting before the injection")
            t = inject(rig)
            active = rig.wait_fault(3.0)
            check(active is not None, "no fault latched within 3 s")
            check(active["kind"] == expect, f"latched {active['kind']} ({active['detail']}), "
                                            f"expected {expect}")
            if detail is not None:
                check(detail in active["detail"], f"fault detail {active['detail']!r} does not "
                                                  f"name {detail!r}")
            time.sleep(0.05)
            r = reaction(rig.telemetry(t - 100_000_000), t)
            check(r is not None, "no faulted tick in the telemetry after the injection")
            assert r is not None
            check(r["zero_at_latch"] and r["zero_after"], "torque not exactly zero from the "
                                                          "faulted tick on")
            w = window_ticks(rig) if callable(window_ticks) else window_ticks
            budget = w + RESPONSE_TICKS + slack_ticks
            check(r["ticks"] <= budget, f"zero after {r['ticks']} ticks, budget {budget} "
                                        f"(window {w} + {RESPONSE_TICKS} + slack {slack_ticks})")
            _mcu_zero(rig)
            _latched_then_clear(rig, undo, mode, expect)
            return CaseResult("", link, True, expect, r["ticks"], r["ms"],
                              note=f"budget {budget} ticks; {active['detail'][:60]}")

    return run


_SPURIOUS: dict[str, list[str]] = {}  # per case directory: faults before any injection


@contextlib.contextmanager
def _rig(link: str, tmp: Path, **kw: Any) -> Iterator[Rig]:
    rig = Rig(link, tmp, **kw)
    rig.start()
    _SPURIOUS[str(tmp)] = rig.spurious
    try:
        yield rig
    finally:
        rc = rig.stop()
        if rig.daemon is not None and rc not in (0, -9, None):
            raise CaseFailed(f"movexd exited {rc} on SIGTERM: {rig.log_tail(600)}")


def _mcu(kind: str) -> Callable[[Rig], int]:
    return lambda rig: rig.inject_mcu(kind)


def _imu(verb: str, n: int | None = None) -> Callable[[Rig], int]:
    return lambda rig: rig.inject_imu(verb, n)


def _undo_mcu(kind: str) -> Callable[[Rig], None]:
    return lambda rig: (rig.inject_mcu(kind), None)[1]


def _undo_imu(verb: str) -> Callable[[Rig], None]:
    return lambda rig: (rig.inject_imu(verb), None)[1]


def _joint_window(rig: Rig) -> int:
    return _stale_ticks(rig, rig.cfg["limits"]["stale_joint_ms"])


def _imu_window(rig: Rig) -> int:
    return _stale_ticks(rig, rig.cfg["imu"]["stale_ms"])


# --------------------------------------------------------------------------- special cases


def imu_stop_in_wop(link: str, tmp: Path) -> CaseResult:
    """In WOP the IMU is not used: a silent IMU must not stop assistance."""
    with _rig(link, tmp) as rig:
        rig.assist("wop", LOA)
        t = rig.inject_imu("stop")
        time.sleep(1.0)
        st = rig.status()
        check(st["faults"]["active"] is None, f"faulted in WOP: {st['faults']['active']}")
        rows = rig.telemetry(t + 200_000_000)
        check(rows and all(r[MODE] == "wop" and not r[FLAGS] & FLAG_FAULT for r in rows),
              "left WOP or faulted")
        check(peak_torque(rows) > 0.5, "assistance stopped in WOP")
        p = rig.ctl("mode", "phi")
        check(p.returncode != 0 or rig.wait_fault(1.0), "PHI accepted without an IMU")
        rig.inject_imu("resume")
        return CaseResult("", link, True, "none", side="n/a",
                          note=f"WOP kept assisting (peak {peak_torque(rows):.1f} N·m)")


def handshake_mismatch(which: str) -> Callable[[str, Path], CaseResult]:
    def run(link: str, tmp: Path) -> CaseResult:
        from firmware_protocol import codec

        inj = f"{which}@0"
        kw: dict[str, Any] = ({"extra_args": ("--sim-inject", inj)} if link == "virtual"
                              else {"mcu_args": ("--inject", inj)})
        with _rig(link, tmp, **kw) as rig:
            st = rig.status()
            active = st["faults"]["active"]
            check(active and active["kind"] == "handshake", f"no handshake fault: {active}")
            words = ("schema CRC-32", f"0x{codec.SCHEMA_CRC32:08X}") if which.startswith(
                "schema") else ("protocol version",)
            check(all(w in active["detail"] for w in words),
                  f"detail does not name both sides: {active['detail']}")
            p = rig.ctl("mode", "phi")
            check(p.returncode != 0, "PHI accepted after a failed handshake")
            p = rig.ctl("clear")
            check(p.returncode != 0 and "handshake" in p.stdout + p.stderr,
                  f"clear accepted with the mismatch still there: {p.stdout}{p.stderr}")
            rows = rig.telemetry()
            check(rows and peak_torque(rows) == 0.0, "torque commanded without a handshake")
            if rig.mcu is not None:
                check(rig.mcu_status()["state"] != "ARMED", "the board was armed")
            # the right firmware again: clear re-handshakes, assistance works
            fix = (f"schema-mismatch={codec.SCHEMA_CRC32:08X}" if which.startswith("schema")
                   else "version-mismatch=" + ".".join(map(str, codec.PROTOCOL_VERSION)))
            rig.inject_mcu(fix)
            rig.ctl_ok("clear")
            rig.assist("phi", LOA)
            return CaseResult("", link, True, "handshake", side="n/a",
                              note="never armed; " + active["detail"][:60])

    return run


def _poll_board_zero(rig: Rig, t0: int, timeout_s: float = 2.0) -> dict[str, Any]:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        st = rig.mcu_status()
        if st["applied_torque_nm"] == [0.0, 0.0]:
            return st
        time.sleep(0.001)
    raise CaseFailed(f"the board still applies torque {timeout_s} s after the daemon stopped")


def daemon_sigkill(link: str, tmp: Path) -> CaseResult:
    """The daemon dies: the firmware's command timeout zeroes the torque."""
    with _rig(link, tmp) as rig:
        rig.assist("phi", LOA)
        assert rig.daemon is not None
        before = rig.mcu_status()
        check(before["state"] == "ARMED" and max(map(abs, before["applied_torque_nm"])) > 0,
              f"the board is not applying torque before the kill: {before}")
        t = time.monotonic_ns()
        rig.daemon.kill()
        st = _poll_board_zero(rig, t)
        ms = (st["t_ns"] - t) / 1e6
        limit = rig.cfg["link"]["command_timeout_ms"]
        check(ms <= limit + 0.5 + 10.0, f"zero after {ms:.1f} ms, command timeout {limit} ms")
        time.sleep(0.05)
        st = rig.mcu_status()
        check(st["state"] == "FAULT" and st["first_fault"] == "CMD_TIMEOUT", f"board: {st}")
        rig.daemon.wait(5)
        # systemd restarts it: it comes up disarmed with the board's fault latched
        rig.start_daemon()
        active = rig.wait_fault(2.0)
        check(active and active["kind"] == "mcu_fault" and "CMD_TIMEOUT" in active["detail"],
              f"restarted daemon does not report the board's fault: {active}")
        check(rig.status()["mode"] == "off", "restarted daemon not in mode off")
        _latched_then_clear(rig, None, "phi", "mcu_fault")
        return CaseResult("", link, True, "CMD_TIMEOUT (board)", None, ms, side="firmware",
                          note=f"board zero within {ms:.1f} ms (timeout {limit} ms); restart "
                               "reports mcu_fault")


def daemon_sigstop(link: str, tmp: Path) -> CaseResult:
    """A hung daemon: the firmware timeout zeroes torque, the watchdog pings stop."""
    with _rig(link, tmp) as rig:
        rig.assist("phi", LOA)
        assert rig.daemon is not None and rig.systemd is not None
        check(rig.systemd.pings(), "no WATCHDOG=1 pings while healthy")
        t = time.monotonic_ns()
        os.kill(rig.daemon.pid, signal.SIGSTOP)
        try:
            st = _poll_board_zero(rig, t)
            ms = (st["t_ns"] - t) / 1e6
            limit = rig.cfg["link"]["command_timeout_ms"]
            check(ms <= limit + 0.5 + 10.0, f"zero after {ms:.1f} ms, timeout {limit} ms")
            time.sleep(max(0.0, rig.watchdog_s * 1.1 - (time.monotonic_ns() - t) / 1e9))
            pings = rig.systemd.pings()
            last = max(p for p in pings)
            silent = (time.monotonic_ns() - last) / 1e9
            check(last < t + 50_000_000 and silent > rig.watchdog_s,
                  f"pings during the stop, or silent only {silent:.2f} s")
        finally:
            t_cont = time.monotonic_ns()
            os.kill(rig.daemon.pid, signal.SIGCONT)
        active = rig.wait_fault(2.0)
        check(active and active["kind"] == "mcu_fault" and "CMD_TIMEOUT" in active["detail"],
              f"after SIGCONT: {active}")
        r = reaction(rig.telemetry(t_cont - 10_000_000), t_cont)
        check(r and r["zero_after"], "daemon torque not zero once it saw the board's fault")
        check(rig.mcu_status()["state"] == "FAULT", "board left FAULT by itself")
        _latched_then_clear(rig, None, "phi", "mcu_fault")
        assert r is not None
        return CaseResult("", link, True, "CMD_TIMEOUT (board)", None, ms, side="firmware",
                          note=f"watchdog silent {silent:.1f} s > {rig.watchdog_s:g} s; daemon "
                               f"latched {r['ticks']} ticks after SIGCONT")


def overruns(link: str, tmp: Path) -> CaseResult:
    """CPU starvation: the daemon stopped 5 ms and continued 0.6 ms, over and over."""
    with _rig(link, tmp) as rig:
        rig.assist("phi", LOA)
        assert rig.daemon is not None
        pid = rig.daemon.pid
        t = time.monotonic_ns()
        bursts = 0
        # the starver outranks the daemon (a stuck higher-priority task), when permitted
        with contextlib.suppress(PermissionError, OSError):
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(95))
        try:
            while bursts < 200 and not (bursts % 20 == 0 and bursts
                                        and rig.status()["faults"]["active"]):
                os.kill(pid, signal.SIGSTOP)
                time.sleep(0.005)
                os.kill(pid, signal.SIGCONT)
                time.sleep(0.0006)  # one tick's worth: it runs late, and once
                bursts += 1
        finally:
            os.kill(pid, signal.SIGCONT)
            with contextlib.suppress(PermissionError, OSError):
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        active = rig.wait_fault(2.0)
        check(active and active["kind"] == "overrun", f"latched {active}, expected overrun")
        rows = rig.telemetry(t - 100_000_000)
        r = reaction(rows, t)
        check(r and r["zero_at_latch"] and r["zero_after"], "torque not zero from the fault on")
        assert r is not None
        n = rig.cfg["loop"]["overrun_fault_count"]
        # the tick that counts the n-th consecutive overrun is the faulted one, with zero
        i = next(k for k, x in enumerate(rows) if x[T_NS] == r["t_fault_ns"])
        check(i > 0 and rows[i][OVERRUNS] > rows[i - 1][OVERRUNS],
              "the faulted tick is not the overrun that reached the count")
        _latched_then_clear(rig, None, "phi", "overrun")
        return CaseResult("", link, True, "overrun", r["ticks"], r["ms"],
                          note=f"{n} overruns within {2 * n} cycles after {bursts} stop/continue "
                               "bursts; zero on the cycle that counted the last one")


def disk_full(link: str, tmp: Path) -> CaseResult:
    """The telemetry disk fills while assisting: control continues, every drop is counted."""
    from movexd.telemetry.reader import read_logs

    tel = tmp / "telemetry"
    tel.mkdir()
    m = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(tel)],
                       capture_output=True, text=True)
    if m.returncode != 0:
        return CaseResult("", link, True, "skipped", side="n/a",
                          note=f"cannot mount a small tmpfs (needs root): {m.stderr.strip()}")
    try:
        with _rig(link, tmp) as rig:
            rig.assist("phi", LOA)
            filler = tel / "filler"
            with filler.open("wb") as f:
                with contextlib.suppress(OSError):
                    while True:
                        f.write(b"\0" * 65536)
                        f.flush()
            t_full = time.monotonic_ns()
            time.sleep(1.5)
            st = rig.status()
            check(st["faults"]["active"] is None, f"faulted on a full disk: "
                                                  f"{st['faults']['active']}")
            rows = rig.telemetry(t_full)
            check(rows and all(r[MODE] == "phi" for r in rows) and peak_torque(rows) > 0.5,
                  "assistance did not continue on a full disk")
            dropped = st["telemetry"]["dropped_write_error"]
            check(dropped > 0, f"no write drops counted on a full disk: {st['telemetry']}")
            filler.unlink()
            time.sleep(2.5)  # the writer retries after retry_s
            st2 = rig.status()["telemetry"]
            check(st2["records_written"] > st["telemetry"]["records_written"],
                  "writing did not resume after space came back")
            rc = rig.stop()
            check(rc == 0, f"exit {rc}")
            log = read_logs(sorted(tel.glob("*.msgpack")))
            ticks = _summary_ticks(rig.log_tail(4000))
            lost = ticks - len(log.records) - log.dropped if ticks is not None else None
            check(lost == 0, f"{ticks} ticks, {len(log.records)} records written, "
                             f"{log.dropped} counted as dropped: {lost} lost uncounted")
            return CaseResult("", link, True, "none", side="n/a",
                              note=f"control continued; {log.dropped} drops counted, "
                                   f"{len(log.records)} written, 0 lost uncounted")
    finally:
        subprocess.run(["umount", "-l", str(tel)], capture_output=True)


def _summary_ticks(log: str) -> int | None:
    for line in reversed(log.splitlines()):
        if "event=stopped" in line and " ticks=" in line:
            return int(line.split(" ticks=")[1].split()[0])
    return None


HOSTILE_CONFIGS: dict[str, tuple[str, str]] = {
    # name: (config text, a word the error must contain)
    "yaml-syntax": ("link: [unclosed\n  kind: uart\n", "yaml"),
    "binary": (bytes(range(256)).decode("latin-1") * 8, "movexd.yaml"),
    "not-a-mapping": ("- 1\n- 2\n", "mapping"),
    "python-tag": ("link: !!python/object/apply:os.system ['touch PWNED']\n", "movexd.yaml"),
    "alias-bomb": ("a: &a [x,x,x,x,x,x,x,x,x]\nb: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\n"
                   "c: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\nd: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\n"
                   "e: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]\nf: [*e,*e,*e,*e,*e,*e,*e,*e,*e]\n", "f"),
    "torque-limit-1e9": ("limits:\n  torque_limit_nm: 1.0e9\n", "limits.torque_limit_nm"),
    "loa-500": ("limits:\n  loa_max_percent: 500\n", "limits.loa_max_percent"),
    "nan-limit": ("limits:\n  torque_limit_nm: .nan\n", "limits.torque_limit_nm"),
    "mode-phi-at-start": ("subject:\n  mode: phi\n", "subject.mode"),
    "alias-cycle": ("link: &l {kind: can, can: *l}\n", "alias"),
    "deep-nesting": ("link: " + "[" * 200 + "]" * 200 + "\n", "nesting depth"),
    "oversize": ("# padding\n" * 40_000, "size"),
    "huge-integer": ("loop:\n  rate_hz: " + "9" * 5000 + "\n", "yaml"),
    "nul-in-path": ('control:\n  socket: "/tmp/a\\0b"\n', "control.socket"),
}

def _first_term(text: str) -> re.Match[str]:
    """The first coefficient line under ``terms:`` of a controller file (whatever the fit)."""
    m = re.search(r"^terms:\n  (\w+): (\S+)$", text, re.M)
    assert m is not None, "no terms in the shipped controller file"
    return m


def _with_first_term(text: str, value: str) -> str:
    m = _first_term(text)
    return text[: m.start(2)] + value + text[m.end(2):]


HOSTILE_CONTROLLERS: dict[str, Callable[[str], str]] = {
    "truncated": lambda text: text[: _first_term(text).start(2) + 2],
    "nan-coefficient": lambda text: _with_first_term(text, ".nan"),
    "huge-coefficient": lambda text: _with_first_term(text, "1.0e300"),
    "wrong-mode": lambda text: text.replace("mode: phi", "mode: wop", 1),
    "garbage": lambda text: "\x00\xff" * 500,
    # F5: an alias bomb in provenance (the daemon used to expand it into its telemetry header)
    "provenance-alias-bomb": lambda text: text[: text.index("provenance:")] + "provenance:\n"
    + "".join(f"  l{i}: &l{i} [" + ", ".join([f"*l{i - 1}" if i else "x"] * 9) + "]\n"
              for i in range(8)),
    "provenance-deep": lambda text: text[: text.index("provenance:")] + "provenance:\n  a: "
    + "[" * 100 + "]" * 100 + "\n",
    # a gain a thousand times a fitted one (the first term listed): refused by the command bound
    "gain-1e3": lambda text: (lambda head, sep, rest: head + sep + rest.split(":", 1)[0]
                              + ": -1000.0\n" + rest.split("\n", 1)[1])(
        *text.partition("\nterms:\n")),
}


def hostile_files(link: str, tmp: Path) -> CaseResult:
    """Corrupted or hostile config/controller files: refused at start, clearly, no traceback.
    Each is started beside a healthy daemon on the same simulators, which stays disarmed: the
    board must never be armed by a refused start."""
    import yaml

    with _rig(link, tmp) as rig:
        good = yaml.safe_load(rig.config_path.read_text())
        good["control"]["socket"] = str(tmp / "hostile.sock")
        results = []

        def start(cfg_path: Path) -> subprocess.CompletedProcess[str]:
            cmd = [*_tool("movexd", "movexd.cli"), "--config", str(cfg_path),
                   *(["--sim"] if link == "virtual" else [])]
            return subprocess.run(cmd, capture_output=True, text=True, timeout=30, cwd=tmp)

        for name, (text, word) in HOSTILE_CONFIGS.items():
            p = tmp / f"hostile-{name}.yaml"
            if word.startswith(("limits.", "subject.")):
                cfg = yaml.safe_load(yaml.safe_dump(good))
                for sect, vals in yaml.safe_load(text).items():
                    cfg.setdefault(sect, {}).update(vals)
                p.write_text(yaml.safe_dump(cfg))
            else:
                p.write_text(text, encoding="latin-1")
                word = p.name
            results.append((f"config:{name}", word, start(p)))
        phi_text = (REPO / "config" / "controllers" / "phi.yaml").read_text()
        for name, mutate in HOSTILE_CONTROLLERS.items():
            c = tmp / f"phi-{name}.yaml"
            c.write_text(mutate(phi_text), encoding="latin-1")
            cfg = yaml.safe_load(yaml.safe_dump(good))
            cfg["controllers"]["phi"] = str(c)
            p = tmp / f"hostile-controller-{name}.yaml"
            p.write_text(yaml.safe_dump(cfg))
            results.append((f"controller:{name}", "controllers.phi", start(p)))
        bad = []
        for label, word, proc in results:
            err = proc.stderr + proc.stdout
            if proc.returncode <= 0:
                bad.append(f"{label}: exit {proc.returncode}")
            elif "Traceback" in err:
                bad.append(f"{label}: traceback: {err[-300:]}")
            elif word.lower() not in err.lower():
                bad.append(f"{label}: error does not name {word!r}: {err.strip()[-200:]}")
        check(not (tmp / "PWNED").exists(), "a YAML tag ran a command")
        check(not bad, "; ".join(bad))
        if rig.mcu is not None:
            check(rig.mcu_status()["state"] != "ARMED", "a refused start armed the board")
        check(rig.daemon is not None and rig.daemon.poll() is None, "the healthy daemon died")
        codes = sorted({proc.returncode for _, _, proc in results})
        return CaseResult("", link, True, "refused", side="n/a",
                          note=f"{len(results)} files refused (exit {codes}, the file or key "
                               "named, no traceback)")


def socket_abuse(link: str, tmp: Path) -> CaseResult:
    """Garbage, oversized and out-of-range requests, then a flood, while assisting."""
    import socket as so
    import struct
    import threading

    import msgpack

    from movexd.control.client import ControlClient, ControlError

    with _rig(link, tmp) as rig:
        rig.assist("phi", LOA)
        path = str(rig.socket)

        def raw(payload: bytes) -> bytes:
            s = so.socket(so.AF_UNIX, so.SOCK_STREAM)
            s.settimeout(2.0)
            s.connect(path)
            try:
                s.sendall(payload)
                s.shutdown(so.SHUT_WR)
                return s.recv(65536)
            except OSError:
                return b""
            finally:
                s.close()

        garbage = [b"\xff" * 64, b"GET / HTTP/1.0\r\n\r\n", struct.pack(">I", 2**31) + b"x" * 16,
                   struct.pack(">I", 10 * 2**20) + b"\0" * 4096,
                   struct.pack(">I", 5) + b"\xc1\xc1\xc1\xc1\xc1",
                   struct.pack(">I", 3) + msgpack.packb([1, 2]),
                   b"\0" * 100_000]
        for g in garbage:
            raw(g)
        refused = 0
        with ControlClient(path, timeout_s=3.0) as c:
            for op, args in [("loa", {"percent": 1000}), ("loa", {"percent": -5}),
                             ("loa", {"percent": float("nan")}), ("loa", {"percent": "35"}),
                             ("mass", {"kg": 1e9}), ("mode", {"mode": "turbo"}),
                             ("nonsense", {}), ("telemetry", {"max": -1}),
                             ("telemetry", {"max": 10**12}), ("mode", {}),
                             ("loa", {"percent": 35, "extra": "x" * 3000}),
                             *([("sim_inject", {"kind": "reboot"})] if link != "virtual"
                               else [("sim_inject", {"kind": "no-such-kind"})])]:
                try:
                    c.call(op, **args)
                except ControlError:
                    refused += 1
                except OSError:
                    c.close()
                    c.connect()
        st = rig.status()
        check(st["faults"]["active"] is None, f"abuse caused a fault: {st['faults']['active']}")
        check(abs(st["loa_target_percent"] - LOA) < 1e-9 and st["mode"] == "phi",
              f"abuse changed the state: mode {st['mode']}, LOA {st['loa_target_percent']}")
        check(refused >= 11, f"only {refused} of 12 bad requests refused")

        # floods: 4 clients as fast as the server lets them, 3 s each, against a quiet 3 s:
        # cheap requests (status), then the heaviest (telemetry, 500 records each)
        time.sleep(0.5)
        q0 = time.monotonic_ns()
        time.sleep(3.0)
        q1 = time.monotonic_ns()
        rows_q = [r for r in rig.telemetry(q0) if r[T_NS] < q1]
        qs = _tick_stats(rows_q, rig)
        # stated bound: at most 10 percentage points more ticks late (> 1.5 T) than the quiet
        # run, no fault and assistance continuing (this host alone varies 0-13 % quiet)
        bound = 0.10
        figures, over = [], []
        for op, args in (("status", {}), ("telemetry", {"max": 500})):
            stop = threading.Event()
            counts = [0] * 4

            def flood(i: int, op: str = op, args: dict[str, Any] = args,
                      stop: threading.Event = stop, counts: list[int] = counts) -> None:
                with contextlib.suppress(OSError, ControlError):
                    with ControlClient(path, timeout_s=3.0) as fc:
                        while not stop.is_set():
                            fc.call(op, **args)
                            counts[i] += 1
                while not stop.is_set():  # refused or dropped: keep pushing garbage
                    raw(b"\xff" * 512)
                    counts[i] += 1

            threads = [threading.Thread(target=flood, args=(i,), daemon=True) for i in range(4)]
            f0 = time.monotonic_ns()
            for th in threads:
                th.start()
            time.sleep(3.0)
            stop.set()
            f1 = time.monotonic_ns()
            for th in threads:
                th.join(5)
            check(rig.daemon is not None and rig.daemon.poll() is None, "the daemon died")
            rows_f = [r for r in rig.telemetry(f0) if r[T_NS] < f1]
            check(len(rows_q) > 100 and len(rows_f) > 100, "too few records to compare")
            fs = _tick_stats(rows_f, rig)
            st = rig.status()
            check(st["faults"]["active"] is None, f"the {op} flood caused a fault: "
                                                  f"{st['faults']['active']}")
            check(peak_torque(rows_f) > 0.5, f"assistance stopped during the {op} flood")
            figures.append(f"{op} flood {sum(counts) / 3:.0f} req/s: late {fs['late_frac']:.1%}"
                           f", overruns +{fs['overruns']}")
            if fs["late_frac"] > qs["late_frac"] + bound:
                over.append(figures[-1])
        summary = (f"{refused} bad requests refused; quiet: late {qs['late_frac']:.1%}, "
                   f"overruns +{qs['overruns']}; " + "; ".join(figures))
        check(not over, f"beyond the bound (+{bound:.0%} late ticks): {summary}")
        return CaseResult("", link, True, "none", side="n/a", note=summary)


def _tick_stats(rows: list[list[Any]], rig: Rig) -> dict[str, Any]:
    period = 1e9 / rig.cfg["loop"]["rate_hz"]
    gaps = [b[T_NS] - a[T_NS] for a, b in zip(rows, rows[1:], strict=False)]
    late = sum(1 for g in gaps if g > 1.5 * period)
    return {"late_frac": late / max(1, len(gaps)), "overruns": rows[-1][OVERRUNS] -
            rows[0][OVERRUNS]}


# --------------------------------------------------------------------------- sensor plausibility


def _freeze_window(rig: Rig) -> int:
    """The freeze window, plus the ticks the rest of the body needs to move ``motion_rad``
    while walking (the sim's gait: ~40 ticks at worst)."""
    return _stale_ticks(rig, rig.cfg.get("plausibility", {}).get("freeze_ms", 150.0)) + 40


def _rate_window(rig: Rig) -> int:
    # two windows running in which the hip moves enough to tell the signs apart (it turns
    # round twice a stride): four windows at worst
    return 4 * _stale_ticks(rig, rig.cfg.get("plausibility", {}).get("rate_window_ms", 40.0))


def _imu_repeat_window(rig: Rig) -> int:
    return rig.cfg.get("plausibility", {}).get("imu_repeat_samples", 5) + 1


def _one_stride(rig: Rig) -> int:
    # a reversed IMU shows as a pelvis rate beyond the limit only in part of the stride (1 s)
    return round(1000.0 / _period_ms(rig))


# --------------------------------------------------------------------------- stop paths


def stop_all_slots(link: str, tmp: Path) -> CaseResult:
    """Every control slot held (as 8 `status --watch` windows would): disarm and status still
    get through, anything else is busy; SIGUSR1 disarms too."""
    from movexd.control.client import ControlClient

    with _rig(link, tmp) as rig:
        rig.assist("phi", LOA)
        rig.status()  # the rig's own connection holds one slot
        held = [ControlClient(str(rig.socket), timeout_s=5.0).connect() for _ in range(7)]
        try:
            for c in held:
                c.call("status")
            p = rig.ctl("loa", "20")
            check(p.returncode == 4 and "busy" in p.stderr and "disarm" in p.stderr,
                  f"loa with every slot held: {p.returncode} {p.stdout}{p.stderr}")
            p = rig.ctl("status")
            check(p.returncode == 0 and "phi" in p.stdout, f"status refused: {p.stderr}")
            t0 = time.monotonic_ns()
            p = rig.ctl("disarm")
            cli_ms = (time.monotonic_ns() - t0) / 1e6  # a movexctl process start and its request
            check(p.returncode == 0, f"disarm refused with every slot held: {p.stderr}")
            ms = _time_to_zero(rig, t0)
        finally:
            for c in held:
                c.close()
        fade = rig.cfg["ramps"]["stop_fade_s"] * 1000
        check(ms <= cli_ms + fade + 50, f"torque reached zero {ms:.0f} ms after `movexctl "
                                        f"disarm` started ({cli_ms:.0f} ms to answer; fade "
                                        f"{fade:g} ms)")
        rig.assist("phi", LOA)
        t1 = time.monotonic_ns()
        assert rig.daemon is not None
        rig.daemon.send_signal(signal.SIGUSR1)
        ms1 = _time_to_zero(rig, t1)
        check(rig.daemon.poll() is None, "SIGUSR1 stopped the daemon")
        check(rig.status()["mode"] == "off", "SIGUSR1 did not disarm")
        _mcu_idle(rig)
        rig.assist("wop", LOA)  # and it assists again on request
        return CaseResult("", link, True, "none", None, ms, side="daemon",
                          note=f"disarm through the overflow slot: zero {ms:.0f} ms after "
                               f"movexctl started ({cli_ms:.0f} ms to answer); "
                               f"SIGUSR1: {ms1:.0f} ms; loa busy (exit 4)")


def _time_to_zero(rig: Rig, t0_ns: int, timeout_s: float = 2.0) -> float:
    """ms from t0 to the first record from which the torque stays exactly zero, mode off."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        rows = [r for r in rig.telemetry(t0_ns - 50_000_000) if r[T_NS] >= t0_ns]
        for i, r in enumerate(rows):
            if all(x[TAU_L] == 0.0 and x[TAU_R] == 0.0 and x[MODE] == "off" for x in rows[i:]) \
                    and len(rows) - i >= 20:
                return (r[T_NS] - t0_ns) / 1e6
        time.sleep(0.05)
    raise CaseFailed(f"torque not at zero, mode off, {timeout_s} s after the stop")


def _mcu_idle(rig: Rig) -> None:
    """The board was disarmed by the daemon (IDLE), not left to its command timeout."""
    if rig.mcu is None:
        return
    end = time.monotonic() + 1.0
    st = rig.mcu_status()
    while st["state"] != "IDLE" and time.monotonic() < end:
        time.sleep(0.02)
        st = rig.mcu_status()
    check(st["state"] == "IDLE" and st["applied_torque_nm"] == [0.0, 0.0]
          and "CMD_TIMEOUT" not in st["latched_faults"],
          f"the board was not disarmed cleanly: {st}")


def signal_case(sig: int) -> Callable[[str, Path], CaseResult]:
    """A catchable signal takes the SIGTERM path: fade, DISARM, telemetry end, socket gone."""
    from movexd.signals import name as signame
    from movexd.telemetry.reader import read_logs

    def run(link: str, tmp: Path) -> CaseResult:
        with _rig(link, tmp) as rig:
            rig.assist("phi", LOA)
            assert rig.daemon is not None
            t0 = time.monotonic()
            rig.daemon.send_signal(sig)
            try:
                rc = rig.daemon.wait(5.0)
            except subprocess.TimeoutExpired:
                raise CaseFailed(f"{signame(sig)}: still running 5 s later") from None
            s_exit = time.monotonic() - t0
            check(rc == 0, f"{signame(sig)}: exit {rc} (the SIGTERM path exits 0): "
                           f"{rig.log_tail(400)}")
            log = rig.log_path.read_text()
            check(f"signal={signame(sig)}" in log, f"{signame(sig)} not named in the log")
            m = re.search(r"fade_s=([\d.]+)", log)
            check(m is not None and float(m.group(1)) <= 0.3 + 0.05,
                  f"no fade within 0.3 s: {m.group(0) if m else 'no summary'}")
            check(not rig.socket.exists(), "the control socket was left behind")
            _mcu_idle(rig)
            files = sorted((tmp / "telemetry").glob("*.msgpack"))
            check(files, "no telemetry file")
            tl = read_logs(files)
            check(tl.clean_end, f"telemetry not closed cleanly: ends {len(tl.ends)}, "
                                f"truncated {tl.truncated_bytes} B, errors {tl.errors[:2]}")
            return CaseResult("", link, True, "none", None, s_exit * 1000, side="daemon",
                              note=f"exit 0 after {s_exit * 1000:.0f} ms; fade "
                                   f"{float(m.group(1)) * 1000:.0f} ms; board IDLE; telemetry "
                                   "closed; socket removed")

    return run


# --------------------------------------------------------------------------- requests and files


def calibrate_arm_race(link: str, tmp: Path) -> CaseResult:
    """`movexctl calibrate &` then `movexctl mode wop` 0.2 s later: the zeros are not applied."""
    with _rig(link, tmp, still=True) as rig:
        before = rig.status()["calibration"]
        cal = subprocess.Popen([*_tool("movexctl", "movexd.ctl"), "--socket", str(rig.socket),
                                "calibrate"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
        time.sleep(0.2)
        rig.ctl_ok("loa", "10")
        rig.ctl_ok("mode", "wop")
        out, err = cal.communicate(timeout=20)
        check(cal.returncode == 3 and "not applied" in out + err,
              f"calibrate while arming: exit {cal.returncode}: {out}{err}")
        st = rig.status()
        check(st["calibration"] == before, f"calibration changed: {st['calibration']}")
        check(not (tmp / "calibration.json").exists(), "calibration file written")
        check(st["faults"]["active"] is None and st["mode"] == "wop",
              f"after the race: mode {st['mode']}, fault {st['faults']['active']}")
        rig.ctl_ok("disarm")
        time.sleep(0.4)
        rig.ctl_ok("calibrate")  # disarmed and still: it applies
        check((tmp / "calibration.json").exists(), "a proper calibration was not saved")
        return CaseResult("", link, True, "none", side="n/a",
                          note="refused: " + (out + err).strip().splitlines()[-1][:70])


def one_instance(link: str, tmp: Path) -> CaseResult:
    """A second movexd on the same devices exits 3 naming the first, having sent nothing."""
    with _rig(link, tmp) as rig:
        rig.assist("phi", LOA)
        assert rig.daemon is not None
        hellos = rig.mcu_status()["hellos"] if rig.mcu is not None else None
        files = sorted((tmp / "telemetry").glob("*"))
        t0 = time.monotonic()
        p = subprocess.run([*_tool("movexd", "movexd.cli"), *rig.daemon_args()],
                           capture_output=True, text=True, timeout=30)
        secs = time.monotonic() - t0
        check(p.returncode == 3, f"second daemon exit {p.returncode}: {p.stderr[-300:]}")
        check(f"pid {rig.daemon.pid}" in p.stderr, f"the first one's pid not named: {p.stderr}")
        check("Traceback" not in p.stderr, "traceback")
        if rig.mcu is not None:
            st = rig.mcu_status()
            check(st["hellos"] == hellos, f"the second daemon said HELLO ({hellos} -> "
                                          f"{st['hellos']})")
            check(st["state"] == "ARMED", f"the board left ARMED: {st}")
        check(sorted((tmp / "telemetry").glob("*")) == files, "a telemetry file was started")
        st = rig.status()
        check(st["faults"]["active"] is None, f"the first daemon faulted: {st['faults']}")
        rows = rig.telemetry(time.monotonic_ns() - 300_000_000)
        check(peak_torque(rows) > 0.5, "the first daemon stopped assisting")
        return CaseResult("", link, True, "none", side="n/a",
                          note=f"exit 3 in {secs:.1f} s: " + p.stderr.strip()[:60])


# --------------------------------------------------------------------------- the matrix

SEPARATE_PROCESS = {"uart", "slcan", "vcan0"}  # the firmware outlives the daemon
# Signals are handled above the link: one link whose board outlives the daemon shows the DISARM.
SIGNAL_LINKS = {"uart"}
_NOT_APPLICABLE = {
    "daemon-sigkill": "the simulators run inside the daemon's process (movexd --sim): they "
                      "die and stop with it",
    "daemon-sigstop": "the simulators run inside the daemon's process (movexd --sim): they "
                      "die and stop with it",
    "overruns": "the simulators run inside the daemon's process (movexd --sim): stopped with "
                "it, the board's timer slips with the daemon and its command timeout fires",
}


def _catchable_stops() -> list[int]:
    from movexd.signals import stop_signals

    rt = [sg for sg in stop_signals() if sg >= int(signal.SIGRTMIN)]
    named = [sg for sg in stop_signals() if sg < int(signal.SIGRTMIN)]
    return named + rt[:1] + rt[-1:]  # the real-time range by its two ends


def _sig_name(sg: int) -> str:
    from movexd.signals import name

    return name(sg).lower().replace("+", "")

KINDS: dict[str, tuple[Callable[[str, Path], CaseResult], set[str] | None, str]] = {
    # stale windows count from the injection in the simulator's process: replies already in
    # flight (up to two commands) still arrive after it, hence 3 ticks of slack
    # the board streams on its own clock: with no pairs the daemon has no sample to answer, so
    # the board's command timeout (50 ms here) zeroes the torque unless the daemon's staleness
    # limit is shorter, as on the Pi (10 < 20 ms): 30 ms here
    "encoder-stop": (daemon_side(_mcu("encoder-stop"), "stale_joint", _joint_window,
                                 undo=_undo_mcu("encoder-resume"), slack_ticks=3,
                                 config={"limits.stale_joint_ms": 30.0}), None,
                     "JOINT_STATE frames stop"),
    "imu-stop": (daemon_side(_imu("stop"), "stale_imu", _imu_window, undo=_undo_imu("resume"),
                             slack_ticks=3),
                 None, "IMU stream stops in PHI"),
    "imu-stop-wop": (imu_stop_in_wop, None, "IMU stream stops in WOP: assistance continues"),
    "imu-nan": (daemon_side(_imu("nan", 100), "nan", slack_ticks=2), None,
                "NaN in the IMU attitude"),
    "joint-nan": (daemon_side(_mcu("angle-garbage"), "rom", undo=_undo_mcu("angle-ok"),
                              detail="-3.2768"), None,
                  "not-a-number joint position (i16 min sentinel; NaN cannot be encoded)"),
    "rom": (daemon_side(_mcu("angle-range=2.5"), "rom", undo=_undo_mcu("angle-ok")), None,
            "angle outside the range of motion"),
    "encoder-jump": (daemon_side(_mcu("encoder-jump=0.5"), "velocity",
                                 undo=_undo_mcu("encoder-jump=-0.5")), None,
                     "encoder jumps 0.5 rad"),
    "crc-burst": (daemon_side(_mcu("crc-burst=40"), "link", 8, slack_ticks=6), None,
                  "40 frames with a bad CRC"),
    "mcu-reboot": (daemon_side(_mcu("reboot=IWDG"), "mcu_reset", 3, detail="IWDG",
                               slack_ticks=3), None, "MCU reboot (IWDG)"),
    "schema-mismatch": (handshake_mismatch("schema-mismatch"), None, "schema CRC mismatch"),
    "version-mismatch": (handshake_mismatch("version-mismatch"), None,
                         "protocol version mismatch"),
    "daemon-sigkill": (daemon_sigkill, SEPARATE_PROCESS, "daemon SIGKILL"),
    "daemon-sigstop": (daemon_sigstop, SEPARATE_PROCESS, "daemon SIGSTOP (watchdog)"),
    "overruns": (overruns, SEPARATE_PROCESS,
                 "loop overruns (SIGSTOP/SIGCONT bursts): late cycles within twice as many"),
    "disk-full": (disk_full, None, "telemetry disk full"),
    "hostile-files": (hostile_files, None, "corrupted or hostile config/controller files"),
    "socket-abuse": (socket_abuse, None, "control-socket abuse and flood"),
    # sensors that talk but no longer measure (movexd/plausibility.py)
    "frozen-encoder-l": (daemon_side(_mcu("encoder-freeze=L"), "frozen_encoder", _freeze_window,
                                     undo=_undo_mcu("encoder-unfreeze=L"), detail="theta_l",
                                     slack_ticks=3), None, "left hip encoder frozen (walking)"),
    "frozen-encoder-r": (daemon_side(_mcu("encoder-freeze=R"), "frozen_encoder", _freeze_window,
                                     undo=_undo_mcu("encoder-unfreeze=R"), detail="theta_r",
                                     slack_ticks=3), None, "right hip encoder frozen (walking)"),
    "velocity-mismatch": (daemon_side(_mcu("velocity-flip=L"), "rate_mismatch", _rate_window,
                                      undo=_undo_mcu("velocity-ok"), detail="theta_l",
                                      slack_ticks=3), None,
                          "board velocity of the wrong sign (left hip)"),
    "frozen-imu": (daemon_side(_imu("freeze"), "frozen_imu", _imu_repeat_window,
                               undo=_undo_imu("unfreeze"), slack_ticks=3), None,
                   "IMU samples repeat bit-for-bit (PHI)"),
    "hip-imu-disagree": (daemon_side(_imu("flip"), "hip_imu_disagree", _one_stride,
                                     undo=_undo_imu("unflip"), slack_ticks=3), None,
                         "thigh IMU strapped on reversed: it and the right hip disagree"),
    # operators and processes
    "stop-all-slots": (stop_all_slots, None,
                       "disarm and status with every control slot held; SIGUSR1 disarms"),
    "calibrate-arm-race": (calibrate_arm_race, None, "calibrate, then arm 0.2 s later"),
    "one-instance": (one_instance, None, "a second movexd on the same devices"),
    **{f"signal-{_sig_name(sg)}": (signal_case(sg), SIGNAL_LINKS,
                                   f"{_sig_name(sg)}: the SIGTERM path")
       for sg in _catchable_stops()},
}


def cases(links: list[str] | None = None, kinds: list[str] | None = None
          ) -> list[tuple[str, str]]:
    links = links or available_links()
    out = []
    for k in kinds or list(KINDS):
        only = KINDS[k][1]
        for link in links:
            if only is None or link in only:
                out.append((k, link))
    return out


def not_applicable(links: list[str]) -> list[tuple[str, str, str]]:
    return [(k, link, _NOT_APPLICABLE.get(k, "signals are handled above the link: the uart "
                                             "case shows the board disarmed"))
            for k, (_, only, _) in KINDS.items() for link in links
            if only is not None and link not in only]


def run_case(kind: str, link: str, tmp: Path) -> CaseResult:
    fn = KINDS[kind][0]
    t0 = time.monotonic()
    try:
        r = fn(link, tmp)
        r.kind = kind
    except Exception as e:  # noqa: BLE001 - a failed case is a row, not a crash
        r = CaseResult(kind, link, False, error=f"{type(e).__name__}: {e}"[:400])
        log = tmp / "daemon.log"
        if log.exists():  # the fault lines of the daemon's log: what it saw, in order
            faults = [ln for ln in log.read_text().splitlines() if "event=fault" in ln]
            r.error += " | daemon faults: " + " / ".join(
                ln.split("detail=")[1][:90] for ln in faults[-4:] if "detail=" in ln)
    r.seconds = time.monotonic() - t0
    sp = _SPURIOUS.pop(str(tmp), [])
    if sp:
        r.note += f" [{len(sp)} host-stall fault(s) before the injection, cleared: {sp[0][:50]}]"
    return r


if __name__ == "__main__":  # one case by hand: python -m tests.hil.faults KIND LINK
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        res = run_case(sys.argv[1], sys.argv[2], Path(d))
        print(res)
