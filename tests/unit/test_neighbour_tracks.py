"""A follower's tracks of all its neighbours at once are the tracks of each, to the bit."""

from __future__ import annotations

import numpy as np
import pytest

from agents.collection import ReceivedPlan
from agents.config import load_config
from agents.follower import FollowerAgent
from agents.rendezvous import landing_spots

DT = 0.2


@pytest.fixture(scope="module")
def cfg():
    return load_config(overrides=["solver.codegen=false"])


def _agent(cfg) -> FollowerAgent:
    names = [f"f{i + 1}" for i in range(cfg.scenario.followers)]
    return FollowerAgent(cfg, "f1", landing_spots(cfg)[0], names[1:])


def _plan(name: str, p0, v, step: int, N: int) -> ReceivedPlan:
    st = np.zeros((N + 1, 9))
    st[:, 0:3] = np.asarray(p0) + np.outer(np.arange(N + 1) * DT, v)
    st[:, 3:6] = v
    return ReceivedPlan(name, step, "follower", st)


def _scene(agent: FollowerAgent, t: int) -> None:
    """f2 with a plan of this step, f3 with one three steps old, f4 measured only, f5 resting
    on the deck, f6 gone (its plan flown out); the boat at rest at the origin."""
    N = agent.N
    flights = {"f2": ((0.0, 5.0, 8.0), (1.0, 0.0, -0.5)), "f3": ((4.0, -3.0, 6.0), (0.0, 1.5, 0.0)),
               "f4": ((-6.0, 2.0, 5.0), (0.8, -0.4, 0.0)), "f5": ((0.4, -0.3, 0.05), (0, 0, 0)),
               "f6": ((3.0, 3.0, 4.0), (-1.0, 0.0, 0.0))}
    for k in range(t + 1):
        agent.observe_leader(k * DT, np.zeros(3))
        for name, (p0, v) in flights.items():
            agent.observe_many(name, np.array([k * DT - 0.1, k * DT]),
                               np.array([np.add(p0, np.multiply(v, k * DT - 0.1)),
                                         np.add(p0, np.multiply(v, k * DT))]))
    agent.receive(_plan("f2", *flights["f2"], t, N))
    agent.receive(_plan("f3", *flights["f3"], t - 3, N))
    agent.receive(_plan("f6", *flights["f6"], t - 1, N))
    agent.set_gone("f6", True, t)


def test_all_neighbours_at_once_are_each_neighbours_track(cfg):
    agent, t = _agent(cfg), 12
    _scene(agent, t)
    batch = agent.neighbour_tracks(t)
    sources = {}
    for name, (tr, src) in zip(agent.neighbours, batch, strict=True):
        one, one_src = agent.track(name, t)
        sources[name] = src
        assert src == one_src, name
        assert tr.age == one.age, name
        for field in ("pos", "vel", "lam", "predicted"):
            np.testing.assert_array_equal(getattr(tr, field), getattr(one, field),
                                          err_msg=f"{name} {field}")
    # every kind of track was compared
    assert sources == {"f2": "plan", "f3": "shift", "f4": "ekf", "f5": "deck", "f6": "flyout"}


def test_a_neighbour_never_measured_fails_as_its_own_track_does(cfg):
    agent = _agent(cfg)
    agent.observe_leader(0.0, np.zeros(3))
    with pytest.raises(RuntimeError, match="before any update"):
        agent.track("f2", 0)
    with pytest.raises(RuntimeError, match="before any update"):
        agent.neighbour_tracks(0)
