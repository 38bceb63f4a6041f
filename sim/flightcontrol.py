"""Cascaded multirotor flight control in pure numpy: the emulated autopilot's inner loops.

position (P) -> velocity (PI + feed-forward) -> acceleration -> thrust vector and attitude
-> body rates (P on the SO(3) attitude error) -> angular acceleration (P) -> torques -> mixer.

This is the part of a real autopilot that sits in front of JSBSim (which only integrates
forces); the structure mirrors ArduCopter/PX4 so the MPC above it sees a familiar plant.
No clocks or I/O here: `update` is given the state and the step length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.quadrotor import ROTOR_XY_SIGN, ROTOR_YAW_SIGN, QuadParams, euler_enu_to_rot, wrap_pi


@dataclass(frozen=True)
class ControlGains:
    """Loop gains and limits (SI units, per axis x/y/z where a triple)."""

    kp_pos: tuple[float, float, float] = (1.3, 1.3, 1.3)  # (m/s)/m
    kp_vel: tuple[float, float, float] = (3.5, 3.5, 4.0)  # (m/s^2)/(m/s)
    ki_vel: tuple[float, float, float] = (1.5, 1.5, 2.0)  # (m/s^2)/m
    int_limit: float = 2.0  # m/s^2, integrator clamp
    int_input_limit: float = 0.3  # m/s, velocity error seen by the integrator
    max_vel_xy: float = 5.0
    max_vel_up: float = 3.0
    max_vel_down: float = 2.0
    max_acc_xy: float = 5.0
    max_acc_z: float = 4.0
    max_tilt_rad: float = 0.6
    kp_att: tuple[float, float, float] = (6.0, 6.0, 3.0)  # (rad/s)/rad
    max_rate: tuple[float, float, float] = (3.5, 3.5, 1.5)  # rad/s
    kp_rate: tuple[float, float, float] = (22.0, 22.0, 10.0)  # (rad/s^2)/(rad/s)

    def __post_init__(self) -> None:
        for name in ("kp_pos", "kp_vel", "ki_vel", "kp_att", "max_rate", "kp_rate"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(g) and g >= 0.0 for g in v):
                raise ValueError(f"ControlGains.{name}={v} must be three finite values >= 0")
        if not (0.05 <= self.max_tilt_rad <= 1.2):
            raise ValueError(f"ControlGains.max_tilt_rad={self.max_tilt_rad} outside [0.05, 1.2]")


@dataclass
class Setpoint:
    """What the vehicle should do, ENU. Any of position / velocity / acceleration may be None
    (not controlled); yaw None keeps the current heading, yaw_rate adds a feed-forward."""

    pos_enu: np.ndarray | None = None
    vel_enu: np.ndarray | None = None
    acc_enu: np.ndarray | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float = 0.0


@dataclass
class ControlOutput:
    """One step's result: rotor thrusts (4,) N and what the loops asked for (diagnostics)."""

    thrusts_n: np.ndarray
    collective_n: float
    acc_cmd_enu: np.ndarray
    rate_cmd_flu: np.ndarray
    saturated: bool


@dataclass
class _LoopState:
    vel_int: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw_hold: float | None = None


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product (np.cross is slow for single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2],
                     a[0] * b[1] - a[1] * b[0]])


def _vee_err(rd: np.ndarray, r: np.ndarray) -> np.ndarray:
    """SO(3) attitude error 0.5 vee(Rd^T R - R^T Rd) (3,), body axes."""
    m = rd.T @ r
    m = m - m.T
    return 0.5 * np.array([m[2, 1], m[0, 2], m[1, 0]])


class Mixer:
    """Collective thrust and body torques -> four rotor thrusts, with saturation priority:
    roll/pitch torque first, then collective, yaw only with the headroom left."""

    def __init__(self, params: QuadParams) -> None:
        self.params = params
        a = params.arm_xy
        x = ROTOR_XY_SIGN[:, 0] * a
        y = ROTOR_XY_SIGN[:, 1] * a
        self.alloc = np.vstack([np.ones(4), y, -x, params.yaw_coeff_m * ROTOR_YAW_SIGN])
        self.alloc_inv = np.linalg.inv(self.alloc)

    def mix(self, collective_n: float, torque_flu: np.ndarray) -> tuple[np.ndarray, bool]:
        """Rotor thrusts (4,) N within [rotor_min_n, rotor_max_n] and whether any limit bit."""
        lo, hi = self.params.rotor_min_n, self.params.rotor_max_n
        ai = self.alloc_inv
        t_rp = ai[:, 1] * torque_flu[0] + ai[:, 2] * torque_flu[1]
        t_yaw = ai[:, 3] * torque_flu[2]
        sat = False
        span = float(t_rp.max() - t_rp.min())
        if span > hi - lo:
            t_rp = t_rp * ((hi - lo) / span)
            sat = True
        col = collective_n / 4.0
        col_lo, col_hi = lo - float(t_rp.min()), hi - float(t_rp.max())
        if col < col_lo or col > col_hi:
            col = min(max(col, col_lo), col_hi)
            sat = True
        t = col + t_rp
        scale = 1.0
        for ti, yi in zip(t, t_yaw, strict=True):
            if yi > 1e-12:
                scale = min(scale, (hi - ti) / yi)
            elif yi < -1e-12:
                scale = min(scale, (lo - ti) / yi)
        scale = max(0.0, scale)
        if scale < 1.0:
            sat = True
        return np.clip(t + scale * t_yaw, lo, hi), sat


