"""Funnel h_C, the scaled inter-agent distance and the probabilistic tightening numbers."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from agents.constraints import (
    chi2_scale,
    funnel_slope,
    h_c,
    intersample_cut,
    scaled_distance,
    theorem2_bound,
    tightened_radius,
)

H_S, BETA, R = 2.0, 1.0, 2.5  # the paper's funnel


def _h_c_ca(p, centre, h_s=H_S, beta=BETA, r=R) -> float:
    ps, cs = ca.SX.sym("p", 3), ca.SX.sym("c", 2)
    f = ca.Function("h", [ps, cs], [h_c(ps, cs, h_s, beta, r, lib=ca)])
    return float(f(np.asarray(p, float), np.asarray(centre, float)[:2]))


def test_h_c_at_the_centre():
    for z in (0.0, 0.3, 4.0):
        expect = z - H_S / (1.0 + math.exp(BETA * R * R))
        assert h_c([1.0, -2.0, z], [1.0, -2.0], H_S, BETA, R) == pytest.approx(expect, abs=1e-14)
    assert h_c([0, 0, 0], [0, 0], H_S, BETA, R) == pytest.approx(-0.0038535, abs=1e-7)


def test_h_c_on_the_rim_is_half_height():
    for ang in np.linspace(0, 2 * np.pi, 7):
        p = [3.0 + R * math.cos(ang), R * math.sin(ang), 1.7]
        assert h_c(p, [3.0, 0.0], H_S, BETA, R) == pytest.approx(1.7 - H_S / 2, abs=1e-12)


def test_h_c_at_a_landing_spot():
    # 1.5 m from the centre: d^2 - r^2 = 2.25 - 6.25 = -4  ->  z - 2 / (1 + e^4)
    p = [1.5 * math.cos(0.4), 1.5 * math.sin(0.4), 0.2]
    assert h_c(p, [0.0, 0.0], H_S, BETA, R) == pytest.approx(0.2 - 2 / (1 + math.e**4),
                                                             abs=1e-13)
    assert 2 / (1 + math.e**4) == pytest.approx(0.03597, abs=1e-5)


def test_h_c_far_away_is_flat_at_h_s_without_overflow():
    # exp(-beta (d^2 - r^2)) underflows / the clipped exponent never overflows into a warning
    assert h_c([1e4, 0, 3.0], [0, 0], H_S, BETA, R) == pytest.approx(3.0 - H_S, abs=1e-12)
    assert h_c([0.0, 0, 3.0], [0, 0], H_S, 100.0, R) == pytest.approx(3.0, abs=1e-12)


def test_h_c_is_vectorised_over_leading_axes():
    p = np.array([[0, 0, 1.0], [2.5, 0, 1.0], [0, 1.5, 1.0]])
    got = h_c(p, np.zeros((3, 2)), H_S, BETA, R)
    np.testing.assert_allclose(got, [1 - 2 / (1 + math.exp(6.25)), 0.0, 1 - 2 / (1 + math.e**4)],
                               atol=1e-13)


def test_h_c_numpy_and_casadi_agree():
    rng = np.random.default_rng(7)
    for _ in range(30):
        p = rng.uniform([-6, -6, 0], [6, 6, 5])
        c = rng.uniform(-2, 2, 2)
        beta = rng.uniform(0.2, 3.0)
        got_np = h_c(p, c, H_S, beta, R)
        assert _h_c_ca(p, c, beta=beta) == pytest.approx(got_np, abs=1e-12)


def test_scaled_distance_known_offsets():
    assert scaled_distance([0, 0, 0], [3, 4, 0], c_z=2.0) == pytest.approx(5.0)
    assert scaled_distance([0, 0, 1], [0, 0, 0], c_z=2.0) == pytest.approx(2.0)
    assert scaled_distance([1, 2, 3], [1 + 1, 2 + 2, 3 + 1], c_z=2.0) == pytest.approx(3.0)
    assert scaled_distance([0, 0, 0], [1, 1, 1]) == pytest.approx(math.sqrt(3))
    got = scaled_distance(np.zeros((2, 3)), np.array([[0, 0, 0.5], [2, 0, 0]]), c_z=2.0)
    np.testing.assert_allclose(got, [1.0, 2.0])


def test_scaled_distance_numpy_and_casadi_agree():
    a, b = ca.SX.sym("a", 3), ca.SX.sym("b", 3)
    f = ca.Function("d", [a, b], [scaled_distance(a, b, c_z=2.0, lib=ca)])
    rng = np.random.default_rng(3)
    for _ in range(10):
        pi, pj = rng.normal(size=3), rng.normal(size=3)
        assert float(f(pi, pj)) == pytest.approx(scaled_distance(pi, pj, c_z=2.0), abs=1e-14)


def test_chi2_scale():
    assert chi2_scale(0.95) == pytest.approx(5.991, abs=1e-3)
    assert chi2_scale(0.95) == pytest.approx(-2 * math.log(0.05), rel=1e-14)
    assert chi2_scale(1 - math.exp(-1)) == pytest.approx(2.0, abs=1e-14)


def test_tightened_radius():
    s = chi2_scale(0.95)
    lam = np.array([0.0, 0.04, 0.06, -0.3])
    got = tightened_radius(1.0, lam, 0.95, margin=0.1)
    np.testing.assert_allclose(got, 1.1 + np.sqrt(s * np.array([0.0, 0.04, 0.06, 0.0])),
                               atol=1e-14)
    assert got[-1] == pytest.approx(1.1)  # negative lambda clipped to 0
    assert float(tightened_radius(1.0, 1.0 / s, 0.95)) == pytest.approx(2.0)


def test_theorem2_bound():
    assert theorem2_bound(2.5, 1.5, 0.5, 0.95) == pytest.approx(1 / 5.991, abs=1e-4)
    assert theorem2_bound(2.5, 1.5, 0.5, 0.95) == pytest.approx(0.1669, abs=1e-4)
    # single follower at the centre: r_safe + sqrt(s lam) < r
    assert theorem2_bound(2.5, 0.0, 0.5, 0.95) == pytest.approx(4.0 / chi2_scale(0.95))


def test_intersample_cut():
    assert intersample_cut(1.0, 5.6, 0.2) == pytest.approx(1 - math.sqrt(1 - 0.56**2), abs=1e-14)
    assert intersample_cut(1.0, 0.0, 0.2) == 0.0
    assert intersample_cut(1.0, 20.0, 0.2) == 1.0  # path passes through the centre


def _outside(p, centre, rad, c_z=1.0):
    return scaled_distance(p, centre, c_z) >= rad - 1e-9


def test_cells_of_two_unheard_followers_are_apart_by_twice_the_buffer():
    """What i may reach and what j may reach (each by its own rule) never come within
    2 buffer, in the scaled metric, near the pair; the planes are parallel."""
    from agents.constraints import cell_sphere

    rng = np.random.default_rng(3)
    for _ in range(50):
        pi, pj = rng.uniform(-5, 5, 3), rng.uniform(-5, 5, 3)
        if scaled_distance(pi, pj, 2.0) < 2.5:
            continue
        ci, ri = cell_sphere(pi, pj, 0.55, 2.0, 0.35)
        cj, rj = cell_sphere(pj, pi, 0.55, 2.0, 0.35)
        # sample points near the pair; keep those each may occupy
        pts = 0.5 * (pi + pj) + rng.uniform(-4, 4, (4000, 3))
        a = pts[_outside(pts, ci, ri, 2.0)]
        b = pts[_outside(pts, cj, rj, 2.0)]
        assert len(a) and len(b)
        d = scaled_distance(a[:, None, :][:200], b[None, :, :][:, :200], 2.0)
        assert d.min() >= 2 * 0.55 - 0.02
        assert _outside(pi, ci, ri, 2.0) and _outside(pj, cj, rj, 2.0)


def test_a_head_on_cell_leans_to_the_right():
    """j ahead on +x: i may go forward on its right (-y) side, not on its left."""
    from agents.constraints import cell_sphere

    c, r = cell_sphere(np.zeros(3), np.array([4.0, 0.0, 0.0]), 0.5, 1.0, 0.35)
    assert _outside(np.array([2.0, -1.5, 0.0]), c, r)
    assert not _outside(np.array([2.0, 1.5, 0.0]), c, r)


def test_inside_the_buffer_the_plane_is_where_the_follower_stands():
    from agents.constraints import cell_sphere

    pi, pj = np.zeros(3), np.array([0.6, 0.0, 0.0])
    c, r = cell_sphere(pi, pj, 0.55, 1.0, 0.0)
    assert _outside(pi, c, r)  # satisfiable now
    assert not _outside(np.array([0.05, 0.0, 0.0]), c, r)  # but no closer


def test_funnel_slope_is_the_gradient_of_the_funnel_across_the_ground():
    """|grad_xy| of the funnel's height, numpy and casadi alike: a vehicle within e of a
    point across the ground is above the funnel by h_c - e * slope, to first order."""
    rng = np.random.default_rng(3)
    h_s, beta, r = 2.1, 1.0, 2.5
    p = ca.SX.sym("p", 3)
    c = ca.SX.sym("c", 2)
    f_ca = ca.Function("s", [p, c], [funnel_slope(p, c, h_s, beta, r, lib=ca)])
    for _ in range(40):
        pt = np.r_[rng.uniform(-4.0, 4.0, 2), rng.uniform(0.0, 3.0)]
        ctr = rng.uniform(-0.5, 0.5, 2)
        e = 1e-6
        grad = [(h_c(pt + e * ax, ctr, h_s, beta, r) - h_c(pt - e * ax, ctr, h_s, beta, r))
                / (2 * e) for ax in np.eye(3)[:2]]
        slope = float(funnel_slope(pt, ctr, h_s, beta, r))
        assert slope == pytest.approx(math.hypot(*grad), rel=1e-5, abs=1e-8)
        assert float(f_ca(pt, ctr)) == pytest.approx(slope, rel=1e-6, abs=1e-6)
        # the worst horizontal displacement of 1 mm costs what the slope says, to first
        # order (the funnel's curvature, a few per metre at the rim, is the rest)
        for ang in np.linspace(0.0, 2 * np.pi, 16, endpoint=False):
            q = pt + 1e-3 * np.array([np.cos(ang), np.sin(ang), 0.0])
            assert h_c(q, ctr, h_s, beta, r) >= h_c(pt, ctr, h_s, beta, r) - 1e-3 * slope - 5e-6
    # steep at the rim, nearly flat at a landing spot and far out
    assert funnel_slope(np.array([2.5, 0.0, 0.0]), np.zeros(2), h_s, beta, r) > 2.0
    assert funnel_slope(np.array([1.5, 0.0, 0.0]), np.zeros(2), h_s, beta, r) < 0.15
    assert funnel_slope(np.array([8.0, 0.0, 0.0]), np.zeros(2), h_s, beta, r) < 1e-6
