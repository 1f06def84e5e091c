"""Hardware-in-the-loop rig: movexd, the simulated STM32 and the simulated IMU as they run on
the Pi, each in its own process, over one link.

    rig = Rig("uart", tmp_dir).start()     # daemon under NOTIFY_SOCKET, READY=1 awaited
    rig.ctl("mode", "phi")                 # movexctl, as an operator runs it
    rows = rig.telemetry(since_ns)         # the daemon's per-tick records (control socket)
    t = rig.inject_mcu("encoder-stop")     # `movex-sim stm32` stdin: applied now, its time
    rig.mcu_status()                       # the board's state and applied torque
    rig.stop()

Links (LINKS): ``uart`` (a pty pair), ``slcan`` (python-can's slcan driver against the
emulated LAWICEL adapter on a pty), ``virtual`` (python-can's in-process bus: that is
``movexd --sim``, simulators inside the daemon's process, injected through the control
socket), ``vcan0`` (SocketCAN; present only where ``ip link add vcan0 type vcan`` was run).

Every process reads one clock (CLOCK_MONOTONIC is system-wide), so times the simulators report
and the daemon's telemetry time stamps compare directly.
"""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import yaml

from movexd.control.client import ControlClient
from movexd.telemetry.record import FLAG_FAULT, FLAG_MCU_ARMED, INDEX

REPO = Path(__file__).resolve().parents[2]
LINKS = ("uart", "slcan", "virtual", "vcan0")
T_NS, TAU_L, TAU_R = INDEX["time_ns"], INDEX["tau_cmd_l"], INDEX["tau_cmd_r"]
MODE, LOA, FLAGS, OVERRUNS = INDEX["mode"], INDEX["loa"], INDEX["flags"], INDEX["overruns"]


# config/sim.yaml plus what this shared 2-vCPU VM needs: under load it misses up to 40 % of
# 2 ms deadlines and stalls processes for 30+ ms (steal time ~20 %), which the shipped sim
# thresholds (30 ms stale, 12 rad/s, 5 overruns) turn into spurious faults before any
# injection. Every budget below is computed from these values; none is hidden.
HIL_CONFIG: dict[str, Any] = {
    "limits.stale_joint_ms": 100.0,      # the largest the config allows
    "imu.stale_ms": 100.0,
    "limits.max_velocity_rad_s": 50.0,  # likewise; the gait peaks ~5 rad/s, the jump is 250
    "loop.overrun_fault_count": 10,
}


def link_skip_reason(link: str) -> str | None:
    """Why this link cannot run on this machine, or None."""
    if link == "vcan0" and not Path("/sys/class/net/vcan0").exists():
        return "no vcan0 interface (needs SocketCAN: ip link add vcan0 type vcan)"
    return None


def available_links() -> list[str]:
    return [k for k in LINKS if link_skip_reason(k) is None]


def unit_watchdog_s() -> float:
    """WatchdogSec= of the shipped unit: the harness's systemd expects pings within it."""
    text = (REPO / "systemd" / "movexd.service").read_text()
    m = re.search(r"^WatchdogSec=(\d+(?:\.\d+)?)(ms|s)?\s*$", text, re.M)
    if m is None:
        return 2.0
    return float(m.group(1)) / (1000.0 if m.group(2) == "ms" else 1.0)


# As deployed: systemd starts movexd under SCHED_FIFO 80 with CPUSchedulingResetOnFork=true
# (the main thread is FIFO, threads it starts are not; the tick thread raises itself). The
# simulators stand in for hardware, which a busy host never delays: they run above the
# daemon. Only where permitted (root, RLIMIT_RTPRIO); MOVEX_HIL_RT=0: off.
DAEMON_FIFO = 80
SIM_FIFO = 90


_PR_SET_PDEATHSIG = 1


def _fifo(priority: int, reset_on_fork: bool = False) -> Any:
    """preexec_fn: SCHED_FIFO when permitted; SIGTERM when the harness thread that started it
    dies (no orphaned daemons or simulators after an interrupted run)."""
    rt = os.environ.get("MOVEX_HIL_RT", "1") != "0"

    def apply() -> None:
        import ctypes

        ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if rt:
            try:
                policy = os.SCHED_FIFO | (os.SCHED_RESET_ON_FORK if reset_on_fork else 0)
                os.sched_setscheduler(0, policy, os.sched_param(priority))
            except (PermissionError, OSError):
                pass  # runs SCHED_OTHER; timing on a busy host is then the host's

    return apply


