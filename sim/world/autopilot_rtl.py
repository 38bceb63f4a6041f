"""Return to launch as ArduCopter 4.5 flies it, as a small phase machine. Pure.

1. CLIMB straight up to the return height: RTL_ALT above home (at least 2 m), lowered near
   home by the cone (at most RTL_CONE_SLOPE x the distance home, but 2.5 m above the vehicle),
   and never below the vehicle's own height;
2. RETURN to above home at that height (RTL_SPEED, or WPNAV_SPEED);
3. LOITER there RTL_LOIT_TIME, turning to the heading it armed with;
4. LAND: descend and disarm on touchdown (the caller's LAND logic; RTL_ALT_FINAL 0).

The caller flies each phase's goal with its shaped reference and reports when the reference
has arrived; the mode stays RTL (or AUTO, for a mission's RTL item) throughout, as ArduCopter
reports it.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["CLIMB", "LAND", "LOITER", "RETURN", "RTL_ALT_MIN_M", "Rtl", "return_height"]

CLIMB, RETURN, LOITER, LAND = "CLIMB", "RETURN", "LOITER", "LAND"
RTL_ALT_MIN_M = 2.0  # ArduCopter's RTL_ALT_MIN
_CONE_MIN_SLOPE = 0.5  # below this the cone is off (ArduCopter's RTL_MIN_CONE_SLOPE)
_ABS_MIN_CLIMB_M = 2.5  # ArduCopter's RTL_ABS_MIN_CLIMB


def return_height(height_m: float, distance_m: float, rtl_alt_m: float,
                  cone_slope: float) -> float:
    """The height above home RTL returns at, from the vehicle's height above home and its
    horizontal distance from home (m)."""
    target = max(rtl_alt_m, RTL_ALT_MIN_M)
    if cone_slope >= _CONE_MIN_SLOPE:
        target = min(target, max(distance_m * cone_slope, height_m + _ABS_MIN_CLIMB_M))
    return max(target, height_m)


class Rtl:
    """One return: :meth:`goal` is where to fly in the current phase (ENU), :meth:`advance`
    moves to the next phase when the caller says the reference arrived."""

    def __init__(self, pos_enu: np.ndarray, home_enu: np.ndarray, rtl_alt_m: float,
                 cone_slope: float, loiter_s: float) -> None:
        self.home = np.asarray(home_enu, dtype=float).copy()
        dist = math.hypot(pos_enu[0] - self.home[0], pos_enu[1] - self.home[1])
        h = return_height(float(pos_enu[2] - self.home[2]), dist, rtl_alt_m, cone_slope)
        self.z = float(self.home[2] + h)
        self.climb_xy = np.asarray(pos_enu[:2], dtype=float).copy()
        self.loiter_s = loiter_s
        self.phase = CLIMB
        self._loiter_t: float | None = None

    def goal(self) -> np.ndarray:
        if self.phase == CLIMB:
            return np.array([self.climb_xy[0], self.climb_xy[1], self.z])
        return np.array([self.home[0], self.home[1], self.z])

    def advance(self, arrived: bool, now: float) -> str:
        """The phase after this step (``arrived``: the reference reached :meth:`goal`)."""
        if self.phase == CLIMB and arrived:
            self.phase = RETURN
        elif self.phase == RETURN and arrived:
            self.phase = LOITER
            self._loiter_t = now
        elif self.phase == LOITER and self._loiter_t is not None \
                and now - self._loiter_t >= self.loiter_s:
            self.phase = LAND
        return self.phase
