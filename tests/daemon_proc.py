"""The real daemon in its own process, for end-to-end tests: start, control, telemetry, stop.

Times are CLOCK_MONOTONIC nanoseconds, the clock the daemon stamps its telemetry with, so an
instant taken here (e.g. just before an injection) can be placed among the daemon's ticks.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from movexd.control.client import ControlClient, ControlError, Unreachable
from movexd.telemetry.reader import read_logs

REPO = Path(__file__).resolve().parents[1]


def sim_config(tmp: Path, overrides: dict[str, Any] | None = None) -> tuple[Path, dict[str, Any]]:
    """config/sim.yaml with every path in tmp (and absolute controller paths), plus overrides
    merged key by key; returns (path, the merged mapping)."""
    base = yaml.safe_load((REPO / "config" / "sim.yaml").read_text())
    base["controllers"] = {k: str(REPO / "config" / "controllers" / f"{k}.yaml")
                           for k in ("wop", "phi")}
    base["control"]["socket"] = str(tmp / "control.sock")
    base["telemetry"]["dir"] = str(tmp / "telemetry")
    base["calibration"] = {"file": str(tmp / "calibration.json")}

    def merge(dst: dict[str, Any], src: dict[str, Any]) -> None:
        for k, v in src.items():
            if isinstance(v, dict) and isinstance(dst.get(k), dict):
                merge(dst[k], v)
            else:
                dst[k] = v
    merge(base, overrides or {})
    path = tmp / "movexd.yaml"
    path.write_text(yaml.safe_dump(base))
    return path, base


_PREFIX: list[str] | None = None


def daemon_prefix() -> list[str]:
    """The command prefix for test daemons: ``chrt -f 5`` where permitted, so that every daemon
    thread (the link reader and the in-process simulators too, not only the tick thread, which
    asks for its own priority) is real-time and a loaded shared host does not starve them into
    stale-state or command-timeout faults that nothing injected. $MOVEX_TEST_DAEMON_PREFIX
    overrides it ("" for none)."""
    global _PREFIX
    env = os.environ.get("MOVEX_TEST_DAEMON_PREFIX")
    if env is not None:
        return env.split()
    if _PREFIX is None:
        _PREFIX = []
        chrt = shutil.which("chrt")
        if chrt is not None:
            probe = subprocess.run([chrt, "-f", "5", "true"], capture_output=True)
            if probe.returncode == 0:
                _PREFIX = [chrt, "-f", "5"]
    return _PREFIX


class DaemonProc:
    """``movexd`` as a subprocess with its socket and telemetry in ``tmp``."""

    def __init__(self, tmp: Path, *args: str, sim: bool = True,
                 overrides: dict[str, Any] | None = None, startup_s: float = 15.0) -> None:
        tmp.mkdir(parents=True, exist_ok=True)
        self.tmp = tmp
        self.config_path, self.config = sim_config(tmp, overrides)
        self.socket = Path(self.config["control"]["socket"])
        self.telemetry_dir = Path(self.config["telemetry"]["dir"])
        prefix = daemon_prefix()
        cmd = [*prefix, sys.executable, "-m", "movexd.cli", "--config", str(self.config_path),
               "--status-interval", "0", *(["--sim"] if sim else []), *args]
        self.log_path = tmp / "daemon.log"
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT,
                                     cwd=tmp, start_new_session=True)
        self.client = ControlClient(str(self.socket), timeout_s=5.0)
        self.setup_faults: list[dict[str, Any]] = []
        self._wait_ready(startup_s)

    # ------------------------------------------------------------------ lifecycle
    def _wait_ready(self, timeout_s: float) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise AssertionError(f"movexd exited with {self.proc.returncode}:\n{self.log()}")
            if self.socket.exists():
                try:
                    self.client.call("status")
                    return
                except (Unreachable, ControlError):
                    self.client.close()
            time.sleep(0.02)
        self.kill()
        raise AssertionError(f"movexd not ready within {timeout_s} s:\n{self.log()}")

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text()

    def stop(self, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        """Send sig, wait for the exit; the return code."""
        self.client.close()
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            rc = self.proc.wait(timeout_s)
        finally:
            if self.proc.poll() is None:
                self.kill()
            self._log.close()
        return rc

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    # ------------------------------------------------------------------ control
    def call(self, op: str, **args: Any) -> dict[str, Any]:
        return self.client.call(op, **args)

    def refused(self, op: str, **args: Any) -> str:
        """Call op expecting a refusal; its message."""
        try:
            r = self.client.call(op, **args)
        except ControlError as e:
            return e.message
        raise AssertionError(f"{op} {args} was not refused: {r}")

    def wait_for(self, pred: Any, timeout_s: float = 3.0, every_s: float = 0.03,
                 what: str = "condition") -> dict[str, Any]:
        """Poll status until pred(status) is true; that status."""
        end = time.monotonic() + timeout_s
        st = self.call("status")
        while not pred(st):
            if time.monotonic() > end:
                raise AssertionError(f"{what} not reached within {timeout_s} s; status "
                                     f"{json.dumps(st, default=str)[:1500]}")
            time.sleep(every_s)
            st = self.call("status")
        return st

    def assisting(self, mode: str, min_tau_nm: float = 0.3, timeout_s: float = 4.0,
                  attempts: int = 3) -> None:
        """Arm, enter mode and wait until the commanded torque is clearly non-zero.

        A fault before anything was injected (a host stall starving the simulators) is
        cleared and the set-up repeated, noted in ``self.setup_faults``."""
        for attempt in range(attempts):
            try:
                self.call("mode", mode="zero")
                self.call("mode", mode=mode)
            except ControlError:
                pass  # faulted in between: seen below
            st = self.wait_for(lambda s: s["faults"]["active"] is not None or (
                s["mode"] == mode and max(abs(s["tau_l"]), abs(s["tau_r"])) > min_tau_nm),
                timeout_s, what=f"assisting in {mode}")
            f = st["faults"]["active"]
            if f is None:
                return
            self.setup_faults.append(f)
            print(f"\n(set-up: spurious {f['kind']} fault before the injection: "
                  f"{f['detail']}; cleared, attempt {attempt + 2})")
            time.sleep(0.1)
            self.call("clear")
        raise AssertionError(f"could not assist in {mode}: faults {self.setup_faults}")

    # ------------------------------------------------------------------ telemetry
    def telemetry(self, settle_s: float = 0.15) -> dict[str, np.ndarray]:
        """Every tick recorded so far, as columns (the writer flushes every 20 ms)."""
        if settle_s:
            time.sleep(settle_s)
        files = sorted(self.telemetry_dir.glob("*.msgpack"))
        assert files, f"no telemetry in {self.telemetry_dir}"
        log = read_logs(files)
        assert not log.errors, log.errors
        return log.columns()


def tau_peak(col: dict[str, np.ndarray]) -> np.ndarray:
    return np.maximum(np.abs(col["tau_cmd_l"]), np.abs(col["tau_cmd_r"]))