class FlightController:
    """The cascade above; call `update` at a fixed rate (100-400 Hz)."""

    def __init__(self, params: QuadParams | None = None, gains: ControlGains | None = None,
                 gravity: float = 9.81) -> None:
        self.params = params or QuadParams()
        self.gains = gains or ControlGains()
        self.gravity = float(gravity)
        self.mixer = Mixer(self.params)
        self._J = np.array(self.params.inertia_kg_m2)
        g = self.gains  # as arrays once: update runs 200 times a second per vehicle
        self._kp_pos, self._kp_vel = np.array(g.kp_pos), np.array(g.kp_vel)
        self._ki_vel, self._kp_att = np.array(g.ki_vel), np.array(g.kp_att)
        self._max_rate, self._kp_rate = np.array(g.max_rate), np.array(g.kp_rate)
        self._s = _LoopState()

    def reset(self) -> None:
        """Forget integrators and the held heading (on the ground, or after a teleport)."""
        self._s = _LoopState()

    def acceleration_command(self, x: np.ndarray, sp: Setpoint, dt: float,
                             integrate: bool = True) -> np.ndarray:
        """Outer loops: desired ENU acceleration (3,) m/s^2 from the 9-state `x`."""
        g = self.gains
        p, v = x[0:3], x[3:6]
        kp_pos = self._kp_pos
        v_cmd = np.zeros(3) if sp.vel_enu is None else np.array(sp.vel_enu, dtype=float)
        if sp.pos_enu is not None:
            v_cmd = v_cmd + kp_pos * (np.asarray(sp.pos_enu, dtype=float) - p)
        vxy = math.hypot(v_cmd[0], v_cmd[1])
        if vxy > g.max_vel_xy:
            v_cmd[0:2] *= g.max_vel_xy / vxy
        v_cmd[2] = min(max(v_cmd[2], -g.max_vel_down), g.max_vel_up)
        if sp.pos_enu is None and sp.vel_enu is None:
            a = np.zeros(3)
        else:
            ev = v_cmd - v
            a = self._kp_vel * ev + self._s.vel_int
            if integrate:
                # Integrate only near steady state, so manoeuvres do not wind it up.
                ev_i = np.where(np.abs(ev) < g.int_input_limit, ev, 0.0)
                self._s.vel_int = np.minimum(np.maximum(
                    self._s.vel_int + self._ki_vel * ev_i * dt, -g.int_limit), g.int_limit)
            a += (self.params.drag_n_per_mps / self.params.mass_kg) * v_cmd
        if sp.acc_enu is not None:
            a = a + np.asarray(sp.acc_enu, dtype=float)
        axy = math.hypot(a[0], a[1])
        if axy > g.max_acc_xy:
            a[0:2] *= g.max_acc_xy / axy
        a[2] = min(max(a[2], -g.max_acc_z), g.max_acc_z)
        return a

    def update(self, x: np.ndarray, rates_flu: np.ndarray, sp: Setpoint, dt: float,
               integrate: bool = True) -> ControlOutput:
        """One control step. x: ENU 9-state, rates_flu (3,) rad/s, dt s."""
        g = self.gains
        m = self.params.mass_kg
        a = self.acceleration_command(x, sp, dt, integrate)
        f = m * np.array([a[0], a[1], a[2] + self.gravity])
        f[2] = max(f[2], 0.1 * m * self.gravity)
        fxy = math.hypot(f[0], f[1])
        fxy_max = f[2] * math.tan(g.max_tilt_rad)
        if fxy > fxy_max:
            f[0:2] *= fxy_max / fxy
        if sp.yaw_rad is not None:
            yaw_d = float(sp.yaw_rad)
            self._s.yaw_hold = None
        else:
            if self._s.yaw_hold is None:
                self._s.yaw_hold = float(x[8])
            self._s.yaw_hold = wrap_pi(self._s.yaw_hold + sp.yaw_rate_rad_s * dt)
            yaw_d = self._s.yaw_hold
        zd = f / np.linalg.norm(f)
        xc = np.array([math.cos(yaw_d), math.sin(yaw_d), 0.0])
        yd = _cross(zd, xc)
        yd /= np.linalg.norm(yd)
        xd = _cross(yd, zd)
        rd = np.array([xd, yd, zd]).T
        r = euler_enu_to_rot(float(x[6]), float(x[7]), float(x[8]))
        collective = float(f @ r[:, 2])
        e_r = _vee_err(rd, r)
        w_cmd = -self._kp_att * e_r
        w_cmd[2] += sp.yaw_rate_rad_s * r[2, 2]
        w_cmd = np.minimum(np.maximum(w_cmd, -self._max_rate), self._max_rate)
        w = np.asarray(rates_flu, dtype=float)
        alpha = self._kp_rate * (w_cmd - w)
        torque = self._J * alpha + _cross(w, self._J * w)
        thrusts, sat = self.mixer.mix(collective, torque)
        return ControlOutput(thrusts, collective, a, w_cmd, sat)


__all__ = ["ControlGains", "ControlOutput", "FlightController", "Mixer", "Setpoint"]
