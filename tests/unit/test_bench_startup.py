"""The start-up benchmark's table, from hand-made figures."""

from sim.bench.startup import TARGETS, markdown


def test_the_table_carries_each_fleets_figures():
    res = {"targets": TARGETS, "repeats": 3, "fleets": {
        "paper (6 followers)": {"agent": "f6", "startup_s": {"median": 1.234, "max": 2.5},
                                "rss_mb_at_up": 151.2, "rss_mb_max": 160.7},
        "scale24 (24 followers)": {"agent": "f24", "startup_s": {"median": 3.5, "max": 4.0},
                                   "rss_mb_at_up": 201.0, "rss_mb_max": 249.6}}}
    md = markdown(res)
    assert "| paper (6 followers) | f6 | 1.23 | 2.50 | 151 | 161 |" in md
    assert "| scale24 (24 followers) | f24 | 3.50 | 4.00 | 201 | 250 |" in md
    assert "<= 3.0 s" in md and "< 250.0 MB" in md
