"""Algorithm 1 (multiple-follower rendezvous) and Theorem 2, as pure functions.

The loop that calls them lives in the runner (one process) or the daemons; here are the
pieces every caller must agree on: landing spots, references, the landing test, the order
of the sequential first iteration, and the probabilistic landing condition.
"""

from __future__ import annotations

import math

import numpy as np

from agents import models
from agents.config import Config
from agents.constraints import chi2_scale, theorem2_bound

__all__ = [
    "follower_names", "follower_reference", "has_landed", "landing_error", "landing_spots",
    "optimal_assignment", "priorities", "sequential_order", "spot_layout", "start_positions",
    "theorem2",
]


def follower_names(m: int) -> list[str]:
    return [f"f{i}" for i in range(1, m + 1)]


def start_positions(cfg: Config) -> np.ndarray:
    """Paper Sec. VI: p_i = [R0 cos(2 i pi / M), R0 sin(2 i pi / M), h0], i = 1..M. (M, 3).

    With `platform.landing_order = "inner_first"` a follower starts `start_height_step`
    higher per priority rank, so followers do not reach the crowded deck together.
    """
    p = _start_circle(cfg)
    if cfg.platform.landing_order == "inner_first":
        p[:, 2] += cfg.follower.start_height_step * priorities(cfg)
    return p


def _start_circle(cfg: Config) -> np.ndarray:
    m, fc = cfg.scenario.followers, cfg.follower
    ang = 2 * np.pi * np.arange(1, m + 1) / m
    return np.stack([fc.start_radius * np.cos(ang), fc.start_radius * np.sin(ang),
                     np.full(m, fc.start_height)], -1)


