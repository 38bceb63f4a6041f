"""The reliability document is rendered from the campaign's JSON alone (pure), so its table
must carry the numbers of the results, and a crash or collision must stand out."""

from __future__ import annotations

from sim.campaigns.reliability import ClassResult, failures, render


def _results(classes: list[ClassResult], **kw) -> dict:
    from dataclasses import asdict

    return {"profile": "quick", "command": "rdv reliability --profile quick",
            "date": "2026-01-02 03:04 UTC", "commit": "abc1234", "wall_s": 90.0,
            "classes": [asdict(c) for c in classes], **kw}


def _row(text: str, name: str) -> list[str]:
    line = next(ln for ln in text.splitlines() if ln.startswith("|") and f"| {name} |" in ln)
    return [c.strip() for c in line.strip("|").split("|")]


def test_the_table_has_the_numbers_of_the_results() -> None:
    res = _results([
        ClassResult("fuzz", "input", tried=5000, caught=5000, runs=["landed"],
                    min_distance_R=1.234, min_hc_m=0.5, notes="all refused", seconds=61,
                    must_catch_all=True),
        ClassResult("3_bernoulli_30 (1 process)", "network", tried=2, caught=2,
                    runs=["landed", "safe_hold"], min_distance_R=1.01, min_hc_m=-0.012),
    ])
    text = render(res)
    assert _row(text, "fuzz") == ["input", "fuzz", "5000", "5000", "1", "0", "0", "0", "0",
                                  "1.234", "+0.500"]
    assert _row(text, "3_bernoulli_30 (1 process)") == [
        "network", "3_bernoulli_30 (1 process)", "2", "2", "1", "1", "0", "0", "0", "1.010",
        "-0.012"]
    assert _row(text, "**total**")[2:9] == ["5002", "5002", "2", "1", "0", "0", "0"]
    assert "**Verdict:** passed" in text
    assert "- **fuzz** (61 s): all refused" in text
    # the line saying how it was made
    assert "`rdv reliability --profile quick`" in text and "abc1234" in text
    assert "2026-01-02 03:04 UTC" in text and "profile quick" in text


def test_a_crash_a_collision_and_an_uncaught_attack_stand_out() -> None:
    res = _results([
        ClassResult("SIGKILL follower", "process", tried=1, caught=1, runs=["collision"],
                    min_distance_R=0.9, min_hc_m=0.1),
        ClassResult("solver", "solver", runs=["crash"],
                    notes="Traceback (most recent call last):\n  boom\nValueError: x"),
        ClassResult("ACL", "security", tried=7, caught=6, must_catch_all=True),
    ])
    res["failures"] = failures(res)
    text = render(res)
    assert _row(text, "SIGKILL follower")[6] == "**1**"  # collision
    assert _row(text, "solver")[7] == "**1**"  # crash
    assert _row(text, "ACL")[3] == "**6**"  # caught fewer than tried
    assert "FAILED" in text and "ValueError: x" in text and "```" in text
    assert len(res["failures"]) == 3


def test_empty_classes_and_no_git_are_handled() -> None:
    text = render(_results([ClassResult("mTLS", "security")], commit=None))
    assert _row(text, "mTLS") == ["security", "mTLS", "0", "0", "0", "0", "0", "0", "0", "–",
                                  "–"]
    assert "(none)" in text and "unknown (no git)" in text
    text = render(_results([]))
    assert "(no class was run)" in text and "passed" in text
