"""ENU inside the project, NED on the wire: the conversions at the MAVLink edge. Pure.

- world: ENU (x east, y north, z up) <-> local NED (x north, y east, z down):
  ``x_ned = y_enu``, ``y_ned = x_enu``, ``z_ned = -z_enu`` (the same map both ways);
- yaw: ``yaw_ned = pi/2 - yaw_enu`` (heading clockwise from north vs. angle counter-clockwise
  from east), wrapped to [-pi, pi); a yaw rate changes sign;
- attitude: MAVLink ATTITUDE is ZYX Euler angles of the FRD body in NED; the project's
  ``[phi, theta, psi]`` (agents/models.py, R = Rz(psi) Ry(theta) Rx(phi)) are ZYX Euler angles of
  a FLU body (x forward, y left, z up) in ENU. Both describe the same physical attitude when
  ``phi = roll``, ``theta = -pitch``, ``psi = pi/2 - yaw``: a positive roll lowers the right side
  in both, a positive project theta is nose *down* (it tilts thrust towards +x body), a positive
  NED pitch is nose up. :func:`rotation_enu_flu` and :func:`rotation_ned_frd` let tests check the
  identity ``R_enu_flu = T R_ned_frd B`` with T the ENU<-NED and B the FRD<-FLU axis maps.

Angles coming in are wrapped (a peer may send any finite value); roll and pitch going out
are sent as they are (a vehicle's own, within (-pi/2, pi/2)).
"""

from __future__ import annotations

import math

import numpy as np

from agents.layout import QATT, QPOS, QVEL

__all__ = [
    "NonFiniteError",
    "attitude_enu_to_ned",
    "attitude_ned_to_enu",
    "enu_to_ned",
    "ned_to_enu",
    "rotation_enu_flu",
    "rotation_ned_frd",
    "state_to_ned",
    "telemetry_state",
    "wrap_pi",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
    "yaw_rate_ned_to_enu",
]


class NonFiniteError(ValueError):
    """A value that is NaN/Inf, or too large for a float32 field; never sent."""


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


def yaw_rate_ned_to_enu(rate_ned: float) -> float:
    """NED yaw rate (rad/s, clockwise seen from above) -> ENU (counter-clockwise)."""
    return -float(rate_ned)


def attitude_ned_to_enu(roll: float, pitch: float, yaw: float) -> tuple[float, float, float]:
    """MAVLink ATTITUDE (rad, FRD body in NED) -> project (phi, theta, psi) (FLU body in ENU),
    each wrapped."""
    for name, a in (("roll", roll), ("pitch", pitch), ("yaw", yaw)):
        if not math.isfinite(a):
            raise NonFiniteError(f"attitude {name} {a!r} is not finite")
    return wrap_pi(float(roll)), wrap_pi(-float(pitch)), yaw_ned_to_enu(yaw)


def attitude_enu_to_ned(phi: float, theta: float, psi: float) -> tuple[float, float, float]:
    """Project (phi, theta, psi) -> MAVLink (roll, pitch, yaw): the inverse of the above;
    roll and pitch as they are, yaw wrapped."""
    return float(phi), -float(theta), yaw_enu_to_ned(psi)


def state_to_ned(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, tuple[float, float, float]]:
    """A vehicle's (9,) ENU state [p, v, phi, theta, psi] -> LOCAL_POSITION_NED position (3,)
    m and velocity (3,) m/s, and ATTITUDE (roll, pitch, yaw) rad."""
    return enu_to_ned(x[QPOS]), enu_to_ned(x[QVEL]), attitude_enu_to_ned(*x[QATT])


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
