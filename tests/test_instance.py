"""One daemon per device: the second is refused before it touches anything, naming the first."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from movexd.instance import DeviceLocks, InstanceLocked, device_key, lock_dir


def test_a_second_holder_is_refused_with_the_first_ones_pid(tmp_path):
    first = DeviceLocks(tmp_path).acquire(["UART /dev/ttyAMA0", "IMU /dev/ttyACM0"])
    with pytest.raises(InstanceLocked) as e:
        DeviceLocks(tmp_path).acquire(["IMU /dev/ttyACM0"])
    assert e.value.pid == os.getpid() and "IMU /dev/ttyACM0" in str(e.value)
    # all or none: a refused acquire keeps nothing it took before the conflict
    other = DeviceLocks(tmp_path)
    with pytest.raises(InstanceLocked):
        other.acquire(["UART /dev/ttyUSB9", "UART /dev/ttyAMA0"])
    assert other.held == {}
    DeviceLocks(tmp_path).acquire(["UART /dev/ttyUSB9"]).close()
    first.close()
    DeviceLocks(tmp_path).acquire(["UART /dev/ttyAMA0", "IMU /dev/ttyACM0"]).close()


def test_a_planted_symlink_is_not_followed(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("keep me\n")
    locks = DeviceLocks(tmp_path)
    from movexd.instance import _lock_name

    (tmp_path / _lock_name("UART /dev/x")).symlink_to(victim)
    with pytest.raises(OSError):
        locks.acquire(["UART /dev/x"])
    assert victim.read_text() == "keep me\n"


def test_one_port_by_two_names_is_one_lock(tmp_path):
    real = tmp_path / "ttyAMA0"
    real.write_text("")
    (tmp_path / "serial0").symlink_to(real)
    assert device_key(str(tmp_path / "serial0")) == device_key(str(real))


def test_lock_dir_prefers_the_service_runtime_directory(monkeypatch, tmp_path):
    monkeypatch.delenv("MOVEXD_LOCK_DIR", raising=False)
    monkeypatch.setenv("RUNTIME_DIRECTORY", str(tmp_path / "rt"))
    assert lock_dir("/somewhere/control.sock") == tmp_path / "rt"
    monkeypatch.delenv("RUNTIME_DIRECTORY")
    import movexd.instance as inst

    monkeypatch.setattr(inst, "SERVICE_RUNTIME_DIR", tmp_path / "none")
    assert lock_dir(tmp_path / "s" / "c.sock") == tmp_path / "s"


def test_a_second_daemon_on_the_same_socket_exits_3_and_starts_nothing(tmp_path):
    sock = tmp_path / "c.sock"
    cmd = [sys.executable, "-m", "movexd.cli", "--sim", "--socket", str(sock),
           "--status-interval", "0"]
    first = subprocess.Popen([*cmd, "--telemetry-dir", str(tmp_path / "tel1"), "--duration",
                              "30"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 20
        while not sock.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sock.exists(), "the first daemon did not come up"
        p = subprocess.run([*cmd, "--telemetry-dir", str(tmp_path / "tel2")],
                           capture_output=True, text=True, timeout=30)
        assert p.returncode == 3, p.stderr
        assert f"pid {first.pid}" in p.stderr and "nothing was sent" in p.stderr
        assert "Traceback" not in p.stderr
        assert not (tmp_path / "tel2").exists()  # no telemetry file, no simulators, no HELLO
        assert first.poll() is None and sock.exists()  # the first one is untouched
    finally:
        first.terminate()
        first.wait(15)
