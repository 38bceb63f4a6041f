"""The bridge's pure conversion: a follower's ENU setpoint -> the SET_POSITION_TARGET_LOCAL_NED
it sends, as its profile says (which fields, which frame, yaw or not).

No I/O and no clocks, so every number that can reach a MAVLink message is checked here (finite,
and representable as float32, the wire type of the position-target fields). The frames and
masks themselves are the MAVLink edge's (bridge/mavlink/).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from agents import wire
from agents.config import BRIDGE_PROFILES, SETPOINT_CONTENTS, BridgeCfg
from bridge.mavlink.frames import NonFiniteError, enu_to_ned, yaw_enu_to_ned
from bridge.mavlink.targets import (
    CONTENT_MASKS,
    FRAME_NAMES,
    MASK_YAW_IGNORE,
    MAV_FRAME_LOCAL_NED,
    PositionTargetNED,
)

__all__ = ["LEAD_SHIFT_MAX_S", "ProfileError", "SetpointProfile", "setpoint_at",
           "setpoint_to_target", "type_mask"]

LEAD_SHIFT_MAX_S = 0.5  # a setpoint is moved along its motion by at most this much time


class ProfileError(ValueError):
    """A setpoint profile that cannot work with the chosen autopilot (raised at start)."""


def type_mask(content: str, use_yaw: bool) -> int:
    """IGNORE-bit type_mask for ``content`` (``bridge.content``); yaw-rate is always ignored."""
    if content not in CONTENT_MASKS:
        raise ProfileError(f"content {content!r} not one of {SETPOINT_CONTENTS}")
    mask = CONTENT_MASKS[content]
    return mask & ~MASK_YAW_IGNORE if use_yaw else mask


@dataclass(frozen=True)
class SetpointProfile:
    """What the bridge puts in each SET_POSITION_TARGET_LOCAL_NED, checked against the autopilot.

    ``frame`` must be MAV_FRAME_LOCAL_NED (1): our setpoints are absolute positions in the
    world frame (ArduPilot: relative to the EKF origin; PX4: its local origin); BODY/OFFSET
    frames would move the target with the vehicle, GLOBAL frames need lat/lon.
    """

    autopilot: str = "emulator"
    frame: int = MAV_FRAME_LOCAL_NED
    content: str = "pos_vel_acc"
    use_yaw: bool = True

    def __post_init__(self) -> None:
        if self.autopilot not in BRIDGE_PROFILES:
            raise ProfileError(f"profile {self.autopilot!r} not one of {BRIDGE_PROFILES}")
        if isinstance(self.frame, bool) or not isinstance(self.frame, int):
            raise ProfileError(f"frame must be an int MAV_FRAME, got {self.frame!r}")
        if self.frame != MAV_FRAME_LOCAL_NED:
            name = FRAME_NAMES.get(self.frame, "unknown")
            raise ProfileError(
                f"frame {self.frame} ({name}) is not supported for profile {self.autopilot!r}: "
                f"setpoints are absolute world positions, use {MAV_FRAME_LOCAL_NED} (LOCAL_NED)")
        if self.content not in CONTENT_MASKS:
            raise ProfileError(f"content {self.content!r} not one of {SETPOINT_CONTENTS}")
        if not isinstance(self.use_yaw, bool):
            raise ProfileError(f"use_yaw must be a bool, got {self.use_yaw!r}")

    @classmethod
    def of(cls, cfg: BridgeCfg) -> SetpointProfile:
        """The profile the bridge's settings ask for."""
        return cls(cfg.profile, cfg.frame, cfg.content, cfg.use_yaw)

    @property
    def mask(self) -> int:
        return type_mask(self.content, self.use_yaw)


def setpoint_at(sp: wire.Setpoint, shift_s: float) -> wire.Setpoint:
    """The setpoint moved ``shift_s`` along its own motion (constant acceleration): position
    p + v s + a s^2 / 2, velocity v + a s; ``shift_s`` clipped to +-LEAD_SHIFT_MAX_S.

    Why: an autopilot that propagates its target by the target's velocity and acceleration
    (ArduCopter's GUIDED does, between two messages) and resets it to each message's position
    flies a setpoint due later (x̂*(1|t), due one step after its step) that much early, and
    every re-send of the same message resets the propagation: sent as the state of the moment
    it is sent, the target is the plan's, on time."""
    s = float(np.clip(shift_s, -LEAD_SHIFT_MAX_S, LEAD_SHIFT_MAX_S))
    if s == 0.0:
        return sp
    acc = np.asarray(sp.acc_mps2, float)
    vel = np.asarray(sp.vel_mps, float)
    return dataclasses.replace(sp, pos_m=np.asarray(sp.pos_m, float) + vel * s + 0.5 * acc * s * s,
                               vel_mps=vel + acc * s)


def setpoint_to_target(sp: wire.Setpoint, profile: SetpointProfile,
                       time_boot_ms: int = 0) -> PositionTargetNED:
    """The NED position target for an ENU setpoint; fields the mask ignores are 0.0.

    Raises :class:`NonFiniteError` for NaN/Inf or float32 overflow anywhere in the used fields,
    so a bad value stops here instead of reaching the autopilot.
    """
    pos = np.asarray(sp.pos_m, dtype=float)
    vel = np.asarray(sp.vel_mps, dtype=float)
    acc = np.asarray(sp.acc_mps2, dtype=float)
    for name, a in (("pos_m", pos), ("vel_mps", vel), ("acc_mps2", acc)):
        if a.shape != (3,):
            raise ValueError(f"{name} shape {a.shape}, not (3,)")
    used = [pos]
    if profile.content in ("pos_vel", "pos_vel_acc"):
        used.append(vel)
    if profile.content == "pos_vel_acc":
        used.append(acc)
    if not all(np.all(np.isfinite(a)) for a in used) or (
            profile.use_yaw and not math.isfinite(sp.yaw_rad)):
        raise NonFiniteError("setpoint has NaN/Inf")
    p = enu_to_ned(pos)
    v = enu_to_ned(vel) if profile.content != "pos" else np.zeros(3)
    a = enu_to_ned(acc) if profile.content == "pos_vel_acc" else np.zeros(3)
    yaw = yaw_enu_to_ned(sp.yaw_rad) if profile.use_yaw else 0.0
    return PositionTargetNED(
        time_boot_ms=int(time_boot_ms) % 2**32, coordinate_frame=profile.frame,
        type_mask=profile.mask, x=float(p[0]), y=float(p[1]), z=float(p[2]),
        vx=float(v[0]), vy=float(v[1]), vz=float(v[2]),
        afx=float(a[0]), afy=float(a[1]), afz=float(a[2]), yaw=float(yaw), yaw_rate=0.0)
