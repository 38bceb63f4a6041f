"""The boat: its controller in closed loop with the world's boat (its drift included), and the
followers' filter of it."""

from __future__ import annotations

import numpy as np
import pytest

from agents.config import load_config
from agents.leader import LeaderAgent
from agents.ocp import leader_reference
from sim.world.plant import World

# a slow boat on a gentle turn in a strong current (drift bounds x1.5): where an
# underactuated hull's position tracking is weakest
SLOW_TURN = ["leader.speed=0.17", "leader.heading=0.51", "leader.turn_rate=0.071",
             "disturbance.boat_sigma=0.03", "disturbance.boat_bound=0.3"]


def _fly(over: list[str], steps: int = 60, seed: int = 7) -> tuple[np.ndarray, np.ndarray]:
    cfg = load_config(overrides=over, seed=seed)
    world, lead = World(cfg, np.random.default_rng(seed)), LeaderAgent(cfg)
    sub, dt = cfg.plant.substeps, cfg.scenario.dt
    us, xs = [], []
    for t in range(steps):
        out = lead.step(t, world.xl.copy())
        assert out.mode == "optimal", (t, out.mode)
        us.append(out.u)
        xs.append(world.xl.copy())
        for _ in range(sub):
            world._boat_substep(out.u, dt / sub)
    return np.array(us), np.array(xs)


def _tracking(cfg, xs: np.ndarray) -> np.ndarray:
    """Distance from the reference after the first 2 s (the start's transient)."""
    ref = np.array([leader_reference(cfg, t * cfg.scenario.dt)[0, :2] for t in range(len(xs))])
    return np.linalg.norm(xs[10:, :2] - ref[10:], axis=1)


@pytest.mark.parametrize("seed", [7, 11])
def test_a_slow_boat_in_a_current_keeps_its_thrust_smooth(seed):
    """No step switches an input across half its range or more, and no input rests on its
    bound, where the paper's cost (no weight on the inputs) switches the thrust between its
    bounds from one step to the next on the same boat and current; the path is followed as
    closely (median distance within 1.5 times the paper cost's)."""
    cfg = load_config(overrides=SLOW_TURN)
    bound = np.array([cfg.leader.tau_x_max, cfg.leader.tau_n_max])
    us, xs = _fly(SLOW_TURN, seed=seed)
    assert np.max(np.abs(np.diff(us, axis=0)) / bound) < 1.0
    assert np.all(np.abs(us) < 0.98 * bound)
    paper_us, paper_xs = _fly([*SLOW_TURN, "leader.r_rate=[0.0, 0.0]"], seed=seed)
    assert np.max(np.abs(np.diff(paper_us[:, 0])) / bound[0]) > 1.0  # it chatters
    assert np.median(_tracking(cfg, xs)) <= 1.5 * np.median(_tracking(cfg, paper_xs))


def test_the_boat_filter_covers_the_current_it_is_told_of():
    """The filter's surge and sway noise: the hull's own plus the current's intensity squared
    (the paper scenario's current gives the density it always had, 5e-4 m^2/s^3)."""
    from agents.follower import boat_velocity_noise

    assert boat_velocity_noise(load_config()) == (5e-4, 5e-4)
    rough = load_config(overrides=["disturbance.boat_sigma=0.04"])
    assert boat_velocity_noise(rough) == pytest.approx((1e-4 + 0.04**2, 1e-4 + 0.04**2))
    calm = load_config(overrides=["disturbance.enabled=false"])
    assert boat_velocity_noise(calm) == (1e-4, 1e-4)
