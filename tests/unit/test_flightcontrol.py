"""Cascaded flight control on the JSBSim quadrotor: mixer, hover, step, tracking."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from sim.world.flightcontrol import ControlGains, FlightController, FlightTarget, Mixer
from sim.world.quadrotor import AirframeParams, Home, JSBSimQuad, euler_enu_to_rot

DT = 1.0 / 400.0
DECIMATION = 2  # control at 200 Hz, as the autopilot runs it


def fly(sp: Callable[[float], FlightTarget], duration_s: float, x0: np.ndarray,
        wind: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Closed loop; returns times (n,) and ENU states (n, 9) after each physics step."""
    q = JSBSimQuad(Home(), DT, start_enu=x0)
    if wind is not None:
        q.set_wind(wind)
    c = FlightController(q.params, gravity=q.gravity)
    n = int(duration_s / DT)
    ts, xs = np.empty(n), np.empty((n, 9))
    for k in range(n):
        if k % DECIMATION == 0:
            q.set_inputs(c.update(q.state_enu(), q.rates_flu(), sp(k * DT),
                                  DT * DECIMATION).thrusts_n)
        q.run(1)
        ts[k], xs[k] = (k + 1) * DT, q.state_enu()
    return ts, xs


def _x0(z: float = 10.0, vx: float = 0.0, vy: float = 0.0) -> np.ndarray:
    return np.array([0.0, 0.0, z, vx, vy, 0.0, 0.0, 0.0, 0.0])


def test_mixer_reproduces_torques_when_unsaturated() -> None:
    m = Mixer(AirframeParams())
    torque = np.array([0.05, -0.03, 0.01])
    t, sat = m.mix(14.0, torque)
    assert not sat
    np.testing.assert_allclose(m.alloc @ t, [14.0, *torque], atol=1e-9)


def test_mixer_saturation_keeps_roll_pitch_and_sheds_yaw() -> None:
    p = AirframeParams()
    m = Mixer(p)
    torque = np.array([0.4, 0.0, 0.3])
    t, sat = m.mix(28.0, torque)
    assert sat
    assert np.all(t >= p.rotor_min_n - 1e-12) and np.all(t <= p.rotor_max_n + 1e-12)
    achieved = m.alloc @ t
    assert achieved[1] == pytest.approx(0.4, abs=1e-9)  # roll kept in full
    assert abs(achieved[3]) < 0.3  # yaw gets what is left
    assert achieved[0] < 28.0  # collective gave way before roll


def test_mixer_scales_impossible_roll_pitch() -> None:
    p = AirframeParams()
    m = Mixer(p)
    t, sat = m.mix(10.0, np.array([5.0, 5.0, 0.0]))
    assert sat
    assert np.all(t >= p.rotor_min_n - 1e-12) and np.all(t <= p.rotor_max_n + 1e-12)
    achieved = m.alloc @ t
    assert achieved[1] == pytest.approx(achieved[2], rel=1e-6)  # direction kept


def test_hover_at_10_m_holds_within_a_few_cm() -> None:
    ts, xs = fly(lambda t: FlightTarget(pos_enu=np.array([0.0, 0.0, 10.0])), 6.0, _x0())
    err = np.linalg.norm(xs[:, 0:3] - [0.0, 0.0, 10.0], axis=1)
    assert err[ts > 2.0].max() < 0.02
    assert np.abs(xs[ts > 2.0, 6:8]).max() < 0.01


def test_hover_rejects_a_wind_gust() -> None:
    ts, xs = fly(lambda t: FlightTarget(pos_enu=np.array([0.0, 0.0, 10.0])), 8.0, _x0(),
                 wind=np.array([3.0, 0.0, 0.0]))
    err = np.linalg.norm(xs[:, 0:3] - [0.0, 0.0, 10.0], axis=1)
    assert err.max() < 0.1
    assert err[ts > 6.0].max() < 0.02


