"""Log lines: plain values, UTC time, both formats, journald priorities (prefix and journal API)."""

from __future__ import annotations

import io
import json
import logging
import os
import sys
import types
from pathlib import Path

import pytest

from movexd.logging import configure, get_logger, render_console, under_journald, utc_iso_ms

# 2026-05-01T12:00:00.123456789Z
T_NS = 1_777_636_800_123_456_789
TS = "2026-05-01T12:00:00.123Z"


@pytest.fixture(autouse=True)
def _console_again():
    yield
    configure("info", fmt="console", stream=sys.stderr, journald=False)


def _clock() -> int:
    return T_NS


def test_console_line_plain_values_no_reprs():
    buf = io.StringIO()
    configure("info", fmt="console", stream=buf, journald=False, clock=_clock)
    log = get_logger("movexd")
    log.info("ready", socket=Path("/run/movexd/control.sock"), rate_hz=500,
             realtime={"sched_fifo_priority": 70, "cpu": None, "mlockall": False, "notes": []},
             startup_ms=207.20000000000002, ratio=0.48350000000000004, phi=-0.0,
             note="two words", faults=["stale_joint"], big=1797333248.0)
    log.debug("hidden")
    assert buf.getvalue() == (
        f"ts={TS} level=info event=ready logger=movexd socket=/run/movexd/control.sock "
        'rate_hz=500 realtime={"sched_fifo_priority":70,"cpu":null,"mlockall":false,"notes":[]} '
        'startup_ms=207.2 ratio=0.4835 phi=0 note="two words" faults=["stale_joint"] '
        "big=1797333248\n")
    for literal in ("'", "None", "True", "False", "0.48350000000000004"):
        assert literal not in buf.getvalue()


def test_json_line_same_fields():
    buf = io.StringIO()
    configure("info", fmt="json", stream=buf, journald=False, clock=_clock)
    get_logger("tick").error("fault", kind="stale_joint", detail="joint state 32 ms old",
                             t_ns=123, theta_l=0.32190000000000001, tau=float("nan"))
    line = buf.getvalue()
    assert line.endswith("\n") and line.count("\n") == 1
    rec = json.loads(line)
    assert list(rec)[:4] == ["ts", "level", "event", "logger"]
    assert rec == {"ts": TS, "level": "error", "event": "fault", "logger": "tick",
                   "kind": "stale_joint", "detail": "joint state 32 ms old", "t_ns": 123,
                   "theta_l": 0.3219, "tau": "nan"}


def test_a_bare_configure_keeps_the_chosen_format():
    """The daemon's runtime reconfigures the level only: --log-format json must survive it."""
    buf = io.StringIO()
    configure("info", fmt="json", stream=buf, journald=False, clock=_clock)
    configure("warning", stream=buf, journald=False, clock=_clock)
    get_logger().warning("w")
    get_logger().info("quiet")
    assert json.loads(buf.getvalue())["event"] == "w"


def test_exception_stays_on_one_line():
    buf = io.StringIO()
    configure("info", fmt="console", stream=buf, journald=False, clock=_clock)
    try:
        raise RuntimeError("boom")
    except RuntimeError:
        get_logger("telemetry").error("failed", exc_info=True)
    lines = buf.getvalue().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"ts={TS} level=error event=failed logger=telemetry exception=\"")
    assert "RuntimeError: boom" in lines[0] and "\\n" in lines[0]


def test_stdlib_routed_with_time_and_bad_names():
    buf = io.StringIO()
    configure("warning", fmt="console", stream=buf, journald=False, clock=_clock)
    logging.getLogger("can").warning("bus off")
    logging.getLogger("can").info("quiet")
    assert buf.getvalue().splitlines() == [f'ts={TS} level=warning event="bus off" logger=can']
    with pytest.raises(ValueError, match="not one of"):
        configure("loud")
    with pytest.raises(ValueError, match="log format 'xml' is not one of console, json"):
        configure("info", fmt="xml")


def test_utc_iso_ms():
    assert utc_iso_ms(0) == "1970-01-01T00:00:00.000Z"
    assert utc_iso_ms(T_NS) == TS
    assert render_console({"level": "info", "event": "x", "ts": "t", "a": ""}) == \
        'ts=t level=info event=x a=""'


def _journal_file(tmp_path, monkeypatch):
    f = open(tmp_path / "journal-stream", "w")  # noqa: SIM115 - closed by the caller
    st = os.fstat(f.fileno())
    monkeypatch.setenv("JOURNAL_STREAM", f"{st.st_dev}:{st.st_ino}")
    return f


def test_journald_detected_from_journal_stream(tmp_path, monkeypatch):
    f = _journal_file(tmp_path, monkeypatch)
    other = open(tmp_path / "other", "w")  # noqa: SIM115
    try:
        assert under_journald(f)
        assert not under_journald(other)  # systemd names another stream: not ours
        assert not under_journald(io.StringIO())
        monkeypatch.delenv("JOURNAL_STREAM")
        assert not under_journald(f)
    finally:
        f.close()
        other.close()


