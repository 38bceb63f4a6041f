"""Quadrotor and boat models: trim, numpy/CasADi agreement, RK4 accuracy, boat physics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents import models
from agents.models import (
    B_NX,
    Q_NX,
    BoatParams,
    QuadParams,
    boat_casadi,
    boat_rhs_np,
    boat_world_velocity,
    hover_input,
    quad_casadi,
    quad_rhs_np,
    rk4_np,
)

QP, BP = QuadParams(), BoatParams()
DT = 0.2


def _fine(rhs, x, u, p, T=DT, n=2000):
    """Reference integration: n RK4 substeps over T."""
    for _ in range(n):
        x = rk4_np(rhs, x, u, T / n, p)
    return x


def _cas(f, x, u):
    return np.asarray(f(x, u)).ravel()


@pytest.fixture(scope="module")
def quad_f():
    return quad_casadi(QP, DT, fractions=(0.5, 1.0))


@pytest.fixture(scope="module")
def boat_f():
    return boat_casadi(BP, DT)


# --- quadrotor ------------------------------------------------------------------------------
@pytest.mark.parametrize("pos,psi", [((0.0, 0.0, 0.0), 0.0), ((3.0, -2.0, 7.5), 0.9)])
def test_hover_trim_is_equilibrium_of_numpy_rhs(pos, psi):
    x = np.zeros(Q_NX)
    x[models.QPOS] = pos
    x[8] = psi
    u = hover_input(QP)
    np.testing.assert_array_equal(u, [QP.g, 0.0, 0.0, 0.0])
    assert np.max(np.abs(quad_rhs_np(x, u, QP))) < 1e-12


@pytest.mark.parametrize("pos,psi", [((0.0, 0.0, 0.0), 0.0), ((3.0, -2.0, 7.5), 0.9)])
def test_hover_trim_is_fixed_point_of_casadi_rk4(quad_f, pos, psi):
    x = np.zeros(Q_NX)
    x[models.QPOS] = pos
    x[8] = psi
    for f in quad_f:  # mid-step and full-step maps
        assert np.max(np.abs(_cas(f, x, hover_input(QP)) - x)) < 1e-12


def test_quad_casadi_rk4_equals_numpy_rk4(quad_f):
    rng = np.random.default_rng(1234)
    half, full = quad_f
    for _ in range(25):
        x = np.concatenate([rng.uniform(-5, 5, 3), rng.uniform(-3, 3, 3),
                            rng.uniform(-0.5, 0.5, 2), rng.uniform(-math.pi, math.pi, 1)])
        u = np.array([rng.uniform(0.5, 1.5) * QP.g, *rng.uniform(-0.5, 0.5, 2),
                      rng.uniform(-1, 1)])
        np.testing.assert_allclose(_cas(full, x, u), rk4_np(quad_rhs_np, x, u, DT, QP),
                                   rtol=0, atol=1e-12)
        np.testing.assert_allclose(_cas(half, x, u), rk4_np(quad_rhs_np, x, u, DT / 2, QP),
                                   rtol=0, atol=1e-12)


def test_quad_rhs_known_values():
    """Pitch theta with yaw psi tilts the thrust along (cos psi, sin psi) sin theta."""
    x = np.zeros(Q_NX)
    x[7], x[8] = 0.3, 0.5
    x[3:6] = (1.0, -2.0, 0.5)
    u = np.array([10.0, 0.2, 0.1, 0.7])
    d = quad_rhs_np(x, u, QP)
    np.testing.assert_allclose(d[0:3], [1.0, -2.0, 0.5], atol=1e-15)
    st = math.sin(0.3)
    np.testing.assert_allclose(d[3], 10 * st * math.cos(0.5) - 0.01 * 1.0, atol=1e-12)
    np.testing.assert_allclose(d[4], 10 * st * math.sin(0.5) + 0.01 * 2.0, atol=1e-12)
    np.testing.assert_allclose(d[5], 10 * math.cos(0.3) - QP.g, atol=1e-12)
    np.testing.assert_allclose(d[6:9], [(0.2 - 0.0) / 0.2, (0.1 - 0.3) / 0.2, 0.7], atol=1e-12)


def test_quad_rk4_step_matches_fine_integration_tilted_yawed_moving():
    # Attitude at its reference (phi = k phi_ref): the tilt is held while the yaw turns.
    x = np.array([1.0, -2.0, 6.0, 1.5, -0.8, 0.4, 0.25, -0.3, 0.7])
    u = np.array([11.0, 0.25, -0.3, 0.5])
    fine = _fine(quad_rhs_np, x, u, QP)
    assert np.max(np.abs(fine - x)) > 0.1  # the state really moves
    assert np.max(np.abs(rk4_np(quad_rhs_np, x, u, DT, QP) - fine)) < 1e-5


def test_quad_plant_substeps_match_fine_integration_in_attitude_transient():
    """The plant's 10 substeps per step are accurate even while the attitude lag settles."""
    x = np.array([0.0, 0.0, 5.0, 2.0, 1.0, -0.5, -0.3, 0.4, 0.2])
    u = np.array([12.0, 0.4, -0.2, -0.6])
    coarse = _fine(quad_rhs_np, x, u, QP, n=10)
    assert np.max(np.abs(coarse - _fine(quad_rhs_np, x, u, QP))) < 1e-5


def test_single_rk4_step_of_attitude_lag_is_stability_polynomial():
    """h/tau = 1: one RK4 step multiplies the attitude error by R(-1) = 3/8 (exact: e^-1).

    This is the OCP model's (one RK4 step per 0.2 s) known mismatch with the plant.
    """
    x = np.zeros(Q_NX)
    x[2], x[6] = 5.0, 0.4
    u = np.array([QP.g, 0.0, 0.0, 0.0])
    x1 = rk4_np(quad_rhs_np, x, u, DT, QP)
    assert x1[6] == pytest.approx(0.4 * 0.375, abs=1e-14)
    assert _fine(quad_rhs_np, x, u, QP)[6] == pytest.approx(0.4 * math.exp(-1.0), abs=1e-9)


