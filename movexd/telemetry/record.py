"""The layout of one telemetry record (one control tick).

The tick passes a plain tuple in this order; files store it as a msgpack array, and each file's
header repeats ``FIELDS`` so a reader never depends on this module's version.
"""

from __future__ import annotations

__all__ = ["FIELDS", "FORMAT", "FORMAT_VERSION", "INDEX"]

FORMAT = "movexd-telemetry"
FORMAT_VERSION = 1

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
    "tank_j",                  # energy tank level after the tick, J (movexd/passivity.py)
    "tank_fade",               # leak-share factor in this tick's command, 0..1 (1: all of it)
    "np_l_j", "np_r_j",        # non-passive energy delivered so far this session per hip, J
)
INDEX = {name: i for i, name in enumerate(FIELDS)}