def test_fault_line_under_systemd_carries_priority_err(tmp_path, monkeypatch):
    """Without python-systemd: "<3>" prefixes, which journald turns into PRIORITY=3."""
    monkeypatch.setitem(sys.modules, "systemd", None)  # not importable
    f = _journal_file(tmp_path, monkeypatch)
    try:
        configure("debug", fmt="console", stream=f, clock=_clock)
        log = get_logger("tick")
        log.error("fault", kind="stale_joint", detail="joint state 32 ms old", t_ns=5)
        log.warning("telemetry_records_dropped", new=3)
        log.info("ready")
        log.debug("detail")
        logging.getLogger("can").critical("bus gone")
    finally:
        f.close()
    lines = (tmp_path / "journal-stream").read_text().splitlines()
    assert lines[0] == (f'<3>ts={TS} level=error event=fault logger=tick kind=stale_joint '
                        'detail="joint state 32 ms old" t_ns=5')
    assert [ln[:3] for ln in lines] == ["<3>", "<4>", "<6>", "<7>", "<2>"]


def test_journal_api_used_when_importable(tmp_path, monkeypatch):
    sent = []
    fake = types.ModuleType("systemd.journal")
    fake.send = lambda message, **fields: sent.append((message, fields))  # type: ignore[attr-defined]
    pkg = types.ModuleType("systemd")
    pkg.journal = fake  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "systemd", pkg)
    monkeypatch.setitem(sys.modules, "systemd.journal", fake)
    f = _journal_file(tmp_path, monkeypatch)
    try:
        configure("info", fmt="json", stream=f, clock=_clock)
        get_logger("tick").error("fault", kind="imu_stale")
    finally:
        f.close()
    assert (tmp_path / "journal-stream").read_text() == ""  # nothing on the stream
    (message, fields), = sent
    assert json.loads(message)["kind"] == "imu_stale" and json.loads(message)["ts"] == TS
    assert fields == {"PRIORITY": "3", "SYSLOG_IDENTIFIER": "movexd", "MOVEXD_EVENT": "fault",
                      "MOVEXD_LOGGER": "tick"}


def test_real_daemon_fault_line_has_err_priority_and_utc(tmp_path):
    """The daemon as systemd runs it (stdout is the journal stream): its fault line is <3>."""
    from datetime import UTC, datetime, timedelta

    from tests.realdaemon import RealDaemon

    work = Path(__import__("tempfile").mkdtemp(prefix="movexd-log-"))
    out = work / "daemon.out"
    out.touch()
    st = os.stat(out)
    d = RealDaemon(work, env={"JOURNAL_STREAM": f"{st.st_dev}:{st.st_ino}"})
    d.start()
    try:
        d.wait_ready()
        d.ok("armed", "arm")
        before = datetime.now(UTC)
        d.call("sim_inject", kind="encoder-stop")
        d.until(lambda s: s["faults"]["active"] is not None, what="a fault")
        d.stop()
        lines = d.output().splitlines()
    finally:
        d.cleanup()
    faults = [ln for ln in lines if " event=fault " in ln]
    assert faults, lines[-20:]
    assert faults[0].startswith("<3>ts="), faults[0]
    ts = datetime.strptime(faults[0].split()[0][len("<3>ts="):], "%Y-%m-%dT%H:%M:%S.%fZ")
    assert abs(ts.replace(tzinfo=UTC) - before) < timedelta(seconds=30)
    assert any(ln.startswith("<6>ts=") and " event=ready " in ln for ln in lines)


def test_startup_errors_on_stderr_are_err_under_journald(tmp_path, monkeypatch):
    """A bad config stops the daemon before logging is set up: its lines are <3> all the same."""
    from movexd import cli
    bad = tmp_path / "bad.yaml"
    bad.write_text("limits: {torque_limit_nm: 40}\nloop: {rate_hz: 5}\n")
    f = _journal_file(tmp_path, monkeypatch)
    monkeypatch.setattr(sys, "stderr", f)
    try:
        assert cli.main(["--config", str(bad)]) == 2
    finally:
        f.close()
    lines = (tmp_path / "journal-stream").read_text().splitlines()
    assert len(lines) >= 3 and all(ln.startswith("<3>") for ln in lines), lines
    assert lines[0].startswith("<3>movexd: ")
    assert any("limits.torque_limit_nm" in ln for ln in lines)


def test_uncaught_exceptions_marked_crit_under_journald(tmp_path, monkeypatch):
    import threading

    from movexd.logging import mark_uncaught_errors
    f = _journal_file(tmp_path, monkeypatch)
    monkeypatch.setattr(sys, "stderr", f)
    monkeypatch.setattr(sys, "excepthook", sys.excepthook)
    monkeypatch.setattr(threading, "excepthook", threading.excepthook)
    try:
        mark_uncaught_errors()
        try:
            raise RuntimeError("boom")
        except RuntimeError:
            sys.excepthook(*sys.exc_info())
        t = threading.Thread(target=lambda: 1 / 0)
        t.start()
        t.join()
    finally:
        f.close()
    lines = (tmp_path / "journal-stream").read_text().splitlines()
    assert lines and all(ln.startswith("<2>") for ln in lines)
    assert "<2>RuntimeError: boom" in lines and "<2>ZeroDivisionError: division by zero" in lines
