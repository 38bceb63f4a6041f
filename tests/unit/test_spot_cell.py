"""The plane between two landing spots keeps a pair apart by the sum of the two offsets from
it: a pair enters that rule only when both are beyond the buffer, and once in, a drift
inside the buffer is held where it stands."""

from __future__ import annotations

import numpy as np
import pytest

from agents.collection import Track
from agents.follower import FollowerAgent, hermite_points


def _still(pos, n: int, lam: float = 0.0) -> Track:
    return Track(pos=np.tile(np.asarray(pos, float), (n, 1)), vel=np.zeros((n, 3)),
                 lam=np.full(n, lam), predicted=np.ones(n, bool), age=None)


def _axis(agent: FollowerAgent):
    """The unit vector from f2's spot to f1's and the spots' midpoint."""
    s1, s2 = agent.spot, agent._spots["f2"]
    n = np.array([*(s1 - s2)[:2], 0.0])
    return n / np.linalg.norm(n), 0.5 * (s1 + s2)


def _cell(agent: FollowerAgent, mine: float, theirs: float, height: float = 0.5):
    """f1 and f2 over a platform at rest at the origin, `mine` and `theirs` m from the plane
    bisecting their spots (each on its own side)."""
    n1 = agent.N + 1
    n, mid = _axis(agent)
    lead = _still(np.zeros(3), n1, 1e-4)
    centre = hermite_points(lead.pos, lead.vel, agent.ocp.fractions, agent.dt)[..., :2]
    up = np.array([0.0, 0.0, height])
    x = np.zeros(9)
    x[:3] = mid + mine * n + up
    return agent._spot_cell("f2", x, _still(mid - theirs * n + up, n1, 1e-4), lead, centre)


def test_a_pair_inside_the_buffer_gets_no_plane(agent):
    buffer = agent.budget.cell_buffer()
    assert _cell(agent, 0.3, 0.75) is None  # I am inside: the positions' rules apply
    assert _cell(agent, 0.75, 0.3) is None  # the neighbour is
    assert _cell(agent, buffer + 0.05, buffer + 0.05) is not None


def test_once_entered_a_drift_inside_the_buffer_is_held_where_it_stands(agent):
    assert _cell(agent, 0.75, 0.75) is not None
    centres, radius = _cell(agent, 0.45, 0.75)
    n, mid = _axis(agent)
    # the plane (the huge sphere's surface) passes 1 cm nearer the bisector than where I stand
    gap = np.linalg.norm(mid + 0.45 * n - centres[0, 0]) - radius
    assert gap == pytest.approx(0.01, abs=2e-3)
    # on the far side of the bisector the rule ends, and a new entry needs the buffer again
    assert _cell(agent, -0.1, 0.75) is None
    assert _cell(agent, 0.45, 0.75) is None
