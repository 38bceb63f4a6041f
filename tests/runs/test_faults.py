"""Fault injection on the network, in one process: every run lands all followers or ends in a
safe hold, and never comes closer than R or below the funnel by more than 5 cm.

The rows are in sim/campaigns/faults.py; tests/runs/test_faults_runtime.py runs them through
real processes. The default run has seed 0 of every row, CI seed 1 as a step of its own
(`slow`); `pytest -m slow` runs seeds 1-9.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import pytest
from support import fault_cases

from agents.config import load_config
from sim.analysis.metrics import compute_metrics
from sim.campaigns.faults import ROWS, violations
from sim.runtime.runner import run_inproc

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


@cache
def run(row: str, seed: int) -> dict:
    cfg = load_config(PAPER, ROWS[row], seed=seed)
    res = run_inproc(cfg)
    return compute_metrics(res.record, cfg.to_dict(), res.messages, res.links)


def _check(row: str, seed: int) -> None:
    assert not violations(run(row, seed))


@pytest.mark.parametrize(("row", "seed"),
                         fault_cases((0,)) + fault_cases((1,), (pytest.mark.slow,)))
def test_fault_row(row: str, seed: int) -> None:
    _check(row, seed)


@pytest.mark.slow
@pytest.mark.parametrize(("row", "seed"), fault_cases(range(2, 10)))
def test_fault_row_full_campaign(row: str, seed: int) -> None:
    _check(row, seed)


def test_the_network_model_is_what_the_links_saw() -> None:
    """Losses, delays and blackouts are really applied, per directed link."""
    bern = run("3_bernoulli_30", 0)["links"]
    f = [v for k, v in bern.items() if not k.startswith("leader") and "f1" not in k]
    sent = sum(v["sent"] for v in f)
    assert abs(sum(v["dropped"] for v in f) / sent - 0.3) < 0.06
    delay = run("6_delay_300_100", 0)["links"]["f2->f3"]
    assert 0.2 <= delay["delay_sum_s"] / delay["delivered"] <= 0.4
    part = run("8_partition_5s", 0)["links"]
    assert part["f3->f2"]["dropped_blackout"] > 0 and part["f2->f4"]["dropped_blackout"] == 0
    assert all(v["delivered"] == 0 for k, v in run("2_paper", 0)["links"].items()
               if k.startswith("leader"))