def spot_layout(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """Every landing spot (M, 3) and its ring index (M,), before assignment.

    The paper's single circle of `spot_radius` (spot i at angle 2 i pi / M), or the rings of
    `platform.rings`, inner first, each equally spaced from its `phase` (rad).
    """
    m, pc = cfg.scenario.followers, cfg.platform
    if not pc.rings:
        ang = 2 * np.pi * np.arange(1, m + 1) / m
        spots = np.zeros((m, 3))
        spots[:, 0], spots[:, 1] = pc.spot_radius * np.cos(ang), pc.spot_radius * np.sin(ang)
        return spots, np.zeros(m, int)
    pts, ring = [], []
    for r_i, rg in enumerate(pc.rings):
        n, rad, ph = int(rg["count"]), float(rg["radius"]), float(rg.get("phase", 0.0))
        a = ph + 2 * np.pi * np.arange(n) / n
        pts.append(np.stack([rad * np.cos(a), rad * np.sin(a), np.zeros(n)], -1))
        ring += [r_i] * n
    return np.vstack(pts), np.asarray(ring, int)


def optimal_assignment(cost: np.ndarray) -> np.ndarray:
    """col[i]: the column assigned to row i, with the least summed cost (square (n, n)).

    The shortest-augmenting-path method (Jonker-Volgenant, O(n^3)) exactly as scipy's
    `linear_sum_assignment` runs it, ties broken the same way (checked against it in the
    tests): importing scipy.optimize costs every agent process half a second at start-up.
    """
    c = np.asarray(cost, float)
    if c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise ValueError(f"cost must be square, got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("cost must be finite")
    n = c.shape[0]
    rows = c.tolist()
    u, v = [0.0] * n, [0.0] * n  # dual potentials of rows and columns
    path, col4row, row4col = [-1] * n, [-1] * n, [-1] * n
    for cur in range(n):
        # reversed, so that a constant cost matrix gives the identity (as scipy)
        remaining = list(range(n - 1, -1, -1))
        left = n
        seen_row, seen_col = [False] * n, [False] * n
        dist = [math.inf] * n
        min_val, i, sink = 0.0, cur, -1
        while sink == -1:  # Dijkstra on reduced costs until a free column is reached
            index, lowest = -1, math.inf
            seen_row[i] = True
            ci, ui = rows[i], u[i]
            for it in range(left):
                j = remaining[it]
                r = min_val + ci[j] - ui - v[j]
                if r < dist[j]:
                    path[j], dist[j] = i, r
                if dist[j] < lowest or (dist[j] == lowest and row4col[j] == -1):
                    lowest, index = dist[j], it
            min_val = lowest
            j = remaining[index]
            if row4col[j] == -1:
                sink = j
            else:
                i = row4col[j]
            seen_col[j] = True
            left -= 1
            remaining[index] = remaining[left]
        u[cur] += min_val
        for r in range(n):
            if seen_row[r] and r != cur:
                u[r] += min_val - dist[col4row[r]]
        for j in range(n):
            if seen_col[j]:
                v[j] -= min_val - dist[j]
        j = sink
        while True:  # flip the augmenting path
            r = path[j]
            row4col[j] = r
            col4row[r], j = j, col4row[r]
            if r == cur:
                break
    return np.asarray(col4row, int)


def _assigned(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """(spot per follower (M, 3), ring index per follower (M,))."""
    m, pc = cfg.scenario.followers, cfg.platform
    spots, ring = spot_layout(cfg)
    if pc.assignment == "optimal":
        d = _start_circle(cfg)[:, None, :2] - spots[None, :, :2]
        col = optimal_assignment(np.einsum("ijk,ijk->ij", d, d))
        return spots[col], ring[col]
    if pc.rings:  # by angle: each follower as close as can be to its rule's angle
        want = 2 * np.pi * np.arange(1, m + 1) / m + (np.pi if pc.assignment == "opposite" else 0)
        have = np.arctan2(spots[:, 1], spots[:, 0])
        d = np.angle(np.exp(1j * (want[:, None] - have[None, :])))
        col = optimal_assignment(d**2)
        return spots[col], ring[col]
    ang = 2 * np.pi * np.arange(1, m + 1) / m
    if pc.assignment == "opposite":
        ang = ang + np.pi
    spots = np.zeros((m, 3))
    spots[:, 0] = pc.spot_radius * np.cos(ang)
    spots[:, 1] = pc.spot_radius * np.sin(ang)
    return spots, ring


def priorities(cfg: Config) -> np.ndarray:
    """Priority rank per follower (M,), 0 lands first: the ring of its spot, inner first.

    Inner spots are reached over the outer ones; landing them first means nobody descends
    past a landed neighbour, and followers bound for different rings reach the deck apart.
    """
    return _assigned(cfg)[1].astype(float)


def landing_spots(cfg: Config) -> np.ndarray:
    """Offsets c_i from the platform centre (M, 3), one per follower.

    `opposite` (paper): follower i gets the spot diagonally opposite its start, angle
    2 i pi / M + pi. `nearest`: the spot at its own start angle (no crossing). `optimal`:
    the assignment with the least summed squared horizontal start-to-spot distance.
    """
    if cfg.scenario.followers == 1 and not cfg.platform.rings:
        return np.zeros((1, 3))  # a single follower lands on the centre (Theorem 1's setting)
    return _assigned(cfg)[0]


def follower_reference(leader_pos: np.ndarray, leader_vel: np.ndarray, spot: np.ndarray,
                       use_leader_velocity: bool) -> np.ndarray:
    """x_r,i(k) = [p_l(k) + c_i, v, 0]: (N+1, 9) from the leader track (N+1, 3) each.

    The paper's reference has zero velocity; `use_leader_velocity` ([choice]) asks the
    follower to match the deck's velocity instead, so a moving deck does not drag it behind.
    """
    ref = np.zeros((leader_pos.shape[0], models.Q_NX))
    ref[:, models.QPOS] = leader_pos + spot
    if use_leader_velocity:
        ref[:, models.QVEL] = leader_vel
    return ref


def landing_error(p: np.ndarray, leader_pos0: np.ndarray, spot: np.ndarray) -> float:
    """||p_i - (z_l + c_i)||, m (Algorithm 1 line 4, with the sign slip fixed)."""
    target = np.asarray(leader_pos0)[models.QPOS] + spot
    return float(np.linalg.norm(np.asarray(p)[models.QPOS] - target))


def has_landed(p: np.ndarray, leader_pos0: np.ndarray, spot: np.ndarray, eps: float) -> bool:
    return landing_error(p, leader_pos0, spot) <= eps


def sequential_order(names: list[str]) -> list[str]:
    """Order of the sequential first iteration: by follower index."""
    return sorted(names, key=lambda n: int(n[1:]))


def theorem2(cfg: Config, lam_max: float) -> tuple[bool, float, float]:
    """Theorem 2 with the paper's rim form: (holds, bound on lambda_max, worst-case offset d).

    d = sqrt(s lambda_max) is the worst-case error of the estimated platform position at
    confidence p; the landing is p-safe when the spot plus d stays inside the platform.
    """
    pc = cfg.platform
    outer = max((float(r["radius"]) for r in pc.rings), default=pc.spot_radius)
    bound = theorem2_bound(pc.radius, outer if cfg.scenario.followers > 1 else 0.0,
                           pc.r_safe, cfg.safety.p)
    d = math.sqrt(chi2_scale(cfg.safety.p) * max(lam_max, 0.0))
    return bool(lam_max < bound), bound, d
