"""Solver faults injected into a fraction of the follower solves: the fallback ladder is
followed, every input stays finite and within its bounds, and the paper scenario lands."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agents.config import load_config
from agents.ocp import FollowerOCP
from sim.analysis.metrics import compute_metrics
from sim.runtime.runner import run_inproc

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


def test_five_percent_injected_failures_and_timeouts_still_land_safely():
    cfg = load_config(PAPER, ["solver.inject_failures=0.05", "solver.inject_timeouts=0.02"],
                      seed=3)
    res = run_inproc(cfg)
    rec = res.record
    m = compute_metrics(rec, cfg.to_dict(), res.messages)
    modes = rec["modes"]
    flying = (modes != "landed") & (modes != "")
    fallbacks = np.isin(modes, ["fallback_shifted", "fallback_brake", "fallback_iterate"])
    # about 7 % of the solves were made to fail, and each went down the ladder
    assert 0.03 <= fallbacks.sum() / flying.sum() <= 0.15
    assert m["all_landed"] and m["min_pair_distance_m"] >= m["R"]
    assert m["min_hc"] >= -0.05
    # every input applied is finite and within the OCP's bounds
    ocp = FollowerOCP(cfg, 5)
    u = rec["u"][flying]
    assert np.all(np.isfinite(u))
    assert np.all(u >= ocp.ulo - 1e-9) and np.all(u <= ocp.uhi + 1e-9)


def test_injection_is_seeded_and_leaves_the_world_alone():
    over = ["solver.inject_failures=0.1", "scenario.max_steps=8"]
    a = run_inproc(load_config(PAPER, over, seed=1)).record
    b = run_inproc(load_config(PAPER, over, seed=1)).record
    np.testing.assert_array_equal(a["modes"], b["modes"])
    np.testing.assert_array_equal(a["x"], b["x"])
    clean = run_inproc(load_config(PAPER, ["scenario.max_steps=8"], seed=1)).record
    np.testing.assert_array_equal(a["x"][0], clean["x"][0])  # same world, same start
