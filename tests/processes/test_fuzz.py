"""The fuzz campaign: mutated, duplicated and delayed messages of every class on every key
family the daemons read (and the clock), and a genuine message of every kind lost in turn
every five steps, during a multi-process lockstep run; 5 000 messages by default, the full
100 000 (`rdv fuzz --messages 100000`) with `-m slow`."""

from __future__ import annotations

from pathlib import Path

import pytest

from agents.config import load_config
from sim.campaigns.fuzz import CLASSES, campaign, run_overrides

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


def _under_fire(tmp_path: Path, n: int) -> dict:
    ov = run_overrides(n)
    cfg = load_config(PAPER, ov, seed=1)
    args = [str(PAPER), "--seed", "1"] + [a for o in ov for a in ("--set", o)]
    rep = campaign(cfg, args, tmp_path, n, seed=1)
    assert rep["messages_sent"] >= n
    assert set(rep["by_class"]) == {*CLASSES, "delayed"}  # every class was tried
    # every hostile message was refused and counted (one can reach several subscribers)
    assert rep["rejections_total"] >= rep["messages_sent"]
    for reason in ("malformed", "oversized", "version", "kind", "sender", "shape",
                   "nonfinite", "duplicate", "stamp", "seq_jump", "step_jump"):
        assert rep["rejections_by_reason"].get(reason, 0) > 0, reason
    # a loss of every kind, each made by its publisher, each asked for and recovered by
    # whoever waited for it (nobody waits for the clock)
    assert rep["lost"] >= 0.9 * rep["lost_scheduled"], rep["lost"]
    for family in ("truth", "meas", "manifest", "input", "traj", "link", "ack"):
        assert rep["recovered_by_family"].get(family, 0) >= 1, rep["recovered_by_family"]
    # no process died, hung or raised, and the outcome is the clean run's, bit for bit,
    # the link counts too
    assert rep["outcome"] == "landed" and rep["dead_processes"] == {}
    assert rep["tracebacks"] == 0 and rep["step_ms_max"] < 60_000
    assert rep["trajectories_equal_clean_run"] and rep["max_abs_difference"] == 0.0
    assert rep["links_equal_clean_run"], rep["link_totals"]
    # memory stays bounded under fire (from step 3 on)
    assert rep["rss_growth_kb"] and max(rep["rss_growth_kb"].values()) < 64_000
    return rep


def test_five_thousand_hostile_messages_and_a_loss_of_every_kind_change_nothing(tmp_path):
    rep = _under_fire(tmp_path, 5000)
    assert rep["lost_scheduled"] == 11


@pytest.mark.slow
def test_a_hundred_thousand_hostile_messages_and_two_hundred_losses_change_nothing(tmp_path):
    rep = _under_fire(tmp_path, 100_000)
    assert rep["lost_scheduled"] == 201
    growth = rep["rss_growth_second_half_kb"]
    assert growth and max(growth.values()) < 16_000  # no leak: the second half does not grow
