"""`movex-log replay` on a real recorded session: with the configuration and controllers that
recorded it, nothing differs (requests, a frozen encoder and a board fault included); with
another controller, it says where and by how much."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from movexd.control.client import ControlClient
from tests.daemon_proc import REPO


def _ctl(sock: Path, *args: str) -> None:
    p = subprocess.run([sys.executable, "-m", "movexd.ctl", "--socket", str(sock), *args],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 0, p.stderr


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    """A --sim session: LOA and mode changes, WOP then PHI, then a frozen left encoder."""
    tmp = tmp_path_factory.mktemp("replay")
    sock, tel = tmp / "c.sock", tmp / "tel"
    p = subprocess.Popen([sys.executable, "-m", "movexd.cli", "--sim", "--socket", str(sock),
                          "--telemetry-dir", str(tel), "--status-interval", "0",
                          "--duration", "30"], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    try:
        end = time.monotonic() + 20
        while not sock.exists() and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.5)
        _ctl(sock, "loa", "20")
        _ctl(sock, "mode", "wop")
        time.sleep(2.0)
        _ctl(sock, "mode", "phi")
        time.sleep(1.5)
        _ctl(sock, "loa", "30")
        time.sleep(1.0)
        with ControlClient(str(sock)) as c:
            c.call("sim_inject", kind="encoder-freeze=L")
        time.sleep(0.6)
    finally:
        p.terminate()
        out, _ = p.communicate(timeout=20)
    assert p.returncode == 0, out[-2000:]
    assert "frozen_encoder" in out, out[-2000:]
    return tel


def _replay(tel: Path, *extra: str) -> tuple[dict, str]:
    out = tel.parent / f"replay-{len(extra)}.json"
    p = subprocess.run([sys.executable, "-m", "movexd.tools.log", "replay",
                        *sorted(str(f) for f in tel.glob("*.msgpack")), "--json", str(out),
                        *extra], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return json.loads(out.read_text()), p.stdout


def test_the_recording_replays_to_the_same_decisions(session):
    res, text = _replay(session)
    assert res["ticks"] > 2500 and res["requests_applied"] >= 5
    assert res["differing"] == 0, text
    assert res["max_abs_torque_diff_nm"] < 1e-3  # 32-bit floats in the file
    assert "frozen_encoder" in res["faults_recorded"]
    assert res["faults_replayed"] == res["faults_recorded"]


def test_another_controller_is_told_apart_tick_by_tick(session, tmp_path):
    doc = yaml.safe_load((REPO / "config" / "controllers" / "wop.yaml").read_text())
    doc["terms"] = {k: 1.5 * v for k, v in doc["terms"].items()}
    strong = tmp_path / "wop-strong.yaml"
    strong.write_text(yaml.safe_dump(doc))
    res, text = _replay(session, "--controller", str(strong))
    assert res["differing"] > 100, text
    assert res["max_abs_torque_diff_nm"] > 0.1
    first = res["first_differences"][0]
    assert first["mode_recorded"] == "wop" and first["torque_diff_nm"] > 1e-3
