"""movex-live: a Foxglove WebSocket client on loopback sees the channels advertised and data
from the daemon's control socket (the test fake)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import pytest
import structlog

pytest.importorskip("foxglove", reason="foxglove-sdk (the live extra) is not installed")
ws_client = pytest.importorskip("websockets.sync.client",
                                reason="websockets (a test extra) is not installed")

from movexd.tools.topics import FAULTS, TICK_TOPICS  # noqa: E402
from tests.fake_daemon import FakeDaemon, serve_in_thread  # noqa: E402

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _start_live(sock: str) -> tuple[subprocess.Popen[str], int]:
    proc = subprocess.Popen([sys.executable, "-m", "movexd.tools.live", "--socket", sock,
                             "--port", "0", "--rate", "10"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO)
    line = proc.stdout.readline()
    assert "serving ws://" in line, (line, proc.stderr.read() if proc.poll() else "")
    return proc, int(line.split("ws://")[1].split(" ")[0].rsplit(":", 1)[1])


def test_a_websocket_client_sees_the_channels_and_samples():
    structlog.reset_defaults()  # an earlier test may have left logs going to a closed stream
    d = tempfile.mkdtemp(prefix="movex-live-")
    sock = os.path.join(d, "control.sock")
    with serve_in_thread(sock, FakeDaemon().handle, mode=0o600):
        proc, port = _start_live(sock)
        try:
            with ws_client.connect(f"ws://127.0.0.1:{port}",
                                   subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                   open_timeout=10) as ws:
                topics: dict[str, dict] = {}
                info = None
                end = time.monotonic() + 10
                while time.monotonic() < end and len(topics) < len(TICK_TOPICS) + 1:
                    msg = ws.recv(timeout=5)
                    if isinstance(msg, str):
                        m = json.loads(msg)
                        if m.get("op") == "serverInfo":
                            info = m
                        elif m.get("op") == "advertise":
                            topics.update({c["topic"]: c for c in m["channels"]})
                assert info is not None and info["name"] == "movexd"
                assert set(topics) == set(TICK_TOPICS) | {FAULTS}
                for c in topics.values():
                    assert c["encoding"] == "json" and c["schemaEncoding"] == "jsonschema"
                    assert json.loads(c["schema"])["type"] == "object"
                # subscribe to the joints: binary message frames follow, JSON inside
                joints = topics["/movexd/joints"]
                ws.send(json.dumps({"op": "subscribe",
                                    "subscriptions": [{"id": 1, "channelId": joints["id"]}]}))
                body = None
                end = time.monotonic() + 10
                while body is None and time.monotonic() < end:
                    msg = ws.recv(timeout=5)
                    if isinstance(msg, bytes) and msg[0] == 1:  # opcode 1: message data
                        body = json.loads(msg[1 + 4 + 8:])  # sub id (u32), log time (u64)
                assert body is not None and {"theta_l", "theta_r", "utc_ns"} <= set(body)
                assert abs(body["utc_ns"] - time.time_ns()) < 60e9
        finally:
            proc.terminate()
            proc.wait(10)
    assert proc.returncode == 0


def test_bad_options_are_refused():
    r = subprocess.run([sys.executable, "-m", "movexd.tools.live", "--rate", "100"],
                       capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 2 and "allowed 1 to 20" in r.stderr
