"""Control socket server and schema: validation, framing abuse, permissions, flooding."""

from __future__ import annotations

import asyncio
import grp
import math
import os
import pwd
import socket
import stat
import subprocess
import tempfile
import time

import msgpack
import pytest

from movexd.control import ControlClient, ControlError, SchemaError, validate_args
from movexd.control.protocol import HEADER, encode
from tests.fake_daemon import FakeDaemon, serve_in_thread

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def sock_path():
    d = tempfile.mkdtemp(prefix="movexd-ctl-")
    os.chmod(d, 0o755)  # reachable by the second user in the permission test
    yield os.path.join(d, "control.sock")
    subprocess.run(["rm", "-rf", d], check=False)


@pytest.fixture
def served(sock_path):
    daemon = FakeDaemon()
    with serve_in_thread(sock_path, daemon, group=None) as server:
        yield sock_path, daemon, server


# -- schema -----------------------------------------------------------------------------

@pytest.mark.parametrize("op,args,code,needle", [
    ("fly", {}, "unknown_op", "allowed status"),
    ("mode", {"mode": "fast"}, "invalid_argument", "allowed off, zero, wop, phi"),
    ("mode", {}, "invalid_argument", "missing argument 'mode'"),
    ("loa", {"percent": "35"}, "invalid_argument", "must be a number"),
    ("loa", {"percent": True}, "invalid_argument", "must be a number"),
    ("loa", {"percent": math.nan}, "invalid_argument", "finite"),
    ("loa", {"percent": math.inf}, "invalid_argument", "finite"),
    ("loa", {"percent": 100.5}, "invalid_argument", "allowed 0..100 %"),
    ("loa", {"percent": -1}, "invalid_argument", "out of range"),
    ("mass", {"kg": 19.9}, "invalid_argument", "allowed 20..150 kg"),
    ("mass", {"kg": 1e300}, "invalid_argument", "out of range"),
    ("arm", {"force": True}, "invalid_argument", "unexpected argument 'force'"),
    ("telemetry", {"max": 10**6}, "invalid_argument", "allowed 1..2000"),
    ("status", [], "bad_request", "args must be a map"),
])
def test_schema_rejects(op, args, code, needle):
    with pytest.raises(SchemaError) as e:
        validate_args(op, args)
    assert e.value.code == code
    assert needle in e.value.message


def test_schema_accepts_and_normalises():
    assert validate_args("loa", {"percent": 35}) == ("loa", {"percent": 35.0})
    assert validate_args("mode", {"mode": "phi"}) == ("mode", {"mode": "phi"})
    assert validate_args("status", None) == ("status", {})
    assert validate_args("telemetry", {}) == ("telemetry", {})


# -- server behaviour -------------------------------------------------------------------

def test_round_trip_and_refusal(served):
    path, daemon, _ = served
    with ControlClient(path) as c:
        assert c.call("status")["mode"] == "off"
        c.call("arm")
        assert c.call("loa", percent=35)["message"] == "loa ramping to 35 %"
        with pytest.raises(ControlError) as e:
            c.call("loa", percent=70)
        assert e.value.code == "refused"
        assert "above the configured maximum of 60 %" in e.value.message
    assert daemon.loa == 35.0


def test_socket_mode_and_group(sock_path):
    with serve_in_thread(sock_path, FakeDaemon(), group="no-such-group-xyz", mode=0o660) as s:
        st = os.stat(sock_path)
        assert stat.S_ISSOCK(st.st_mode)
        assert stat.S_IMODE(st.st_mode) == 0o660
        assert st.st_gid == os.getegid()
        assert s.group_warning and "does not exist" in s.group_warning


def test_raw_client_cannot_bypass_validation(served):
    """What movexctl refuses, a raw msgpack client is refused too, and the daemon never sees."""
    path, daemon, _ = served
    with ControlClient(path) as c:
        for req in ({"op": "loa", "args": {"percent": 1e9}},
                    {"op": "loa", "args": {"percent": float("nan")}},
                    {"op": "mode", "args": {"mode": "turbo"}},
                    {"op": "mass", "args": {"kg": "heavy"}},
                    {"op": "handle", "args": {}},
                    {"op": "status", "args": {}, "sudo": True},
                    [1, 2, 3], "status", None, 42):
            resp = c.request(req)
            assert resp["ok"] is False, req
            assert resp["error"]["code"] in {"invalid_argument", "unknown_op", "bad_request"}
            assert resp["error"]["message"]
        assert c.call("status")["mode"] == "off"  # the connection survived all of it
    assert [op for op, _ in daemon.calls] == ["status"]


def _raw(path: str) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(5)
    s.connect(path)
    return s


def _read_frame(s: socket.socket) -> dict | None:
    buf = b""
    while len(buf) < 4:
        chunk = s.recv(4 - len(buf))
        if not chunk:
            return None
        buf += chunk
    (n,) = HEADER.unpack(buf)
    body = b""
    while len(body) < n:
        body += s.recv(n - len(body))
    return msgpack.unpackb(body)


