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
- ``sync_edge``: one edge of the GPIO sync pulse: ``time_ns``, ``utc_ns``, ``level``, ``seq``;
- ``dropped``: records the writer had to drop (``reason``, ``count``);
- ``end``: a clean close.
"""

from __future__ import annotations

__all__ = ["FIELDS", "FORMAT", "FORMAT_VERSION", "READABLE_VERSIONS", "INDEX", "UNITS",
           "REC_CLOCK", "REC_EVENT", "REC_FAULT", "REC_SYNC", "OP_MARK", "OP_SUBJECT",
           "RESULTS"]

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
)
INDEX = {name: i for i, name in enumerate(FIELDS)}

# Units of the tick fields (and of fields a newer daemon appends), for exports and streams.
UNITS: dict[str, str] = {
    "time_ns": "ns", "utc_ns": "ns",
    "theta_l": "rad", "theta_r": "rad", "dtheta_l": "rad/s", "dtheta_r": "rad/s",
    "phi": "rad", "dphi": "rad/s", "u_l": "N·m/kg", "u_r": "N·m/kg",
    "tau_cmd_l": "N·m", "tau_cmd_r": "N·m", "tau_meas_l": "N·m", "tau_meas_r": "N·m",
    "mode": "", "loa": "fraction", "flags": "bits", "overruns": "count",
    "body_mass_kg": "kg", "tank_j": "J", "tank_fade": "fraction", "np_l_j": "J", "np_r_j": "J",
}

REC_CLOCK = "clock"
REC_EVENT = "event"
REC_FAULT = "fault"
REC_SYNC = "sync_edge"
OP_MARK = "mark"        # args: {"text": str}
OP_SUBJECT = "subject"  # args: {"id": str, "mass_kg": float}
RESULTS = ("ok", "refused", "error")
