"""movexctl's text views: words and units, never a Python literal."""

from __future__ import annotations

import re

from movexd.views import plain, render_faults, render_monitor, render_status, sparkline

# What the daemon answered for `status` on the simulators (shape of Daemon.status()).
STATUS = {
    "mode": "phi", "armed": True, "mcu_armed": True,
    "loa_percent": 20.000000000000004, "loa_target_percent": 35.0, "loa_max_percent": 60.0,
    "mass_kg": 75.0,
    "controller": {"wop": "/etc/movexd/controllers/wop.yaml",
                   "phi": "/etc/movexd/controllers/phi.yaml",
                   "wop_provenance": {"data": [{"source": "bovi2011"}], "lam": 0.1},
                   "phi_provenance": {"tasks": ["LG-N", "SA"], "lam": 0.0316}},
    "loop": {"rate_hz": 500, "ticks": 2318, "overruns": 2, "missed": 6,
             "consecutive_overruns": 0, "max_consecutive_overruns": 1},
    "sensors": {"joint_age_ms": 1.417, "imu_age_ms": None, "imu": True, "imu_error": None},
    "theta_l": 0.48350000000000004, "theta_r": -0.0, "phi": None,
    "tau_l": 3.2100000000000004, "tau_r": -0.0,
    "faults": {"active": None, "past": 2},
    "telemetry": {"directory": "/var/lib/movexd/telemetry",
                  "file": "/var/lib/movexd/telemetry/movexd-20260501T120000-0000.msgpack",
                  "files_opened": 1, "records_written": 2310, "bytes_written": 227017,
                  "buffered": 8, "buffer_capacity": 4096, "dropped_total": 0,
                  "dropped_buffer_full": 0, "dropped_write_error": 0, "last_error": None},
    "calibration": "configured mounting, no standing calibration",
    "versions": {"daemon": "0.1.0", "protocol": "1.0", "schema_crc32": "0xA99A16A2",
                 "firmware": None, "firmware_protocol": None, "reset_cause": None, "imu": "ok"},
    # keys a newer daemon may add: still words and units
    "subject": {"id": "S07", "body_mass_kg": 72.5, "marked": False},
    "events_total": 4, "sync_pulse": None, "uptime_s": 12.5,
}

_LITERALS = re.compile(r"True|False|None|[{}\[\]']|\d\.\d{6,}|-0\b")


def test_status_has_words_and_units_not_literals():
    text = render_status(STATUS)
    assert not _LITERALS.search(text), _LITERALS.search(text)
    lines = dict(line.split(":", 1) for line in text.splitlines())
    assert lines["mode"].strip() == "phi, armed"
    assert lines["LOA"].strip() == "20 % (ramping to 35 %, at most 60 %)"
    assert lines["body mass"].strip() == "75 kg"
    assert lines["faults"].strip() == "none active; 2 past"
    assert lines["hip angles"].strip() == "left 0.484 rad (+27.7°), right 0 rad (0.0°)"
    assert lines["thigh angle"].strip() == "φ not available"
    assert lines["torque"].strip() == "left 3.21 N·m, right 0 N·m"
    assert lines["loop"].strip() == "500 Hz, 2318 ticks, 2 overruns, 6 missed, longest " \
                                    "overrun run 1"
    assert lines["sensors"].strip() == "joint state 1.417 ms old, IMU no sample yet"
    assert lines["telemetry"].strip().endswith("2310 records, 227.0 kB written, 0 dropped")
    assert lines["versions"].strip() == ("daemon 0.1.0, protocol 1.0 (schema 0xA99A16A2), "
                                         "firmware not connected, IMU ok")
    assert lines["subject"].strip() == "id S07; body mass 72.5 kg; marked no"
    assert lines["uptime"].strip() == "12.5 s" and lines["sync pulse"].strip() == "none"
    assert "provenance" not in text  # long maps stay in --json


def test_status_active_fault_and_disagreeing_board():
    st = dict(STATUS, armed=False, mcu_armed=True, mode="off",
              faults={"active": {"kind": "stale_joint", "detail": "joint state 32 ms old"},
                      "past": 0})
    text = render_status(st)
    assert "off, disarmed (the motor board reports armed)" in text
    assert "ACTIVE stale_joint: joint state 32 ms old (movexctl faults; movexctl clear); " \
           "0 past" in text


def test_faults_view():
    text = render_faults({"active": [{"kind": "imu_stale", "detail": "IMU sample 40 ms old",
                                      "t_ns": 12_345_000_000,
                                      "utc_ns": 1_777_636_800_123_000_000}],
                          "past": [{"kind": "overrun", "detail": "5 overruns",
                                    "t_ns": 2_000_000_000, "theta_l": 0.1}]})
    assert text.splitlines() == [
        "active faults: 1",
        "  imu_stale at 2026-05-01 12:00:00.123 UTC: IMU sample 40 ms old",
        "past faults: 1",
        "  overrun at monotonic 2.000 s: 5 overruns (theta l 0.1)",
    ]


def test_plain_values():
    assert [plain(v) for v in (None, True, False, [], {}, "", -0.0, 1e-7)] == \
        ["none", "yes", "no", "none", "none", "(empty)", "0", "1e-07"]
    assert plain(0.1 + 0.2, "N·m") == "0.3 N·m"


def test_monitor_trace_ends_at_the_newest_sample():
    trace, lo, hi = sparkline(list(range(100)), 10)
    assert (lo, hi) == (0, 99) and trace[-1] == "█" and trace[0] == "▁"
    frame = render_monitor({"fields": ["theta_l"], "samples": [[0.1], [0.2]]},
                           {"mode": "zero", "armed": True, "loa_percent": 0.0}, 20)
    assert frame.splitlines()[0] == "movexd monitor  mode zero, armed, LOA 0 %"
