"""Safe plans for when an OCP solve fails (the shifted previous plan, then brake and hover),
and what a vehicle flies when its controller stops: its last plan, flown out, then the brake.
"""

from __future__ import annotations

import numpy as np

from agents import models
from agents.config import FollowerCfg


def brake_input(x: np.ndarray, qp: models.QuadParams, fc: FollowerCfg,
                gain: float = 1.0, gain_z: float = 2.0) -> np.ndarray:
    """Input that brakes a quadrotor towards hover where it is: (4,) within the input bounds.

    Desired acceleration a = -gain * v horizontally and -gain_z * v_z vertically (a descent is
    stopped quickly: below the funnel lies the boat), mapped through the yaw to attitude
    references and a tilt-compensated thrust; the yaw rate is zeroed.
    """
    v = x[models.QVEL]
    a = -np.array([gain, gain, gain_z]) * v
    psi = x[8]
    c, s = np.cos(psi), np.sin(psi)
    ax_b = c * a[0] + s * a[1]
    ay_b = -s * a[0] + c * a[1]
    theta = np.clip(np.arctan2(ax_b, qp.g), -fc.tilt_max, fc.tilt_max)
    phi = np.clip(np.arctan2(-ay_b, qp.g), -fc.tilt_max, fc.tilt_max)
    thrust = (qp.g + a[2]) / max(np.cos(phi) * np.cos(theta), 0.5)
    thrust = np.clip(thrust, fc.thrust_min_g * qp.g, fc.thrust_max_g * qp.g)
    return np.array([thrust, phi, theta, 0.0])


def flyout_input(x: np.ndarray, plan: np.ndarray, inputs: np.ndarray, k: int,
                 qp: models.QuadParams, fc: FollowerCfg, kp: float = 4.0,
                 kd: float = 4.0) -> np.ndarray:
    """Input that flies step k of a plan (states (N+1, 9), inputs (N, 4)) from state x, or
    brakes once the plan is used up (k >= N): the plan's own input, its attitude and thrust
    references moved by the acceleration kp e_p + kd e_v that pulls the vehicle back onto
    the plan's state (a PD law, so the vehicle stays within the plan's tube under the
    disturbances instead of drifting away from it open loop).

    A vehicle holds the last plan its controller sent and flies it out when no new one comes
    (a stopped or late controller): its neighbours, who avoid that plan, are not surprised.
    """
    if k < 0 or k >= inputs.shape[0]:
        return brake_input(x, qp, fc)
    a = kp * (plan[k, models.QPOS] - x[models.QPOS]) + kd * (plan[k, models.QVEL]
                                                             - x[models.QVEL])
    c, s = np.cos(x[8]), np.sin(x[8])
    u = np.array(inputs[k], float)
    u[0] += a[2]
    u[1] -= (-s * a[0] + c * a[1]) / qp.g
    u[2] += (c * a[0] + s * a[1]) / qp.g
    u[1:3] = np.clip(u[1:3], -fc.tilt_max, fc.tilt_max)
    u[0] = np.clip(u[0], fc.thrust_min_g * qp.g, fc.thrust_max_g * qp.g)
    return u


def brake_plan(x: np.ndarray, N: int, dt: float, qp: models.QuadParams,
               fc: FollowerCfg) -> tuple[np.ndarray, np.ndarray]:
    """Roll the braking law out over the horizon: states (N+1, 9), inputs (N, 4)."""
    states = np.zeros((N + 1, models.Q_NX))
    inputs = np.zeros((N, models.Q_NU))
    states[0] = x
    for k in range(N):
        inputs[k] = brake_input(states[k], qp, fc)
        states[k + 1] = models.rk4_np(models.quad_rhs_np, states[k], inputs[k], dt, qp)
    return states, inputs


def rollout(x: np.ndarray, inputs: np.ndarray, dt: float,
            qp: models.QuadParams) -> np.ndarray:
    """States (N+1, 9) of the model flown from x with `inputs` (N, 4): a plan that the
    vehicle can actually fly, whatever produced the inputs."""
    states = np.zeros((inputs.shape[0] + 1, models.Q_NX))
    states[0] = x
    for k, u in enumerate(inputs):
        states[k + 1] = models.rk4_np(models.quad_rhs_np, states[k], u, dt, qp)
    return states


def shifted_plan(states: np.ndarray, inputs: np.ndarray,
                 age: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The previous plan moved `age` steps ahead, last point held; None when used up."""
    N = inputs.shape[0]
    if age >= N:
        return None
    st = np.vstack([states[age:], np.repeat(states[-1:], age, 0)])
    ui = np.vstack([inputs[age:], np.repeat(inputs[-1:], age, 0)])
    return st, ui
