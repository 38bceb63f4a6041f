"""The random campaign's judgement: a draw below R or through the funnel fails and is named
with its replay command; a safe hold is not a failure but counts against the landing share;
the consistency figure weighs every draw's claims."""

from __future__ import annotations

from sim.campaigns.draws import draws
from sim.campaigns.randomized import (
    LAND_SHARE,
    cases,
    consistency,
    failure_kinds,
    summary,
    verdict,
)


def _result(label: str, dmin: float = 1.2, hc: float = 0.1, outcome: str = "landed",
            err: float | None = 0.05, cons: tuple = (0.97, 0.96), count: tuple = (100, 90)):
    seps = [] if dmin >= 1.0 else [{"pair": ["f1", "f2"], "min_distance_m": dmin,
                                    "below_R_m": 1.0 - dmin, "t_s": 2.0, "step": 10,
                                    "first_step": 9, "sources": {"f1": "shift", "f2": "ekf"}}]
    funnel = [] if hc >= -0.05 else [{"agent": "f3", "min_hc": hc, "t_s": 3.0, "step": 15}]
    return {"label": label, "outcome": outcome, "all_landed": outcome == "landed",
            "min_pair_distance_m": dmin, "min_hc": hc, "max_landing_error_m": err,
            "eps": 0.1, "R": 1.0, "separation_violations": seps, "funnel_violations": funnel,
            "hold_reason": None if outcome == "landed" else "not landed after 100 steps: f3 ...",
            "consistency": {"p": 0.95, "share_inside": list(cons), "count": list(count)}}


def test_a_draw_below_the_radius_or_through_the_funnel_fails_a_hold_does_not():
    assert verdict(_result("a")) == []
    (sep,) = verdict(_result("b", dmin=0.93))
    assert "f1 and f2 at 0.930 m < R at step 10" in sep and "f2 ekf" in sep
    assert "f3 h_C -0.120 m at step 15" in verdict(_result("c", hc=-0.12))[0]
    assert verdict(_result("d", outcome="safe_hold", err=None)) == []
    assert verdict(_result("e", outcome="in_flight", err=None)) == ["outcome in_flight"]
    assert "landing error 0.150 m > eps" in verdict(_result("f", err=0.15))[0]


def test_the_summary_holds_the_acceptance():
    ok = [_result(f"d{k}") for k in range(40)]
    for r in ok:
        r["failures"] = verdict(r)
    s = summary(ok)
    assert s["passed"] and s["all_safe"] and s["landed_share"] == 1.0
    hold = _result("h", outcome="safe_hold", err=None)
    hold["failures"] = verdict(hold)
    s = summary([*ok[:20], hold])  # one hold in 21: under LAND_SHARE
    assert s["landed_share"] < LAND_SHARE
    assert s["all_safe"] and not s["passed"] and s["safe_holds"][0]["label"] == "h"
    bad = _result("b", dmin=0.99)
    bad["failures"] = verdict(bad)
    s = summary([*ok, bad])
    assert not s["passed"] and s["failing"] == 1 and s["min_pair_distance_m"] == 0.99


def test_failing_draws_are_counted_by_what_they_broke():
    rs = [_result("a"), _result("b", dmin=0.9), _result("c", dmin=0.9, hc=-0.2),
          _result("d", err=0.2), _result("e", outcome="in_flight", err=None)]
    for r in rs:
        r["failures"] = verdict(r)
    assert [failure_kinds(r) for r in rs] == [[], ["separation"], ["separation", "funnel"],
                                              ["landing"], ["outcome"]]
    s = summary(rs)
    assert s["failing"] == 4
    assert s["failing_by_kind"] == {"separation": ["b", "c"], "funnel": ["c"],
                                    "outcome": ["e"], "landing": ["d"]}


def test_the_consistency_figure_weighs_the_claims():
    c = consistency([_result("a", cons=(1.0, 0.9), count=(100, 100)),
                     _result("b", cons=(0.9, 1.0), count=(300, 100))])
    assert c["count"] == [400, 200]
    assert abs(c["share_inside"][0] - 0.925) < 1e-12 and abs(c["share_inside"][1] - 0.95) < 1e-12
    assert not c["ok"]  # 0.925 < p


def test_each_case_replays_its_draw():
    ds = draws(3, 5)
    cs = cases(ds, ("scenario.max_steps=40",))
    assert [c.label for c in cs] == ["draw000", "draw001", "draw002"]
    for d, c in zip(ds, cs, strict=True):
        assert c.seed == d.seed and c.overrides[-1] == "scenario.max_steps=40"
        assert f"--seed {d.seed}" in c.tags["command"]
        assert c.tags["command"].endswith("--set 'scenario.max_steps=40'")
    assert draws(3, 5)[1].overrides == ds[1].overrides  # one seed drives every draw
