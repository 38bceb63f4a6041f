"""Agent dynamics: the 9-state quadrotor follower and the 3-DoF Fossen boat leader.

Each model exists twice, from one definition of its continuous dynamics: as CasADi
functions (RK4 over a step, for the OCP) and as numpy functions (for the plant and tests).
Frames are ENU, z up. State layouts are named slices (agents/layout.py), never bare
indices.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

# the state layouts (names re-exported here: models.QPOS is layout.QPOS)
from agents.layout import (  # noqa: F401
    B_NU,
    B_NX,
    B_PSI,
    B_SURGE,
    B_SWAY,
    B_TAU_N,
    B_TAU_X,
    B_YAWRATE,
    BETA,
    BNU,
    BPOS,
    Q_NU,
    Q_NX,
    Q_PHI,
    Q_PSI,
    Q_THETA,
    Q_VX,
    Q_VY,
    Q_VZ,
    QATT,
    QPOS,
    QVEL,
    U_PHI,
    U_THETA,
    U_THRUST,
    U_YAWRATE,
)

__all__ = [
    "BoatParams", "QuadParams", "boat_casadi", "boat_rhs_np", "boat_world_velocity", "hover_input",
    "quad_casadi", "quad_rhs_casadi", "quad_rhs_np", "rk4_np",
]


@dataclass(frozen=True)
class QuadParams:
    """Mass-normalised quadrotor with first-order attitude response (REFERENCE §2)."""

    g: float = 9.81
    tau_phi: float = 0.2
    tau_theta: float = 0.2
    k_phi: float = 1.0
    k_theta: float = 1.0
    drag: tuple[float, float, float] = (0.01, 0.01, 0.0)


@dataclass(frozen=True)
class BoatParams:
    """Fossen 3-DoF surface vessel, 2 m Otter-class numbers (REFERENCE §3)."""

    m11: float = 85.5
    m22: float = 162.5
    m33: float = 41.4
    d11: float = 77.6
    d22: float = 162.5
    d33: float = 41.4


def _quad_rhs(x, u, p: QuadParams, lib):
    """Continuous quadrotor dynamics, written once for casadi and numpy (`lib`)."""
    phi, theta, psi = x[Q_PHI], x[Q_THETA], x[Q_PSI]
    T = u[U_THRUST]
    cphi, sphi = lib.cos(phi), lib.sin(phi)
    cth, sth = lib.cos(theta), lib.sin(theta)
    cpsi, spsi = lib.cos(psi), lib.sin(psi)
    # R(phi, theta, psi) e3 for a ZYX (yaw-pitch-roll) rotation.
    ax = T * (cphi * sth * cpsi + sphi * spsi) - p.drag[0] * x[Q_VX]
    ay = T * (cphi * sth * spsi - sphi * cpsi) - p.drag[1] * x[Q_VY]
    az = T * (cphi * cth) - p.g - p.drag[2] * x[Q_VZ]
    dphi = (p.k_phi * u[U_PHI] - phi) / p.tau_phi
    dth = (p.k_theta * u[U_THETA] - theta) / p.tau_theta
    dpsi = u[U_YAWRATE]
    return [x[Q_VX], x[Q_VY], x[Q_VZ], ax, ay, az, dphi, dth, dpsi]


def _boat_rhs(x, u, p: BoatParams, lib):
    """Continuous boat dynamics: eta_dot = R(psi) nu, M nu_dot + C(nu) nu + D nu = tau."""
    psi, su, sv, r = x[B_PSI], x[B_SURGE], x[B_SWAY], x[B_YAWRATE]
    c, s = lib.cos(psi), lib.sin(psi)
    tau_x, tau_n = u[B_TAU_X], u[B_TAU_N]
    # C(nu) nu with C = [[0,0,-m22 v],[0,0,m11 u],[m22 v,-m11 u,0]].
    du = (tau_x + p.m22 * sv * r - p.d11 * su) / p.m11
    dv = (-p.m11 * su * r - p.d22 * sv) / p.m22
    dr = (-(p.m22 * sv * su - p.m11 * su * sv) + tau_n - p.d33 * r) / p.m33
    return [c * su - s * sv, s * su + c * sv, r, du, dv, dr]


def boat_trim_input(x: np.ndarray, p: BoatParams) -> np.ndarray:
    """The input [tau_X, tau_N] that holds the boat's surge and yaw rate where they are
    (du = dr = 0 in :func:`_boat_rhs`): what it was applying while it cruised so."""
    su, sv, r = x[B_SURGE], x[B_SWAY], x[B_YAWRATE]
    return np.array([p.d11 * su - p.m22 * sv * r,
                     p.d33 * r + (p.m22 - p.m11) * sv * su])


class _NumpyLib:
    cos = staticmethod(np.cos)
    sin = staticmethod(np.sin)


def _rk4(f, x, u, h):
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def quad_rhs_np(x: np.ndarray, u: np.ndarray, p: QuadParams) -> np.ndarray:
    """Quadrotor state derivative. x: (9,), u: (4,)."""
    return np.array(_quad_rhs(x, u, p, _NumpyLib), dtype=float)


def boat_rhs_np(x: np.ndarray, u: np.ndarray, p: BoatParams) -> np.ndarray:
    """Boat state derivative. x: (6,), u: (2,) = [tau_X N, tau_N N m]."""
    return np.array(_boat_rhs(x, u, p, _NumpyLib), dtype=float)


def rk4_np(rhs, x: np.ndarray, u: np.ndarray, h: float, p) -> np.ndarray:
    """One RK4 step of length h (s) of a numpy right-hand side."""
    return _rk4(lambda xx, uu: rhs(xx, uu, p), x, u, h)


def quad_casadi(p: QuadParams, dt: float,
                fractions: tuple[float, ...] = (1.0,)) -> list[ca.Function]:
    """RK4 discretisations of the quadrotor as CasADi functions, one per step fraction.

    `fractions=(0.5, 1.0)` gives the mid-step and full-step maps used for inter-sample
    constraints; each is a single RK4 step of length fraction*dt from the stage start.
    """
    x = ca.SX.sym("x", Q_NX)
    u = ca.SX.sym("u", Q_NU)

    def f(xx, uu):
        return ca.vertcat(*_quad_rhs(xx, uu, p, ca))

    return [ca.Function(f"quad_rk4_{i}", [x, u], [_rk4(f, x, u, fr * dt)])
            for i, fr in enumerate(fractions)]


def quad_rhs_casadi(p: QuadParams) -> ca.Function:
    """Continuous quadrotor dynamics x_dot = f(x, u) as a CasADi function."""
    x = ca.SX.sym("x", Q_NX)
    u = ca.SX.sym("u", Q_NU)
    return ca.Function("quad_rhs", [x, u], [ca.vertcat(*_quad_rhs(x, u, p, ca))])


def boat_casadi(p: BoatParams, dt: float) -> ca.Function:
    """One RK4 step of length dt of the boat as a CasADi function."""
    x = ca.SX.sym("x", B_NX)
    u = ca.SX.sym("u", B_NU)

    def f(xx, uu):
        return ca.vertcat(*_boat_rhs(xx, uu, p, ca))

    return ca.Function("boat_rk4", [x, u], [_rk4(f, x, u, dt)])


def hover_input(p: QuadParams) -> np.ndarray:
    """Trim input that holds a level quadrotor still: thrust g, zero attitude references."""
    return np.array([p.g, 0.0, 0.0, 0.0])


def boat_world_velocity(x: np.ndarray) -> np.ndarray:
    """World-frame (ENU) horizontal velocity of the boat, (..., 2) from states (..., 6)."""
    psi = x[..., B_PSI]
    su, sv = x[..., B_SURGE], x[..., B_SWAY]
    return np.stack([np.cos(psi) * su - np.sin(psi) * sv, np.sin(psi) * su + np.cos(psi) * sv], -1)
