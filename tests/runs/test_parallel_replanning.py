"""Two followers replanning in parallel keep R (docs/CONCEPTS.md, "Why two followers keep
R"): head-on, each against the other's last plan, with and without lost plans, and over
random pairs, ages and disturbances. True plant distances, at every substep."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from support import INTERPRETED

from agents.config import load_config
from sim.analysis.metrics import pair_distance_series
from sim.runtime.runner import run_inproc

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"
# two followers on a circle, each landing on the spot diagonally opposite: they cross
# through the platform's centre head-on; nobody is silent, so both replan at every step on
# the other's plan of the step before
HEAD_ON = ("scenario.followers=2", "comm.silent=[]", "scenario.max_steps=60", *INTERPRETED)


def _run(overrides: tuple[str, ...], seed: int) -> tuple[float, dict]:
    cfg = load_config(PAPER, (*HEAD_ON, *overrides), seed=seed)
    rec = run_inproc(cfg).record
    d, _ = pair_distance_series(rec)
    return float(d.min()), rec


@pytest.mark.parametrize("seed", [0, 1])
def test_head_on_in_parallel_keeps_separation(seed):
    dmin, rec = _run((), seed)
    assert dmin >= 1.0
    assert rec["landed"][-1].all()
    # every solve kept its collision constraints: no fallback, no softened collision slack
    assert not np.isin(rec["modes"], ["fallback_shifted", "fallback_brake",
                                      "fallback_iterate"]).any()


def test_head_on_with_half_the_plans_lost_and_twice_the_disturbance_keeps_separation():
    dmin, rec = _run(("comm.network={default={loss=0.5}}", "disturbance.quad_bound=0.3",
                      "disturbance.quad_sigma=0.2"), 3)
    assert dmin >= 1.0
    assert rec["landed"][-1].all()


@settings(max_examples=6, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(loss=st.floats(0.0, 0.6), scale=st.floats(1.0, 2.0), height=st.floats(6.0, 15.0),
       radius=st.floats(4.0, 9.0), speed=st.floats(0.0, 2.0),
       heading=st.floats(-3.1, 3.1), seed=st.integers(0, 10_000))
def test_random_pairs_ages_and_disturbances_keep_separation(loss, scale, height, radius, speed,
                                                   heading, seed):
    over = (f"comm.network={{default={{loss={loss:.3f}}}}}",
            f"disturbance.quad_bound={0.15 * scale:.4f}",
            f"disturbance.quad_sigma={0.1 * scale:.4f}",
            f"disturbance.boat_bound={0.2 * scale:.4f}",
            f"follower.start_height={height:.3f}", f"follower.start_radius={radius:.3f}",
            f"leader.speed={speed:.3f}", f"leader.heading={heading:.3f}")
    dmin, _ = _run(over, seed)
    assert dmin >= 1.0
