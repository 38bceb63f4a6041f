"""A late step on a wall clock finds the next steps' samples already in: it fuses only those
up to its own time and keeps the rest for the steps they belong to, so a filter is never
asked to predict back from a newer sample (which stopped a follower: ValueError)."""

from __future__ import annotations

import numpy as np

from agents.policy import MeasurementFeed


class _Agent:
    def __init__(self) -> None:
        self.seen: dict[str, list[float]] = {}

    def observe_many(self, target: str, stamps: np.ndarray, zs: np.ndarray) -> None:
        prev = self.seen.setdefault(target, [])
        assert not prev or stamps[0] > prev[-1]  # in time order, never twice
        prev.extend(stamps.tolist())


def _group(target: str, t0: float, n: int) -> tuple:
    st = t0 + 0.04 * np.arange(1, n + 1)
    return target, np.zeros((n, 3)) + st[:, None], st


def test_samples_after_the_step_are_held_for_the_next():
    feed, agent = MeasurementFeed(), _Agent()
    # step 6 (t = 1.2 s) planned late: the samples of steps 6 and 7 are in already
    groups = [_group("leader", 1.0, 10), _group("f2", 1.0, 10)]
    feed.feed(agent, groups, until=1.2)
    assert agent.seen["leader"][-1] <= 1.2 + 1e-9 and len(agent.seen["leader"]) == 5
    assert feed.deferred == 10 and sum(g[2].size for g in feed.held) == 10
    feed.feed(agent, [_group("f2", 1.4, 5)], until=1.4)  # step 7 and its own new samples
    assert np.allclose(agent.seen["leader"], 1.0 + 0.04 * np.arange(1, 11))
    assert np.allclose(agent.seen["f2"], 1.0 + 0.04 * np.arange(1, 11))
    assert feed.held and max(agent.seen["f2"]) <= 1.4 + 1e-9
    feed.feed(agent, [], until=2.0)
    assert not feed.held and np.allclose(agent.seen["f2"][-5:], 1.4 + 0.04 * np.arange(1, 6))
    assert feed.deferred == 15  # counted once each, however long held


def test_without_a_step_time_everything_is_fused_at_once():
    feed, agent = MeasurementFeed(), _Agent()
    feed.feed(agent, [_group("leader", 1.0, 10)])
    assert len(agent.seen["leader"]) == 10 and not feed.held and feed.deferred == 0
    feed.feed(agent, [_group("leader", 1.0, 10)])  # a copy: nothing fused twice
    assert len(agent.seen["leader"]) == 10 and feed.duplicates == 10
