"""Issue 6 end to end: the real movexd started as systemd starts it, movexctl as a subprocess.

One walking daemon (module fixture) serves most tests, in file order; others start their own:
a still subject (calibration, restart after kill -9, only the tick real-time), one without an
IMU whose telemetry directory is a full disk, and one whose MCU handshake fails at start.
"""

from __future__ import annotations

import grp
import json
import os
import re
import shutil
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import pytest

from firmware_protocol import codec
from movexd.telemetry.reader import read_log
from movexd.telemetry.record import INDEX
from tests.realdaemon import REPO, RealDaemon, retry_on_timing_fault, settle, write_config
from tests.test_control import outsider  # noqa: F401 - the second-user fixture

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="Linux only")


@pytest.fixture(scope="module")
def walking():
    d = RealDaemon().start()
    try:
        d.ready_t = d.wait_ready()
        yield d
    finally:
        d.cleanup()


def _files(d: RealDaemon) -> list[Path]:
    return sorted((d.workdir / "telemetry").glob("*.msgpack"))


# -- systemd: READY, STATUS, WATCHDOG -------------------------------------------------------

def test_ready_only_when_mcu_and_imu_are_up(walking):
    t_ready, note = walking.wait_note("READY", "1")
    st = walking.status()  # the socket serves by the time READY arrives
    assert st["versions"]["firmware"] and st["versions"]["firmware_protocol"], st["versions"]
    assert st["sensors"]["imu"] is True and st["sensors"]["imu_age_ms"] is not None
    assert st["sensors"]["joint_age_ms"] is not None
    assert note["STATUS"].startswith("mode off,") and "no fault" in note["STATUS"]
    assert not any("READY" in n for t, n in walking.notes if t < t_ready)


def test_watchdog_pings_at_half_the_period(walking):
    walking.wait_note("WATCHDOG", "1", after=walking.ready_t + 2.0, timeout_s=5)
    pings = [t for t in walking.times("WATCHDOG") if t > walking.ready_t]
    gaps = [b - a for a, b in zip(pings, pings[1:], strict=False)]
    assert len(gaps) >= 3, pings
    # WATCHDOG_USEC is 1 s: a ping every 0.5 s (the supervisor looks every 50 ms)
    assert 0.45 <= statistics.median(gaps) <= 0.65, gaps
    assert max(gaps) < 0.9, gaps


# -- movexctl status ------------------------------------------------------------------------

def test_status_text_and_json(walking):
    r = walking.ctl("status")
    assert r.returncode == 0, r.stderr
    for needle in ("off, disarmed", "LOA:", "body mass:", "75 kg", "controllers:", "wop.yaml",
                   "loop:", "500 Hz", "overruns", "sensors:", "joint state", "ms old",
                   "hip angles:", "thigh angle:", "torque:", "N·m", "faults:", "none active",
                   "telemetry:", "0 dropped", "versions:", "firmware 0.",
                   "protocol " + ".".join(map(str, codec.PROTOCOL_VERSION))):
        assert needle in r.stdout, (needle, r.stdout)
    for literal in ("True", "False", "None", "{", "[", "'"):  # words and units, no reprs
        assert literal not in r.stdout, (literal, r.stdout)
    r1, r2 = walking.ctl("status", "--json"), walking.ctl("status", "--json")
    assert r1.returncode == 0 and r2.returncode == 0, r1.stderr + r2.stderr
    a, b = json.loads(r1.stdout), json.loads(r2.stdout)
    assert a["mode"] == "off" and a["armed"] is False and a["mass_kg"] == 75.0
    assert a["loa_max_percent"] == 60
    assert a["controller"]["wop"].endswith("wop.yaml") and a["controller"]["phi_provenance"]
    assert a["loop"]["rate_hz"] == 500 and a["loop"]["ticks"] > 0 and "overruns" in a["loop"]
    assert 0 <= a["sensors"]["joint_age_ms"] < 500 and 0 <= a["sensors"]["imu_age_ms"] < 500
    assert b["loop"]["ticks"] > a["loop"]["ticks"]  # the loop runs between two calls
    assert a["theta_r"] != b["theta_r"]  # the simulated subject walks
    assert isinstance(a["phi"], float) and abs(a["phi"]) < 1.5
    assert a["tau_l"] == 0.0 and a["tau_r"] == 0.0  # off: no torque
    tel = a["telemetry"]
    assert tel["file"] and os.path.isfile(tel["file"]) and tel["dropped_total"] == 0
    v = a["versions"]
    assert v["daemon"] and v["protocol"] == ".".join(map(str, codec.PROTOCOL_VERSION))
    assert v["firmware"] and v["imu"] == "ok"


