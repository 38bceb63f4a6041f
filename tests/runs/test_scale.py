"""Fleets beyond the paper's six: 12 and 24 followers on ring spots, optimally assigned, with
inner rings landing first, under the paper's communication losses (leader never heard, f1
silent from step 10). Every run lands all followers and keeps R between every pair.

CI lands the 12-follower fleet of seed 0 (about 40 s, interpreted: no other test builds its
problems); `pytest -m slow` runs seeds 0-4 of both fleets (about 5 minutes on two cores).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from support import INTERPRETED

from agents.config import load_config
from agents.follower import FollowerAgent
from sim.analysis.metrics import compute_metrics
from sim.campaigns.campaign import Case, run_cases
from sim.campaigns.faults import violations
from sim.runtime.runner import run_inproc

CONFIG = Path(__file__).resolve().parents[2] / "config"
SEEDS = tuple(range(5))


def _check(r: dict) -> None:
    assert r["all_landed"], r
    assert r["min_pair_distance_m"] >= r["R"], (r["min_pair_distance_m"], r["min_pair"])
    assert not r["violations"], r["violations"]


def test_scale12_seed0_lands_apart_with_selection() -> None:
    cfg = load_config(CONFIG / "scale12.toml", INTERPRETED, seed=0)
    agents: list[FollowerAgent] = []

    def make(c, name, spot, neighbours):
        agents.append(FollowerAgent(c, name, spot, neighbours))
        return agents[-1]

    res = run_inproc(cfg, make_follower=make)
    m = compute_metrics(res.record, cfg.to_dict(), res.messages)
    _check({**m, "violations": violations(m)})
    # spread out at the start, a follower is constrained against fewer than its 11
    # neighbours; near the deck all of them are in reach and it solves the full problem
    assert all(a.slots == 5 for a in agents)
    assert sum(a.selection.skipped for a in agents) > 0
    assert sum(a.selection.grown for a in agents) > 0


@pytest.mark.slow
@pytest.mark.parametrize("fleet", ["scale12", "scale24"])
def test_scale_campaign(fleet: str) -> None:
    cases = [Case(fleet, str(CONFIG / f"{fleet}.toml"), seed=s) for s in SEEDS]
    for r in run_cases(cases, jobs=2, progress=False):
        _check(r)
