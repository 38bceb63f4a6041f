"""EKF N-step predictors: accuracy, covariance growth, heading wrap, purity, errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm

from agents.predictor import (
    BOAT_PSI,
    BOAT_R,
    BOAT_U,
    BOAT_V,
    BoatPredictor,
    Prediction,
    QuadPredictor,
    boat_jacobian,
    boat_process_noise,
    boat_step,
    lam_max_full,
    lam_max_xy,
    wrap_angle,
)

DT, N = 0.2, 20
RATE = 0.05  # s, 20 Hz measurements
QC = (5e-4, 5e-4, 5e-5)


def _line_truth(t: float, heading: float = 0.3, speed: float = 1.0) -> np.ndarray:
    return np.array([speed * math.cos(heading) * t, speed * math.sin(heading) * t, heading])


def _feed_line(pred: BoatPredictor, duration: float, rng: np.random.Generator | None) -> None:
    for i in range(round(duration / RATE) + 1):
        t = i * RATE
        z = _line_truth(t)
        if rng is not None:
            z = z + rng.normal(0.0, [0.1, 0.1, 0.05])
        pred.update(t, z)


def _generic_rk4(x: np.ndarray, dt: float) -> np.ndarray:
    def f(s: np.ndarray) -> np.ndarray:
        c, sn = math.cos(s[BOAT_PSI]), math.sin(s[BOAT_PSI])
        u, v, r = s[BOAT_U], s[BOAT_V], s[BOAT_R]
        return np.array([c * u - sn * v, sn * u + c * v, r, 0.0, 0.0, 0.0])

    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


# --- model functions ------------------------------------------------------------------------


def test_boat_step_is_rk4_and_jacobian_matches_finite_difference() -> None:
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = rng.normal(0.0, 1.0, 6)
        x[BOAT_PSI] = rng.uniform(-3.0, 3.0)
        x[BOAT_R] *= 0.3
        ref = _generic_rk4(x, DT)
        got = boat_step(x, DT)
        assert np.allclose(got[:2], ref[:2], atol=1e-12)
        assert abs(wrap_angle(got[BOAT_PSI] - ref[BOAT_PSI])) < 1e-12
        J = boat_jacobian(x, DT)
        h = 1e-6
        J_fd = np.empty((6, 6))
        for j in range(6):
            e = np.zeros(6)
            e[j] = h
            J_fd[:, j] = (_generic_rk4(x + e, DT) - _generic_rk4(x - e, DT)) / (2 * h)
        assert np.allclose(J, J_fd, atol=1e-8)


def test_boat_process_noise_equals_van_loan() -> None:
    x = np.array([3.0, -1.0, 0.7, 1.2, -0.2, 0.1])
    # Continuous linearisation A = df/dx and noise input G = [0; I3].
    c, s = math.cos(x[BOAT_PSI]), math.sin(x[BOAT_PSI])
    u, v = x[BOAT_U], x[BOAT_V]
    A = np.zeros((6, 6))
    A[0, 2], A[0, 3], A[0, 4] = -(s * u + c * v), c, -s
    A[1, 2], A[1, 3], A[1, 4] = c * u - s * v, s, c
    A[2, 5] = 1.0
    G = np.vstack([np.zeros((3, 3)), np.eye(3)])
    M = np.zeros((12, 12))
    M[:6, :6] = -A
    M[:6, 6:] = G @ np.diag(QC) @ G.T
    M[6:, 6:] = A.T
    E = expm(M * DT)
    Q_vl = E[6:, 6:].T @ E[:6, 6:]
    Q = boat_process_noise(x, DT, QC)
    assert np.allclose(Q, Q_vl, rtol=1e-9, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(Q) > -1e-15)
    # Coupling terms are present (a first-order G Qc G^T dt would leave positions at 0).
    assert Q[0, 0] > 0 and Q[0, 3] != 0


def test_lam_helpers() -> None:
    rng = np.random.default_rng(2)
    L = rng.normal(size=(7, 3, 3))
    cov = L @ np.swapaxes(L, 1, 2)
    assert np.allclose(lam_max_xy(cov), np.linalg.eigvalsh(cov[:, :2, :2])[:, -1])
    assert np.allclose(lam_max_full(cov), np.linalg.eigvalsh(cov)[:, -1])
    assert wrap_angle(math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


# --- boat predictor -------------------------------------------------------------------------


def test_boat_noise_free_line_prediction() -> None:
    b = BoatPredictor()
    _feed_line(b, 3.0, None)
    p = b.predict(3.0, DT, N)
    assert p.pos.shape == (N + 1, 3) and p.pos_cov.shape == (N + 1, 3, 3)
    truth = _line_truth(3.0 + N * DT)
    assert np.linalg.norm(p.pos[N, :2] - truth[:2]) < 0.15
    assert np.allclose(p.pos[:, 2], 0.0)
    assert np.allclose(p.vel[N], [math.cos(0.3), math.sin(0.3), 0.0], atol=0.02)
    assert np.all(np.diff(p.lam_max) >= -1e-12)
    assert p.lam_max[N] > p.lam_max[0]
    assert np.allclose(p.pos_cov[:, 2, :], 0.0) and np.allclose(p.pos_cov[:, :, 2], 0.0)


def test_boat_noisy_line_prediction() -> None:
    b = BoatPredictor()
    _feed_line(b, 3.0, np.random.default_rng(42))
    p = b.predict(3.0, DT, N)
    truth = _line_truth(3.0 + N * DT)
    assert np.linalg.norm(p.pos[N, :2] - truth[:2]) < 0.5
    assert np.all(np.diff(p.lam_max) >= -1e-12)


def test_boat_keeps_moving_over_horizon() -> None:
    b = BoatPredictor()
    _feed_line(b, 3.0, np.random.default_rng(7))
    x = b.state
    filtered_speed = math.hypot(x[BOAT_U], x[BOAT_V])
    assert filtered_speed > 0.8
    p = b.predict(3.0, DT, N)
    speed_end = np.linalg.norm(p.vel[N, :2])
    assert abs(speed_end - filtered_speed) <= 0.1 * filtered_speed
    # Distance covered over the horizon matches the filtered speed (no decay to a stop).
    travelled = np.linalg.norm(p.pos[N, :2] - p.pos[0, :2])
    assert travelled == pytest.approx(filtered_speed * N * DT, rel=0.1)


def test_stationary_boat_lambda_within_paper_bound() -> None:
    rng = np.random.default_rng(3)
    b = BoatPredictor()
    for i in range(round(5.0 / RATE) + 1):
        b.update(i * RATE, rng.normal(0.0, [0.1, 0.1, 0.05]))
    p = b.predict(5.0, DT, N)
    assert p.lam_max[N] < 0.17
    assert p.lam_max[N] < 0.06  # the paper's observed value; REFERENCE expects ~0.04
    assert np.all(np.diff(p.lam_max) >= -1e-12)
    assert np.allclose(p.lam_max, lam_max_xy(p.pos_cov))


def test_heading_wrap_across_pi() -> None:
    rng = np.random.default_rng(11)
    b = BoatPredictor()
    psi0, rate, speed = math.pi - 0.4, 0.2, 1.0  # crosses +pi after 2 s
    errs = []
    for i in range(round(4.0 / RATE) + 1):
        t = i * RATE
        psi = psi0 + rate * t
        z = np.array([0.0, 0.0, float(wrap_angle(psi))]) + rng.normal(0.0, [0.1, 0.1, 0.05])
        z[2] = float(wrap_angle(z[2]))
        # Position along the circular arc (exact for constant u, r).
        z[0] += speed / rate * (math.sin(psi) - math.sin(psi0))
        z[1] += -speed / rate * (math.cos(psi) - math.cos(psi0))
        b.update(t, z)
        if t >= 0.5:
            errs.append(abs(float(wrap_angle(b.state[BOAT_PSI] - psi))))
    assert max(errs) < 0.1
    assert -math.pi < b.state[BOAT_PSI] <= math.pi
    assert np.all(np.isfinite(b.cov)) and np.trace(b.cov) < 1.0


def test_boat_predict_propagates_to_t_now() -> None:
    b = BoatPredictor(deck_height=0.4)
    _feed_line(b, 3.0, None)
    p_later = b.predict(3.5, DT, N)
    assert np.linalg.norm(p_later.pos[0, :2] - _line_truth(3.5)[:2]) < 0.02
    assert np.allclose(p_later.pos[:, 2], 0.4)
    assert b.time == pytest.approx(3.0)


# --- quadrotor predictor --------------------------------------------------------------------


def test_quad_constant_velocity_recovered_and_linear_prediction() -> None:
    q = QuadPredictor()
    p0, v0 = np.array([1.0, -2.0, 8.0]), np.array([0.5, -0.3, -0.8])
    for i in range(round(2.0 / RATE) + 1):
        t = i * RATE
        q.update(t, p0 + v0 * t)
    assert np.linalg.norm(q.state[3:] - v0) < 0.1
    p = q.predict(2.0, DT, N)
    second_diff = p.pos[2:] - 2 * p.pos[1:-1] + p.pos[:-2]
    assert np.allclose(second_diff, 0.0, atol=1e-12)
    assert np.allclose(p.vel, p.vel[0])
    assert np.linalg.norm(p.pos[N] - (p0 + v0 * (2.0 + N * DT))) < 0.4
    assert np.all(np.diff(p.lam_max) > 0)
    assert np.allclose(p.lam_max, lam_max_full(p.pos_cov))


# --- purity and errors ----------------------------------------------------------------------


@pytest.mark.parametrize("cls", [BoatPredictor, QuadPredictor])
def test_predict_does_not_modify_filter(cls: type) -> None:
    rng = np.random.default_rng(5)
    f = cls()
    for i in range(20):
        f.update(i * RATE, rng.normal(0.0, 0.1, 3))
    x, P, t = f.state, f.cov, f.time
    p = f.predict(t + 0.13, DT, N)
    assert np.array_equal(f.state, x) and np.array_equal(f.cov, P) and f.time == t
    assert not p.pos.flags.writeable
    f.update(t + RATE, rng.normal(0.0, 0.1, 3))  # the filter still works afterwards


@pytest.mark.parametrize("cls", [BoatPredictor, QuadPredictor])
def test_errors(cls: type) -> None:
    f = cls()
    assert not f.initialised
    with pytest.raises(RuntimeError):
        f.predict(0.0, DT, N)
    with pytest.raises(ValueError, match="non-finite"):
        f.update(0.0, np.array([0.0, np.nan, 0.0]))
    f.update(1.0, np.zeros(3))
    assert f.initialised
    with pytest.raises(ValueError, match=r"t=0\.5.*1\.0"):
        f.update(0.5, np.zeros(3))
    with pytest.raises(ValueError, match="non-finite"):
        f.update(1.1, np.array([np.inf, 0.0, 0.0]))
    with pytest.raises(ValueError):
        f.update(1.1, np.zeros(2))
    with pytest.raises(ValueError):
        f.predict(0.5, DT, N)
    with pytest.raises(ValueError):
        f.predict(1.0, 0.0, N)
    f.update(1.0, np.zeros(3))  # equal time is allowed (no propagation)
    assert f.time == 1.0


def test_prediction_validates_shapes_and_default_lam() -> None:
    cov = np.zeros((3, 3, 3))
    cov[:, 0, 0] = [1.0, 2.0, 3.0]
    cov[:, 2, 2] = [0.5, 5.0, 0.1]
    p = Prediction(pos=np.zeros((3, 3)), vel=np.zeros((3, 3)), pos_cov=cov)
    assert np.allclose(p.lam_max, [1.0, 5.0, 3.0])
    assert p.n_steps == 2
    with pytest.raises(ValueError):
        Prediction(pos=np.zeros((3, 3)), vel=np.zeros((2, 3)), pos_cov=cov)


@pytest.mark.parametrize("cls", [BoatPredictor, QuadPredictor])
def test_native_ekf_equals_filterpy(cls):
    """The default numpy EKF runs filterpy's equations: same states, covariances and
    predictions as filterpy's ExtendedKalmanFilter over an irregular, noisy sequence."""
    rng = np.random.default_rng(3)
    native, ref = cls(ekf="native"), cls(ekf="filterpy")
    t = 0.0
    for k in range(300):
        t += float(rng.uniform(0.01, 0.2))  # irregular gaps, some split into substeps
        z = np.array([0.5 * t, -0.2 * t, 3.1 * np.sin(0.3 * t)]) + rng.normal(0, 0.1, 3)
        native.update(t, z)
        ref.update(t, z)
        if k % 50 == 0:
            a, b = native.predict(t + 0.05, 0.2, 20), ref.predict(t + 0.05, 0.2, 20)
            np.testing.assert_allclose(a.pos, b.pos, rtol=0, atol=1e-9)
            np.testing.assert_allclose(a.lam, b.lam, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(native.state, ref.state, rtol=0, atol=1e-9)
    np.testing.assert_allclose(native.cov, ref.cov, rtol=1e-9, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(native.cov) > 0)


@pytest.mark.parametrize("ekf", ["native", "filterpy"])
def test_a_group_of_measurements_fuses_as_one_update_each(ekf):
    """update_many (a message's group of samples) gives the very floats of one update per
    sample, including the first sample that starts the filter and repeated stamps."""
    rng = np.random.default_rng(8)
    ts = np.cumsum(rng.uniform(0.0, 0.1, 40))
    ts[7] = ts[6]  # an equal stamp: fused, not propagated
    zs = np.array([0.4, -0.1, 2.0]) * ts[:, None] + rng.normal(0, 0.1, (40, 3))
    one, many = QuadPredictor(ekf=ekf), QuadPredictor(ekf=ekf)
    for t, z in zip(ts, zs, strict=True):
        one.update(t, z)
    many.update_many(ts[:15], zs[:15])
    many.update_many(ts[15:], zs[15:])
    np.testing.assert_array_equal(many.state, one.state)
    np.testing.assert_array_equal(many.cov, one.cov)
    assert many.time == one.time
    a, b = many.predict(ts[-1] + 0.1, DT, N), one.predict(ts[-1] + 0.1, DT, N)
    np.testing.assert_array_equal(a.pos, b.pos)
    np.testing.assert_array_equal(a.lam_max, b.lam_max)


def test_a_bad_group_of_measurements_is_refused_and_leaves_the_filter_alone():
    q = QuadPredictor()
    q.update_many(np.array([0.0, 0.05]), np.zeros((2, 3)))
    x, P = q.state, q.cov
    with pytest.raises(ValueError, match="non-finite"):
        q.update_many(np.array([0.1, 0.15]), np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0]]))
    with pytest.raises(ValueError, match=r"\(2, 3\)"):
        q.update_many(np.array([0.1, 0.15]), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="before the filter time"):
        q.update_many(np.array([0.01]), np.zeros((1, 3)))
    with pytest.raises(ValueError, match="before the filter time"):  # out of order
        q.update_many(np.array([0.1, 0.2, 0.15]), np.ones((3, 3)))
    np.testing.assert_array_equal(q.state, x)
    np.testing.assert_array_equal(q.cov, P)


def test_unknown_ekf_backend_is_refused():
    with pytest.raises(ValueError, match="EKF backend"):
        QuadPredictor(ekf="kalman")
