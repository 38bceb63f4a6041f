"""The shaped reference a multicopter's position controller follows for a ground station's
target: a point that moves towards a position target (or at a velocity target) within speed
and acceleration limits, and the heading that faces along it. Pure, numpy-free per step.

ArduCopter does not fly a GCS's "go to" as a step into its position loop: it plans a path at
WPNAV_SPEED / WPNAV_SPEED_UP / WPNAV_SPEED_DN with WPNAV_ACCEL / WPNAV_ACCEL_Z, and by default
(WP_YAW_BEHAVIOR) turns to face the way it is going, at most ATC_SLEW_YAW (60 deg/s). The
emulator's flight controller tracks this reference (position, velocity and acceleration
feed-forward) to centimetres, so a move ends where ArduCopter's ends and takes about as long.
Horizontal and vertical motion are shaped apart, as ArduCopter's position controller does. The
approach to a position is a square-root profile (v = sqrt(2 a d), linear with gain
`APPROACH_GAIN` close in), so the reference arrives in finite time without overshoot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["APPROACH_GAIN", "YAW_SLEW_RAD_S", "MoveLimits", "ShapedMove", "YawSlew",
           "approach_speed"]

APPROACH_GAIN = 3.0  # 1/s: the linear part of the square-root approach
YAW_SLEW_RAD_S = math.radians(60.0)  # ArduCopter's ATC_SLEW_YAW default, 6000 cdeg/s
_FACE_MIN_FRAC = 0.05  # ArduCopter turns to the path once faster than 5 % of WPNAV_SPEED


@dataclass(frozen=True)
class MoveLimits:
    """Speed (m/s) and acceleration (m/s^2) limits of one shaped move."""

    speed_xy: float
    speed_up: float
    speed_down: float
    accel_xy: float
    accel_z: float


def approach_speed(distance: float, accel: float, gain: float = APPROACH_GAIN) -> float:
    """The speed (m/s) at which to approach a point ``distance`` m away so as to stop on it
    with deceleration ``accel``: linear (gain x d) close in, sqrt(2 a d) beyond, continuous."""
    d = max(0.0, distance)
    knee = accel / (gain * gain)
    if d <= knee:
        return gain * d
    return math.sqrt(2.0 * accel * (d - 0.5 * knee))


def _toward(v: float, target: float, step: float) -> float:
    return target if abs(target - v) <= step else v + math.copysign(step, target - v)


class ShapedMove:
    """A reference point (ENU, m and m/s) moving towards a position target or at a velocity
    target. :meth:`start` sets it on the vehicle; :meth:`step` advances it by dt and returns
    (position, velocity, acceleration) for the flight controller."""

    def __init__(self) -> None:
        self.p = [0.0, 0.0, 0.0]
        self.v = [0.0, 0.0, 0.0]
        self.goal: tuple[float, float, float] | None = None  # position target
        self.vel_goal: tuple[float, float, float] = (0.0, 0.0, 0.0)  # when goal is None
        self.limits = MoveLimits(5.0, 2.5, 1.5, 2.5, 1.0)

    def start(self, pos: tuple[float, ...] | list[float],
              vel: tuple[float, ...] | list[float]) -> None:
        """Put the reference on the vehicle (its position and velocity now)."""
        self.p = [float(pos[0]), float(pos[1]), float(pos[2])]
        self.v = [float(vel[0]), float(vel[1]), float(vel[2])]

    def go_to(self, goal: tuple[float, ...] | list[float], limits: MoveLimits) -> None:
        self.goal = (float(goal[0]), float(goal[1]), float(goal[2]))
        self.limits = limits

    def fly(self, vel: tuple[float, ...] | list[float], limits: MoveLimits) -> None:
        """Move at ``vel`` (clipped to the limits) until told otherwise."""
        self.goal = None
        self.vel_goal = (float(vel[0]), float(vel[1]), float(vel[2]))
        self.limits = limits

    def stop(self, limits: MoveLimits | None = None) -> None:
        """Decelerate to a standstill and hold where that is."""
        self.fly((0.0, 0.0, 0.0), limits or self.limits)

    def remaining_m(self) -> float:
        """Distance from the reference to the position target (0 with a velocity target)."""
        if self.goal is None:
            return 0.0
        return math.dist(self.p, self.goal)

    def step(self, dt: float) -> tuple[list[float], list[float], list[float]]:
        lim = self.limits
        p, v = self.p, self.v
        if self.goal is not None:
            ex, ey, ez = (self.goal[i] - p[i] for i in range(3))
            dxy = math.hypot(ex, ey)
            s = min(lim.speed_xy, approach_speed(dxy, lim.accel_xy))
            wx, wy = (s * ex / dxy, s * ey / dxy) if dxy > 1e-9 else (0.0, 0.0)
            sz = approach_speed(abs(ez), lim.accel_z)
            wz = min(sz, lim.speed_up) if ez >= 0 else -min(sz, lim.speed_down)
        else:
            wx, wy, wz = self.vel_goal
            n = math.hypot(wx, wy)
            if n > lim.speed_xy:
                wx, wy = wx * lim.speed_xy / n, wy * lim.speed_xy / n
            wz = min(max(wz, -lim.speed_down), lim.speed_up)
        # horizontal: the velocity change as a vector, so the path stays straight
        dvx, dvy = wx - v[0], wy - v[1]
        dv = math.hypot(dvx, dvy)
        cap = lim.accel_xy * dt
        if dv > cap:
            dvx, dvy = dvx * cap / dv, dvy * cap / dv
        vz = _toward(v[2], wz, lim.accel_z * dt)
        a = [dvx / dt, dvy / dt, (vz - v[2]) / dt] if dt > 0 else [0.0, 0.0, 0.0]
        v[0] += dvx
        v[1] += dvy
        v[2] = vz
        for i in range(3):
            p[i] += v[i] * dt
        if self.goal is not None:  # land exactly on the goal once there
            if math.hypot(self.goal[0] - p[0], self.goal[1] - p[1]) < 1e-4 \
                    and abs(v[0]) + abs(v[1]) < 1e-3:
                p[0], p[1], v[0], v[1] = self.goal[0], self.goal[1], 0.0, 0.0
            if abs(self.goal[2] - p[2]) < 1e-4 and abs(v[2]) < 1e-3:
                p[2], v[2] = self.goal[2], 0.0
        return list(p), list(v), a

    def course(self) -> float | None:
        """ENU heading of the reference's horizontal velocity once it is fast enough to face
        (5 % of its speed limit, as ArduCopter), else None."""
        if math.hypot(self.v[0], self.v[1]) > _FACE_MIN_FRAC * self.limits.speed_xy:
            return math.atan2(self.v[1], self.v[0])
        return None


class YawSlew:
    """A heading command that turns towards its target at most `YAW_SLEW_RAD_S`."""

    def __init__(self, yaw: float = 0.0) -> None:
        self.yaw = yaw
        self.target = yaw

    def reset(self, yaw: float) -> None:
        self.yaw = self.target = yaw

    def step(self, dt: float) -> float:
        err = math.remainder(self.target - self.yaw, 2.0 * math.pi)
        cap = YAW_SLEW_RAD_S * dt
        self.yaw = math.remainder(self.yaw + max(-cap, min(cap, err)), 2.0 * math.pi)
        return self.yaw
