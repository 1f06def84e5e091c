"""The run-time passivity monitor: one energy tank per hip (pure arithmetic; safety.py owns it).

Per tick (dt s), per hip i, with the command tau_i (N*m) the safety layer sends, the hip rate
w_i (rad/s), and the gains g = LOA * body mass * mode weight of the controllers in use:

    lossless_i = sum over modes of g * (u_i - leak_i - diss_i)     conservative + gyroscopic
    passive_i  = sum over modes of g * (u_i - leak_i)              ... + dissipative
    P_np,i     = (tau_i - passive_i) * w_i      power of everything that has no passivity proof:
                                                the leak terms, and what saturation and the slew
                                                limit change (W)
    D_i        = -(sum over modes of g * diss_i) * w_i >= 0        power the damping absorbs (W)
    E_gain     = -sum over modes of (g - g_prev) * storage          (J, split half per hip)

    level_i <- min(capacity, level_i - (P_np,i - D_i) * dt - E_gain / 2)

storage is the conservative terms' potential Phi(theta) (J/kg, 0 standing), so E_gain is what a
change of LOA or mode weight does to the energy the conservative part holds. With these terms,
the energy the command delivers over any stretch of time is exactly

    delivered = sum_i integral(tau_i * w_i dt) = Delta(g * Phi) + (drawn from the tanks)

so over any closed motion at constant gain, the wearer receives at most what the tanks hold.
The tank refills only with energy taken out of the wearer (damping, and negative P_np), up to
the capacity.

Fade: the leak share of the command is multiplied by fade_i = clip((level_i - reserve) /
(fade_start - reserve), 0, 1), a continuous function of a continuous level, and the slew limit
acts after it: the fade never steps the torque. A leak term alone cannot empty the tank (its
drain vanishes as the fade closes); below the reserve only saturation, slew and gain changes can
draw. A tick that would take a level below zero while drawing is a PASSIVITY fault: the
command of that tick is not sent (zero torque, latched), so the energy delivered never exceeds
what the tanks held.
"""

from __future__ import annotations

import math

_isfinite = math.isfinite


class EnergyTank:
    """Two tanks (left, right hip), in J. Values in, values out; no clock, no I/O."""

    __slots__ = ("capacity_j", "fade_start_j", "reserve_j", "level_l", "level_r", "fade_l",
                 "fade_r", "drawn_l", "drawn_r", "refilled_l", "refilled_r")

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
        """Full tanks (at arming): a new session starts with the whole budget."""
        self.level_l = self.level_r = self.capacity_j
        self.fade_l = self.fade_r = 1.0
        self.drawn_l = self.drawn_r = 0.0
        self.refilled_l = self.refilled_r = 0.0

    def fade(self, level_j: float) -> float:
        """The leak share's factor at this level: 1 above fade start, 0 at the reserve."""
        if level_j >= self.fade_start_j:
            return 1.0
        if level_j <= self.reserve_j:
            return 0.0
        return (level_j - self.reserve_j) / (self.fade_start_j - self.reserve_j)

    def account(self, dt_s: float, np_power_l: float, np_power_r: float, diss_power_l: float,
                diss_power_r: float, gain_j: float) -> str | None:
        """Book one tick. Powers in W (see the module doc), gain_j in J. Returns None, or why
        the tick must not be sent ('empty' or 'not finite'); the levels are then left as they
        were."""
        half = 0.5 * gain_j
        take_l = (np_power_l - diss_power_l) * dt_s + half
        take_r = (np_power_r - diss_power_r) * dt_s + half
        new_l = self.level_l - take_l
        new_r = self.level_r - take_r
        if not (_isfinite(new_l) and _isfinite(new_r)):
            return "not finite"
        if (new_l < 0.0 and take_l > 0.0) or (new_r < 0.0 and take_r > 0.0):
            return "empty"
        cap = self.capacity_j
        if take_l > 0.0:
            self.drawn_l += take_l
        else:
            self.refilled_l -= take_l
        if take_r > 0.0:
            self.drawn_r += take_r
        else:
            self.refilled_r -= take_r
        self.level_l = cap if new_l > cap else new_l
        self.level_r = cap if new_r > cap else new_r
        self.fade_l = self.fade(self.level_l)
        self.fade_r = self.fade(self.level_r)
        return None

    def status(self) -> dict[str, object]:
        return {"tank_j": [round(self.level_l, 4), round(self.level_r, 4)],
                "capacity_j": self.capacity_j,
                "fade": [round(self.fade_l, 4), round(self.fade_r, 4)],
                "drawn_j": [round(self.drawn_l, 4), round(self.drawn_r, 4)],
                "refilled_j": [round(self.refilled_l, 4), round(self.refilled_r, 4)]}
