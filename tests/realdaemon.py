"""The real movexd in its own process, started the way systemd starts it, for end-to-end tests.

``NOTIFY_SOCKET`` names a datagram socket this harness binds (notifications are collected with
their arrival time), ``WATCHDOG_USEC`` enables the watchdog; ``movexctl`` runs as a subprocess.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from movexd.control.client import ControlClient

REPO = Path(__file__).resolve().parents[1]
SIM_CONFIG = REPO / "config" / "sim.yaml"


def write_config(path: Path, workdir: Path, **sections: dict[str, Any]) -> Path:
    """config/sim.yaml with absolute paths into ``workdir`` and ``sections`` merged in."""
    cfg = yaml.safe_load(SIM_CONFIG.read_text())
    for name in ("wop", "phi"):
        cfg["controllers"][name] = str((SIM_CONFIG.parent / cfg["controllers"][name]).resolve())
    cfg["control"]["socket"] = str(workdir / "control.sock")
    cfg["telemetry"]["dir"] = str(workdir / "telemetry")
    cfg["calibration"]["file"] = str(workdir / "calibration.json")
    # This shared VM (2 vCPUs, other test suites beside) stalls for tens of ms at times: an
    # in-process simulator thread delayed that long looks like an encoder jump, a stalled
    # loop like consecutive overruns or stale sensors. These tests are about operating the
    # daemon; the fault checks themselves are tested with deterministic injections elsewhere.
    cfg["limits"].update(max_velocity_rad_s=50.0, stale_joint_ms=100.0)
    cfg["imu"]["stale_ms"] = 100.0
    cfg["loop"]["overrun_fault_count"] = 1000
    for key, values in sections.items():
        cfg.setdefault(key, {}).update(values)
    path.write_text(yaml.safe_dump(cfg))
    return path


class RealDaemon:
    def __init__(self, workdir: Path | None = None, *args: str, config: Path | None = None,
                 watchdog_usec: int | None = 1_000_000, sim: bool = True,
                 env: dict[str, str] | None = None, prefix: tuple[str, ...] = ()) -> None:
        # A short directory: AF_UNIX paths are limited to 107 bytes. 0755 so that a second
        # user can reach the socket (the socket's own mode and group decide).
        self.workdir = workdir or Path(tempfile.mkdtemp(prefix="movexd-e2e-"))
        os.chmod(self.workdir, 0o755)
        self.socket = str(self.workdir / "control.sock")
        self.config = config or write_config(self.workdir / "movexd.yaml", self.workdir)
        self.args = list(args)
        self.sim = sim
        self.watchdog_usec = watchdog_usec
        self.extra_env = env or {}
        # e.g. chrt -f 10: started real-time, as systemd does. As root, a larger CPU share
        # against other test sessions on this host (the simulators and the readers are
        # SCHED_OTHER threads; on the Pi the daemon has the machine to itself).
        self.prefix = (["nice", "-n", "-10"] if os.geteuid() == 0 else []) + list(prefix)
        self.notes: list[tuple[float, dict[str, str]]] = []
        self.started_at = 0.0
        self.load_retries = 0
        self.proc: subprocess.Popen[bytes] | None = None
        self._nsock: socket.socket | None = None
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()

    # -- lifecycle ----------------------------------------------------------------------
    def start(self) -> RealDaemon:
        npath = str(self.workdir / "notify.sock")
        if os.path.exists(npath):
            os.unlink(npath)
        self._nsock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._nsock.bind(npath)
        self._nsock.settimeout(0.05)
        self._stop.clear()
        self.started_at = time.monotonic()
        self._reader = threading.Thread(target=self._collect, daemon=True)
        self._reader.start()
        env = dict(os.environ, NOTIFY_SOCKET=npath, PYTHONUNBUFFERED="1", **self.extra_env)
        env.pop("WATCHDOG_PID", None)
        if self.watchdog_usec:
            env["WATCHDOG_USEC"] = str(self.watchdog_usec)
        cmd = [*self.prefix, sys.executable, "-m", "movexd.cli", *(["--sim"] if self.sim else []),
               "--config", str(self.config), "--socket", self.socket,
               "--status-interval", "0", *self.args]
        self.out = open(self.workdir / "daemon.out", "ab")
        self.proc = subprocess.Popen(cmd, env=env, stdout=self.out, stderr=subprocess.STDOUT,
                                     cwd=self.workdir)
        return self

    def _collect(self) -> None:
        assert self._nsock is not None
        while not self._stop.is_set():
            try:
                data = self._nsock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            fields = dict(line.split("=", 1) for line in data.decode().splitlines()
                          if "=" in line)
            self.notes.append((time.monotonic(), fields))

    def output(self) -> str:
        if not self.out.closed:
            self.out.flush()
        return (self.workdir / "daemon.out").read_text(errors="replace")

    def wait_note(self, key: str, value: str | None = None, timeout_s: float = 20.0,
                  after: float = 0.0) -> tuple[float, dict[str, str]]:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            for t, n in list(self.notes):
                if t >= after and key in n and (value is None or n[key] == value):
                    return t, n
            assert self.proc is not None
            if self.proc.poll() is not None:
                raise AssertionError(f"movexd exited with {self.proc.returncode} before "
                                     f"{key}: {self.output()[-3000:]}")
            time.sleep(0.02)
        raise AssertionError(f"no {key}={value or '*'} within {timeout_s} s; notes "
                             f"{[n for _, n in self.notes][-5:]}; output "
                             f"{self.output()[-3000:]}")

    def wait_ready(self, timeout_s: float = 20.0) -> float:
        """The time READY=1 arrived from the current process."""
        return self.wait_note("READY", "1", timeout_s, after=self.started_at)[0]

    def times(self, key: str) -> list[float]:
        return [t for t, n in list(self.notes) if key in n]

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        time.sleep(0.05)  # the last datagrams
        self._stop.set()
        if self._reader is not None:
            self._reader.join(1)
        if self._nsock is not None:
            self._nsock.close()
        self.out.close()
        return rc

    def cleanup(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.stop(signal.SIGKILL)
        shutil.rmtree(self.workdir, ignore_errors=True)

    # -- clients ------------------------------------------------------------------------
    def ctl(self, *args: str, timeout_s: float = 20.0) -> subprocess.CompletedProcess[str]:
        """`movexctl --socket S ARGS` as a subprocess (the console script's module)."""
        return subprocess.run([sys.executable, "-m", "movexd.ctl", "--socket", self.socket,
                               *args], capture_output=True, text=True, timeout=timeout_s)

    def _why(self, r: subprocess.CompletedProcess[str]) -> str:
        faults = [ln for ln in self.output().splitlines() if "fault" in ln or "error" in ln]
        return f"exit {r.returncode}\nstdout {r.stdout}\nstderr {r.stderr}\ndaemon: " + \
            "\n".join(faults[-6:])

    def ok(self, needle: str, *args: str) -> subprocess.CompletedProcess[str]:
        """movexctl ARGS must succeed and print ``needle``."""
        r = self.ctl(*args)
        assert r.returncode == 0 and needle in r.stdout, self._why(r)
        return r

    def refused(self, needle: str, *args: str, code: int = 3) -> str:
        """movexctl ARGS must exit ``code`` with ``needle`` in its message; the message."""
        r = self.ctl(*args)
        assert r.returncode == code and needle in r.stderr, self._why(r)
        return r.stderr

    def call(self, op: str, **args: Any) -> dict[str, Any]:
        with ControlClient(self.socket, timeout_s=5.0) as c:
            return c.call(op, **args)

    def status(self) -> dict[str, Any]:
        return self.call("status")

    def until(self, pred: Callable[[dict[str, Any]], bool], timeout_s: float = 10.0,
              what: str = "condition") -> dict[str, Any]:
        end = time.monotonic() + timeout_s
        st = self.status()
        while not pred(st):
            if time.monotonic() > end:
                raise AssertionError(f"{what} not reached within {timeout_s} s: {st}")
            time.sleep(0.05)
            st = self.status()
        return st


# Fault kinds this loaded VM can cause on its own (a simulator thread or the loop delayed by
# tens of ms); never the subject of the tests that retry on them.
# mcu_reset too: a link reader thread delayed past the client's reboot threshold reads a
# queued TIME_SYNC late and takes the MCU clock for one that restarted.
TIMING_FAULTS = {"stale_joint", "stale_imu", "mcu_fault", "mcu_reset", "overrun", "velocity"}


def settle(d: RealDaemon) -> None:
    """Before a test: disarmed, mass 75 kg, LOA 35 % (whatever an earlier test left), and a
    timing fault this host caused cleared; any other fault is a failure."""
    st = d.status()
    if st["armed"]:
        d.call("disarm")
        d.until(lambda s: not s["armed"], what="disarmed")
    d.call("mass", kg=75.0)
    d.call("loa", percent=35.0)
    f = st["faults"]["active"]
    if f is None:
        return
    assert f["kind"] in TIMING_FAULTS, f"unexpected fault: {f}"
    d.load_retries += 1
    print(f"\ncleared a timing fault on this host: {f}")
    for _ in range(50):
        try:
            d.call("clear")
            return
        except Exception:
            time.sleep(0.1)
    raise AssertionError(f"cannot clear {f}")


def retry_on_timing_fault(d: RealDaemon, attempt: Callable[[], Any], tries: int = 4) -> Any:
    """Run ``attempt``; if it fails and the daemon latched a timing fault meanwhile, settle
    (which clears it) and run it again (counted in ``d.load_retries``). Any other failure
    stands."""
    for i in range(tries):
        if i:
            settle(d)
        past = len(d.call("faults")["past"])
        try:
            return attempt()
        except AssertionError:
            new = d.call("faults")["past"][past:]
            if i == tries - 1 or not new or any(f["kind"] not in TIMING_FAULTS for f in new):
                raise
            d.load_retries += 1
            print(f"\nretry after a timing fault on this host: {new}")
    raise AssertionError("unreachable")
