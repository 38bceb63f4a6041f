"""Algorithm 1 pieces: starts, landing spots, references, the landing test, Theorem 2."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from agents.config import load_config
from agents.rendezvous import (
    follower_names,
    follower_reference,
    has_landed,
    landing_error,
    landing_spots,
    sequential_order,
    start_positions,
    theorem2,
)


def _cfg(m, *extra):
    return load_config(overrides=[f"scenario.followers={m}", *extra])


def test_start_positions_paper_m6(default_cfg):
    p = start_positions(default_cfg)
    assert p.shape == (6, 3)
    for i in range(1, 7):
        a = 2 * i * math.pi / 6
        np.testing.assert_allclose(p[i - 1], [5 * math.cos(a), 5 * math.sin(a), 10.0],
                                   atol=1e-12)
    np.testing.assert_allclose(p[5], [5.0, 0.0, 10.0], atol=1e-12)  # f6 at angle 2 pi


@pytest.mark.parametrize("m", [6, 4])
def test_landing_spots_opposite_the_start(m):
    cfg = _cfg(m)
    starts, spots = start_positions(cfg), landing_spots(cfg)
    assert spots.shape == (m, 3)
    np.testing.assert_allclose(np.linalg.norm(spots[:, :2], axis=1), 1.5, atol=1e-12)
    np.testing.assert_array_equal(spots[:, 2], 0.0)
    for i in range(m):
        a = 2 * (i + 1) * math.pi / m + math.pi
        np.testing.assert_allclose(spots[i, :2], [1.5 * math.cos(a), 1.5 * math.sin(a)],
                                   atol=1e-12)
        # diagonally opposite: the spot direction is minus the start direction
        u_start = starts[i, :2] / np.linalg.norm(starts[i, :2])
        np.testing.assert_allclose(spots[i, :2] / 1.5, -u_start, atol=1e-12)
    # Assumption 1: spots at least R apart (M = 6: chord 1.5; M = 4: 1.5 sqrt 2)
    d = [np.linalg.norm(a - b) for a, b in itertools.combinations(spots, 2)]
    assert min(d) >= cfg.safety.R
    assert min(d) == pytest.approx(1.5 if m == 6 else 1.5 * math.sqrt(2), abs=1e-12)
    # and every spot is r_safe inside the platform
    assert np.all(np.linalg.norm(spots[:, :2], axis=1) + cfg.platform.r_safe
                  <= cfg.platform.radius + 1e-12)


def test_landing_spots_nearest_share_the_start_angle():
    cfg = _cfg(6, "platform.assignment=nearest")
    starts, spots = start_positions(cfg), landing_spots(cfg)
    np.testing.assert_allclose(spots[:, :2], starts[:, :2] * 1.5 / 5.0, atol=1e-12)


@pytest.mark.parametrize("assignment", ["opposite", "nearest"])
def test_single_follower_lands_on_the_centre(assignment):
    cfg = _cfg(1, f"platform.assignment={assignment}")
    np.testing.assert_array_equal(landing_spots(cfg), np.zeros((1, 3)))
    np.testing.assert_allclose(start_positions(cfg), [[5.0, 0.0, 10.0]], atol=1e-12)


def test_follower_names_and_sequential_order():
    assert follower_names(3) == ["f1", "f2", "f3"]
    assert sequential_order(["f10", "f2", "f1", "f9"]) == ["f1", "f2", "f9", "f10"]


def test_follower_reference():
    lp = np.array([[0.0, 0.0, 0.0], [0.2, 0.1, 0.0]])
    lv = np.array([[1.0, 0.5, 0.0], [1.0, 0.5, 0.0]])
    spot = np.array([1.5, 0.0, 0.0])
    ref = follower_reference(lp, lv, spot, use_leader_velocity=True)
    assert ref.shape == (2, 9)
    np.testing.assert_allclose(ref[:, :3], lp + spot)
    np.testing.assert_allclose(ref[:, 3:6], lv)
    np.testing.assert_array_equal(ref[:, 6:], 0.0)
    paper = follower_reference(lp, lv, spot, use_leader_velocity=False)
    np.testing.assert_array_equal(paper[:, 3:], 0.0)  # the paper's zero-velocity reference


def test_landing_error_and_has_landed():
    spot = np.array([1.5, 0.0, 0.0])
    boat = np.array([10.0, -2.0, 0.0])
    p = np.array([11.5 + 0.03, -2.0 + 0.04, 0.0, 9.0, 9.0, 9.0, 0, 0, 0])  # 5 cm off
    assert landing_error(p, boat, spot) == pytest.approx(0.05, abs=1e-12)
    assert has_landed(p, boat, spot, eps=0.1)
    assert has_landed(p, boat, spot, eps=0.05 + 1e-12)
    assert not has_landed(p, boat, spot, eps=0.049)
    # the sign of Algorithm 1 line 4 is fixed: p - (z_l + c), not p - (z_l - c)
    assert landing_error(np.array([8.5, -2.0, 0.0]), boat, spot) == pytest.approx(3.0)
    # hovering at the funnel height over the spot (0.036 m) counts for the paper's eps
    assert has_landed(np.array([11.5, -2.0, 0.036]), boat, spot, eps=0.1)


def test_theorem2_paper_numbers(default_cfg):
    holds, bound, d = theorem2(default_cfg, 0.06)
    assert holds
    assert bound == pytest.approx(1 / 5.9915, abs=1e-4)
    assert d == pytest.approx(math.sqrt(5.9915 * 0.06), abs=1e-4)
    holds, bound2, d2 = theorem2(default_cfg, 0.2)
    assert not holds and bound2 == bound
    assert d2 == pytest.approx(math.sqrt(5.9915 * 0.2), abs=1e-4)
    assert theorem2(default_cfg, -1.0)[2] == 0.0  # negative lambda clipped


def test_theorem2_single_follower_uses_r_safe():
    holds, bound, _ = theorem2(_cfg(1), 0.5)
    assert bound == pytest.approx((2.5 - 0.5) ** 2 / 5.9915, abs=1e-4)  # 0.668
    assert holds
