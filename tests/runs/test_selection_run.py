"""Neighbour selection in a whole 12-follower run: more neighbours can bind than there are
slots near the deck, and the ranked choice never leaves out a binding constraint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from support import BIND_TOL, INTERPRETED, constraint_points

from agents.config import load_config
from agents.follower import FollowerAgent
from sim.runtime.runner import run_inproc

CONFIGS = Path(__file__).resolve().parents[2] / "config"


class _RankRecording(FollowerAgent):
    """A follower that keeps, for every step solved on its K nearest neighbours, the numbers
    of the relevant ones it left out and the plan it flew."""

    log: list

    def step(self, t, x):
        escalated = self.selection.escalated
        out = super().step(t, x)
        rest = getattr(self, "_last_rest", None)
        if rest is not None and out.mode in ("optimal", "acceptable"):
            nb_pos, nb_rad, _ = self._nb
            self.log.append((rest, nb_pos[rest], nb_rad[rest], out.plan,
                             self.selection.escalated > escalated))
        self._last_rest = None
        return out

    def _select(self, t, x, nb_pos, nb_rad):
        res = super()._select(t, x, nb_pos, nb_rad)
        self._last_rest = None if res[4] is None else res[4][0]
        return res


def test_ranked_slots_never_leave_out_a_binding_constraint():
    """12 followers (seed 0): near the deck more neighbours can bind than there are slots, and
    the K nearest the previous plan are constrained. Every plan flown from such a step keeps
    every left-out neighbour's constraints, at the OCP's own constraint points, clear of
    binding: none of them would have been active in the full problem. A step whose plan came
    too near one is solved again on the full problem (escalated)."""
    cfg = load_config(CONFIGS / "scale12.toml", INTERPRETED, seed=0)
    agents: list[_RankRecording] = []

    def make(c, name, spot, neighbours):
        agents.append(_RankRecording(c, name, spot, neighbours))
        agents[-1].log = []
        return agents[-1]

    run_inproc(cfg, make_follower=make)
    ranked = sum(a.selection.ranked for a in agents)
    assert ranked > 50  # the rule is exercised, and it replaces most full-size solves
    assert sum(a.selection.grown for a in agents) < ranked
    checked = 0
    C = np.array([1.0, 1.0, cfg.safety.c_z])
    for a in agents:
        for rest, nb_pos, nb_rad, plan, escalated in a.log:
            if escalated:
                continue  # flown from the full problem: every relevant neighbour was in it
            pts = constraint_points(a.ocp, plan)
            dist = np.linalg.norm(C * (pts[None] - nb_pos), axis=-1)
            assert np.all((nb_rad == 0) | (dist >= nb_rad + BIND_TOL)), (a.name, rest)
            checked += len(rest)
    assert checked > 100
