"""Pure conversions at the MAVLink edge: ENU setpoints -> SET_POSITION_TARGET_LOCAL_NED fields,
NED telemetry -> the project's 9-state ENU row, type masks, profiles and autopilot mode names.

No I/O and no clocks, so every number that can reach a MAVLink message is checked here (finite,
and representable as float32, the wire type of the position-target fields).

Frames (REFERENCE §5):

- world: ENU (x east, y north, z up) <-> local NED (x north, y east, z down):
  ``x_ned = y_enu``, ``y_ned = x_enu``, ``z_ned = -z_enu`` (the same map both ways);
- yaw: ``yaw_ned = pi/2 - yaw_enu`` (heading clockwise from north vs. angle counter-clockwise
  from east), wrapped to [-pi, pi);
- attitude: MAVLink ATTITUDE is ZYX Euler angles of the FRD body in NED; the project's
  ``[phi, theta, psi]`` (agents/models.py, R = Rz(psi) Ry(theta) Rx(phi)) are ZYX Euler angles of
  a FLU body (x forward, y left, z up) in ENU. Both describe the same physical attitude when
  ``phi = roll``, ``theta = -pitch``, ``psi = pi/2 - yaw``: a positive roll lowers the right side
  in both, a positive project theta is nose *down* (it tilts thrust towards +x body), a positive
  NED pitch is nose up. :func:`rotation_enu_flu` and :func:`rotation_ned_frd` let tests check the
  identity ``R_enu_flu = T R_ned_frd B`` with T the ENU<-NED and B the FRD<-FLU axis maps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents import wire

__all__ = [
    "ARDUCOPTER_MODES",
    "CONTENTS",
    "FRAME_NAMES",
    "MASK_POS",
    "MASK_POS_VEL",
    "MASK_POS_VEL_ACC",
    "MASK_YAW_IGNORE",
    "MASK_YAW_RATE_IGNORE",
    "MAV_FRAME_LOCAL_NED",
    "PROFILES",
    "PX4_MAIN_MODES",
    "PX4_OFFBOARD_MAIN",
    "NonFiniteError",
    "PositionTargetNED",
    "ProfileError",
    "SetpointProfile",
    "arducopter_mode_number",
    "attitude_enu_to_ned",
    "attitude_ned_to_enu",
    "enu_to_ned",
    "mode_name",
    "ned_to_enu",
    "px4_custom_mode",
    "px4_decode",
    "rotation_enu_flu",
    "rotation_ned_frd",
    "setpoint_to_target",
    "telemetry_state",
    "type_mask",
    "wrap_pi",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
]

MAV_FRAME_LOCAL_NED = 1
FRAME_NAMES = {1: "LOCAL_NED", 7: "LOCAL_OFFSET_NED", 8: "BODY_NED", 9: "BODY_OFFSET_NED",
               0: "GLOBAL", 6: "GLOBAL_RELATIVE_ALT"}

# type_mask bits are IGNORE flags (REFERENCE §5)
MASK_POS = 0x0DF8           # 3576: use x, y, z
MASK_POS_VEL = 0x0DC0       # 3520: use x, y, z, vx, vy, vz
MASK_POS_VEL_ACC = 0x0C00   # 3072: use position, velocity and acceleration
MASK_YAW_IGNORE = 0x0400    # 1024
MASK_YAW_RATE_IGNORE = 0x0800  # 2048
_CONTENT_MASKS = {"pos": MASK_POS, "pos_vel": MASK_POS_VEL, "pos_vel_acc": MASK_POS_VEL_ACC}
CONTENTS: tuple[str, ...] = tuple(_CONTENT_MASKS)
PROFILES: tuple[str, ...] = ("emulator", "ardupilot", "px4")

_F32_MAX = float(np.finfo(np.float32).max)

ARDUCOPTER_MODES: dict[int, str] = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE",
    16: "POSHOLD", 17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS",
    21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID",
    26: "AUTOROTATE", 27: "AUTO_RTL",
}
_ARDUCOPTER_NUMBERS = {v: k for k, v in ARDUCOPTER_MODES.items()}

PX4_MAIN_MODES: dict[int, str] = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO",
                                  6: "OFFBOARD", 7: "STABILIZED", 8: "RATTITUDE"}
PX4_AUTO_SUB_MODES: dict[int, str] = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION",
                                      5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET", 9: "PRECLAND"}
PX4_OFFBOARD_MAIN = 6


class ProfileError(ValueError):
    """A setpoint profile that cannot work with the chosen autopilot (raised at start)."""


class NonFiniteError(ValueError):
    """A value that is NaN/Inf, or too large for a float32 field; never sent."""


# ----------------------------------------------------------------------------- angles, frames


def wrap_pi(a: float) -> float:
    """``a`` wrapped to [-pi, pi) (finite input required)."""
    if not math.isfinite(a):
        raise NonFiniteError(f"angle {a!r} is not finite")
    w = (a + math.pi) % (2.0 * math.pi) - math.pi
    return -math.pi if w >= math.pi else w


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """(3,) ENU vector -> (3,) NED vector (positions m, velocities m/s, accelerations m/s^2)."""
    a = np.asarray(v, dtype=float)
    if a.shape != (3,):
        raise ValueError(f"expected a (3,) vector, got shape {a.shape}")
    return np.array([a[1], a[0], -a[2]])


def ned_to_enu(v: np.ndarray) -> np.ndarray:
    """(3,) NED vector -> (3,) ENU vector (the map is its own inverse)."""
    return enu_to_ned(v)


def yaw_enu_to_ned(yaw_enu: float) -> float:
    """ENU yaw (rad, CCW from east) -> NED yaw (rad, CW from north), wrapped."""
    return wrap_pi(math.pi / 2.0 - float(yaw_enu))


def yaw_ned_to_enu(yaw_ned: float) -> float:
    """NED yaw -> ENU yaw, wrapped (the same formula: it is an involution)."""
    return wrap_pi(math.pi / 2.0 - float(yaw_ned))


def attitude_ned_to_enu(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """MAVLink ATTITUDE (rad, FRD body in NED) -> project (phi, theta, psi) (FLU body in ENU)."""
    for name, a in (("roll", roll), ("pitch", pitch), ("yaw", yaw)):
        if not math.isfinite(a):
            raise NonFiniteError(f"attitude {name} {a!r} is not finite")
    return wrap_pi(float(roll)), wrap_pi(-float(pitch)), yaw_ned_to_enu(yaw)


def attitude_enu_to_ned(phi: float, theta: float, psi: float) -> tuple[float, float, float]:
    """Project (phi, theta, psi) -> MAVLink (roll, pitch, yaw): the inverse of the above."""
    return attitude_ned_to_enu(phi, theta, psi)  # same formula, it is an involution


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_enu_flu(phi: float, theta: float, psi: float) -> np.ndarray:
    """(3, 3) body(FLU) -> world(ENU) rotation of the project model: Rz(psi) Ry(theta) Rx(phi)."""
    return _rz(psi) @ _ry(theta) @ _rx(phi)


def rotation_ned_frd(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(3, 3) body(FRD) -> world(NED) rotation of MAVLink's Euler angles (ZYX)."""
    return _rz(yaw) @ _ry(pitch) @ _rx(roll)