def test_5_m_step_settles_without_overshoot() -> None:
    ts, xs = fly(lambda t: FlightTarget(pos_enu=np.array([5.0, 0.0, 10.0]), yaw_rad=0.0), 7.0,
                 _x0())
    overshoot = (xs[:, 0].max() - 5.0) / 5.0
    assert overshoot < 0.10
    outside = np.where(np.abs(xs[:, 0] - 5.0) > 0.05)[0]
    assert ts[outside[-1]] < 4.0  # within 5 cm after 4 s
    assert abs(xs[:, 2] - 10.0).max() < 0.1


def test_climb_step_settles() -> None:
    _, xs = fly(lambda t: FlightTarget(pos_enu=np.array([0.0, 0.0, 15.0])), 7.0, _x0())
    assert xs[:, 2].max() < 15.5
    assert abs(xs[-1, 2] - 15.0) < 0.05


def test_moving_setpoint_tracked_with_velocity_feed_forward() -> None:
    v = np.array([1.6, 1.2, 0.0])  # 2 m/s

    def sp(t: float) -> FlightTarget:
        return FlightTarget(pos_enu=np.array([0.0, 0.0, 10.0]) + v * t, vel_enu=v)

    ts, xs = fly(sp, 6.0, _x0(vx=v[0], vy=v[1]))
    ref = np.array([0.0, 0.0, 10.0]) + np.outer(ts, v)
    err = np.linalg.norm(xs[:, 0:3] - ref, axis=1)
    assert err.max() < 0.1
    assert err[ts > 2.0].max() < 0.03


def test_velocity_only_and_yaw_setpoints() -> None:
    _, xs = fly(lambda t: FlightTarget(vel_enu=np.array([0.0, 1.0, 0.5]), yaw_rad=1.0), 5.0, _x0())
    np.testing.assert_allclose(xs[-1, 3:6], [0.0, 1.0, 0.5], atol=0.03)
    assert xs[-1, 8] == pytest.approx(1.0, abs=0.02)


def test_gains_are_validated() -> None:
    with pytest.raises(ValueError, match="kp_pos"):
        ControlGains(kp_pos=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match="max_tilt_rad"):
        ControlGains(max_tilt_rad=2.0)


def _reference_rate_command(c: FlightController, x: np.ndarray, a: np.ndarray,
                            yaw_d: float) -> tuple[float, np.ndarray]:
    """Collective and body-rate command in matrix form, as the scalar `update` expands it."""
    f = c.params.mass_kg * (a + np.array([0.0, 0.0, c.gravity]))
    f[2] = max(f[2], 0.1 * c.params.mass_kg * c.gravity)
    f[0:2] *= min(1.0, f[2] * math.tan(c.gains.max_tilt_rad) / np.linalg.norm(f[0:2]))
    zd = f / np.linalg.norm(f)
    yd = np.cross(zd, [math.cos(yaw_d), math.sin(yaw_d), 0.0])
    yd /= np.linalg.norm(yd)
    rd = np.column_stack([np.cross(yd, zd), yd, zd])
    r = euler_enu_to_rot(*x[6:9])
    e = rd.T @ r - r.T @ rd
    w = -np.array(c.gains.kp_att) * 0.5 * np.array([e[2, 1], e[0, 2], e[1, 0]])
    return float(f @ r[:, 2]), np.clip(w, -np.array(c.gains.max_rate), c.gains.max_rate)


def test_scalar_cascade_matches_the_matrix_form() -> None:
    """The hand-expanded SO(3) attitude loop against its matrix form."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        c = FlightController(AirframeParams())
        x = rng.normal(size=9) * [2, 2, 2, 0.5, 0.5, 0.5, 0.3, 0.3, 2]
        yaw = float(rng.uniform(-3, 3))
        out = c.update(x, np.zeros(3), FlightTarget(pos_enu=x[0:3] + rng.normal(size=3) * 0.5,
                                                yaw_rad=yaw), 0.005)
        col, w = _reference_rate_command(c, x, out.acc_cmd_enu, yaw)
        assert out.collective_n == pytest.approx(col, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(out.rate_cmd_flu, w, atol=1e-12)
        if not out.saturated:
            np.testing.assert_allclose(c.mixer.alloc[0] @ out.thrusts_n, col, atol=1e-9)
