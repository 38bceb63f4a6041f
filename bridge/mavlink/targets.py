"""SET_POSITION_TARGET_LOCAL_NED (id 84) and SET_POSITION_TARGET_GLOBAL_INT (id 86): their
coordinate frames, the IGNORE bits of their type mask, and the local target's fields as the
bridge sends them. Pure.

A type mask's bits say which fields to *ignore* (REFERENCE §5): position, velocity and
acceleration are used or ignored as whole groups, force-for-acceleration is never supported,
yaw and yaw rate each have a bit. :func:`mask_use` is the strict reading the bridge's own masks
satisfy; :func:`arducopter_mask_use` is how ArduCopter 4.5 reads any mask it is sent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from bridge.mavlink.frames import NonFiniteError

__all__ = [
    "CONTENT_MASKS",
    "FRAME_NAMES",
    "GLOBAL_FRAMES",
    "IGN_ACC",
    "IGN_FORCE",
    "IGN_POS",
    "IGN_VEL",
    "IGN_YAW",
    "IGN_YAW_RATE",
    "MASK_POS",
    "MASK_POS_VEL",
    "MASK_POS_VEL_ACC",
    "MASK_YAW_IGNORE",
    "MASK_YAW_RATE_IGNORE",
    "MAV_FRAME_BODY_NED",
    "MAV_FRAME_BODY_OFFSET_NED",
    "MAV_FRAME_LOCAL_NED",
    "MAV_FRAME_LOCAL_OFFSET_NED",
    "SET_POSITION_TARGET_LOCAL_NED",
    "MaskUse",
    "PositionTargetNED",
    "arducopter_mask_use",
    "mask_use",
]

SET_POSITION_TARGET_LOCAL_NED = 84  # message id
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8  # ArduCopter: an offset from the vehicle, rotated by its heading
MAV_FRAME_BODY_OFFSET_NED = 9  # the same in ArduCopter
FRAME_NAMES = {0: "GLOBAL", 1: "LOCAL_NED", 3: "GLOBAL_RELATIVE_ALT", 5: "GLOBAL_INT",
               6: "GLOBAL_RELATIVE_ALT_INT", 7: "LOCAL_OFFSET_NED", 8: "BODY_NED",
               9: "BODY_OFFSET_NED", 10: "GLOBAL_TERRAIN_ALT", 11: "GLOBAL_TERRAIN_ALT_INT"}
#: global frames and what their altitude is above: mean sea level, home, or the terrain
GLOBAL_FRAMES = {0: "amsl", 5: "amsl", 3: "home", 6: "home", 10: "terrain", 11: "terrain"}

# the IGNORE bits, by group
IGN_POS, IGN_VEL, IGN_ACC = 0x0007, 0x0038, 0x01C0
IGN_FORCE, IGN_YAW, IGN_YAW_RATE = 0x0200, 0x0400, 0x0800
MASK_YAW_IGNORE = IGN_YAW            # 1024
MASK_YAW_RATE_IGNORE = IGN_YAW_RATE  # 2048
# what the bridge sends: the groups it uses, yaw ignored (cleared when a yaw is sent), yaw rate
# always ignored
MASK_POS = IGN_VEL | IGN_ACC | IGN_YAW | IGN_YAW_RATE      # 0x0DF8 = 3576: use x, y, z
MASK_POS_VEL = IGN_ACC | IGN_YAW | IGN_YAW_RATE            # 0x0DC0 = 3520: and vx, vy, vz
MASK_POS_VEL_ACC = IGN_YAW | IGN_YAW_RATE                  # 0x0C00 = 3072: and afx, afy, afz
#: setpoint content (bridge.content) -> its type mask
CONTENT_MASKS = {"pos": MASK_POS, "pos_vel": MASK_POS_VEL, "pos_vel_acc": MASK_POS_VEL_ACC}

_F32_MAX = float(np.finfo(np.float32).max)


@dataclass(frozen=True)
class MaskUse:
    """What a type mask asks the receiver to use."""

    pos: bool
    vel: bool
    acc: bool
    yaw: bool
    yaw_rate: bool


def mask_use(mask: int) -> MaskUse | None:
    """The groups a received type mask uses, or None for a mask no autopilot here follows (a
    group half ignored, force instead of acceleration, or nothing used at all)."""
    groups = (mask & IGN_POS, mask & IGN_VEL, mask & IGN_ACC)
    full = (IGN_POS, IGN_VEL, IGN_ACC)
    use = [g == 0 for g in groups]
    partial = any(g not in (0, f) for g, f in zip(groups, full, strict=True))
    if partial or mask & IGN_FORCE or not any(use):
        return None
    return MaskUse(use[0], use[1], use[2], not mask & IGN_YAW, not mask & IGN_YAW_RATE)


def arducopter_mask_use(mask: int) -> MaskUse | None:
    """The groups ArduCopter 4.5 uses from a received type mask, or None where it stops the
    vehicle instead: a group counts as ignored when any of its bits is set; position alone,
    position + velocity (+ acceleration), velocity (+ acceleration) and acceleration alone are
    followed; the force bit with acceleration used, position + acceleration without velocity and
    nothing at all are not."""
    pos, vel, acc = not mask & IGN_POS, not mask & IGN_VEL, not mask & IGN_ACC
    if (mask & IGN_FORCE and acc) or (pos and acc and not vel) or not (pos or vel or acc):
        return None
    return MaskUse(pos, vel, acc, not mask & IGN_YAW, not mask & IGN_YAW_RATE)


@dataclass(frozen=True)
class PositionTargetNED:
    """The fields of SET_POSITION_TARGET_LOCAL_NED (id 84) except the target ids.

    Units: m, m/s, m/s^2, rad; ignored fields are 0.0. All finite and float32-representable.
    """

    time_boot_ms: int
    coordinate_frame: int
    type_mask: int
    x: float
    y: float
    z: float
    vx: float
    vy: float
    vz: float
    afx: float
    afy: float
    afz: float
    yaw: float
    yaw_rate: float

    def __post_init__(self) -> None:
        for name in ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw", "yaw_rate"):
            _check_f32(getattr(self, name), name)
        if not 0 <= self.time_boot_ms < 2**32:
            raise ValueError(f"time_boot_ms {self.time_boot_ms} outside uint32")
        if not 0 <= self.type_mask < 2**16:
            raise ValueError(f"type_mask {self.type_mask} outside uint16")

    def send_args(self, target_system: int, target_component: int) -> tuple:
        """Positional arguments of ``mav.set_position_target_local_ned_send``."""
        return (self.time_boot_ms, target_system, target_component, self.coordinate_frame,
                self.type_mask, self.x, self.y, self.z, self.vx, self.vy, self.vz,
                self.afx, self.afy, self.afz, self.yaw, self.yaw_rate)


def _check_f32(v: float, name: str) -> None:
    if not isinstance(v, float) or not math.isfinite(v) or abs(v) > _F32_MAX:
        raise NonFiniteError(f"{name} {v!r} is not a finite float32")
