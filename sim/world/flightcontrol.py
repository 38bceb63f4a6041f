"""Cascaded multirotor flight control in plain Python floats: the emulated autopilot's inner loops.

position (P) -> velocity (PI + feed-forward) -> acceleration -> thrust vector and attitude
-> body rates (P on the SO(3) attitude error) -> angular acceleration (P) -> torques -> mixer.

This is the part of a real autopilot that sits in front of JSBSim (which only integrates
forces); the structure mirrors ArduCopter/PX4 so the MPC above it sees a familiar plant.
No clocks or I/O here: `update` is given the state and the step length.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.world.quadrotor import ROTOR_XY_SIGN, ROTOR_YAW_SIGN, AirframeParams, wrap_pi


def _clip_xy(x: float, y: float, limit: float) -> tuple[float, float]:
    """A horizontal vector cut to `limit` in magnitude, its direction kept."""
    n = math.hypot(x, y)
    if n > limit:
        k = limit / n
        return x * k, y * k
    return x, y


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
class FlightTarget:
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
    vel_int: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_hold: float | None = None


class Mixer:
    """Collective thrust and body torques -> four rotor thrusts, with saturation priority:
    roll/pitch torque first, then collective, yaw only with the headroom left."""

    def __init__(self, params: AirframeParams) -> None:
        self.params = params
        a = params.arm_xy
        x = ROTOR_XY_SIGN[:, 0] * a
        y = ROTOR_XY_SIGN[:, 1] * a
        self.alloc = np.vstack([np.ones(4), y, -x, params.yaw_coeff_m * ROTOR_YAW_SIGN])
        self.alloc_inv = np.linalg.inv(self.alloc)
        # columns of the inverse as floats: `mix_scalar` runs at the control rate per vehicle
        self._roll = tuple(self.alloc_inv[:, 1].tolist())
        self._pitch = tuple(self.alloc_inv[:, 2].tolist())
        self._yaw = tuple(self.alloc_inv[:, 3].tolist())

    def mix(self, collective_n: float, torque_flu: np.ndarray) -> tuple[np.ndarray, bool]:
        """Rotor thrusts (4,) N within [rotor_min_n, rotor_max_n] and whether any limit bit."""
        tx, ty, tz = np.asarray(torque_flu, dtype=float).tolist()
        t, sat = self.mix_scalar(float(collective_n), tx, ty, tz)
        return np.array(t), sat

    def mix_scalar(self, collective_n: float, tx: float, ty: float,
                   tz: float) -> tuple[list[float], bool]:
        """`mix` on plain floats (no numpy: four rotors are cheaper in scalar Python)."""
        lo, hi = self.params.rotor_min_n, self.params.rotor_max_n
        t_rp = [r * tx + p * ty for r, p in zip(self._roll, self._pitch, strict=True)]
        t_yaw = [y * tz for y in self._yaw]
        sat = False
        rp_min, rp_max = min(t_rp), max(t_rp)
        span = rp_max - rp_min
        if span > hi - lo:
            k = (hi - lo) / span
            t_rp = [v * k for v in t_rp]
            rp_min, rp_max = min(t_rp), max(t_rp)
            sat = True
        col = collective_n / 4.0
        col_lo, col_hi = lo - rp_min, hi - rp_max
        if col < col_lo or col > col_hi:
            col = min(max(col, col_lo), col_hi)
            sat = True
        t = [col + v for v in t_rp]
        scale = 1.0
        for ti, yi in zip(t, t_yaw, strict=True):
            if yi > 1e-12:
                scale = min(scale, (hi - ti) / yi)
            elif yi < -1e-12:
                scale = min(scale, (lo - ti) / yi)
        scale = max(0.0, scale)
        if scale < 1.0:
            sat = True
        return [min(max(ti + scale * yi, lo), hi) for ti, yi in zip(t, t_yaw, strict=True)], sat


def _vec3(v: object) -> tuple[float, float, float]:
    a, b, c = np.asarray(v, dtype=float).tolist()
    return a, b, c


class FlightController:
    """The cascade above; call `update` at a fixed rate (100-400 Hz).

    The loops are written on Python floats rather than 3-vectors: at 200 Hz for several
    vehicles, numpy's per-call overhead on (3,) arrays costs more than the arithmetic.
    """

    def __init__(self, params: AirframeParams | None = None, gains: ControlGains | None = None,
                 gravity: float = 9.81) -> None:
        self.params = params or AirframeParams()
        self.gains = gains or ControlGains()
        self.gravity = float(gravity)
        self.mixer = Mixer(self.params)
        g, p = self.gains, self.params
        self._J = tuple(float(v) for v in p.inertia_kg_m2)
        self._kp_pos, self._kp_vel = tuple(g.kp_pos), tuple(g.kp_vel)
        self._ki_vel, self._kp_att = tuple(g.ki_vel), tuple(g.kp_att)
        self._max_rate, self._kp_rate = tuple(g.max_rate), tuple(g.kp_rate)
        self._drag_per_mass = p.drag_n_per_mps / p.mass_kg
        self._tan_tilt = math.tan(g.max_tilt_rad)
        self._s = _LoopState()

    def reset(self) -> None:
        """Forget integrators and the held heading (on the ground, or after a teleport)."""
        self._s = _LoopState()

    def acceleration_command(self, x: np.ndarray, sp: FlightTarget, dt: float,
                             integrate: bool = True) -> np.ndarray:
        """Outer loops: desired ENU acceleration (3,) m/s^2 from the 9-state `x`."""
        xs = np.asarray(x, dtype=float).tolist()
        return np.array(self._accel(xs, sp, dt, integrate))

    def _accel(self, x: list[float], sp: FlightTarget, dt: float,
               integrate: bool) -> tuple[float, float, float]:
        g = self.gains
        if sp.vel_enu is None:
            cx = cy = cz = 0.0
        else:
            cx, cy, cz = _vec3(sp.vel_enu)
        if sp.pos_enu is not None:
            px, py, pz = _vec3(sp.pos_enu)
            kx, ky, kz = self._kp_pos
            cx += kx * (px - x[0])
            cy += ky * (py - x[1])
            cz += kz * (pz - x[2])
        cx, cy = _clip_xy(cx, cy, g.max_vel_xy)
        cz = min(max(cz, -g.max_vel_down), g.max_vel_up)
        if sp.pos_enu is None and sp.vel_enu is None:
            ax = ay = az = 0.0
        else:
            ex, ey, ez = cx - x[3], cy - x[4], cz - x[5]
            kx, ky, kz = self._kp_vel
            ix, iy, iz = self._s.vel_int
            ax, ay, az = kx * ex + ix, ky * ey + iy, kz * ez + iz
            if integrate:
                # Integrate only near steady state, so manoeuvres do not wind it up.
                lim, il = g.int_input_limit, g.int_limit
                kx, ky, kz = self._ki_vel
                ix += kx * (ex if abs(ex) < lim else 0.0) * dt
                iy += ky * (ey if abs(ey) < lim else 0.0) * dt
                iz += kz * (ez if abs(ez) < lim else 0.0) * dt
                self._s.vel_int = (min(max(ix, -il), il), min(max(iy, -il), il),
                                   min(max(iz, -il), il))
            d = self._drag_per_mass
            ax += d * cx
            ay += d * cy
            az += d * cz
        if sp.acc_enu is not None:
            fx, fy, fz = _vec3(sp.acc_enu)
            ax, ay, az = ax + fx, ay + fy, az + fz
        ax, ay = _clip_xy(ax, ay, g.max_acc_xy)
        az = min(max(az, -g.max_acc_z), g.max_acc_z)
        return ax, ay, az

    def update(self, x: np.ndarray, rates_flu: np.ndarray, sp: FlightTarget, dt: float,
               integrate: bool = True) -> ControlOutput:
        """One control step. x: ENU 9-state, rates_flu (3,) rad/s, dt s."""
        xs = np.asarray(x, dtype=float).tolist()
        m, grav = self.params.mass_kg, self.gravity
        a = self._accel(xs, sp, dt, integrate)
        f0, f1, f2 = m * a[0], m * a[1], m * (a[2] + grav)
        f2 = max(f2, 0.1 * m * grav)
        fxy = math.hypot(f0, f1)
        fxy_max = f2 * self._tan_tilt
        if fxy > fxy_max:
            k = fxy_max / fxy
            f0 *= k
            f1 *= k
        s = self._s
        if sp.yaw_rad is not None:
            yaw_d = float(sp.yaw_rad)
            s.yaw_hold = None
        else:
            if s.yaw_hold is None:
                s.yaw_hold = xs[8]
            s.yaw_hold = wrap_pi(s.yaw_hold + sp.yaw_rate_rad_s * dt)
            yaw_d = s.yaw_hold
        # desired body axes: z along the thrust, x towards the heading
        nf = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        z0, z1, z2 = f0 / nf, f1 / nf, f2 / nf
        cy, sy = math.cos(yaw_d), math.sin(yaw_d)
        y0, y1, y2 = -z2 * sy, z2 * cy, z0 * sy - z1 * cy  # z x (cos, sin, 0)
        ny = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
        y0, y1, y2 = y0 / ny, y1 / ny, y2 / ny
        x0, x1, x2 = y1 * z2 - y2 * z1, y2 * z0 - y0 * z2, y0 * z1 - y1 * z0
        # current body axes: the columns of euler_enu_to_rot
        phi, theta, psi = xs[6], xs[7], xs[8]
        cf, sf = math.cos(phi), math.sin(phi)
        ct, st = math.cos(theta), math.sin(theta)
        cp, sp_ = math.cos(psi), math.sin(psi)
        r00, r10, r20 = cp * ct, sp_ * ct, -st
        r01, r11, r21 = cp * st * sf - sp_ * cf, sp_ * st * sf + cp * cf, ct * sf
        r02, r12, r22 = cp * st * cf + sp_ * sf, sp_ * st * cf - cp * sf, ct * cf
        collective = f0 * r02 + f1 * r12 + f2 * r22
        # SO(3) error 0.5 vee(Rd^T R - R^T Rd), body axes
        e0 = 0.5 * ((z0 * r01 + z1 * r11 + z2 * r21) - (y0 * r02 + y1 * r12 + y2 * r22))
        e1 = 0.5 * ((x0 * r02 + x1 * r12 + x2 * r22) - (z0 * r00 + z1 * r10 + z2 * r20))
        e2 = 0.5 * ((y0 * r00 + y1 * r10 + y2 * r20) - (x0 * r01 + x1 * r11 + x2 * r21))
        ka0, ka1, ka2 = self._kp_att
        mr0, mr1, mr2 = self._max_rate
        wc0 = min(max(-ka0 * e0, -mr0), mr0)
        wc1 = min(max(-ka1 * e1, -mr1), mr1)
        wc2 = min(max(-ka2 * e2 + sp.yaw_rate_rad_s * r22, -mr2), mr2)
        w0, w1, w2 = _vec3(rates_flu)
        kr0, kr1, kr2 = self._kp_rate
        j0, j1, j2 = self._J
        h0, h1, h2 = j0 * w0, j1 * w1, j2 * w2  # angular momentum; torque adds w x Jw
        tq0 = j0 * (kr0 * (wc0 - w0)) + (w1 * h2 - w2 * h1)
        tq1 = j1 * (kr1 * (wc1 - w1)) + (w2 * h0 - w0 * h2)
        tq2 = j2 * (kr2 * (wc2 - w2)) + (w0 * h1 - w1 * h0)
        thrusts, sat = self.mixer.mix_scalar(collective, tq0, tq1, tq2)
        return ControlOutput(np.array(thrusts), collective, np.array(a),
                             np.array([wc0, wc1, wc2]), sat)


__all__ = ["ControlGains", "ControlOutput", "FlightController", "FlightTarget", "Mixer"]
