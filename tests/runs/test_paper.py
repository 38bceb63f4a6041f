"""The paper's scenario end to end, in one process: landing, true separation between the
control steps, funnel margins and Theorem 2, for several seeds and variants.

CI runs seeds 0-1 of every variant; `pytest -m slow` runs the full 10-seed campaign.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest
from support import INTERPRETED

from agents.config import load_config
from sim.analysis.metrics import compute_metrics
from sim.runtime.runner import run_inproc

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"
VARIANTS = {
    "paper": (),
    "m4": ("scenario.followers=4", *INTERPRETED),
    "boat1ms": ("leader.speed=1.0",),
}
CI_SEEDS = (0, 1)
FULL_SEEDS = tuple(range(2, 10))


@cache
def run(variant: str, seed: int):
    cfg = load_config(PAPER, VARIANTS[variant], seed=seed)
    res = run_inproc(cfg)
    return res, compute_metrics(res.record, cfg.to_dict(), res.messages)


def _check(variant: str, seed: int) -> None:
    _, m = run(variant, seed)
    R = m["R"]
    assert m["all_landed"], {n: a["landed"] for n, a in m["agents"].items()}
    assert m["last_landing_step"] <= 40
    for name, a in m["agents"].items():
        assert a["landing_error_m"] <= 0.1, (name, a["landing_error_m"])
    # true plant, every integration substep: the separation the paper requires
    assert m["min_pair_distance_m"] >= R, (m["min_pair_distance_m"], m["min_pair"])
    assert m["min_hc"] >= -0.05
    assert m["theorem2_holds"]
    assert m["lambda_max_P"] < 0.17


@pytest.mark.parametrize("seed", CI_SEEDS)
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_lands_safely(variant: str, seed: int) -> None:
    _check(variant, seed)


@pytest.mark.slow
@pytest.mark.parametrize("seed", FULL_SEEDS)
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_lands_safely_full_campaign(variant: str, seed: int) -> None:
    _check(variant, seed)


def test_paper_communication_pattern() -> None:
    """The leader is never heard; f1 goes silent at step 10; the first step is sequential."""
    res, m = run("paper", 0)
    src = res.record["sources"]  # (steps, M, 1 + M): column 0 is the leader
    assert set(src[:, :, 0].ravel()) <= {"ekf"}
    # sequential first iteration: f2..f6 solve on the plans of those before them, at age 0
    for i in range(1, 6):
        assert all(src[0, i, 1 + j] == "plan" for j in range(i)), src[0, i]
    # before step 10 every follower hears the others (shifted plans); from step 10 on f1's
    # plans stop, so the others shift f1's last plan (from step 9) until it runs out at age
    # N - 1, then predict f1 (EKF, or the deck model once it rests on the platform)
    assert all(src[5, i, 1 + j] == "shift" for i in range(6) for j in range(6) if i != j)
    # (or, over the platform, the cell between the two landing spots when it binds less)
    assert all(src[12, i, 1] in ("shift", "spot") and src[12, 0, 1 + i] in ("shift", "spot")
               for i in range(1, 6))
    f2_plan = [t for t in range(10, 40) if t < len(src) and src[t, 1, 1] in ("shift", "spot")]
    assert f2_plan and max(f2_plan) <= 9 + 18  # never older than N - 2 = 18 steps
    assert m["messages"]["dropped"] > 0 and m["messages"]["delivered"] > 0


def test_run_is_deterministic_for_a_seed() -> None:
    cfg = load_config(PAPER, ("scenario.max_steps=6",), seed=3)
    a, b = run_inproc(cfg).record, run_inproc(cfg).record
    np.testing.assert_array_equal(a["x"], b["x"])
    np.testing.assert_array_equal(a["fine_p"], b["fine_p"])
    c = run_inproc(load_config(PAPER, ("scenario.max_steps=6",), seed=4)).record
    assert not np.array_equal(a["x"], c["x"])


def test_naive_baseline_is_worse_than_the_predictor() -> None:
    """Without the EKF (last plan unshifted, last measurement held) the fleet does worse."""
    _, ekf = run("paper", 0)
    cfg = load_config(PAPER, ("predictor.use_ekf=false",), seed=0)
    res = run_inproc(cfg)
    naive = compute_metrics(res.record, cfg.to_dict(), res.messages)
    worse = (not naive["all_landed"]
             or naive["min_pair_distance_m"] < ekf["min_pair_distance_m"] - 1e-3
             or naive["min_hc"] < ekf["min_hc"] - 1e-3
             or naive["last_landing_step"] > ekf["last_landing_step"])
    assert worse, (naive["all_landed"], naive["min_pair_distance_m"], naive["min_hc"])
