"""movexctl against a served fake handler: outputs, messages and exit codes."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import tempfile

import pytest

from movexd.ctl import main
from tests.fake_daemon import FakeDaemon, serve_in_thread


def run(*argv: str, env_socket: str | None = None) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    code = main(list(argv), out=out, err=err)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture
def daemon():
    d = tempfile.mkdtemp(prefix="movexctl-")
    path = os.path.join(d, "c.sock")
    fake = FakeDaemon(imu=False)
    with serve_in_thread(path, fake, group=None):
        yield path, fake
    shutil.rmtree(d, ignore_errors=True)


def test_commands_and_refusals(daemon):
    path, fake = daemon
    s = ("--socket", path)
    assert run(*s, "arm")[:2] == (0, "armed (zero torque)\n")
    assert run(*s, "mode", "wop")[0] == 0 and fake.mode == "wop"
    assert run(*s, "loa", "35")[0] == 0 and fake.loa == 35.0
    assert run(*s, "loa", "20%")[0] == 0 and fake.loa == 20.0
    assert run(*s, "mass", "82.5")[0] == 0 and fake.mass == 82.5

    code, _, err = run(*s, "loa", "70")
    assert code == 3 and "refused by movexd: LOA 70 % is above the configured maximum" in err
    code, _, err = run(*s, "mode", "phi")
    assert code == 3 and "needs the IMU" in err
    fake.faults = [{"code": "imu_stale", "age_ms": 40}]
    code, _, err = run(*s, "arm")
    assert code == 3 and "cannot arm while faulted: imu_stale" in err
    code, out, _ = run(*s, "faults")
    assert code == 0 and "active faults: 1" in out and "code=imu_stale age_ms=40" in out
    assert run(*s, "clear")[0] == 0 and fake.faults == [] and fake.mode == "off"
    fake.moving = True
    code, _, err = run(*s, "calibrate")
    assert code == 3 and "stand still" in err
    assert fake.loa == 20.0  # nothing refused changed state


@pytest.mark.parametrize("argv,needle", [
    (("mode", "fast"), "invalid choice: 'fast'"),
    (("loa", "abc"), "LOA must be a number in 0..100 %, got 'abc'"),
    (("loa", "nan"), "out of range"),
    (("loa", "150"), "allowed 0..100 %"),
    (("mass", "5"), "allowed 20..150 kg"),
    (("frobnicate",), "invalid choice"),
    ((), "required"),
])
def test_usage_errors_exit_2(argv, needle, capsys):
    code = main(["--socket", "/nonexistent.sock", *argv])
    assert code == 2
    assert needle in capsys.readouterr().err


def test_unreachable_exit_4(tmp_path):
    path = str(tmp_path / "absent.sock")
    code, _, err = run("--socket", path, "status")
    assert code == 4 and path in err and "is movexd running?" in err
    import socket
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(path)  # bound, never listening: a stale socket
    code, _, err = run("--socket", path, "arm")
    s.close()
    assert code == 4 and "not running" in err


def test_socket_from_environment(daemon, monkeypatch):
    path, _ = daemon
    monkeypatch.setenv("MOVEXD_SOCKET", path)
    code, out, _ = run("status")
    assert code == 0 and "mode: off" in out


def test_status_json_and_watch(daemon):
    path, fake = daemon
    code, out, _ = run("--socket", path, "status", "--json")
    st = json.loads(out)
    assert code == 0 and st["mode"] == "off" and st["loop"]["rate_hz"] == 500.0
    code, out, _ = run("--socket", path, "status", "--watch", "--count", "3", "--interval", "0.05")
    assert code == 0 and out.count("mode: off") == 3
    assert out.index("mode: off") < out.index("armed: False") < out.index("loop:")


def test_monitor_frames(daemon):
    path, _ = daemon
    code, out, _ = run("--socket", path, "monitor", "--count", "2", "--interval", "0.05",
                       "--width", "40")
    assert code == 0
    frames = [f for f in out.split("\n\n") if f.strip()]
    assert len(frames) == 2
    for label in ("θl", "θr", "φ ", "τl", "τr"):
        assert label in frames[0]
    trace_line = next(line for line in frames[0].splitlines() if line.startswith("θl"))
    assert any(ch in trace_line for ch in "▁▂▃▄▅▆▇█")
    assert "mode=off" in frames[0]


def test_help_everywhere_and_completion(capsys):
    assert main(["--help"]) == 0
    assert "exit codes" in capsys.readouterr().out
    for cmd in ("status", "mode", "loa", "mass", "arm", "monitor", "calibrate"):
        assert main([cmd, "--help"]) == 0
    capsys.readouterr()
    assert main(["completion"]) == 0
    assert "complete -F _movexctl movexctl" in capsys.readouterr().out


def test_console_script_subprocess(daemon):
    """The installed entry point, as an operator runs it: exit codes cross the process boundary."""
    path, _ = daemon
    exe = shutil.which("movexctl", path=os.path.dirname(sys.executable))
    cmd = [exe] if exe else [sys.executable, "-m", "movexd.ctl"]
    r = subprocess.run([*cmd, "--socket", path, "loa", "99"], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 3 and "above the configured maximum of 60 %" in r.stderr
    r = subprocess.run([*cmd, "--socket", path, "loa", "x"], capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 2
