"""The layout of telemetry: one tick record per control tick, and the map records around it.

The tick passes a plain tuple in ``FIELDS`` order; files store it as a msgpack array, and each
file's header repeats ``FIELDS`` so a reader never depends on this module's version. Fields are
only ever appended: a reader takes the names from the file's header, so a newer file (more
fields) and an older one (fewer) both read.

Besides the ticks, the stream holds maps whose ``type`` is one of:

- ``header`` (first in each file): format, fields, ``created_monotonic_ns`` and
  ``created_utc_ns`` (one clock pair, int64 ns; format 1 had a float32 ``created_unix_s``);
- ``clock``: a (``mono_ns``, ``utc_ns``) pair read by the writer thread, at least once a
  second, and at once when the UTC offset moves by more than the writer's step threshold
  (``step: true``; the pair before it is written too, so a step is bracketed by two pairs);
- ``event``: an operator command: ``time_ns`` (monotonic), ``utc_ns``, ``uid`` (peer uid or
  None), ``op``, ``args`` (map), ``result`` (``ok``, ``refused``, ``error``), ``message``;
  trial labels are ``op: mark`` (``args.text``) and the subject ``op: subject``
  (``args.id``, ``args.mass_kg``);
- ``fault``: a latched fault: ``time_ns``, ``utc_ns``, ``kind``, ``detail``, ``values``;
- ``input``: what the cycle applied beside the sensors, stamped with that tick's ``time_ns``:
  ``what: request`` (``op``, ``args``, ``ok``) or ``what: fault`` (``kind``, ``detail``: found
  by the MCU session or the supervisor); with the tick records, what ``movex-log replay`` needs;
- ``sync_edge``: one edge of the GPIO sync pulse: ``time_ns``, ``utc_ns``, ``level``, ``seq``;
- ``dropped``: records the writer had to drop (``reason``, ``count``);
- ``end``: a clean close.
"""

from __future__ import annotations

__all__ = ["FIELDS", "FORMAT", "FORMAT_VERSION", "READABLE_VERSIONS", "INDEX", "UNITS",
           "REC_CLOCK", "REC_EVENT", "REC_FAULT", "REC_INPUT", "REC_SYNC", "FLAG_NAMES",
           "OP_MARK", "OP_SUBJECT", "RESULTS"]

FORMAT = "movexd-telemetry"
FORMAT_VERSION = 2
READABLE_VERSIONS = (1, 2)  # 1: header time as float32 created_unix_s, no clock pairs

FIELDS: tuple[str, ...] = (
    "time_ns",      # monotonic ns of the tick
    "theta_l", "theta_r",      # hip angles, rad (flexion positive)
    "dtheta_l", "dtheta_r",    # hip angular velocities, rad/s
    "phi", "dphi",             # global right-thigh angle, rad; its rate, rad/s
    "u_l", "u_r",              # raw controller output, N·m/kg before LOA scaling
    "tau_cmd_l", "tau_cmd_r",  # commanded torque after the safety layer, N·m
    "tau_meas_l", "tau_meas_r",  # measured torque, N·m (None if the MCU does not report it)
    "mode",                    # "off" | "zero" | "wop" | "phi"
    "loa",                     # level of assistance actually applied, fraction 0..1
    "flags",                   # bit field of safety/sensor flags (daemon-defined)
    "overruns",                # loop overruns so far
    "body_mass_kg",            # the body mass torque is scaled by, kg
    "tank_j",                  # energy tank level after the tick, J (movexd/passivity.py)
    "tank_fade",               # leak-share factor in this tick's command, 0..1 (1: all of it)
    "np_l_j", "np_r_j",        # non-passive energy delivered so far this session per hip, J
    "raw_l", "raw_r",          # the wire positions before the encoder zeros, rad (the step's
    "sample_ns",               # input, for `movex-log replay`) and when the board took them
)

# The bits of the "flags" field (the only definition; tools name them from here).
FLAG_SATURATED = 1     # vector saturation scaled the command this tick
FLAG_SLEWED = 2        # the slew limit held the command back
FLAG_FAULT = 4         # a fault is latched
FLAG_IMU_VALID = 8     # phi and dphi hold a valid IMU sample
FLAG_MCU_ARMED = 16    # the board is armed
FLAG_CROSSFADE = 32    # a mode cross-fade is under way
FLAG_JOINT_NEW = 64    # a new joint pair this tick (else the last one held)
FLAG_IMU_NEW = 128     # a new IMU sample this tick
FLAG_IMU_INVALID = 256  # ... and it was invalid (NaN, valid flag 0, filter not running)
FLAG_RELOADING = 512   # new controller files are fading in
FLAG_TEST_TORQUE = 1024  # a test torque (movexctl test-torque) is in the command
FLAG_NAMES = {FLAG_SATURATED: "saturated", FLAG_SLEWED: "slewed", FLAG_FAULT: "fault",
              FLAG_IMU_VALID: "imu_valid", FLAG_MCU_ARMED: "mcu_armed",
              FLAG_CROSSFADE: "crossfade", FLAG_JOINT_NEW: "joint_new", FLAG_IMU_NEW: "imu_new",
              FLAG_IMU_INVALID: "imu_invalid", FLAG_RELOADING: "reloading",
              FLAG_TEST_TORQUE: "test_torque"}
INDEX = {name: i for i, name in enumerate(FIELDS)}

# Units of the tick fields (and of fields a newer daemon appends), for exports and streams.
UNITS: dict[str, str] = {
    "time_ns": "ns", "utc_ns": "ns",
    "theta_l": "rad", "theta_r": "rad", "dtheta_l": "rad/s", "dtheta_r": "rad/s",
    "phi": "rad", "dphi": "rad/s", "u_l": "N·m/kg", "u_r": "N·m/kg",
    "tau_cmd_l": "N·m", "tau_cmd_r": "N·m", "tau_meas_l": "N·m", "tau_meas_r": "N·m",
    "mode": "", "loa": "fraction", "flags": "bits", "overruns": "count",
    "body_mass_kg": "kg", "tank_j": "J", "tank_fade": "fraction", "np_l_j": "J", "np_r_j": "J",
    "raw_l": "rad", "raw_r": "rad", "sample_ns": "ns",
}

REC_CLOCK = "clock"
REC_EVENT = "event"
REC_FAULT = "fault"
REC_INPUT = "input"  # what the cycle applied beside the sensors: what="request" (op, args),
                     # what="fault" (kind, detail: found outside the step); for the replay
REC_SYNC = "sync_edge"
OP_MARK = "mark"        # args: {"text": str}
OP_SUBJECT = "subject"  # args: {"id": str, "mass_kg": float}
RESULTS = ("ok", "refused", "error")
