"""The operator record against the real daemon: every movexctl command of a scripted session,
accepted or refused, is an event with its uid in telemetry (and the log); marks, the subject and
the calibrations with their history; faults as fault records."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from movexd.calibration import read_history
from tests.realdaemon import RealDaemon

SESSION = [  # (movexctl arguments, the op the daemon sees, expected result)
    (["subject", "S07", "--mass", "72.5"], "subject", "ok"),
    (["calibrate"], "calibrate", "ok"),
    (["mark", "trial", "1:", "standing"], "mark", "ok"),
    (["loa", "99"], "loa", "refused"),  # above the configured maximum
    (["loa", "20"], "loa", "ok"),
    (["arm"], "arm", "ok"),
    (["mass", "80"], "mass", "ok"),  # armed in zero: still allowed
    (["mode", "wop"], "mode", "ok"),
    (["mass", "70"], "mass", "refused"),  # assisting
    (["disarm"], "disarm", "ok"),
    (["clear"], "clear", "ok"),
]


def _events(tel_dir) -> list[dict]:
    p = subprocess.run([sys.executable, "-m", "movexd.tools.log", "events",
                        *sorted(str(f) for f in tel_dir.glob("*.msgpack")), "--json"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return [json.loads(ln) for ln in p.stdout.splitlines() if ln.strip()]


def test_every_command_of_a_session_is_an_event_with_its_uid(tmp_path):
    work = tmp_path / "d"
    work.mkdir()
    d = RealDaemon(work, "--sim-still", "--telemetry-dir", str(tmp_path / "tel"))
    try:
        d.start()
        d.wait_ready()
        for argv, _, want in SESSION:
            r = d.ctl(*argv)
            assert (r.returncode == 0) == (want == "ok"), (argv, r.stdout, r.stderr)
        st = d.status()
        assert st["subject"] == "S07"
        assert d.stop() == 0
        out = (work / "daemon.out").read_text()
        hist = read_history(work / "calibration.json")
    finally:
        d.cleanup()
    events = [e for e in _events(tmp_path / "tel") if e.get("type", "event") == "event"]
    got = [(e["op"], e["result"]) for e in events]
    assert got == [(op, res) for _, op, res in SESSION]
    for e in events:
        assert e["uid"] == os.geteuid()
        assert isinstance(e["utc_ns"], int) and e["utc_ns"] > 1_600_000_000 * 10**9
    by_op = {e["op"]: e for e in events}
    assert by_op["mark"]["args"] == {"text": "trial 1: standing"}
    assert by_op["subject"]["args"] == {"id": "S07", "mass_kg": 72.5}
    assert "above the configured maximum" in events[3]["message"]
    # the calibration is kept with its history, and the log has the commands too
    assert len(hist) == 1 and "theta_zero_l_rad" in hist[0] and hist[0]["utc_ns"] > 0
    assert out.count("event=command") == len(SESSION)
