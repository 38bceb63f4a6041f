"""Resting on the deck (agents/follower.py `_on_deck`): a silent neighbour at rest on a moving
deck is followed as riding it at every step, although its filter's velocity wanders with the
measurement noise; one skimming low over the deck towards its spot is not."""

from __future__ import annotations

import numpy as np
import pytest

from agents.config import load_config
from agents.follower import FollowerAgent
from agents.rendezvous import landing_spots

DT = 0.2
RATE = 25  # measurements per second, as the world sends them
WARM = 10  # steps of measurements before the filters have settled
BOAT_V = np.array([1.2, 0.6])  # m/s, heading along it


@pytest.fixture(scope="module")
def cfg():
    return load_config(overrides=["solver.codegen=false"], seed=0)


def _sources(cfg, skim: float, seed: int, steps: int = 40,
             agent: FollowerAgent | None = None) -> list[str]:
    """The source f1 gives f2 at every step: f2 on the deck 1.2 m off its centre,
    moving over it at `skim` m/s; f1's measurements of both as noisy as the world's."""
    rng = np.random.default_rng(seed)
    names = [f"f{i + 1}" for i in range(cfg.scenario.followers)]
    agent = agent or _f1(cfg)
    heading = float(np.arctan2(BOAT_V[1], BOAT_V[0]))
    sp, spsi = cfg.predictor.sigma_p, cfg.predictor.sigma_psi
    out = []
    for t in range(steps):
        ts = t * DT + np.arange(-RATE * DT + 1, 1) / RATE
        for s in ts:
            boat = np.array([*(BOAT_V * s), heading])
            agent.observe_leader(float(s), boat + rng.normal(0, [sp, sp, spsi]))
        f2 = np.stack([[*(BOAT_V * s + [-1.2 + skim * s, 0.3]), 0.0] for s in ts])
        agent.observe_many("f2", ts, f2 + rng.normal(0, sp, f2.shape))
        for other in names[2:]:  # the others far away, hovering
            far = [30.0 + 5 * names.index(other), 0.0, 10.0]
            agent.observe_many(other, ts, np.tile(far, (ts.size, 1)))
        out.append(agent.track("f2", t)[1])
    return out


def _f1(cfg) -> FollowerAgent:
    names = [f"f{i + 1}" for i in range(cfg.scenario.followers)]
    return FollowerAgent(cfg, "f1", landing_spots(cfg)[0], names[1:])


@pytest.mark.parametrize("seed", range(5))
def test_a_neighbour_at_rest_on_the_moving_deck_rides_it_at_every_step(cfg, seed):
    # (its filter's own velocity, judged alone, took it for moving at 1-9 of these 30 steps)
    src = _sources(cfg, skim=0.0, seed=seed)
    assert set(src[WARM:]) == {"deck"}, src


@pytest.mark.parametrize("seed", range(3))
def test_a_neighbour_skimming_over_the_deck_is_not_taken_for_resting(cfg, seed):
    src = _sources(cfg, skim=0.6, seed=seed)
    assert "deck" not in src[WARM:], src


@pytest.mark.parametrize(("skim", "src"), [(0.0, "deck"), (0.6, "ekf")])
def test_a_resting_neighbour_is_avoided_over_the_whole_horizon(cfg, skim, src):
    """Resting, it rides the deck: its track is as tight at the horizon's end as now, so it
    is avoided at every step, like a dead neighbour's failsafe track; one flying and known
    from the EKF only is avoided over the first steps alone (its set beyond would swallow
    the platform; the receding horizon replans)."""
    agent = _f1(cfg)
    steps = 30
    assert _sources(cfg, skim=skim, seed=0, steps=steps, agent=agent)[-1] == src
    t = steps - 1
    x = np.zeros(9)
    x[:3] = [*(BOAT_V * t * DT + [1.0, -1.0]), 2.0]  # f1 above the deck, beside f2
    lead, _ = agent.track("leader", t)
    _, rad, _, sources, _ = agent._constraints(t, x, x, lead, None)
    assert sources["f2"] == src
    avoided = (rad[0] > 0).all(axis=1)  # (N,): at every point of the step
    first = max(cfg.safety.predicted_steps, cfg.safety.cell_steps)
    assert avoided[:first].all(), avoided
    assert cfg.scenario.horizon > first
    assert avoided[first:].all() if src == "deck" else not avoided[first:].any(), avoided
