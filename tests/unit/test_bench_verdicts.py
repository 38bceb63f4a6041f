"""The benchmark suite states each performance target against the run's own figures."""

from __future__ import annotations

from sim.bench.scale import TARGETS, verdicts, verdicts_markdown


def _row(median: float, p99: float, ratio: float) -> dict:
    return {"fatrop": {"all": {"median": median, "p99": p99}}, "ratio_median": ratio}


def test_each_target_is_judged_on_the_figures_and_a_miss_is_shown():
    res = {"solver": "fatrop", "targets": TARGETS,
           "neighbours": {"5": _row(2.5, 20.7, 5.5), "23": _row(4.6, 30.0, 8.8)},
           "closed_loop": {"24": {"lockstep_steady_realtime_factor": 0.9}}}
    startup = {"targets": {"startup_s": 3.0, "rss_mb": 250.0},
               "fleets": {"a": {"startup_s": {"max": 0.3}, "rss_mb_max": 70.0},
                          "b": {"startup_s": {"max": 3.2}, "rss_mb_max": 71.0}}}
    got = {v["target"]: v for v in verdicts(res, startup)}
    assert len(got) == 7
    assert got["5 neighbours: median solve, ms"]["met"]
    assert not got["5 neighbours: p99 solve, ms"]["met"]
    assert got["5 neighbours: ipopt median / ours"]["met"]
    ratio = got["23 neighbours' median / 5 neighbours'"]
    assert abs(ratio["measured"] - 4.6 / 2.5) < 1e-12 and ratio["met"]
    assert not got["24 followers as processes, lockstep pace, x real time"]["met"]
    assert not got["agent start-up, s (max over fleets)"]["met"]  # the worst fleet counts
    assert got["agent resident memory, MB (max over fleets)"]["measured"] == 71.0
    table = verdicts_markdown(list(got.values()))
    assert table.count("| NO |") == 3 and table.count("| yes |") == 4


def test_targets_without_figures_are_left_out():
    res = {"solver": "fatrop", "targets": TARGETS, "neighbours": {"0": _row(1.5, 6.4, 5.8)}}
    assert verdicts(res) == []
