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
    assert code == 0 and "active faults: 1" in out and "imu_stale (age 40 ms)" in out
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
    assert code == 0 and "off, disarmed" in out


def test_status_json_and_watch(daemon):
    path, fake = daemon
    code, out, _ = run("--socket", path, "status", "--json")
    st = json.loads(out)
    assert code == 0 and st["mode"] == "off" and st["loop"]["rate_hz"] == 500.0
    code, out, _ = run("--socket", path, "status", "--watch", "--count", "3", "--interval", "0.05")
    assert code == 0 and out.count("off, disarmed") == 3
    assert out.index("mode:") < out.index("LOA:") < out.index("loop:")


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
    assert "mode off, disarmed" in frames[0]


def test_help_everywhere_and_completion(capsys):
    assert main(["--help"]) == 0
    assert "exit codes" in capsys.readouterr().out
    for cmd in ("status", "mode", "loa", "mass", "arm", "monitor", "calibrate"):
        assert main([cmd, "--help"]) == 0
    capsys.readouterr()
    assert main(["completion"]) == 0
    assert "complete -F _movex movexd movexctl" in capsys.readouterr().out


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


# -- numbers and paths that cannot work: a clear error, never a traceback ---------------------

@pytest.mark.parametrize("argv,needle", [
    (("--timeout", "-1", "status"), "timeout -1 is out of range: allowed more than 0 and up to "
                                    "3600 s"),
    (("--timeout", "nan", "status"), "timeout nan is out of range"),
    (("--timeout", "inf", "status"), "timeout inf is out of range"),
    (("--timeout", "0", "status"), "timeout 0 is out of range"),
    (("--timeout", "1e9", "status"), "timeout 1e9 is out of range"),
    (("--timeout", "soon", "status"), "timeout must be a number more than 0"),
    (("status", "--watch", "--interval", "0"), "interval 0 is out of range: allowed 0.05..3600 s"),
    (("status", "--watch", "--interval", "nan"), "interval nan is out of range"),
    (("status", "--watch", "--count", "0"), "count 0 is out of range: allowed 1..1000000000"),
    (("status", "--watch", "--count", "2.5"), "count must be a whole number"),
    (("monitor", "--interval=-inf"), "interval -inf is out of range"),
    (("monitor", "--count", "-3"), "count -3 is out of range"),
    (("monitor", "--width", "0"), "width 0 is out of range: allowed 10..1000"),
    (("monitor", "--width", "100000"), "width 100000 is out of range"),
    (("mass", "inf"), "mass inf is out of range"),
    (("loa", "-0.5"), "LOA -0.5 is out of range"),
    (("test-torque", "middle", "1"), "invalid choice: 'middle'"),
    (("test-torque", "left", "0"), "torque 0 is out of range: allowed -2..2 N·m, not 0"),
    (("test-torque", "left", "2.5"), "torque 2.5 is out of range"),
    (("test-torque", "right", "nan"), "torque nan is out of range"),
    (("test-torque", "right", "1", "--seconds", "0"), "seconds 0 is out of range: allowed more "
                                                      "than 0 and up to 1 s"),
    (("test-torque", "right", "1", "--seconds", "5"), "seconds 5 is out of range"),
    (("--socket", "", "status"), "--socket: the socket path is empty"),
    (("--socket", "/tmp/" + "x" * 120, "status"), "a Unix socket path holds at most 107"),
    (("--socket", "/tmp/a\0b", "status"), "the socket path contains a NUL byte"),
])
def test_bad_numbers_and_socket_paths_exit_2(argv, needle, capsys):
    code = main(list(argv))
    err = capsys.readouterr().err
    assert code == 2, err
    assert needle in err and "Traceback" not in err


def test_socket_path_from_environment_checked_too(monkeypatch):
    monkeypatch.setenv("MOVEXD_SOCKET", "/tmp/" + "y" * 200)
    code, _, err = run("status")
    assert code == 2 and "MOVEXD_SOCKET: the socket path is 205 bytes long" in err