# --- boat -----------------------------------------------------------------------------------
def test_boat_casadi_rk4_equals_numpy_rk4(boat_f):
    rng = np.random.default_rng(99)
    for _ in range(25):
        x = np.concatenate([rng.uniform(-10, 10, 2), rng.uniform(-math.pi, math.pi, 1),
                            rng.uniform(-3, 3, 1), rng.uniform(-1, 1, 1),
                            rng.uniform(-0.35, 0.35, 1)])
        u = np.array([rng.uniform(-130, 130), rng.uniform(-70, 70)])
        np.testing.assert_allclose(_cas(boat_f, x, u), rk4_np(boat_rhs_np, x, u, DT, BP),
                                   rtol=0, atol=1e-12)


def test_boat_rk4_step_matches_fine_integration_yawed_moving():
    """One 0.2 s RK4 step (the OCP's model) on a yawed boat cruising and turning gently."""
    x = np.array([2.0, -1.0, 0.8, 1.0, 0.0, 0.05])
    u = np.array([80.0, 2.0])
    fine = _fine(boat_rhs_np, x, u, BP)
    assert np.max(np.abs(fine - x)) > 0.1
    assert np.max(np.abs(rk4_np(boat_rhs_np, x, u, DT, BP) - fine)) < 1e-5


def test_boat_plant_substeps_match_fine_integration_hard_manoeuvre():
    """Sway and a hard yaw torque couple through the Munk moment (|h lambda| ~ 0.4 at 0.2 s,
    single-step error ~6e-5); the plant's 10 substeps per step stay far below 1e-5."""
    x = np.array([2.0, -1.0, 0.8, 1.2, 0.3, 0.2])
    u = np.array([90.0, -25.0])
    fine = _fine(boat_rhs_np, x, u, BP)
    assert np.max(np.abs(fine - x)) > 0.2
    assert np.max(np.abs(_fine(boat_rhs_np, x, u, BP, n=10) - fine)) < 1e-7


def test_boat_at_rest_with_zero_input_stays_put(boat_f):
    x = np.array([3.0, -4.0, 1.1, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(boat_rhs_np(x, np.zeros(2), BP), np.zeros(B_NX))
    xn = x.copy()
    for _ in range(50):
        xn = rk4_np(boat_rhs_np, xn, np.zeros(2), DT, BP)
    np.testing.assert_array_equal(xn, x)
    assert np.max(np.abs(_cas(boat_f, x, np.zeros(2)) - x)) < 1e-15


def test_boat_constant_surge_thrust_reaches_tau_over_d11():
    x = np.zeros(B_NX)
    tau_x = 77.6  # = d11 * 1 m/s
    h = 0.05
    for _ in range(round(20.0 / h)):
        x = rk4_np(boat_rhs_np, x, np.array([tau_x, 0.0]), h, BP)
    assert x[3] == pytest.approx(tau_x / BP.d11, abs=1e-6)
    assert x[3] == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(x[[1, 2, 4, 5]], 0.0, atol=1e-12)  # no sway, no turn
    # Distance run: u(t) = 1 - exp(-t d11/m11)  ->  x(20) = 20 - (m11/d11)(1 - exp(-20 d11/m11))
    tc = BP.m11 / BP.d11
    assert x[0] == pytest.approx(20.0 - tc * (1 - math.exp(-20.0 / tc)), abs=1e-5)


def test_boat_yaw_torque_spins_to_tau_over_d33():
    x = np.zeros(B_NX)
    for _ in range(200):
        x = rk4_np(boat_rhs_np, x, np.array([0.0, 4.14]), 0.1, BP)
    assert x[5] == pytest.approx(4.14 / BP.d33, abs=1e-6)  # 0.1 rad/s
    np.testing.assert_allclose(x[[0, 1, 3, 4]], 0.0, atol=1e-12)


def test_boat_world_velocity_rotates_body_velocity():
    x = np.zeros(B_NX)
    x[2], x[3] = math.pi / 2, 1.0
    np.testing.assert_allclose(boat_world_velocity(x), [0.0, 1.0], atol=1e-15)
    x[3], x[4] = 0.0, 1.0  # sway at psi = pi/2 points to -x
    np.testing.assert_allclose(boat_world_velocity(x), [-1.0, 0.0], atol=1e-15)
    batch = np.zeros((3, B_NX))
    batch[:, 2] = [0.0, math.pi, -math.pi / 2]
    batch[:, 3] = 2.0
    np.testing.assert_allclose(boat_world_velocity(batch), [[2, 0], [-2, 0], [0, -2]],
                               atol=1e-15)


def test_boat_world_velocity_matches_position_rate():
    x = np.array([0.0, 0.0, 0.6, 1.3, -0.4, 0.1])
    np.testing.assert_allclose(boat_rhs_np(x, np.zeros(2), BP)[0:2], boat_world_velocity(x),
                               atol=1e-15)


@pytest.mark.parametrize("x", [
    [0.0, 0.0, 0.3, 1.0, 0.0, 0.0],
    [1.0, 2.0, -0.7, 0.6, 0.05, 0.12],
    [0.0, 0.0, 2.0, -0.4, -0.1, -0.3],
])
def test_boat_trim_input_holds_surge_and_yaw_rate(x):
    x = np.asarray(x)
    d = boat_rhs_np(x, models.boat_trim_input(x, BP), BP)
    assert abs(d[models.B_SURGE]) < 1e-12 and abs(d[models.B_YAWRATE]) < 1e-12
