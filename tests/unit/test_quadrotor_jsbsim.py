"""JSBSim adapter: frame conventions against the project model, contact with ground and deck."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.models import QuadParams as ModelParams
from agents.models import quad_rhs_np
from sim.world.quadrotor import FT, Deck, Home, JSBSimQuad

DT = 1.0 / 400.0


def _state(**kw: float) -> np.ndarray:
    x = np.zeros(9)
    for i, k in enumerate(("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi")):
        x[i] = kw.get(k, 0.0)
    return x


@pytest.fixture(scope="module")
def quad() -> JSBSimQuad:
    return JSBSimQuad(Home(43.0, 10.0, 5.0), DT)


def test_enu_state_maps_to_expected_jsbsim_state(quad: JSBSimQuad) -> None:
    x = _state(x=5.0, y=10.0, z=20.0, vx=2.0, vy=1.0, vz=0.5, phi=0.1, theta=0.2, psi=0.0)
    quad.teleport(x)
    f = quad.fdm
    m, n = quad.home.radii()
    assert f["position/lat-geod-deg"] == pytest.approx(43.0 + math.degrees(10.0 / m), abs=1e-9)
    assert f["position/long-gc-deg"] == pytest.approx(10.0 + math.degrees(5.0 / n), abs=1e-9)
    assert f["position/h-sl-meters"] == pytest.approx(25.0, abs=1e-6)
    assert f["velocities/v-north-fps"] * FT == pytest.approx(1.0, abs=1e-6)
    assert f["velocities/v-east-fps"] * FT == pytest.approx(2.0, abs=1e-6)
    assert f["velocities/v-down-fps"] * FT == pytest.approx(-0.5, abs=1e-6)
    assert f["attitude/phi-rad"] == pytest.approx(0.1, abs=1e-6)
    assert f["attitude/theta-rad"] == pytest.approx(-0.2, abs=1e-6)  # ENU nose-down = NED -
    assert f["attitude/psi-rad"] == pytest.approx(math.pi / 2, abs=1e-6)  # facing east
    np.testing.assert_allclose(quad.state_enu(), x, atol=1e-6)


def test_known_jsbsim_state_maps_to_expected_enu(quad: JSBSimQuad) -> None:
    """Set JSBSim's own initial conditions (NED, FRD) and read the adapter's ENU state."""
    f = quad.fdm
    m, n = quad.home.radii()
    f["ic/lat-geod-deg"] = 43.0 - math.degrees(7.0 / m)  # 7 m south
    f["ic/long-gc-deg"] = 10.0 + math.degrees(4.0 / n)  # 4 m east
    f["ic/h-sl-ft"] = (5.0 + 12.0) / FT  # 12 m above the 5 m home
    f["ic/vn-fps"] = 3.0 / FT
    f["ic/ve-fps"] = -1.0 / FT
    f["ic/vd-fps"] = 0.5 / FT  # sinking
    f["ic/phi-rad"] = -0.05
    f["ic/theta-rad"] = 0.1  # nose up
    f["ic/psi-true-rad"] = 0.0  # facing north
    f["ic/p-rad_sec"] = 0.0
    f["ic/q-rad_sec"] = 0.0
    f["ic/r-rad_sec"] = 0.2  # turning right (clockwise from above)
    assert f.run_ic()
    quad._read_fdm()
    x = quad.state_enu()
    np.testing.assert_allclose(x, [4.0, -7.0, 12.0, -1.0, 3.0, -0.5, -0.05, -0.1, math.pi / 2],
                               atol=1e-6)
    assert quad.rates_flu()[2] == pytest.approx(-0.2)  # ENU yaw rate: clockwise is negative


def test_known_geodetic_state_maps_to_enu() -> None:
    home = Home(43.0, 10.0, 0.0)
    m, n = home.radii()
    p = home.to_enu(43.0 + math.degrees(30.0 / m), 10.0 - math.degrees(12.0 / n), 7.5)
    np.testing.assert_allclose(p, [-12.0, 30.0, 7.5], atol=1e-9)
    np.testing.assert_allclose(home.to_enu(*home.to_geodetic(np.array([3.0, -4.0, 2.0]))),
                               [3.0, -4.0, 2.0], atol=1e-9)


@pytest.mark.parametrize(("phi", "theta", "psi"), [(0.0, 0.2, 0.0), (0.0, 0.2, math.pi / 2),
                                                   (0.15, 0.0, 0.0), (0.1, -0.2, 0.7)])
def test_tilted_thrust_accelerates_as_the_project_model(quad: JSBSimQuad, phi: float,
                                                        theta: float, psi: float) -> None:
    """Equal rotor thrusts on a tilted body: JSBSim's acceleration equals agents.models'."""
    quad.set_wind(np.zeros(3))
    x = _state(z=50.0, phi=phi, theta=theta, psi=psi)
    thrust = 4 * 3.5
    quad.set_inputs(np.full(4, thrust / 4))
    quad._thrust[:] = thrust / 4  # skip the motor lag for this check
    quad.teleport(x)
    quad.run(40)
    a = (quad.state_enu()[3:6] - x[3:6]) / (40 * DT)
    model = ModelParams(g=quad.gravity, tau_phi=1e9, tau_theta=1e9, drag=(0, 0, 0))
    u = np.array([thrust / quad.params.mass_kg, phi, theta, 0.0])
    expect = quad_rhs_np(x, u, model)[3:6]
    np.testing.assert_allclose(a, expect, atol=0.03)
    np.testing.assert_allclose(quad.state_enu()[6:9], x[6:9], atol=1e-3)


def test_positive_yaw_moment_turns_counter_clockwise(quad: JSBSimQuad) -> None:
    quad.teleport(_state(z=50.0, psi=0.3))
    w = quad.params.mass_kg * quad.gravity / 4
    quad.set_inputs(np.full(4, w), yaw_moment_nm=0.05)
    quad.run(200)
    assert quad.state_enu()[8] > 0.35
    assert quad.rates_flu()[2] > 0.0


def test_hover_thrust_holds_altitude(quad: JSBSimQuad) -> None:
    quad.teleport(_state(z=10.0))
    w = quad.params.mass_kg * quad.gravity / 4
    quad.set_inputs(np.full(4, w))
    quad._thrust[:] = w
    quad.run(400)
    assert abs(quad.state_enu()[2] - 10.0) < 0.03  # only earth-rotation effects remain


def test_falls_to_ground_and_stays_there(quad: JSBSimQuad) -> None:
    quad.set_deck(None)
    quad.teleport(_state(x=3.0, z=2.0))
    quad.set_inputs(np.zeros(4))
    quad.run(800)
    x = quad.state_enu()
    assert quad.landed and not quad.on_deck
    assert x[2] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(x[3:6], 0.0, atol=1e-9)
    quad.run(400)
    assert quad.state_enu()[0] == pytest.approx(3.0, abs=1e-3)


def test_thrust_above_weight_lifts_off(quad: JSBSimQuad) -> None:
    quad.teleport(_state(z=0.0))
    assert quad.landed
    quad.set_inputs(np.full(4, 1.3 * quad.params.mass_kg * quad.gravity / 4))
    quad.run(400)
    assert not quad.landed and quad.state_enu()[2] > 0.3


def test_touchdown_on_moving_deck_is_carried() -> None:
    q = JSBSimQuad(Home(), DT)
    v_deck = np.array([1.0, 0.0, 0.0])
    centre = np.array([0.0, 0.0])
    height = 1.5
    q.teleport(_state(x=0.2, z=2.5, vx=1.0))
    for k in range(2400):
        q.set_deck(Deck(height, tuple(v_deck), tuple(centre), 2.0))
        # Slight under-thrust: a gentle descent onto the deck, then rest on it.
        q.set_inputs(np.full(4, 0.9 * q.params.mass_kg * q.gravity / 4))
        q.run(1)
        centre = centre + v_deck[:2] * DT
        if k == 1200:
            assert q.on_deck
            offset = q.state_enu()[0:2] - centre
    x = q.state_enu()
    assert q.on_deck
    assert x[2] == pytest.approx(height)
    np.testing.assert_allclose(x[3:6], v_deck, atol=1e-9)
    np.testing.assert_allclose(x[0:2] - centre, offset, atol=0.03)


def test_outside_the_deck_lands_on_the_ground() -> None:
    q = JSBSimQuad(Home(), DT)
    q.teleport(_state(x=10.0, z=2.0))
    q.set_inputs(np.zeros(4))
    for _ in range(1000):
        q.set_deck(Deck(1.5, (1.0, 0.0, 0.0), (0.0, 0.0), 2.0))
        q.run(1)
    assert q.landed and not q.on_deck and q.state_enu()[2] == 0.0


def test_non_finite_inputs_are_refused(quad: JSBSimQuad) -> None:
    with pytest.raises(ValueError):
        quad.set_inputs(np.array([1.0, np.nan, 1.0, 1.0]))
    with pytest.raises(ValueError):
        quad.teleport(np.full(9, np.inf))
    with pytest.raises(ValueError):
        Deck(float("nan"))


def test_commands_are_clipped_to_the_rotor_range() -> None:
    q = JSBSimQuad(Home(), DT, start_enu=_state(z=10.0))
    p = q.params
    q.spin_up([-1.0, 2.0, 100.0, p.rotor_max_n])
    np.testing.assert_array_equal(q.rotor_thrusts, [p.rotor_min_n, 2.0, p.rotor_max_n,
                                                    p.rotor_max_n])
    q.set_inputs(np.zeros(4))
    q.run(1)  # first-order lag towards the command
    a = min(1.0, DT / p.motor_tau_s)
    np.testing.assert_allclose(q.rotor_thrusts, (1.0 - a) * np.array([0.0, 2.0, 7.5, 7.5]))
