"""The random campaign's CI subset: the first 20 draws of seed 0 from the documented
distribution (sim/campaigns/draws.py), in one process, judged by the safety acceptance: in
every draw the true minimum pair distance at every substep is at least R and h_C at least
-0.05 m, every follower lands within eps (or the draw ends in a safe hold whose reason is
named), and at least 97 % of the draws land. The full campaign is one command:
`rdv campaign --random 300 --seed 0`. Marked slow (about 6 minutes on two cores): `.ci/run`
runs it as a step of its own."""

from __future__ import annotations

import pytest

from sim.campaigns.campaign import run_cases
from sim.campaigns.draws import draws
from sim.campaigns.randomized import LAND_SHARE, cases, summary, verdict

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def results() -> list[dict]:
    out = run_cases(cases(draws(20, 0)), jobs=2, progress=False)
    for r in out:
        r["failures"] = verdict(r)
    return out


def test_every_draw_keeps_the_distance_and_the_funnel(results):
    failing = {r["label"]: r["failures"] for r in results if r["failures"]}
    assert not failing, failing
    assert min(r["min_pair_distance_m"] for r in results) >= results[0]["R"]


def test_the_draws_land_within_eps(results):
    s = summary(results)
    assert s["landed_share"] >= LAND_SHARE, [(r["label"], r["outcome"], r["hold_reason"])
                                             for r in results if not r["all_landed"]]
    assert all(r["max_landing_error_m"] <= r["eps"] for r in results if r["all_landed"])
