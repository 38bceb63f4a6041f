"""Fallback plans: the braking law, its roll-out, and the shifted previous plan."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents import models
from agents.config import FollowerCfg
from agents.fallback import brake_input, brake_plan, shifted_plan

QP = models.QuadParams()
FC = FollowerCfg()
N, DT = 20, 0.2


def _moving(v, psi=0.0, z=5.0):
    x = np.zeros(models.Q_NX)
    x[2] = z
    x[models.QVEL] = v
    x[8] = psi
    return x


def _within_bounds(u):
    assert np.all(u[..., 0] >= FC.thrust_min_g * QP.g - 1e-12)
    assert np.all(u[..., 0] <= FC.thrust_max_g * QP.g + 1e-12)
    assert np.all(np.abs(u[..., 1:3]) <= FC.tilt_max + 1e-12)
    assert np.all(np.abs(u[..., 3]) <= FC.yaw_rate_max)


@pytest.mark.parametrize("psi", [0.0, 1.2, -2.5])
def test_brake_input_on_hover_is_hover_trim(psi):
    u = brake_input(_moving((0.0, 0.0, 0.0), psi), QP, FC)
    np.testing.assert_array_equal(u, models.hover_input(QP))


def test_brake_input_known_values():
    # +x at 1 m/s, heading 0, gain 1.5: pitch back by atan(1.5 / g), tilt-compensated thrust
    u = brake_input(_moving((1.0, 0.0, 0.0)), QP, FC, gain=1.5)
    th = math.atan2(-1.5, QP.g)
    np.testing.assert_allclose(u, [QP.g / math.cos(th), 0.0, th, 0.0], atol=1e-12)
    # +x at 1 m/s with the nose along +y: the brake is a roll (phi < 0 pushes towards -x)
    u = brake_input(_moving((1.0, 0.0, 0.0), psi=math.pi / 2), QP, FC, gain=1.5)
    np.testing.assert_allclose(u, [QP.g / math.cos(th), th, 0.0, 0.0], atol=1e-12)
    # descending at 1 m/s: thrust g + gain_z (default 2: a descent is stopped quickly)
    u = brake_input(_moving((0.0, 0.0, -1.0)), QP, FC, gain=1.5)
    np.testing.assert_allclose(u, [QP.g + 2.0, 0.0, 0.0, 0.0], atol=1e-12)
    u = brake_input(_moving((0.0, 0.0, -1.0)), QP, FC, gain=1.5, gain_z=0.8)
    np.testing.assert_allclose(u, [QP.g + 0.8, 0.0, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("v", [(2.0, 0.0, 0.0), (-1.2, 1.6, 0.0), (0.0, 0.0, 2.0)])
def test_brake_input_decelerates(v):
    """The commanded (steady-attitude) acceleration opposes the velocity."""
    x = _moving(v, psi=0.4)
    u = brake_input(x, QP, FC)
    xs = x.copy()
    xs[6:8] = u[1:3]  # attitude settled on its reference
    acc = models.quad_rhs_np(xs, u, QP)[3:6]
    assert np.dot(acc, np.asarray(v)) < -0.5 * np.dot(v, v)


def test_brake_input_saturates_within_bounds():
    for v in [(30.0, 0.0, 0.0), (0.0, -30.0, 0.0), (20.0, 20.0, -30.0), (0.0, 0.0, 30.0)]:
        _within_bounds(brake_input(_moving(v, psi=0.3), QP, FC))
    u = brake_input(_moving((30.0, 0.0, 0.0)), QP, FC)
    assert u[2] == pytest.approx(-FC.tilt_max)


@pytest.mark.parametrize("psi", [0.0, 0.7])
def test_brake_plan_brings_a_2mps_follower_to_rest_within_bounds(psi):
    v0 = 2.0 * np.array([math.cos(0.3), math.sin(0.3), 0.0])
    states, inputs = brake_plan(_moving(v0, psi), N, DT, QP, FC)
    assert states.shape == (N + 1, 9) and inputs.shape == (N, 4)
    np.testing.assert_array_equal(states[0], _moving(v0, psi))
    _within_bounds(inputs)
    speed = np.linalg.norm(states[:, models.QVEL], axis=1)
    # strictly decreasing while the follower still moves (> 0.1 m/s) ...
    slow = int(np.argmax(speed < 0.1))
    assert slow > 0
    assert np.all(np.diff(speed[: slow + 1]) < 0)
    # ... then it stays slow and ends almost at rest
    assert speed[slow:].max() < 0.1
    assert speed[-1] < 0.05
    # the plan is the roll-out of the law under the model
    for k in (0, 5, 19):
        np.testing.assert_allclose(inputs[k], brake_input(states[k], QP, FC), atol=1e-12)
        np.testing.assert_allclose(
            states[k + 1], models.rk4_np(models.quad_rhs_np, states[k], inputs[k], DT, QP),
            atol=1e-12)


def test_brake_plan_speed_decreases_monotonically():
    v0 = 2.0 * np.array([math.cos(0.3), math.sin(0.3), 0.0])
    states, _ = brake_plan(_moving(v0), N, DT, QP, FC)
    speed = np.linalg.norm(states[:, models.QVEL], axis=1)
    assert np.all(np.diff(speed) <= 1e-9)


def test_brake_plan_of_a_hover_is_a_hover():
    x = _moving((0.0, 0.0, 0.0), psi=0.5)
    states, inputs = brake_plan(x, N, DT, QP, FC)
    np.testing.assert_allclose(states, np.tile(x, (N + 1, 1)), atol=1e-12)
    np.testing.assert_allclose(inputs, np.tile(models.hover_input(QP), (N, 1)), atol=1e-12)


def _plan():
    states = np.arange((N + 1) * 9, dtype=float).reshape(N + 1, 9)
    inputs = 1000.0 + np.arange(N * 4, dtype=float).reshape(N, 4)
    return states, inputs


def test_shifted_plan_age_zero_is_identity():
    states, inputs = _plan()
    st, ui = shifted_plan(states, inputs, 0)
    np.testing.assert_array_equal(st, states)
    np.testing.assert_array_equal(ui, inputs)


def test_shifted_plan_age_three_moves_rows_and_holds_the_last():
    states, inputs = _plan()
    st, ui = shifted_plan(states, inputs, 3)
    assert st.shape == states.shape and ui.shape == inputs.shape
    np.testing.assert_array_equal(st[: N + 1 - 3], states[3:])
    np.testing.assert_array_equal(st[N + 1 - 3:], np.tile(states[-1], (3, 1)))
    np.testing.assert_array_equal(ui[: N - 3], inputs[3:])
    np.testing.assert_array_equal(ui[N - 3:], np.tile(inputs[-1], (3, 1)))
    assert st[0, 0] == states[3, 0] and ui[0, 0] == inputs[3, 0]


def test_shifted_plan_last_usable_age_and_used_up():
    states, inputs = _plan()
    st, ui = shifted_plan(states, inputs, N - 1)
    np.testing.assert_array_equal(st[0], states[N - 1])
    np.testing.assert_array_equal(st[1:], np.tile(states[-1], (N, 1)))
    np.testing.assert_array_equal(ui, np.tile(inputs[-1], (N, 1)))
    for age in (N, N + 1, 100):
        assert shifted_plan(states, inputs, age) is None


def test_shifted_plan_does_not_modify_its_input():
    states, inputs = _plan()
    s0, u0 = states.copy(), inputs.copy()
    st, _ = shifted_plan(states, inputs, 2)
    st[:] = -1.0
    np.testing.assert_array_equal(states, s0)
    np.testing.assert_array_equal(inputs, u0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_plan_flown_out_stays_in_the_tube_its_neighbours_allow_it(seed):
    """A stopped controller's vehicle tracks its last plan (flyout_input) under the
    disturbance bound, a constant push in a random direction (the worst case): at every
    step it is within the separation budget's spread for a plan of that age, which is what
    its neighbours avoid; flown open loop, the same inputs leave it."""
    from agents.config import load_config
    from agents.fallback import flyout_input, rollout
    from agents.separation import budget

    cfg = load_config()
    qp, fc, dt, N = models.QuadParams(), cfg.follower, cfg.scenario.dt, cfg.scenario.horizon
    rng = np.random.default_rng(seed)
    x0 = np.zeros(models.Q_NX)
    x0[models.QPOS], x0[models.QVEL] = [0.0, 0.0, 6.0], rng.uniform(-1.0, 1.0, 3)
    u = np.tile([qp.g, 0.0, 0.0, 0.0], (N, 1)) + rng.uniform(-1, 1, (N, 4)) * [0.5, 0.1, 0.1, 0]
    plan = rollout(x0, u, dt, qp)
    push = cfg.disturbance.quad_bound * np.sign(rng.uniform(-1.0, 1.0, 3))
    bud = budget(cfg)
    # the point one step ahead of a plan of age k is index k + 1 of the plan
    spread = np.array([float(bud.spread(a, np.array(1.0))) for a in range(N)])
    off = {}
    for law in ("flyout", "open"):
        x, err = x0.copy(), []
        for k in range(N):
            uk = flyout_input(x, plan, u, k, qp, fc) if law == "flyout" else u[k]
            x = models.rk4_np(models.quad_rhs_np, x, uk, dt, qp)
            x[models.QPOS] += 0.5 * push * dt * dt
            x[models.QVEL] += push * dt
            err.append(np.linalg.norm(x[models.QPOS] - plan[k + 1, models.QPOS]))
        off[law] = np.array(err)
    assert np.all(off["flyout"] <= spread + 1e-9), (off["flyout"], spread)
    assert np.any(off["open"] > spread)