# ----------------------------------------------------------------------------- profiles, masks


def type_mask(content: str, use_yaw: bool) -> int:
    """IGNORE-bit type_mask for ``content`` in :data:`CONTENTS`; yaw-rate is always ignored."""
    if content not in _CONTENT_MASKS:
        raise ProfileError(f"content {content!r} not one of {CONTENTS}")
    mask = _CONTENT_MASKS[content]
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
        if self.autopilot not in PROFILES:
            raise ProfileError(f"profile {self.autopilot!r} not one of {PROFILES}")
        if isinstance(self.frame, bool) or not isinstance(self.frame, int):
            raise ProfileError(f"frame must be an int MAV_FRAME, got {self.frame!r}")
        if self.frame != MAV_FRAME_LOCAL_NED:
            name = FRAME_NAMES.get(self.frame, "unknown")
            raise ProfileError(
                f"frame {self.frame} ({name}) is not supported for profile {self.autopilot!r}: "
                f"setpoints are absolute world positions, use {MAV_FRAME_LOCAL_NED} (LOCAL_NED)")
        if self.content not in _CONTENT_MASKS:
            raise ProfileError(f"content {self.content!r} not one of {CONTENTS}")
        if not isinstance(self.use_yaw, bool):
            raise ProfileError(f"use_yaw must be a bool, got {self.use_yaw!r}")

    @property
    def mask(self) -> int:
        return type_mask(self.content, self.use_yaw)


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


def telemetry_state(pos_ned: tuple[float, float, float], vel_ned: tuple[float, float, float],
                    att_ned: tuple[float, float, float]) -> np.ndarray:
    """LOCAL_POSITION_NED (x, y, z m; vx, vy, vz m/s) + ATTITUDE (roll, pitch, yaw rad) ->
    (9,) ENU state [p, v, phi, theta, psi] as in agents/models.py. Raises NonFiniteError."""
    p = np.asarray(pos_ned, dtype=float)
    v = np.asarray(vel_ned, dtype=float)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        raise NonFiniteError("position/velocity has NaN/Inf")
    phi, theta, psi = attitude_ned_to_enu(*att_ned)
    return np.concatenate([ned_to_enu(p), ned_to_enu(v), [phi, theta, psi]])


# ----------------------------------------------------------------------------- modes


def arducopter_mode_number(name: str) -> int:
    """ArduCopter custom_mode for a mode name ("GUIDED" -> 4)."""
    try:
        return _ARDUCOPTER_NUMBERS[name]
    except KeyError:
        raise ValueError(f"unknown ArduCopter mode {name!r}") from None


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode as it appears in HEARTBEAT: main mode in bits 16-23, sub mode 24-31."""
    return ((main & 0xFF) << 16) | ((sub & 0xFF) << 24)


def px4_decode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 HEARTBEAT custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_name(autopilot: str, custom_mode: int) -> str:
    """A mode name valid as a wire name (``wire.NAME_RE``) for ``custom_mode`` of a profile."""
    if autopilot == "px4":
        main, sub = px4_decode(custom_mode)
        name = PX4_MAIN_MODES.get(main, f"MAIN_{main}")
        if main == 4:
            name = f"AUTO_{PX4_AUTO_SUB_MODES.get(sub, str(sub))}"
        return name
    return ARDUCOPTER_MODES.get(int(custom_mode), f"MODE_{int(custom_mode) & 0xFFFFFFFF}")
