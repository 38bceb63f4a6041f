"""`rdv reliability` in CI: a representative subset of the quick profile (every group, trimmed
to about two minutes on two cores) through the same code as the full campaign: the JSON and
the document are written, the counts are consistent, and nothing collided or crashed."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from sim.campaigns.reliability import failures, run

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"

# about 45 s: a step of CI's own (`.ci/run`), beside the default run
pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("openssl") is None, reason="no openssl")]


def test_a_trimmed_quick_campaign_writes_a_consistent_account(tmp_path) -> None:
    params = {"fuzz_messages": 3000, "rows": ("1_no_loss", "3_bernoulli_30"),
              "inproc_seeds": (0,), "solver_seeds": (3,), "mavlink_repeats": 2}
    res = run(PAPER, tmp_path, "quick", only=["fuzz", "rows_inproc", "solver",
                                              "process:SIGKILL follower", "zenoh_security",
                                              "mavlink_signing"],
              params=params, jobs=2)
    saved = json.loads((tmp_path / "reliability.json").read_text())
    doc = (tmp_path / "RELIABILITY.md").read_text()
    assert saved["classes"] == json.loads(json.dumps(res["classes"]))
    names = [c["name"] for c in saved["classes"]]
    assert names[:3] == ["fuzz", "1_no_loss (1 process)", "3_bernoulli_30 (1 process)"]
    assert {c["group"] for c in saved["classes"]} == {"input", "network", "solver", "process",
                                                     "security", "mavlink"}
    for c in saved["classes"]:
        assert 0 <= c["caught"] <= c["tried"], c
        assert f"| {c['name']} |" in doc
        if c["group"] in ("input", "network", "solver", "process"):
            assert c["runs"], c  # flight classes fly
            assert c["tried"] > 0, c
    # zero collisions, zero crashes, every attack and hostile message caught
    assert failures(saved) == [] and saved["failures"] == [], saved["failures"]
    assert "**Verdict:** passed" in doc and "rdv reliability" in doc
    fuzz = saved["classes"][0]
    assert fuzz["tried"] >= 3000 and fuzz["runs"] == ["landed"]
