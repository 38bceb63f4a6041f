"""The plant: integration, fine positions, sensors, the deck carrying landed followers,
seeded bounded disturbances."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents import models
from agents.config import ConfigError, load_config
from agents.rendezvous import start_positions
from sim.world.plant import OUProcess, World
from sim.world.sensors import Measurements

QP = models.QuadParams()
HOVER = models.hover_input(QP)
OFF = "disturbance.enabled=false"


def _world(*overrides, seed=0) -> World:
    return World(load_config(overrides=list(overrides)), np.random.default_rng(seed))


def _hover_all(w: World) -> dict[int, np.ndarray]:
    return {i: HOVER.copy() for i in range(len(w.names))}


def test_initial_state(default_cfg):
    w = World(default_cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(w.xl, np.zeros(6))
    np.testing.assert_allclose(w.x[:, :3], start_positions(default_cfg))
    np.testing.assert_array_equal(w.x[:, 3:], 0.0)
    assert w.names == [f"f{i}" for i in range(1, 7)] and w.t == 0.0
    w2 = _world("leader.speed=1.0", "leader.heading=0.5")
    np.testing.assert_array_equal(w2.xl, [0, 0, 0.5, 1.0, 0, 0])
    np.testing.assert_array_equal(w2.platform_centre(), [0.0, 0.0, 0.0])


def test_undisturbed_boat_and_hovering_followers_stay_put():
    w = _world(OFF)
    x0 = w.x.copy()
    for _ in range(3):
        _fine_p, fine_pl, _ = w.advance(np.zeros(2), _hover_all(w), [])
    np.testing.assert_array_equal(w.xl, np.zeros(6))
    np.testing.assert_allclose(w.x, x0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fine_pl, 0.0, atol=1e-15)
    assert w.t == pytest.approx(0.6) and w.step_index == 3


def test_advance_returns_fine_positions_ending_at_the_state():
    w = _world(OFF, "leader.speed=1.0", "plant.substeps=10", "predictor.meas_rate=25")
    for i in range(6):
        w.x[i, 3] = 1.0  # drifting along +x at 1 m/s, hover thrust
    x0 = w.x.copy()
    fine_p, fine_pl, _ = w.advance(np.array([77.6, 0.0]), _hover_all(w), [])
    assert fine_p.shape == (10, 6, 3) and fine_pl.shape == (10, 3)
    np.testing.assert_array_equal(fine_p[-1], w.x[:, :3])
    np.testing.assert_array_equal(fine_pl[-1], w.platform_centre())
    # the substeps are the 0.02 s points of the motion: x(t) = x0 + (1 - e^{-d t}) / d
    d = QP.drag[0]
    t = 0.02 * np.arange(1, 11)
    np.testing.assert_allclose(fine_p[:, 0, 0], x0[0, 0] + (1 - np.exp(-d * t)) / d, atol=1e-9)
    np.testing.assert_allclose(fine_p[:, :, 1:], np.broadcast_to(x0[:, 1:3], (10, 6, 2)),
                               atol=1e-12)
    # the boat holds 1 m/s surge with tau_X = d11: its centre moves 0.02 m per substep
    np.testing.assert_allclose(fine_pl[:, 0], t, atol=1e-9)


def test_the_sea_is_a_floor():
    w = _world(OFF)
    w.x[0, 2] = 0.01
    u = _hover_all(w)
    u[0] = np.array([0.0, 0.0, 0.0, 0.0])  # no thrust: it falls
    w.advance(np.zeros(2), u, [])
    assert w.x[0, 2] == 0.0


def _check_step_measurements(w: World, m: Measurements, observers, n_per_step, t0):
    M = len(w.names)
    for obs in observers:
        times = [t for t, _ in m.leader[obs]]
        assert len(times) == n_per_step
        np.testing.assert_allclose(times, t0 + w.cfg.scenario.dt * np.arange(1, n_per_step + 1)
                                   / n_per_step, atol=1e-12)
        fm = m.followers[obs]
        assert len(fm) == n_per_step * (M - 1)
        assert obs not in {name for _, name, _ in fm}  # nobody measures itself


def test_measurements_per_step_at_20_substeps():
    w = _world(OFF, "plant.substeps=20", "predictor.meas_rate=20")
    obs = ["f1", "f4"]
    _, _, m = w.advance(np.zeros(2), _hover_all(w), obs)
    _check_step_measurements(w, m, obs, 4, 0.0)  # meas_rate 20 Hz * dt 0.2 s
    _, _, m = w.advance(np.zeros(2), _hover_all(w), obs)
    _check_step_measurements(w, m, obs, 4, 0.2)


def test_measurements_per_step_at_20_hz():
    w = _world(OFF, "plant.substeps=20", "predictor.meas_rate=20")
    obs = ["f2"]
    _, _, m = w.advance(np.zeros(2), _hover_all(w), obs)
    _check_step_measurements(w, m, obs, 4, 0.0)


@pytest.mark.parametrize("rate", [1.0, 30.0])
def test_measurement_rates_that_do_not_divide_the_step_are_refused(rate):
    with pytest.raises(ConfigError, match=r"predictor\.meas_rate"):
        _world(OFF, f"predictor.meas_rate={rate}")


def test_noise_free_measurements_are_the_truth():
    w = _world(OFF, "plant.substeps=20", "predictor.sigma_p=0", "predictor.sigma_psi=0",
               "leader.speed=1.0", "leader.heading=0.3")
    _, _, m = w.advance(np.array([77.6, 0.0]), _hover_all(w), ["f3"])
    t, z = m.leader["f3"][-1]
    assert t == pytest.approx(0.2)
    np.testing.assert_allclose(z, w.xl[:3], atol=1e-15)
    last = {name: p for _, name, p in m.followers["f3"][-5:]}
    for j, name in enumerate(w.names):
        if name != "f3":
            np.testing.assert_allclose(last[name], w.x[j, :3], atol=1e-15)


def test_landed_followers_ride_the_deck():
    w = _world(OFF, "leader.speed=1.0", "leader.heading=0.7")
    w.x[2, :3] = [1.0, -0.5, 0.05]  # on the deck at (1, -0.5) from the centre
    w.x[2, 3:] = 0.0
    w.land(2)
    p0, c0 = w.x[2, :3].copy(), w.platform_centre()
    u = _hover_all(w)
    del u[2]  # a landed follower gets no input
    for _ in range(5):
        fine_p, fine_pl, _ = w.advance(np.array([77.6, 0.0]), u, [])
    shift = w.platform_centre() - c0
    assert np.linalg.norm(shift) == pytest.approx(1.0, abs=1e-6)  # 1 s at 1 m/s
    np.testing.assert_allclose(shift[:2], [math.cos(0.7), math.sin(0.7)], atol=1e-6)
    np.testing.assert_allclose(w.x[2, :3], p0 + shift, atol=1e-12)
    np.testing.assert_allclose(fine_p[:, 2], fine_pl + (p0 - c0), atol=1e-12)
    np.testing.assert_allclose(w.x[2, 3:5], models.boat_world_velocity(w.xl), atol=1e-12)
    np.testing.assert_array_equal(w.x[2, 5:], 0.0)
    w.land(2)  # landing twice keeps the first offset
    np.testing.assert_allclose(w.landed_offset[2], p0 - c0, atol=1e-12)


def test_warmup_measurements():
    w = _world(OFF, "predictor.sigma_p=0", "predictor.sigma_psi=0", "leader.speed=1.0",
               "plant.substeps=20", "predictor.meas_rate=20")
    x0, xl0 = w.x.copy(), w.xl.copy()
    obs = ["f1", "f2", "f5"]
    m = w.warmup_measurements(obs)
    n = round(w.cfg.predictor.warmup * w.cfg.predictor.meas_rate)
    assert n == 40
    for o in obs:
        times = np.array([t for t, _ in m.leader[o]])
        assert len(times) == n
        assert np.all(times < 0) and np.all(np.diff(times) > 0)
        np.testing.assert_allclose(times, -np.arange(n, 0, -1) / 20.0, atol=1e-12)
        # the boat kept its initial velocity (1 m/s along +x) before t = 0
        zs = np.array([z for _, z in m.leader[o]])
        np.testing.assert_allclose(zs[:, 0], times, atol=1e-12)
        np.testing.assert_allclose(zs[:, 1:], 0.0, atol=1e-12)
        fm = m.followers[o]
        assert len(fm) == n * 5 and all(t < 0 for t, _, _ in fm)
    # and the world is left as it was
    np.testing.assert_array_equal(w.x, x0)
    np.testing.assert_array_equal(w.xl, xl0)
    assert w.t == 0.0


def _run(seed, steps=3, *overrides):
    w = _world(*overrides, seed=seed)
    for _ in range(steps):
        _, _, m = w.advance(np.array([40.0, 5.0]), _hover_all(w), ["f1"])
    return w, m


def test_same_seed_same_run_different_seed_different_run():
    a, ma = _run(1)
    b, mb = _run(1)
    c, _ = _run(2)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.xl, b.xl)
    np.testing.assert_array_equal(ma.leader["f1"][-1][1], mb.leader["f1"][-1][1])
    assert not np.array_equal(a.x, c.x)
    assert not np.array_equal(a.xl, c.xl)


def test_ou_process_stays_within_its_bound():
    rng = np.random.default_rng(4)
    ou = OUProcess(3, sigma=5.0, tau=0.5, bound=0.15, rng=rng)
    vals = np.array([ou.advance(0.02).copy() for _ in range(5000)])
    assert np.abs(vals).max() <= 0.15
    assert np.mean(np.abs(vals) == 0.15) > 0.5  # hard-driven: mostly clipped
    free = OUProcess(1, sigma=0.1, tau=1.0, bound=10.0, rng=rng)
    xs = np.array([free.advance(0.05)[0] for _ in range(40000)])
    # unclipped stationary standard deviation sigma sqrt(tau / 2)
    assert xs.std() == pytest.approx(0.1 * math.sqrt(0.5), rel=0.1)


def test_a_bank_of_ou_processes_draws_the_stream_of_separate_ones():
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    bank = OUProcess((4, 3), sigma=0.3, tau=0.5, bound=0.2, rng=a)
    single = [OUProcess(3, sigma=0.3, tau=0.5, bound=0.2, rng=b) for _ in range(4)]
    for _ in range(50):
        np.testing.assert_array_equal(bank.advance(0.02),
                                      np.array([s.advance(0.02) for s in single]))


def test_measurements_grouped_per_observer_are_the_per_sample_samples():
    """The sim's message groups (boat first, then every other follower, each oldest first)
    hold exactly the samples the one-process runner feeds, in each target's time order."""
    w = _world("plant.substeps=20")
    obs = ["f2", "f5"]
    m = w.warmup_measurements(obs)
    _, _, step = w.advance(np.array([77.6, 0.0]), _hover_all(w), obs)
    m.extend(step)
    groups = m.by_observer("leader")
    assert list(groups) == obs
    for o in obs:
        g = groups[o]
        assert [t for t, _, _ in g] == ["leader", *[n for n in w.names if n != o]]
        ts = [t for t, _ in m.leader[o]]
        assert len(ts) > 4 and np.all(np.diff(ts) > 0)
        np.testing.assert_array_equal(g[0][2], ts)
        np.testing.assert_array_equal(g[0][1], np.array([z for _, z in m.leader[o]]))
        for target, z, st in g[1:]:
            rows = [(t, p) for t, n, p in m.followers[o] if n == target]
            np.testing.assert_array_equal(st, [t for t, _ in rows])
            np.testing.assert_array_equal(z, np.array([p for _, p in rows]))
        assert sum(len(st) for _, _, st in g) == len(m.leader[o]) + len(m.followers[o])