def test_garbage_and_oversized(served):
    path, daemon, server = served
    s = _raw(path)
    # Not msgpack at all, inside a valid frame: answered, connection kept.
    s.sendall(HEADER.pack(5) + b"\xc1\xc1\xc1\xc1\xc1")
    assert _read_frame(s)["error"]["code"] == "bad_request"
    # A map claiming a billion entries in a tiny frame: bounded decoder refuses.
    s.sendall(HEADER.pack(5) + b"\xdf\x3b\x9a\xca\x00")
    assert _read_frame(s)["error"]["code"] == "bad_request"
    s.sendall(encode({"op": "status"}))
    assert _read_frame(s)["ok"] is True
    # Oversized: refused from the header alone, then closed.
    s.sendall(HEADER.pack(10_000_000))
    resp = _read_frame(s)
    assert resp["error"]["code"] == "too_large" and "4096" in resp["error"]["message"]
    assert _read_frame(s) is None
    s.close()
    # A client that sends half a frame and disconnects does not hurt the server.
    s = _raw(path)
    s.sendall(HEADER.pack(100) + b"\x81")
    s.close()
    with ControlClient(path) as c:
        assert c.call("status")["mode"] == "off"


def test_handler_crash_is_internal_error(sock_path):
    def handler(op, args):
        if op == "arm":
            raise ZeroDivisionError("bug")
        if op == "faults":
            return {"bad": object()}  # not encodable
        return {"mode": "off"}

    with serve_in_thread(sock_path, handler, group=None):
        with ControlClient(sock_path) as c:
            for op in ("arm", "faults"):
                with pytest.raises(ControlError) as e:
                    c.call(op)
                assert e.value.code == "internal"
            assert c.call("status") == {"mode": "off"}


def test_async_handler_and_timeout(sock_path):
    async def handler(op, args):
        if op == "calibrate":
            await asyncio.sleep(5)
        return {"op": op}

    with serve_in_thread(sock_path, handler, group=None, handler_timeout_s=0.2):
        with ControlClient(sock_path) as c:
            assert c.call("status") == {"op": "status"}
            with pytest.raises(ControlError) as e:
                c.call("calibrate")
            assert e.value.code == "timeout"


def test_stale_socket_replaced_and_live_one_protected(sock_path):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(sock_path)
    s.close()  # a dead daemon's leftover
    with serve_in_thread(sock_path, FakeDaemon(), group=None):
        with pytest.raises(RuntimeError, match="already serving"):
            with serve_in_thread(sock_path, FakeDaemon(), group=None):
                pass
    assert not os.path.exists(sock_path)  # removed on close


def test_flood_is_throttled_and_loop_keeps_ticking(sock_path):
    """A client hammering the socket is slowed by back-pressure; a 500 Hz task keeps running."""
    daemon = FakeDaemon()
    ticks = []

    async def ticker():
        while True:
            ticks.append(time.monotonic())
            await asyncio.sleep(0.002)

    with serve_in_thread(sock_path, daemon, group=None, rate_per_s=200, burst=10,
                         global_rate_per_s=300) as server:
        fut = asyncio.run_coroutine_threadsafe(ticker(), server.loop)
        time.sleep(0.1)
        n0, t0 = len(ticks), time.monotonic()
        clients = [_raw(sock_path) for _ in range(4)]
        frame = encode({"op": "status"})
        sent = 0
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            for c in clients:  # pipelined: send without waiting for answers
                try:
                    c.setblocking(False)
                    c.send(frame)
                    sent += 1
                except BlockingIOError:
                    pass
                try:
                    c.recv(65536)
                except BlockingIOError:
                    pass
        elapsed = time.monotonic() - t0
        fut.cancel()
        for c in clients:
            c.close()
        served_n = server.stats["requests"]
    assert server.stats["throttled"] > 0
    assert served_n <= 300 * elapsed + 40  # the global rate bounds the work done
    # The ticker was not starved: at least half its nominal slots (sleep(0.002) ≈ 3 ms each).
    assert len(ticks) - n0 >= 0.5 * elapsed / 0.004, (len(ticks) - n0, elapsed)


