"""sd_notify against real Unix datagram sockets (path and abstract namespace)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import uuid

import pytest

from movexd.sdnotify import Notifier, WatchdogPinger, watchdog_interval_s


def _parse(datagram: bytes) -> dict[str, str]:
    return dict(line.split("=", 1) for line in datagram.decode().split("\n") if line)


@pytest.fixture
def path_socket(tmp_path):
    path = str(tmp_path / "notify.sock")
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(path)
    s.settimeout(2.0)
    yield path, s
    s.close()


@pytest.fixture
def abstract_socket():
    name = f"movexd-test-{uuid.uuid4().hex}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(b"\0" + name.encode())
    s.settimeout(2.0)
    yield "@" + name, s
    s.close()


def test_ready_status_watchdog_stopping_on_path_socket(path_socket):
    path, s = path_socket
    n = Notifier(environ={"NOTIFY_SOCKET": path})
    assert n.enabled
    assert n.ready(status="mode=off")
    assert _parse(s.recv(4096)) == {"READY": "1", "STATUS": "mode=off"}
    n.status("mode=wop faults=none\nsecond line")
    assert _parse(s.recv(4096)) == {"STATUS": "mode=wop faults=none second line"}
    n.watchdog()
    assert _parse(s.recv(4096)) == {"WATCHDOG": "1"}
    n.stopping()
    assert _parse(s.recv(4096)) == {"STOPPING": "1"}
    assert n.sent == 4 and n.errors == 0
    n.close()


def test_abstract_namespace(abstract_socket):
    addr, s = abstract_socket
    n = Notifier(environ={"NOTIFY_SOCKET": addr})
    assert n.ready()
    assert _parse(s.recv(4096)) == {"READY": "1"}


def test_child_process_started_like_systemd(path_socket):
    """A separate process with NOTIFY_SOCKET in its environment, as systemd starts it."""
    path, s = path_socket
    code = "from movexd.sdnotify import Notifier; Notifier().ready('up')"
    env = dict(os.environ, NOTIFY_SOCKET=path)
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=20)
    assert _parse(s.recv(4096)) == {"READY": "1", "STATUS": "up"}


def test_noop_when_unset():
    n = Notifier(environ={})
    assert not n.enabled
    assert n.ready() is False and n.watchdog() is False and n.stopping() is False
    assert n.errors == 0


def test_missing_socket_counts_error_not_raise(tmp_path):
    n = Notifier(environ={"NOTIFY_SOCKET": str(tmp_path / "absent.sock")})
    assert n.ready() is False
    assert n.errors == 1


def test_watchdog_interval():
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000"}) == 2.0
    mine = {"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}
    assert watchdog_interval_s(mine) == 2.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "junk"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None


def test_pinger_pings_at_half_period_only_while_healthy(path_socket):
    path, s = path_socket
    n = Notifier(environ={"NOTIFY_SOCKET": path})
    p = WatchdogPinger(n, interval_s=1.0)
    assert p.enabled
    sent_at = []
    # Simulated 500 Hz loop for 3 s, healthy for the first 2 s, then unhealthy.
    for i in range(1500):
        t = i * 2_000_000
        if p.poll(t, healthy=t < 2_000_000_000):
            sent_at.append(t)
    assert sent_at == [0, 500_000_000, 1_000_000_000, 1_500_000_000]
    for _ in sent_at:
        assert _parse(s.recv(4096)) == {"WATCHDOG": "1"}
    s.setblocking(False)
    with pytest.raises(BlockingIOError):
        s.recv(4096)


def test_pinger_disabled_without_watchdog(path_socket):
    path, _ = path_socket
    p = WatchdogPinger(Notifier(environ={"NOTIFY_SOCKET": path}), interval_s=None)
    assert not p.enabled
    assert p.poll(0, True) is False