def test_measurements_only_by_the_fleets_followers():
    with pytest.raises(ValueError, match="observers must be followers"):
        _world().measure(["leader"])


def test_world_disturbances_respect_their_bounds():
    w = _world("disturbance.boat_sigma=5.0", "disturbance.quad_sigma=50.0")
    dc = w.cfg.disturbance
    for _ in range(5):
        xl0, x0 = w.xl.copy(), w.x.copy()
        w.advance(np.zeros(2), _hover_all(w), [])
        # a boat at rest drifts only with the bounded current
        assert np.all(np.abs(w.xl[:2] - xl0[:2]) <= dc.boat_bound * 0.2 + 1e-12)
        np.testing.assert_array_equal(w.xl[2:], 0.0)
        # hovering quadrotors: a velocity change of at most quad_bound * dt per axis
        assert np.all(np.abs(w.x[:, 3:6] - x0[:, 3:6]) <= dc.quad_bound * 0.2 + 1e-9)
    assert np.abs(w.xl[:2]).max() > 0.0 and np.abs(w.x[:, 3:6]).max() > 0.0  # they act
    assert np.abs(w.boat_dist.value).max() <= dc.boat_bound
    assert np.abs(w.quad_dist.value).max() <= dc.quad_bound


def test_ou_process_has_no_world_methods():
    assert not hasattr(OUProcess, "warmup_measurements")