def test_connection_limit_refuses_other_ops_but_a_stop_always_gets_through(sock_path):
    daemon = FakeDaemon()
    with serve_in_thread(sock_path, daemon, group=None, max_connections=2, max_overflow=2) as srv:
        held = [ControlClient(sock_path).connect() for _ in range(2)]
        for c in held:
            c.call("status")
        with ControlClient(sock_path) as extra, pytest.raises(ControlError) as e:
            extra.call("loa", percent=10)
        assert e.value.code == "busy" and "disarm" in e.value.message
        # what an operator needs while every slot is held (8 `status --watch` windows, say)
        daemon.handle("arm", {})
        with ControlClient(sock_path) as c:
            assert c.call("status")["mode"] == "zero"
        with ControlClient(sock_path) as c:
            c.call("disarm")
        assert daemon.mode == "off"
        daemon.handle("arm", {})
        with ControlClient(sock_path) as c:
            c.call("mode", mode="off")
        assert daemon.mode == "off"
        assert srv.stats["overflow_served"] == 3
        # the overflow is bounded too: with its slots held, even a stop is busy (the signal
        # and the e-stop remain; docs/operating.md)
        waiting = [socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) for _ in range(2)]
        for w in waiting:
            w.connect(sock_path)
        time.sleep(0.2)
        with ControlClient(sock_path) as c, pytest.raises(ControlError) as e:
            c.call("disarm")
        assert e.value.code == "busy"
        for w in waiting:
            w.close()
        time.sleep(0.2)
        with ControlClient(sock_path) as c:
            c.call("disarm")
        for c in held:
            c.close()


def test_a_stop_is_never_throttled(sock_path):
    daemon = FakeDaemon()
    with serve_in_thread(sock_path, daemon, group=None, rate_per_s=1.0, burst=1,
                         global_rate_per_s=1.0) as srv, ControlClient(sock_path) as c:
        c.call("status")
        t0 = time.monotonic()
        for _ in range(5):
            c.call("disarm")
            c.call("mode", mode="off")
        assert srv.stats["throttled"] == 0
        c.call("faults")
        c.call("faults")
        assert srv.stats["throttled"] >= 1
        assert time.monotonic() - t0 < 5  # (bounded only so a regression cannot hang the suite)


# -- a real second user -----------------------------------------------------------------

TEST_USER = "movextest"
TEST_GROUP = "movextestgrp"


@pytest.fixture
def outsider():
    if os.geteuid() != 0:
        pytest.skip("needs root to create a second user and switch to it")
    created = []
    for cmd, name in ((["groupadd", "--system", TEST_GROUP], TEST_GROUP),):
        try:
            grp.getgrnam(name)
        except KeyError:
            subprocess.run(cmd, check=True)
            created.append(("groupdel", name))
    try:
        pwd.getpwnam(TEST_USER)
    except KeyError:
        r = subprocess.run(["useradd", "--system", "--no-create-home", "--shell",
                            "/usr/sbin/nologin", TEST_USER], capture_output=True, text=True)
        if r.returncode != 0:
            pytest.skip(f"useradd failed: {r.stderr.strip()}")
        created.append(("userdel", TEST_USER))
    yield pwd.getpwnam(TEST_USER), grp.getgrnam(TEST_GROUP)
    for cmd, name in reversed(created):
        subprocess.run([cmd, name], check=False)


def _ctl_as(user, path, extra_groups=(), *args):
    """Run movexctl's main() in a forked child that has become ``user``.

    A fork rather than exec: the interpreter may live under a directory the test user cannot
    read (e.g. /root/.pyenv); the credentials the server sees are the child's all the same.
    """
    rfd, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:  # child
        code = 99
        try:
            import io
            import json

            from movexd.ctl import main
            os.close(rfd)
            os.setgroups(list(extra_groups))
            os.setgid(user.pw_gid)
            os.setuid(user.pw_uid)
            out, err = io.StringIO(), io.StringIO()
            code = main(["--socket", path, *args], out=out, err=err)
            os.write(wfd, json.dumps([code, out.getvalue(), err.getvalue()]).encode())
        finally:
            os._exit(0 if code != 99 else 99)
    os.close(wfd)
    data = b""
    while chunk := os.read(rfd, 65536):
        data += chunk
    os.close(rfd)
    os.waitpid(pid, 0)
    import json
    code, out, err = json.loads(data)
    return subprocess.CompletedProcess([], code, out, err)


def test_outsider_refused_by_peer_credentials(sock_path, outsider):
    user, group = outsider
    # World-connectable socket, so only the SO_PEERCRED check stands in the way.
    with serve_in_thread(sock_path, FakeDaemon(), group=TEST_GROUP, mode=0o666) as server:
        r = _ctl_as(user, sock_path, (), "status")
        assert r.returncode == 4, r.stderr
        assert "neither root nor a member of group 'movextestgrp'" in r.stderr
        assert "hint" in r.stderr
        assert server.stats["refused_peers"] == 1
        # The same user with the group as a supplementary group is let in.
        r = _ctl_as(user, sock_path, (group.gr_gid,), "status")
        assert r.returncode == 0, r.stderr
        assert "off, disarmed" in r.stdout


def test_outsider_stopped_by_socket_mode(sock_path, outsider):
    user, _ = outsider
    with serve_in_thread(sock_path, FakeDaemon(), group=TEST_GROUP, mode=0o660):
        assert os.stat(sock_path).st_gid == grp.getgrnam(TEST_GROUP).gr_gid
        r = _ctl_as(user, sock_path, (), "arm")
        assert r.returncode == 4
        assert "permission denied" in r.stderr and sock_path in r.stderr