def _tool(name: str, module: str) -> list[str]:
    exe = Path(sys.executable).parent / name
    return [str(exe)] if exe.exists() else [sys.executable, "-m", module]


class FakeSystemd:
    """The service manager's side of sd_notify: a datagram socket; every message time-stamped."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[tuple[int, dict[str, str]]] = []
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._run, daemon=True, name="fake-systemd")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            fields = dict(line.partition("=")[::2] for line in data.decode().splitlines())
            with self._cond:
                self.messages.append((time.monotonic_ns(), fields))
                self._cond.notify_all()

    def wait_for(self, key: str, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        with self._cond:
            while not any(key in f for _, f in self.messages):
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def pings(self) -> list[int]:
        with self._cond:
            return [t for t, f in self.messages if f.get("WATCHDOG") == "1"]

    def close(self) -> None:
        self._stop.set()
        self.sock.close()
        self._thread.join(1.0)


class SimProcess:
    """`movex-sim stm32|imu` in its own process; first stdout line is its device path."""

    def __init__(self, args: list[str], log: Path) -> None:
        self._log = log.open("w")
        self.proc = subprocess.Popen([*_tool("movex-sim", "movexd.simcli"), *args],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self._log, text=True, bufsize=1,
                                     preexec_fn=_fifo(SIM_FIFO))
        assert self.proc.stdout is not None
        self.path = self.proc.stdout.readline().strip()
        if not self.path:
            raise RuntimeError(f"movex-sim {' '.join(args)} did not start: "
                               f"{log.read_text()[-500:]}")
        self._lock = threading.Lock()

    def command(self, line: str, reply: bool = True) -> dict[str, Any] | None:
        assert self.proc.stdin is not None and self.proc.stdout is not None
        with self._lock:
            self.proc.stdin.write(line + "\n")
            self.proc.stdin.flush()
            if not reply:
                return None
            out = self.proc.stdout.readline()
        if not out:
            raise RuntimeError(f"simulator closed its output after {line!r}")
        return json.loads(out)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()


class Rig:
    """One daemon and its simulators on one link."""

    def __init__(self, link: str, tmp: Path, *, config: dict[str, Any] | None = None,
                 watchdog_s: float | None = None, telemetry: bool = True,
                 extra_args: tuple[str, ...] = (), mcu_args: tuple[str, ...] = (),
                 still: bool = False) -> None:
        reason = link_skip_reason(link)
        if reason is not None:
            raise RuntimeError(f"link {link} unavailable: {reason}")
        self.link = link
        self.tmp = tmp
        self.overrides = config or {}
        self.watchdog_s = unit_watchdog_s() if watchdog_s is None else watchdog_s
        self.telemetry_on = telemetry
        self.extra_args = extra_args
        self.mcu_args = mcu_args
        self.still = still  # the wearer stands still (for calibration)
        self.mcu: SimProcess | None = None
        self.imu: SimProcess | None = None
        self.daemon: subprocess.Popen[str] | None = None
        self.systemd: FakeSystemd | None = None
        self.socket = tmp / "control.sock"
        self.config_path = tmp / "movexd.yaml"
        self.log_path = tmp / "daemon.log"
        self._client: ControlClient | None = None
        self.cfg: dict[str, Any] = {}
        self.spurious: list[str] = []  # faults latched before anything was injected

    # ------------------------------------------------------------------ life cycle
    def build_config(self) -> dict[str, Any]:
        cfg = yaml.safe_load((REPO / "config" / "sim.yaml").read_text())
        cfg["controllers"] = {k: str(REPO / "config" / "controllers" / f"{k}.yaml")
                              for k in ("wop", "phi")}
        cfg["control"]["socket"] = str(self.socket)
        cfg["telemetry"]["dir"] = str(self.tmp / "telemetry")
        cfg["calibration"] = {"file": str(self.tmp / "calibration.json")}
        for dotted, value in {**HIL_CONFIG, **self.overrides}.items():
            node = cfg
            *path, last = dotted.split(".")
            for k in path:
                node = node.setdefault(k, {})
            node[last] = value
        return cfg

    def start(self, timeout_s: float = 20.0, expect_ready: bool = True) -> Rig:
        cfg = self.build_config()
        t0 = time.monotonic_ns()
        timeout_ms = str(cfg["link"].get("command_timeout_ms", 50))
        if self.link != "virtual":
            sim = ["stm32", "--gait-t0-ns", str(t0), "--cmd-timeout-ms", timeout_ms,
                   *(["--still"] if self.still else []), *self.mcu_args]
            sim += {"uart": ["--uart", "pty"], "slcan": ["--slcan", "pty"],
                    "vcan0": ["--can", "socketcan:vcan0"]}[self.link]
            self.mcu = SimProcess(sim, self.tmp / "stm32.log")
            if cfg["imu"].get("enabled", True):
                self.imu = SimProcess(["imu", "--baud", str(cfg["imu"]["baud"]), "--epoch-ns",
                                       str(t0), *(["--still"] if self.still else [])],
                                      self.tmp / "imu.log")
                cfg["imu"]["port"] = self.imu.path
            keep = {"command_timeout_ms": cfg["link"].get("command_timeout_ms", 50)}
            if self.link == "uart":
                cfg["link"] = {"kind": "uart", "uart": {"port": self.mcu.path,
                                                        "baud": 1_000_000}, **keep}
            elif self.link == "slcan":
                cfg["link"] = {"kind": "can", "can": {"interface": "slcan",
                                                      "channel": self.mcu.path,
                                                      "bitrate": 1_000_000}, **keep}
            else:
                cfg["link"] = {"kind": "can", "can": {"interface": "socketcan",
                                                      "channel": "vcan0"}, **keep}
        self.cfg = cfg
        self.config_path.write_text(yaml.safe_dump(cfg))
        self.systemd = FakeSystemd(self.tmp / "notify.sock")
        return self.start_daemon(timeout_s, expect_ready)

    def start_daemon(self, timeout_s: float = 20.0, expect_ready: bool = True) -> Rig:
        """(Re)start movexd as systemd would, on the running simulators; await READY=1."""
        assert self.systemd is not None
        self.systemd.messages.clear()
        if self._client is not None:  # a connection to a previous daemon
            self._client.close()
            self._client = None
        env = dict(os.environ, NOTIFY_SOCKET=str(self.systemd.path),
                   WATCHDOG_USEC=str(int(self.watchdog_s * 1e6)), PYTHONUNBUFFERED="1")
        env.pop("WATCHDOG_PID", None)
        cmd = [*_tool("movexd", "movexd.cli"), *self.daemon_args(),
               *([] if self.telemetry_on else ["--no-telemetry"]), *self.extra_args]
        with self.log_path.open("a") as log:
            self.daemon = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                           text=True,
                                           preexec_fn=_fifo(DAEMON_FIFO, reset_on_fork=True))
        if expect_ready and not self.systemd.wait_for("READY", timeout_s):
            self.stop()
            raise RuntimeError(f"movexd on {self.link} sent no READY=1 within {timeout_s} s: "
                               + self.log_tail())
        return self

    def daemon_args(self) -> list[str]:
        """The daemon's command-line arguments on this rig (config, --sim on virtual)."""
        sim = ["--sim", *(["--sim-still"] if self.still else [])] if self.link == "virtual" else []
        return ["--config", str(self.config_path), *sim]

    def log_tail(self, n: int = 1500) -> str:
        try:
            return self.log_path.read_text()[-n:]
        except OSError:
            return "(no log)"

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM the daemon (fade out, disarm), then the simulators; the daemon's exit code."""
        if self._client is not None:
            self._client.close()
            self._client = None
        rc = None
        if self.daemon is not None:
            if self.daemon.poll() is None:
                self.daemon.send_signal(signal.SIGCONT)
                self.daemon.terminate()
            try:
                rc = self.daemon.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.daemon.kill()
                rc = self.daemon.wait(5)
        for p in (self.mcu, self.imu):
            if p is not None:
                p.stop()
        if self.systemd is not None:
            self.systemd.close()
        return rc

    def __enter__(self) -> Rig:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ control
    def ctl(self, *args: str, timeout_s: float = 20.0) -> subprocess.CompletedProcess[str]:
        """movexctl, as an operator runs it (a process per command)."""
        return subprocess.run([*_tool("movexctl", "movexd.ctl"), "--socket", str(self.socket),
                               *args], capture_output=True, text=True, timeout=timeout_s)

    def ctl_ok(self, *args: str) -> str:
        p = self.ctl(*args)
        if p.returncode != 0:
            raise AssertionError(f"movexctl {' '.join(args)} failed ({p.returncode}): "
                                 f"{p.stdout}{p.stderr}\n--- daemon log:\n{self.log_tail()}")
        return p.stdout

    def call(self, op: str, **args: Any) -> Any:
        if self._client is None:
            self._client = ControlClient(str(self.socket), timeout_s=5.0).connect()
        try:
            return self._client.call(op, **args)
        except OSError:
            self._client.close()
            self._client = None
            raise

    def status(self) -> dict[str, Any]:
        return self.call("status")

    def telemetry(self, since_ns: int = 0, max_n: int = 2000) -> list[list[Any]]:
        return self.call("telemetry", max=max_n, since_ns=since_ns)["samples"]

    # ------------------------------------------------------------------ injection
    def inject_mcu(self, kind: str) -> int:
        """Apply a `movex-sim stm32` injection now; monotonic ns at which it took effect."""
        if self.mcu is None:  # in-process simulators: through the control socket
            t = time.monotonic_ns()
            self.call("sim_inject", kind=kind)
            return t
        r = self.mcu.command(f"inject {kind}")
        assert r is not None
        if "error" in r:
            raise ValueError(r["error"])
        return int(r["t_ns"])

    def inject_imu(self, verb: str, n: int | None = None) -> int:
        """IMU simulator command (stop, resume, nan, invalid, corrupt, mute, unmute)."""
        t = time.monotonic_ns()
        if self.imu is None:
            self.call("sim_inject", kind=f"imu-{verb}" + (f"={n}" if n is not None else ""))
        else:
            self.imu.command(verb + (f" {n}" if n is not None else ""), reply=False)
        return t

    def mcu_status(self) -> dict[str, Any]:
        if self.mcu is None:
            raise RuntimeError("the in-process simulator has no separate status channel")
        r = self.mcu.command("status")
        assert r is not None
        return r

    # ------------------------------------------------------------------ scenarios
    def assist(self, mode: str = "phi", loa_percent: float = 35.0, timeout_s: float = 8.0,
               retries: int = 2) -> list[list[Any]]:
        """Enter a mode at an LOA through movexctl and wait until the LOA ramp and cross-fade
        are done and torque flows; the recent records.

        A fault latched while getting there (nothing injected yet: a host stall beyond the
        thresholds) is recorded in ``self.spurious``, cleared, and the attempt repeated."""
        for attempt in range(retries + 1):
            try:
                return self._assist(mode, loa_percent, timeout_s)
            except AssertionError:
                active = self.status()["faults"]["active"]
                if active is None or attempt == retries:
                    raise
                self.spurious.append(f"{active['kind']}: {active['detail']}")
                time.sleep(0.2)
                self.ctl("clear")
        raise AssertionError("unreachable")

    def _assist(self, mode: str, loa_percent: float, timeout_s: float) -> list[list[Any]]:
        self.ctl_ok("loa", f"{loa_percent:g}")
        self.ctl_ok("mode", mode)
        end = time.monotonic() + timeout_s
        want = loa_percent / 100.0
        while time.monotonic() < end:
            if self.status()["faults"]["active"] is not None:
                break
            rows = self.telemetry(time.monotonic_ns() - 500_000_000)
            if rows and all(r[MODE] == mode and abs(r[LOA] - want) < 1e-6
                            and r[FLAGS] & FLAG_MCU_ARMED for r in rows[-50:]) and \
                    max(abs(r[TAU_L]) + abs(r[TAU_R]) for r in rows) > 0.5 and \
                    not rows[-1][FLAGS] & 32:
                return rows
            time.sleep(0.1)
        raise AssertionError(f"not assisting in {mode} at {loa_percent} % after {timeout_s} s: "
                             f"{self.status()}\n{self.log_tail()}")

    def wait_fault(self, timeout_s: float = 3.0) -> dict[str, Any] | None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            active = self.status()["faults"]["active"]
            if active:
                return active
            time.sleep(0.02)
        return None


def reaction(rows: list[list[Any]], t_inj_ns: int) -> dict[str, Any] | None:
    """From the daemon's records: the first faulted tick after an injection, how many ticks and
    ms after it, whether its torque and every later one is exactly zero."""
    after = [r for r in rows if r[T_NS] > t_inj_ns]
    for i, r in enumerate(after):
        if r[FLAGS] & FLAG_FAULT:
            rest = after[i:]
            return {"ticks": i + 1, "ms": (r[T_NS] - t_inj_ns) / 1e6,
                    "zero_at_latch": r[TAU_L] == 0.0 and r[TAU_R] == 0.0,
                    "zero_after": all(x[TAU_L] == 0.0 and x[TAU_R] == 0.0 for x in rest),
                    "t_fault_ns": r[T_NS]}
    return None


def peak_torque(rows: list[list[Any]]) -> float:
    return max((max(abs(r[TAU_L]), abs(r[TAU_R])) for r in rows), default=0.0)
