"""The fuzz campaign in CI: 5 000 mutated messages of every class on every key the daemons
read, during a multi-process lockstep run (`rdv fuzz --messages 100000` is the full one)."""

from __future__ import annotations

from pathlib import Path

from agents.config import load_config
from sim.campaigns.fuzz import CLASSES, campaign, run_overrides

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


def test_five_thousand_hostile_messages_change_nothing(tmp_path):
    ov = run_overrides(5000)
    cfg = load_config(PAPER, ov, seed=1)
    args = [str(PAPER), "--seed", "1"] + [a for o in ov for a in ("--set", o)]
    rep = campaign(cfg, args, tmp_path, 5000, seed=1)
    assert rep["messages_sent"] >= 5000
    assert set(rep["by_class"]) == set(CLASSES)  # every class was tried
    # every hostile message was refused and counted (one can reach several subscribers)
    assert rep["rejections_total"] >= rep["messages_sent"]
    for reason in ("malformed", "oversized", "version", "kind", "sender", "shape",
                   "nonfinite", "duplicate", "stamp", "seq_jump", "step_jump"):
        assert rep["rejections_by_reason"].get(reason, 0) > 0, reason
    # no process died or hung, and the outcome is the clean run's, bit for bit
    assert rep["dead_processes"] == {}
    assert rep["trajectories_equal_clean_run"] and rep["max_abs_difference"] == 0.0
    # memory stays bounded under fire (from step 3 on)
    assert rep["rss_growth_kb"] and max(rep["rss_growth_kb"].values()) < 64_000
