"""Neighbour selection: a neighbour is left out of the OCP only when none of its constraints
can bind, so the selected problem has the full problem's optimum.

The argument: every trajectory of the OCP's model stays inside `reach_box` (checked here on
solves pushed to the model's limits and on every accepted solve of a recorded paper run); a
neighbour whose every point is farther from that box than its radius therefore has no
constraint that can bind (or be violated), and dropping it leaves the optimum unchanged
(checked by solving both problems on the same numbers).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from support import BIND_TOL, constraint_points, constraint_times

from agents import models
from agents.config import load_config
from agents.follower import (
    FollowerAgent,
    neighbour_gaps,
    reach_box,
    select_neighbours,
)
from agents.ocp import FAR, FollowerOCP
from agents.rendezvous import follower_reference
from sim.runtime.runner import run_inproc

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


def _inside(lo, hi, pts, tol=1e-6) -> bool:
    flat = pts.reshape(-1, 3)
    return bool(np.all(flat >= lo - tol) and np.all(flat <= hi + tol))


@pytest.fixture(scope="module")
def cfg():
    return load_config(overrides=["solver.codegen=false", "safety.selection_margin=0.0",
                                 "solver.max_iter=500"])


@pytest.fixture(scope="module")
def ocp0(cfg):
    return FollowerOCP(cfg, 0)


def test_gaps_and_selection_by_hand():
    lo, hi = np.zeros((2, 3)), np.ones((2, 3))
    nb_pos = np.array([[[[3.0, 0.5, 0.5]], [[1.5, 0.5, 0.5]]],   # 0.5 m from the box at k=1
                       [[[9.0, 9.0, 9.0]], [[9.0, 9.0, 9.0]]]])  # far
    nb_rad = np.full((2, 2, 1), 1.0)
    gaps = neighbour_gaps(lo, hi, nb_pos, nb_rad, 1.0)
    np.testing.assert_allclose(gaps[0], -0.5)
    assert gaps[1] > 0
    nb_rad[0] = 0.0  # a disabled slot never binds
    assert np.isinf(neighbour_gaps(lo, hi, nb_pos, nb_rad, 1.0)[0])
    chosen, over = select_neighbours(np.array([0.3, -0.1, -2.0, -0.5]), 2)
    assert chosen == [1, 2, 3] and over  # never dropped: the caller grows the OCP
    assert select_neighbours(np.array([0.3, -0.1]), 2) == ([1], False)


@pytest.mark.parametrize("seed", range(6))
def test_reach_box_holds_every_extreme_solve(cfg, ocp0, seed):
    """Pushed towards a reference 30 m away in a random direction, the plan stays in the box."""
    rng = np.random.default_rng(seed)
    fc = cfg.follower
    x0 = np.zeros(models.Q_NX)
    x0[:3] = [0.0, 0.0, 10.0]
    x0[3:5] = rng.uniform(-fc.vxy_max, fc.vxy_max, 2)
    x0[5] = rng.uniform(fc.vz_min, fc.vz_max)
    x0[6:8] = rng.uniform(-fc.tilt_max, fc.tilt_max, 2)
    d = rng.normal(size=3)
    d[2] = abs(d[2]) * np.sign(rng.uniform(-1, 1))
    target = x0[:3] + 30 * d / np.linalg.norm(d)
    target[2] = max(target[2], 0.0)
    N = ocp0.N
    lead = np.repeat(target[None], N + 1, 0)
    xref = follower_reference(lead, np.zeros((N + 1, 3)), np.zeros(3), False)
    centre = np.full((N, len(ocp0.fractions), 2), 500.0)  # the funnel far away
    ocp0.reset_warm_start()
    sol = ocp0.solve(x0, xref, centre, np.zeros((0, N, 2, 3)), np.zeros((0, N, 2)))
    assert sol.ok, sol.solver_status
    lo, hi = reach_box(x0, cfg, constraint_times(ocp0).ravel())
    assert _inside(lo, hi, constraint_points(ocp0, sol.states), tol=0.02)
    # and the box is not loose by orders of magnitude: the solve reaches a good part of it
    moved = np.abs(sol.states[-1, :3] - x0[:3]).max()
    assert moved > 0.4 * np.abs(np.r_[hi[-1] - x0[:3], x0[:3] - lo[-1]]).max()


class _Recording(FollowerAgent):
    """A follower that keeps the numbers of every solve."""

    log: list

    def _select(self, t, x, nb_pos, nb_rad):
        res = super()._select(t, x, nb_pos, nb_rad)
        self.log.append((x.copy(), nb_pos.copy(), nb_rad.copy(), res[0]))
        return res

    def step(self, t, x):
        n = len(self.log)
        out = super().step(t, x)
        if len(self.log) > n and out.mode in ("optimal", "acceptable"):
            self.log[-1] = (*self.log[-1], out.plan)
        return out


@pytest.fixture(scope="module")
def recorded():
    cfg = load_config(PAPER, seed=0)
    logs: list = []

    def make(c, name, spot, neighbours):
        agent = _Recording(c, name, spot, neighbours)
        agent.log = []
        logs.append(agent.log)
        return agent

    run_inproc(cfg, make_follower=make)
    return cfg, [e for lg in logs for e in lg if len(e) == 5]


def test_selection_never_drops_a_binding_constraint(recorded):
    """Every accepted solve of the paper run (seed 0, all five neighbours constrained): its plan
    is in the reach box, and every constraint that binds belongs to a kept neighbour."""
    cfg, solves = recorded
    assert len(solves) > 100
    binding = kept = 0
    for x, nb_pos, nb_rad, ocp, plan in solves:
        lo, hi = reach_box(x, cfg, constraint_times(ocp).ravel())
        pts = constraint_points(ocp, plan)
        assert _inside(lo, hi, pts, tol=0.02)
        gaps = neighbour_gaps(lo, hi, nb_pos, nb_rad, cfg.safety.c_z)
        chosen, _ = select_neighbours(gaps, 0)
        C = np.array([1.0, 1.0, cfg.safety.c_z])
        dist = np.linalg.norm(C * (pts[None] - nb_pos), axis=-1)
        bind = (nb_rad > 0) & (dist < nb_rad + BIND_TOL)
        for j in np.flatnonzero(bind.any(axis=(1, 2))):
            binding += 1
            assert j in chosen, (j, gaps)
            kept += 1
    assert binding > 0 and kept == binding  # the run does press against its neighbours


def test_selected_problem_has_the_full_optimum():
    """Far-apart followers: the far neighbours are left out and the plan does not change."""
    # iterations to spare: the optimum compared, not the realtime iteration limit's iterate
    cfg = load_config(overrides=["solver.codegen=false", "solver.tol=1e-6",
                                 "solver.max_iter=200", "safety.neighbour_slots=1"])
    N, nf = cfg.scenario.horizon, cfg.safety.intersample
    x0 = np.zeros(models.Q_NX)
    x0[:3] = [0.0, 0.0, 10.0]
    x0[3] = 2.0
    lead = np.repeat(np.array([[8.0, 0.0, 0.0]]), N + 1, 0)
    xref = follower_reference(lead, np.zeros((N + 1, 3)), np.zeros(3), False)
    centre = np.full((N, nf, 2), 8.0)
    # neighbour 0 crosses the path ahead; neighbours 1, 2 stay 40 m away
    t = cfg.scenario.dt * (np.arange(N)[:, None] + np.arange(1, nf + 1)[None] / nf)
    nb_pos = np.zeros((3, N, nf, 3))
    nb_pos[0] = np.stack([4.0 + 0 * t, -6.0 + 2.0 * t, 7.0 + 0 * t], -1)
    nb_pos[1] = np.stack([0 * t - 40.0, 0 * t, 10.0 + 0 * t], -1)
    nb_pos[2] = np.stack([0 * t, 0 * t + 40.0, 10.0 + 0 * t], -1)
    nb_rad = np.full((3, N, nf), 1.1)
    agent = FollowerAgent(cfg, "f1", np.zeros(3), ["f2", "f3", "f4"])
    ocp, pos, rad, n, _ = agent._select(0, x0, nb_pos, nb_rad)
    assert n == 1 and ocp.nb == 1 and agent.selection.skipped == 2
    np.testing.assert_array_equal(pos[0], nb_pos[0])
    sel = ocp.solve(x0, xref, centre, pos, rad)
    full = FollowerOCP(cfg, 3).solve(x0, xref, centre, nb_pos, nb_rad)
    assert sel.ok and full.ok
    # equal up to the interior-point tolerance (the far constraints still carry a barrier term)
    np.testing.assert_allclose(sel.states, full.states, atol=1e-2)


def test_more_relevant_than_slots_grows_the_ocp():
    cfg = load_config(overrides=["solver.codegen=false", "safety.neighbour_slots=1"])
    N, nf = cfg.scenario.horizon, cfg.safety.intersample
    x0 = np.zeros(models.Q_NX)
    x0[:3] = [0.0, 0.0, 5.0]
    nb_pos = np.zeros((3, N, nf, 3))
    nb_pos[0, ..., :] = [1.5, 0.0, 5.0]
    nb_pos[1, ..., :] = [-1.5, 0.0, 5.0]
    nb_pos[2, ..., :] = FAR
    nb_rad = np.full((3, N, nf), 1.1)
    agent = FollowerAgent(cfg, "f1", np.zeros(3), ["f2", "f3", "f4"])
    ocp, pos, rad, n, _ = agent._select(0, x0, nb_pos, nb_rad)
    assert n == 2 and ocp.nb == 3 and agent.selection.grown == 1
    np.testing.assert_array_equal(pos[:2], nb_pos[:2])
    assert np.all(rad[2] == 0.0)


def test_the_full_problem_can_be_built_before_the_run():
    """A daemon with compiled NLPs builds the full-size problem at start-up (its first compile
    takes a minute): the step that needs it then solves on that same problem."""
    cfg = load_config(overrides=["solver.codegen=false", "safety.neighbour_slots=1"])
    agent = FollowerAgent(cfg, "f1", np.zeros(3), ["f2", "f3", "f4"])
    agent.prepare_full()
    full = agent._full
    assert full is not None and full.nb == 3 and agent.ocp.nb == 1
    N, nf = cfg.scenario.horizon, cfg.safety.intersample
    x0 = np.zeros(models.Q_NX)
    x0[:3] = [0.0, 0.0, 5.0]
    nb_pos = np.zeros((3, N, nf, 3))
    nb_pos[0, ...] = [1.5, 0.0, 5.0]
    nb_pos[1, ...] = [-1.5, 0.0, 5.0]
    ocp, _, _, _, _ = agent._select(0, x0, nb_pos, np.full((3, N, nf), 1.1))
    assert ocp is full
    fits = FollowerAgent(cfg, "f1", np.zeros(3), ["f2"])  # one neighbour, one slot
    fits.prepare_full()
    assert fits._full is None


def test_all_fit_keeps_the_full_problem(default_cfg):
    """The paper's five neighbours fit the default slots: the problem is the full one."""
    assert default_cfg.safety.neighbour_slots >= default_cfg.scenario.followers - 1


