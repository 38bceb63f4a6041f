"""The state and input layouts of the two models, as names (agents/models.py defines the
dynamics over them), and the layout of a measurement group. No dependencies but numpy, so
every part of the project, the MAVLink edge too, can index states by name. Frames are ENU,
z up.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "BETA",
    "BNU",
    "BPOS",
    "B_NU",
    "B_NX",
    "B_PSI",
    "B_SURGE",
    "B_SWAY",
    "B_TAU_N",
    "B_TAU_X",
    "B_UV",
    "B_YAWRATE",
    "QATT",
    "QPOS",
    "QVEL",
    "QVEL_XY",
    "Q_NU",
    "Q_NX",
    "Q_PHI",
    "Q_PSI",
    "Q_THETA",
    "Q_VX",
    "Q_VY",
    "Q_VZ",
    "Q_Z",
    "U_PHI",
    "U_THETA",
    "U_THRUST",
    "U_YAWRATE",
    "Group",
]

# --- quadrotor: x = [p(3), v(3), phi, theta, psi], u = [T, phi_ref, theta_ref, psi_rate_ref]
QPOS = slice(0, 3)
QVEL = slice(3, 6)
QATT = slice(6, 9)
QVEL_XY = slice(3, 5)  # the horizontal velocity
Q_Z = 2  # the height
Q_VX, Q_VY, Q_VZ = 3, 4, 5  # the velocity's components (Q_VZ: the vertical speed)
Q_PHI, Q_THETA, Q_PSI = 6, 7, 8  # roll, pitch, heading (yaw)
Q_NX = 9
Q_NU = 4
U_THRUST, U_PHI, U_THETA, U_YAWRATE = 0, 1, 2, 3

# --- a measurement group: one target's samples of one observer, oldest first:
# (target, z (k, 3) = boat [x, y, psi] or quadrotor position, stamps_s (k,) run time)
Group = tuple[str, np.ndarray, np.ndarray]

# --- boat: x = [x, y, psi, u, v, r] (eta = world pose, nu = body velocities), u = [tau_X, tau_N]
BPOS = slice(0, 2)
BETA = slice(0, 3)
BNU = slice(3, 6)
B_UV = slice(3, 5)  # surge and sway speed
B_PSI = 2
B_SURGE, B_SWAY, B_YAWRATE = 3, 4, 5
B_TAU_X, B_TAU_N = 0, 1  # the inputs: surge force, yaw moment
B_NX = 6
B_NU = 2