# -- every command and refusal --------------------------------------------------------------

def test_usage_errors_exit_2(walking):
    r = walking.refused("invalid choice: 'turbo'", "mode", "turbo", code=2)
    assert "off" in r and "phi" in r
    walking.refused("LOA must be a number in 0..100 %, got 'lots'", "loa", "lots", code=2)
    walking.refused("mass must be a number", "mass", "heavy", code=2)
    walking.refused("invalid choice", "frobnicate", code=2)
    assert walking.status()["loa_target_percent"] == 35  # nothing reached the daemon


def test_commands_and_refusals(walking):
    d = walking
    settle(d)
    msg = d.refused("refused by movexd: LOA 80 % is above the configured maximum of 60 %",
                    "loa", "80")
    assert "limits.loa_max_percent" in msg

    def assisting():
        d.ok("body mass 80 kg", "mass", "80")
        d.ok("armed (mode zero)", "arm")
        st = d.status()
        assert st["armed"] and st["mode"] == "zero" and st["mass_kg"] == 80.0
        d.ok("mode wop", "mode", "wop")
        d.refused("body mass can change only while not assisting", "mass", "70")
        d.ok("LOA target 40 % (ramping at 20 %/s)", "loa", "40")
        st = d.until(lambda s: s["loa_percent"] == 40 and abs(s["tau_l"]) + abs(s["tau_r"]) > 0,
                     what="assisting at 40 %")
        assert st["mode"] == "wop" and st["mcu_armed"] and st["mass_kg"] == 80.0
        d.ok("mode phi", "mode", "phi")
        assert d.status()["mode"] == "phi"
        d.ok("disarming: torque fades to zero", "disarm")
        st = d.until(lambda s: not s["armed"] and not s["mcu_armed"], what="disarmed")
        assert st["mode"] == "off" and st["tau_l"] == 0.0 and st["tau_r"] == 0.0
        assert st["faults"]["active"] is None
    retry_on_timing_fault(d, assisting)
    d.ok("body mass 75 kg", "mass", "75")
    assert "active faults:" in d.ok("past faults:", "faults").stdout
    d.refused("the subject moved", "calibrate")  # walking, not standing still
    d.ok("LOA target 35 %", "loa", "35")


def test_fault_refusals_and_clear(walking):
    d = walking
    settle(d)
    d.call("sim_inject", kind="encoder-stop")  # the motor board stops reporting
    st = d.until(lambda s: s["faults"]["active"] is not None, what="a fault")
    assert st["faults"]["active"]["kind"] == "stale_joint"
    assert "movexctl clear" in d.refused("faulted (stale_joint", "arm")
    d.refused("faulted (stale_joint", "mode", "wop")
    d.refused("joint states still stale", "clear")
    r = d.ctl("status")
    assert "stale_joint" in r.stdout
    assert any("FAULT stale_joint" in n.get("STATUS", "") for _, n in d.notes), d.notes[-3:]
    d.call("sim_inject", kind="encoder-resume")
    time.sleep(0.2)
    d.ok("fault cleared; mode off (arm again)", "clear")
    r = d.ctl("faults")
    assert r.returncode == 0 and "active faults: 0" in r.stdout
    assert re.search(r"past faults: [1-9]", r.stdout) and "stale_joint" in r.stdout
    t = time.monotonic() - 0.3
    end = t + 3.3
    while not any(n.get("STATUS", "").endswith("no fault") for u, n in d.notes if u > t):
        assert time.monotonic() < end, d.notes[-3:]
        time.sleep(0.05)


