"""What a GUIDED target asks of the vehicle, read as ArduCopter 4.5 reads it. Pure.

SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED (1: about the EKF origin),
LOCAL_OFFSET_NED (7: an offset from the vehicle), BODY_NED and BODY_OFFSET_NED (8 and 9: an
offset from the vehicle rotated by its heading, velocities and accelerations rotated too, a
yaw relative to its heading); SET_POSITION_TARGET_GLOBAL_INT, DO_REPOSITION and a guided
MISSION_ITEM in a global frame (altitude above mean sea level, home or the terrain, which is
the flat ground at the EKF origin's height here). The type mask is read by
:func:`bridge.mavlink.targets.arducopter_mask_use`; a frame or mask ArduCopter does not follow
makes it stop and hold (:data:`STOP`), as ArduCopter's ``mode_guided.init(true)`` does.

Everything comes out in the project's ENU frame: ``x_ned = y_enu`` and so on (frames.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.mavlink.frames import ned_to_enu, wrap_pi, yaw_ned_to_enu, yaw_rate_ned_to_enu
from bridge.mavlink.targets import (
    GLOBAL_FRAMES,
    MAV_FRAME_BODY_NED,
    MAV_FRAME_BODY_OFFSET_NED,
    MAV_FRAME_LOCAL_NED,
    MAV_FRAME_LOCAL_OFFSET_NED,
    MaskUse,
)
from sim.world.quadrotor import Home

__all__ = ["STOP", "GuidedTarget", "Where", "global_position", "local_target"]


@dataclass(frozen=True)
class Where:
    """The vehicle and its references when a target arrives (ENU, m; yaw ENU rad)."""

    pos_enu: np.ndarray
    yaw_enu: float
    home_enu: np.ndarray
    origin: Home


@dataclass(frozen=True)
class GuidedTarget:
    """A target in ENU: ``shaped`` position-only or velocity-only targets are flown along the
    shaped reference (sim/world/motion.py), the others as given (the MPC's pos+vel+acc);
    ``yaw`` None: the vehicle chooses (WP_YAW_BEHAVIOR); ``times_out``: GUID_TIMEOUT applies
    (velocity and acceleration targets)."""

    pos: np.ndarray | None = None
    vel: np.ndarray | None = None
    acc: np.ndarray | None = None
    yaw: float | None = None
    yaw_rate: float | None = None

    @property
    def shaped(self) -> bool:
        return (self.pos is None) != (self.vel is None) and self.acc is None

    @property
    def times_out(self) -> bool:
        return self.vel is not None or self.acc is not None


STOP = GuidedTarget()  # stop and hold where the vehicle comes to rest


def _rotate_body(v_fr: tuple[float, float], yaw_enu: float) -> tuple[float, float]:
    """A body (forward, right) pair -> (north, east) for a vehicle heading ``yaw_enu``."""
    h = math.pi / 2.0 - yaw_enu  # NED heading
    c, s = math.cos(h), math.sin(h)
    return c * v_fr[0] - s * v_fr[1], s * v_fr[0] + c * v_fr[1]


def local_target(frame: int, use: MaskUse, pos_ned: tuple[float, float, float],
                 vel_ned: tuple[float, float, float], acc_ned: tuple[float, float, float],
                 yaw_ned: float, yaw_rate_ned: float, where: Where) -> GuidedTarget:
    """SET_POSITION_TARGET_LOCAL_NED's fields -> a target; :data:`STOP` for a frame other than
    1, 7, 8, 9. Values are assumed finite (checked by the caller)."""
    if frame not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_NED,
                     MAV_FRAME_BODY_OFFSET_NED):
        return STOP
    body = frame in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED)

    def vec(v: tuple[float, float, float]) -> np.ndarray:
        n, e = _rotate_body((v[0], v[1]), where.yaw_enu) if body else (v[0], v[1])
        return ned_to_enu(np.array([n, e, v[2]]))

    pos = vel = acc = None
    if use.pos:
        pos = vec(pos_ned)
        if frame != MAV_FRAME_LOCAL_NED:
            pos = pos + where.pos_enu
    if use.vel:
        vel = vec(vel_ned)
    if use.acc:
        acc = vec(acc_ned)
    yaw = None
    if use.yaw:
        yaw = (wrap_pi(where.yaw_enu - float(yaw_ned)) if body
               else yaw_ned_to_enu(float(yaw_ned)))
    rate = yaw_rate_ned_to_enu(float(yaw_rate_ned)) if use.yaw_rate else None
    return GuidedTarget(pos, vel, acc, yaw, rate)


def global_position(frame: int, lat_e7: int, lon_e7: int, alt_m: float,
                    where: Where) -> np.ndarray | None:
    """A global frame's latitude, longitude (degrees x 1e7) and altitude -> ENU position, or
    None for a frame that is not global."""
    ref = GLOBAL_FRAMES.get(frame)
    if ref is None:
        return None
    p = where.origin.to_enu(lat_e7 / 1e7, lon_e7 / 1e7, where.origin.alt_m)
    if ref == "amsl":
        p[2] = float(alt_m) - where.origin.alt_m
    elif ref == "home":
        p[2] = float(where.home_enu[2]) + float(alt_m)
    else:  # terrain: the flat ground at the origin's height
        p[2] = float(alt_m)
    return p
