"""The run-time passivity monitor: the energy tank (pure arithmetic; safety.py owns it).

Per tick (dt s), per hip i, with the command tau_i (N*m) the safety layer sends, the hip rate
w_i (rad/s), and the gains g = LOA * body mass * mode weight of the controllers in use:

    P_np,i  = (tau_i - sum_modes g * (u_i - leak_i)) * w_i   power of everything without a
              passivity proof: the leak terms, and what saturation and the slew limit change
              (W); integrated per hip (np_l_j, np_r_j) to show where it came from
    D       = -sum_i sum_modes g * diss_i * w_i >= 0          power the damping absorbs (W)
    P_ll    = sum_i sum_modes g * (u_i - leak_i - diss_i) * w_i   the lossless part's power
    S       = sum_modes g * storage   energy the conservative part gives moving from standing
              to here at this gain (J; storage = Phi(theta), the conservative terms' potential)

    level    <- min(capacity, level - (P_np,l + P_np,r - D) * dt)      the tank
    residual <- residual + P_ll * dt - (S - S_previous)                 the lossless ledger

The residual is zero in continuous time at constant gain: the lossless part only moves energy in
and out of its potential. It books what a change of LOA or mode weight does to that energy
(-dg * Phi) and the rectangle rule's remainder, uncapped so that its wiggles do not ratchet
against the cap. Then, over any stretch of ticks, exactly,

    delivered = sum of tau_i * w_i * dt = (S - S_at_arming) + (drawn from the tank) + residual

and with available = level - max(S, 0) - residual, from arming (standing, S = 0) on,

    delivered <= capacity - available

A tick may not take `available` below zero: the wearer never receives more than the capacity.
The tank refills only with energy taken out of the wearer (damping, and negative P_np), up to
the capacity. One tank serves both hips: the conservative and gyroscopic terms move energy from
one hip to the other (only their sum is lossless), so per-hip tanks would book those transfers
as injection on one side and waste them against the cap on the other.

Fade: the leak share of the command is multiplied by fade = clip((available - reserve) /
(fade_start - reserve), 0, 1), a continuous function of continuous quantities, and the slew
limit acts after it: the fade never steps the torque. A leak term alone cannot exhaust the
budget (its drain vanishes as the fade closes); below the reserve only saturation, slew, gain
changes and the motion into the conservative part's potential can draw. A tick that would take
`available` below zero while shrinking it is a PASSIVITY fault: the command of that tick is not
sent (zero torque, latched).
"""

from __future__ import annotations

import math

_isfinite = math.isfinite


class EnergyTank:
    """One tank for both hips, in J, and the per-hip non-passive energy. Values in, values out;
    no clock, no I/O."""

    __slots__ = ("capacity_j", "fade_start_j", "reserve_j", "level_j", "stored_j", "residual_j",
                 "fade", "np_l_j", "np_r_j", "drawn_j", "refilled_j")

    def __init__(self, capacity_j: float, fade_start_fraction: float,
                 reserve_fraction: float) -> None:
        if not (_isfinite(capacity_j) and capacity_j > 0.0):
            raise ValueError(f"tank capacity must be a positive number of J, got {capacity_j!r}")
        if not 0.0 <= reserve_fraction < fade_start_fraction <= 1.0:
            raise ValueError("need 0 <= reserve < fade start <= 1 (fractions of the capacity), "
                             f"got reserve {reserve_fraction!r}, fade start "
                             f"{fade_start_fraction!r}")
        self.capacity_j = float(capacity_j)
        self.fade_start_j = capacity_j * fade_start_fraction
        self.reserve_j = capacity_j * reserve_fraction
        self.reset()

    def reset(self) -> None:
        """A full tank (at arming): a new session starts with the whole budget."""
        self.level_j = self.capacity_j
        self.stored_j = 0.0
        self.residual_j = 0.0
        self.fade = 1.0
        self.np_l_j = self.np_r_j = 0.0
        self.drawn_j = self.refilled_j = 0.0

    def fade_at(self, level_j: float) -> float:
        """The leak share's factor at this level: 1 above fade start, 0 at the reserve."""
        if level_j >= self.fade_start_j:
            return 1.0
        if level_j <= self.reserve_j:
            return 0.0
        return (level_j - self.reserve_j) / (self.fade_start_j - self.reserve_j)

    @property
    def available_j(self) -> float:
        s = self.stored_j
        return self.level_j - (s if s > 0.0 else 0.0) - self.residual_j

    def account(self, dt_s: float, np_power_l: float, np_power_r: float, diss_power: float,
                lossless_power: float, stored_j: float) -> str | None:
        """Book one tick. Powers in W, stored_j (S, see the module doc) in J. Returns None, or
        why the tick must not be sent ('empty' or 'not finite'); the tank is then left as it
        was."""
        e_l = np_power_l * dt_s
        e_r = np_power_r * dt_s
        take = e_l + e_r - diss_power * dt_s
        new = self.level_j - take
        residual = self.residual_j + lossless_power * dt_s - (stored_j - self.stored_j)
        left = new - (stored_j if stored_j > 0.0 else 0.0) - residual
        if not _isfinite(left):
            return "not finite"
        if left < 0.0 and left < self.available_j:
            return "empty"
        self.np_l_j += e_l
        self.np_r_j += e_r
        if take > 0.0:
            self.drawn_j += take
        else:
            self.refilled_j -= take
        cap = self.capacity_j
        self.level_j = cap if new > cap else new
        self.stored_j = stored_j
        self.residual_j = residual
        self.fade = self.fade_at(self.available_j)
        return None

    def status(self) -> dict[str, object]:
        return {"tank_j": round(self.level_j, 4), "capacity_j": self.capacity_j,
                "available_j": round(self.available_j, 4),
                "lossless_residual_j": round(self.residual_j, 6),
                "fade": round(self.fade, 4),
                "non_passive_j": [round(self.np_l_j, 4), round(self.np_r_j, 4)],
                "drawn_j": round(self.drawn_j, 4), "refilled_j": round(self.refilled_j, 4)}