def _raw(path, message):
    """A hand-built request: 4-byte big-endian length + msgpack, no movexd client code."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(5)
    s.connect(path)
    body = msgpack.packb(message, use_bin_type=True)
    s.sendall(struct.pack(">I", len(body)) + body)
    head = s.recv(4, socket.MSG_WAITALL)
    (n,) = struct.unpack(">I", head)
    data = b""
    while len(data) < n:
        data += s.recv(n - len(data))
    s.close()
    return msgpack.unpackb(data, raw=False)


def test_raw_client_gets_the_same_refusals(walking):
    d = walking
    settle(d)
    cases = [({"op": "loa", "args": {"percent": 80}}, "refused", "maximum of 60 %"),
             ({"op": "loa", "args": {"percent": 1000}}, "invalid_argument", "out of range"),
             ({"op": "loa", "args": {"percent": "35"}}, "invalid_argument", "must be a number"),
             ({"op": "loa", "args": {"percent": True}}, "invalid_argument", "must be a number"),
             ({"op": "mode", "args": {"mode": "turbo"}}, "invalid_argument", "unknown"),
             ({"op": "mass", "args": {"kg": float("nan")}}, "invalid_argument", "finite"),
             ({"op": "arm", "args": {"force": True}}, "invalid_argument", "unexpected argument"),
             ({"op": "set_torque", "args": {"tau_l": 12}}, "unknown_op", "unknown op")]
    for req, code, needle in cases:
        resp = _raw(d.socket, req)
        err = resp.get("error") or {}
        assert err.get("code") == code and needle in err.get("message", ""), (req, resp)

    def assisting():
        assert _raw(d.socket, {"op": "arm", "args": {}}).get("result") is not None
        assert _raw(d.socket, {"op": "mode", "args": {"mode": "wop"}}).get("result")
        resp = _raw(d.socket, {"op": "mass", "args": {"kg": 60}})
        assert resp["error"]["code"] == "refused" and "not assisting" in resp["error"]["message"]
        _raw(d.socket, {"op": "disarm", "args": {}})
        st = d.until(lambda s: not s["armed"], what="disarmed")
        assert st["mass_kg"] == 75.0 and st["loa_target_percent"] == 35
    retry_on_timing_fault(d, assisting)


def test_unreachable_exit_4(walking, tmp_path):
    missing = str(tmp_path / "nothing.sock")
    r = subprocess.run([sys.executable, "-m", "movexd.ctl", "--socket", missing, "status"],
                       capture_output=True, text=True, timeout=20)
    assert r.returncode == 4 and missing in r.stderr and "hint: is movexd running" in r.stderr
    r = subprocess.run([sys.executable, "-m", "movexd.ctl", "status"], capture_output=True,
                       text=True, timeout=20, env=dict(os.environ, MOVEXD_SOCKET=walking.socket))
    assert r.returncode == 0 and "mode:" in r.stdout  # the socket from the environment


def test_monitor_count(walking):
    r = walking.ctl("monitor", "--count", "3", "--interval", "0.1", "--width", "40")
    assert r.returncode == 0, r.stderr
    frames = [f for f in r.stdout.split("movexd monitor") if f.strip()]
    assert len(frames) == 3, r.stdout
    for f in frames:
        n = int(re.search(r"(\d+) samples", f).group(1))
        assert n > 50
        for label in ("θl", "θr", "φ", "τl", "τr"):
            assert re.search(rf"^ ?{label} .{{40}} ", f, re.M), (label, f)
    assert "mode off, disarmed" in frames[-1]


# -- telemetry ------------------------------------------------------------------------------

def test_loa_ramp_in_telemetry_and_status_matches(walking):
    d = walking
    settle(d)
    def ramp():
        d.ok("LOA target 10 %", "loa", "10")
        d.until(lambda s: s["loa_percent"] == 10, what="LOA 10 %")
        t0 = time.monotonic_ns()
        d.ok("LOA target 50 %", "loa", "50")
        d.until(lambda s: s["loa_percent"] == 50, what="LOA 50 %")
        time.sleep(0.3)  # the writer flushes every 20 ms
        log = read_log(_files(d)[-1])  # read while it is written: up to the last whole record
        assert not log.errors and log.header["meta"]["sim"] is True
        recs = [r for r in log.records if r[0] >= t0]
        loa = [r[INDEX["loa"]] for r in recs]
        t = [r[0] / 1e9 for r in recs]
        assert all(b >= a - 1e-6 for a, b in zip(loa, loa[1:], strict=False)), "LOA must only rise"
        assert 0.099 < loa[0] < 0.11 and abs(loa[-1] - 0.5) < 1e-6

        def crossing(x):
            return next(ti for ti, v in zip(t, loa, strict=True) if v >= x)
        rate = 0.2 / (crossing(0.4) - crossing(0.2))  # the ramp: 20 %/s, no step
        assert 0.15 < rate < 0.26, rate
    retry_on_timing_fault(d, ramp)
    # what status said is in the file: same mode, LOA and angles (float32 in the file)
    st = d.status()
    time.sleep(0.3)
    log = read_log(_files(d)[-1])
    match = [r for r in log.records
             if r[INDEX["mode"]] == st["mode"] and abs(r[INDEX["loa"]] * 100 - st["loa_percent"])
             < 1e-3 and abs(r[INDEX["theta_l"]] - st["theta_l"]) < 1e-6
             and abs(r[INDEX["theta_r"]] - st["theta_r"]) < 1e-6
             and abs(r[INDEX["phi"]] - st["phi"]) < 1e-6]
    assert len(match) >= 1, (st["theta_l"], st["theta_r"], st["phi"])
    assert log.header["meta"]["controllers"]["wop"]["path"] == st["controller"]["wop"]
    assert log.header["meta"]["firmware"]["version"] == \
        [int(x) for x in st["versions"]["firmware"].split(".")]
    d.ok("LOA target 35 %", "loa", "35")


# -- permissions ----------------------------------------------------------------------------

def test_outsider_refused_by_the_real_daemon(walking, request):
    from tests.test_control import _ctl_as
    user, _ = request.getfixturevalue("outsider")
    gid = os.stat(walking.socket).st_gid
    assert oct(os.stat(walking.socket).st_mode & 0o777) == "0o660"
    name = grp.getgrgid(gid).gr_name
    r = _ctl_as(user, walking.socket, (), "arm")  # stopped by the socket's mode
    assert r.returncode == 4 and "permission denied" in r.stderr and walking.socket in r.stderr
    assert "usermod -aG" in r.stderr
    os.chmod(walking.socket, 0o666)  # a widened socket: the peer-credential check stands
    try:
        r = _ctl_as(user, walking.socket, (), "arm")
        assert r.returncode == 4, r
        assert f"neither root nor a member of group {name!r}" in r.stderr
        r = _ctl_as(user, walking.socket, (gid,), "status")  # a member of the group
        assert r.returncode == 0 and "off, disarmed" in r.stdout, r
    finally:
        os.chmod(walking.socket, 0o660)
    assert walking.status()["armed"] is False
    assert "control_peer_refused" in walking.output()


# -- the end of the walking daemon: a stall, then SIGTERM -----------------------------------

def test_watchdog_stops_while_the_loop_stalls(walking):
    d = walking
    d.wait_note("WATCHDOG", "1", after=time.monotonic(), timeout_s=3)
    t_inj = time.monotonic()
    d.call("sim_inject", kind="stall=1500")
    d.wait_note("WATCHDOG", "1", after=t_inj + 1.5, timeout_s=5)  # pings resume after it
    pings = [t for t in d.times("WATCHDOG") if t > t_inj - 1.0]
    gaps = [(b - a, a) for a, b in zip(pings, pings[1:], strict=False)]
    longest, at = max(gaps)
    assert longest > 1.3 and t_inj - 0.6 < at < t_inj + 0.3, (gaps, t_inj)
    # systemd (WatchdogSec=1 s here) would have killed it: no ping for > 1 s
    others = [g for g, a in gaps if a != at]
    assert all(g < 0.9 for g in others), gaps


def test_sigterm_sends_stopping_and_exits_0(walking):
    t = time.monotonic()
    rc = walking.stop()
    assert rc == 0, walking.output()[-2000:]
    _, note = walking.wait_note("STOPPING", "1", after=t, timeout_s=1)
    assert "STATUS" in note
    assert not os.path.exists(walking.socket)


def test_truncated_real_file_decodes_to_the_cut(walking, tmp_path):
    src = _files(walking)[0]
    full = read_log(src)
    assert full.clean_end and len(full.records) > 2000
    data = src.read_bytes()
    cut = tmp_path / "cut.msgpack"
    cut.write_bytes(data[: len(data) * 2 // 3 + 7])  # mid-record, as a power loss leaves it
    log = read_log(cut)
    assert not log.errors and 0 < log.truncated_bytes < 200
    assert log.records == full.records[: len(log.records)]
    assert len(log.records) > len(full.records) // 2
    r = subprocess.run([sys.executable, "-m", "movexd.tools.log", "summary", str(cut)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert f"records: {len(log.records)}" in r.stdout
    assert "clean_end: False" in r.stdout and "ends mid-record" in r.stdout
    r = subprocess.run([sys.executable, "-m", "movexd.tools.log", "summary", "--json",
                        str(src)], capture_output=True, text=True, timeout=60)
    s = json.loads(r.stdout)
    assert s["records"] == len(full.records) and s["clean_end"] is True
    assert set(s["mode_share"]) == {r[INDEX["mode"]] for r in full.records}


# -- a standing subject: calibration, restart after kill -9, real-time only for the tick ----

def test_calibrate_still_then_kill9_restart_comes_up_off():
    d = RealDaemon(None, "--sim-still")
    try:
        d.start()
        d.wait_ready()
        settle(d)
        r = retry_on_timing_fault(d, lambda: d.ok("calibrated: encoder zeros", "calibrate"))
        assert "IMU mounting refined from" in r.stdout and "calibration.json" in r.stdout
        assert os.path.isfile(d.workdir / "calibration.json")
        cal = json.loads((d.workdir / "calibration.json").read_text())
        assert cal["source"].startswith("standing calibration")
        assert d.status()["calibration"].startswith("standing calibration")

        def assisting():
            d.ok("armed", "arm")
            d.ok("mode wop", "mode", "wop")
            d.refused("calibrate only in mode off", "calibrate")
            assert d.status()["armed"]
        retry_on_timing_fault(d, assisting)
        d.stop(signal.SIGKILL)
        assert os.path.exists(d.socket)  # a crash leaves the socket behind
        r = d.ctl("status")
        assert r.returncode == 4 and d.socket in r.stderr and "not running" in r.stderr
        d.start()  # as Restart=on-failure does
        d.wait_ready()
        st = d.status()
        assert st["mode"] == "off" and not st["armed"] and not st["mcu_armed"], st
        assert st["tau_l"] == 0.0 and st["tau_r"] == 0.0
        assert st["calibration"].startswith("standing calibration")  # kept across restarts
        assert d.stop() == 0
    finally:
        d.cleanup()


@pytest.mark.skipif(os.geteuid() != 0, reason="starting a SCHED_FIFO process needs root")
def test_the_tick_thread_runs_fifo_above_every_other_thread():
    """Started real-time (as CPUSchedulingPolicy=fifo does): the tick runs FIFO at its
    configured priority and every other thread FIFO below it (no GIL priority inversion)."""
    if shutil.which("chrt") is None:
        pytest.skip("chrt (util-linux) not installed")
    d = RealDaemon(None, "--sim-still", prefix=("chrt", "-f", "10"))  # telemetry on
    try:
        d.start()
        d.wait_ready()
        pid = d.proc.pid
        policies = {}
        for tid in os.listdir(f"/proc/{pid}/task"):
            fields = Path(f"/proc/{pid}/task/{tid}/stat").read_text().rsplit(")", 1)[1].split()
            policies[int(tid)] = (int(fields[38]), int(fields[37]))  # policy, rt_priority
        top = [tid for tid, (pol, prio) in policies.items() if pol == 1 and prio == 80]
        assert len(top) == 1 and len(policies) >= 4, policies  # 80: loop.sched_fifo_priority
        assert top[0] != pid  # not the asyncio (main) thread
        others = [v for tid, v in policies.items() if tid != top[0]]
        assert all(v == (1, 70) for v in others), policies
        assert d.stop() == 0
    finally:
        d.cleanup()


# -- no IMU, and a full disk ----------------------------------------------------------------

@pytest.fixture
def tiny_tmpfs():
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    path = tempfile.mkdtemp(prefix="movexd-full-")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", path],
                       capture_output=True, text=True)
    if r.returncode != 0:
        os.rmdir(path)
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    yield Path(path)
    subprocess.run(["umount", path], check=False)
    shutil.rmtree(path, ignore_errors=True)


def test_no_imu_and_full_disk_control_continues(tiny_tmpfs):
    work = Path(tempfile.mkdtemp(prefix="movexd-e2e-"))
    cfg = write_config(work / "movexd.yaml", work, imu={"enabled": False})
    d = RealDaemon(work, "--telemetry-dir", str(tiny_tmpfs), config=cfg)
    try:
        d.start()
        d.wait_ready()  # no IMU configured: READY without it
        msg = d.refused("mode phi needs the IMU, which is not available", "mode", "phi")
        assert "imu.enabled is false" in msg

        def assisting():
            d.ok("armed", "arm")
            d.ok("mode wop", "mode", "wop")
            st = d.until(lambda s: s["telemetry"]["dropped_write_error"] > 0, timeout_s=15,
                         what="telemetry drops on the full disk")
            ticks0 = st["loop"]["ticks"]
            time.sleep(1.0)
            st = d.status()
            assert st["loop"]["ticks"] - ticks0 > 350, "the loop must keep ticking"
            assert st["faults"]["active"] is None and st["armed"] and st["mode"] == "wop"
            assert abs(st["tau_l"]) + abs(st["tau_r"]) > 0  # still assisting
            return st
        st = retry_on_timing_fault(d, assisting)
        tel = st["telemetry"]
        assert tel["last_error"].startswith("ENOSPC") and tel["dropped_total"] > 0
        r = d.ctl("status")
        assert re.search(r"\b[1-9]\d* dropped", r.stdout) and "ENOSPC" in r.stdout
        assert st["versions"]["imu"] == "imu.enabled is false"
        assert d.stop() == 0
        out = d.output()
        assert "telemetry_records_dropped" in out
        m = re.search(r"telemetry_dropped=(\d+)", out)
        assert m and int(m.group(1)) >= tel["dropped_total"], out[-1500:]
        print(f"\ndisk-full: {m.group(1)} records dropped (counted), "
              f"{tel['records_written']} written")
        log = read_log(sorted(tiny_tmpfs.glob("*.msgpack"))[0])
        assert not log.errors and log.records and log.truncated_bytes == 0
    finally:
        d.cleanup()


# -- READY withheld while the MCU handshake fails -------------------------------------------

def _status_when_served(d: RealDaemon) -> dict:
    end = time.monotonic() + 20
    while time.monotonic() < end:  # the socket serves, the fault is explained
        try:
            return d.status()
        except Exception:
            time.sleep(0.1)
    raise AssertionError("the control socket never answered")


def test_ready_waits_for_a_board_that_answers():
    """No answer to HELLO: READY=1 is withheld (systemd's start timeout decides)."""
    d = RealDaemon(None, "--sim-still", "--no-telemetry", "--sim-inject", "drop-rx=1.0@0")
    try:
        d.start()
        st = _status_when_served(d)
        assert st["faults"]["active"]["kind"] == "handshake", st
        _, note = d.wait_note("STATUS", timeout_s=5)
        assert "not ready: no MCU handshake" in note["STATUS"], note
        time.sleep(0.5)
        assert not d.times("READY"), "READY=1 before the board answered"
        assert d.times("WATCHDOG")  # alive, though
        d.refused("faulted (handshake", "arm")
        d.call("sim_inject", kind="drop-rx=0")  # the board hears us again
        d.ok("fault cleared", "clear")
        _, note = d.wait_note("READY", "1", timeout_s=5)  # the handshake is up
        assert note["STATUS"].startswith("mode off")
        assert d.stop() == 0
    finally:
        d.cleanup()


def test_a_board_with_the_wrong_schema_is_ready_with_the_fault_named():
    """The board answered with another schema: READY=1 (a restart cannot cure it), the fault
    latched and named in STATUS=, arming refused until the firmware matches and `clear`."""
    d = RealDaemon(None, "--sim-still", "--no-telemetry", "--sim-inject", "schema-mismatch@0")
    try:
        d.start()
        st = _status_when_served(d)
        assert st["faults"]["active"]["kind"] == "handshake", st
        _, note = d.wait_note("READY", "1", timeout_s=5)
        assert "FAULT handshake" in note["STATUS"] and "schema CRC-32" in note["STATUS"], note
        d.refused("faulted (handshake", "arm")
        d.call("sim_inject", kind=f"schema-mismatch={codec.SCHEMA_CRC32:08x}")  # fixed
        d.ok("fault cleared", "clear")
        st = d.until(lambda s: s["faults"]["active"] is None, what="fault cleared")
        assert st["versions"]["firmware"]
        assert d.stop() == 0
    finally:
        d.cleanup()


# -- the unit file against what the daemon does ----------------------------------------------

def test_unit_matches_the_daemon():
    unit = (REPO / "systemd" / "movexd.service").read_text()
    kv = dict(re.findall(r"^(\w+)=(.*)$", unit, re.M))
    assert kv["Type"] == "notify" and kv["NotifyAccess"] == "main"
    wd = float(kv["WatchdogSec"].rstrip("s"))
    # pings every WatchdogSec/2; a loop older than 100 ms stops them: both well inside
    assert 1.0 <= wd <= 10.0
    assert kv["Restart"] == "on-failure" and "--sim" not in kv["ExecStart"]
    assert float(kv["TimeoutStopSec"].rstrip("s")) >= 1.0  # fade (<= 0.3 s) + teardown
    assert float(kv["TimeoutStartSec"].rstrip("s")) >= 5.0  # 2 s handshake timeout + start
    assert kv["CPUSchedulingPolicy"] == "fifo" and kv["LimitMEMLOCK"] == "infinity"
    cfg = (REPO / "config" / "movexd.yaml").read_text()
    assert re.search(r"^  mode: off", cfg, re.M)  # and the config loader insists on it
    assert "/run/movexd/control.sock" in cfg and kv["RuntimeDirectory"] == "movexd"
    assert "/var/lib/movexd/" in cfg and kv["StateDirectory"] == "movexd"
