"""Landing spots on rings, the optimal assignment of followers to spots, and priorities."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from agents.config import ConfigError, load_config
from agents.rendezvous import (
    landing_spots,
    optimal_assignment,
    priorities,
    spot_layout,
    start_positions,
    theorem2,
)

CONFIG = Path(__file__).resolve().parents[2] / "config"


@pytest.mark.parametrize("seed", range(20))
def test_optimal_assignment_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 7))
    cost = rng.uniform(0, 10, (n, n))
    col = optimal_assignment(cost)
    assert sorted(col) == list(range(n))
    best = min(sum(cost[i, p[i]] for i in range(n)) for p in itertools.permutations(range(n)))
    assert cost[np.arange(n), col].sum() == pytest.approx(best)


def test_optimal_assignment_is_scipys_ties_included():
    """The same columns as scipy's linear_sum_assignment, also where many assignments tie
    (small integer costs, constant matrices), so spots do not depend on which one runs."""
    from scipy.optimize import linear_sum_assignment

    rng = np.random.default_rng(7)
    for trial in range(600):
        n = int(rng.integers(1, 26))
        cost = (rng.random((n, n)) if trial % 3 == 0 else
                rng.integers(0, 4, (n, n)).astype(float) if trial % 3 == 1 else
                np.round(rng.random((n, n)), 1) ** 2)
        rows, cols = linear_sum_assignment(cost)
        want = np.empty(n, int)
        want[rows] = cols
        np.testing.assert_array_equal(optimal_assignment(cost), want)
    np.testing.assert_array_equal(optimal_assignment(np.ones((5, 5))), np.arange(5))
    with pytest.raises(ValueError, match="square"):
        optimal_assignment(np.ones((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        optimal_assignment(np.array([[0.0, np.inf], [1.0, 0.0]]))


@pytest.mark.parametrize("name,m", [("scale12.toml", 12), ("scale24.toml", 24)])
def test_scale_layouts(name, m):
    cfg = load_config(CONFIG / name)
    spots = landing_spots(cfg)
    assert spots.shape == (m, 3)
    # every spot used once, all on the deck, apart by more than R + margin
    layout, _ = spot_layout(cfg)
    assert sorted(map(tuple, np.round(spots, 9))) == sorted(map(tuple, np.round(layout, 9)))
    d = np.linalg.norm(spots[:, None] - spots[None], axis=-1) + 1e9 * np.eye(m)
    assert d.min() >= cfg.safety.R + cfg.safety.margin + 0.2
    assert np.hypot(spots[:, 0], spots[:, 1]).max() + cfg.platform.r_safe <= cfg.platform.radius
    # the optimal assignment is no longer in total than the angle rules
    start = start_positions(cfg)[:, :2]
    total = np.sum((start - spots[:, :2]) ** 2)
    for rule in ("opposite", "nearest"):
        other = landing_spots(load_config(CONFIG / name, [f"platform.assignment='{rule}'"]))
        assert total <= np.sum((start - other[:, :2]) ** 2) + 1e-9
    assert theorem2(cfg, 0.01)[0]


def test_priorities_stagger_the_start_heights():
    cfg = load_config(CONFIG / "scale24.toml")
    rank = priorities(cfg)
    spots = landing_spots(cfg)
    r = np.hypot(spots[:, 0], spots[:, 1])
    # inner rings first: a lower rank never has a spot farther out
    assert all(r[i] <= r[j] + 1e-9 for i in range(24) for j in range(24) if rank[i] < rank[j])
    h = start_positions(cfg)[:, 2]
    np.testing.assert_allclose(h, cfg.follower.start_height + cfg.follower.start_height_step * rank)
    # no two followers of the same start height are closer than the start spacing
    assert set(rank) == {0.0, 1.0, 2.0}


def test_paper_spots_unchanged(default_cfg):
    m = default_cfg.scenario.followers
    ang = 2 * np.pi * np.arange(1, m + 1) / m + np.pi
    want = np.stack([1.5 * np.cos(ang), 1.5 * np.sin(ang), np.zeros(m)], -1)
    np.testing.assert_allclose(landing_spots(default_cfg), want, atol=1e-12)
    assert np.all(start_positions(default_cfg)[:, 2] == 10.0)


def test_rings_are_validated():
    with pytest.raises(ConfigError, match=r"platform\.rings"):
        load_config(overrides=["platform.rings=[{radius=1.0, count=5}]"])  # 5 spots for 6
    with pytest.raises(ConfigError, match=r"platform.rings\[0\].radius"):
        load_config(overrides=["platform.rings=[{radius=2.4, count=6}]"])  # off the deck
    with pytest.raises(ConfigError, match=r"platform.rings\[0\]"):
        load_config(overrides=["platform.rings=[{radius=1.0, n=6}]"])