def test_unreachable_hint_says_what_the_path_is(tmp_path):
    """Before, every refused connect said "stale socket", /etc/passwd included."""
    cases = {}
    regular = tmp_path / "notes.txt"
    regular.write_text("x")
    cases[str(regular)] = f"at {regular}: it is a regular file, not a socket"
    cases[str(tmp_path)] = f"at {tmp_path}: it is a directory, not a socket"
    os.mkfifo(tmp_path / "pipe")
    cases[str(tmp_path / "pipe")] = "it is a named pipe, not a socket"
    cases[str(tmp_path / "absent.sock")] = "no such socket (nothing is there)"
    cases[str(tmp_path / "gone" / "c.sock")] = \
        f"no such socket (there is no directory {tmp_path / 'gone'})"
    cases[str(regular / "c.sock")] = "a part of the path is not a directory"
    cases["/etc/passwd"] = "at /etc/passwd: it is a regular file, not a socket"
    for path, needle in cases.items():
        code, _, err = run("--socket", path, "status")
        assert code == 4 and needle in err and "stale" not in err, (path, err)
        assert "Traceback" not in err
    hint = run("--socket", str(regular), "status")[2]
    assert "hint: give the daemon's control socket: control.socket in its configuration" in hint
    import socket
    stale = str(tmp_path / "stale.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(stale)
    try:
        code, _, err = run("--socket", stale, "status")
    finally:
        s.close()
    assert code == 4 and "a socket with no daemon listening" in err and "stale socket" in err


# -- refusals, and modes that do not take effect ----------------------------------------------

def test_mode_that_does_not_take_effect_exits_3(daemon):
    """`mode phi` after an IMU fault printed "mode off" and exited 0."""
    path, fake = daemon
    assert run("--socket", path, "arm")[0] == 0
    fake.mode_sticks = False
    code, out, err = run("--socket", path, "mode", "wop")
    assert (code, out) == (3, "")
    assert err == ("movexctl: refused by movexd: mode wop did not take effect: the daemon is "
                   "in mode zero\n")
    code, out, _ = run("--socket", path, "disarm")  # off is where it goes: no complaint
    assert code == 0


def test_test_torque_request_and_refusal(daemon):
    path, fake = daemon
    code, _, err = run("--socket", path, "test-torque", "left", "1.5")
    assert code == 3 and "refused by movexd: test_torque needs subject.unworn: true" in err
    fake.unworn = True
    code, out, _ = run("--socket", path, "test-torque", "right", "-0.8", "--seconds", "0.3")
    assert code == 0 and out == "right hip: -0.8 N·m for 0.3 s\n"
    assert fake.calls[-1] == ("test_torque", {"joint": "right", "torque_nm": -0.8,
                                              "seconds": 0.3})
    run("--socket", path, "test-torque", "left", "1")
    assert fake.calls[-1][1]["seconds"] == 0.5  # the default


# -- --json on every reading command ------------------------------------------------------------

def test_json_on_reading_commands(daemon):
    path, fake = daemon
    s = ("--socket", path)
    fake.faults = [{"kind": "imu_stale", "detail": "IMU sample 40 ms old", "t_ns": 7}]
    code, out, _ = run(*s, "faults", "--json")
    assert code == 0 and json.loads(out) == {"active": fake.faults, "past": []}
    fake.faults = []
    code, out, _ = run(*s, "calibrate", "--json")
    assert code == 0 and json.loads(out) == {"message": "calibrated"}
    code, out, _ = run(*s, "monitor", "--count", "2", "--interval", "0.05", "--json")
    frames = [json.loads(line) for line in out.splitlines()]
    assert code == 0 and len(frames) == 2
    assert frames[0]["status"]["mode"] == "off" and "theta_l" in frames[0]["telemetry"]["fields"]
    code, out, _ = run(*s, "status", "--watch", "--count", "2", "--interval", "0.05", "--json")
    assert code == 0 and [json.loads(x)["mode"] for x in out.splitlines()] == ["off", "off"]
    code, out, _ = run(*s, "arm", "--json")
    assert code == 0 and json.loads(out)["message"] == "armed (zero torque)"


def test_version_everywhere(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.startswith("movexctl ")
