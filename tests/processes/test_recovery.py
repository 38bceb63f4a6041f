"""A message of each kind lost once mid-run (the test hook RDV_TEST_DROP, sim/campaigns/
drops.py: its publisher leaves it out), through real processes: the step stalls, the
publishers send the stalled step's messages again (the sim its tick, the shaper its copies
and manifests, the agents their last inputs and plans), the ledgers take what was missing and
ignore the rest, and the run lands with the clean run's trajectories, bit for bit, the
recovery counted."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents.bus import free_port
from agents.config import load_config
from sim.campaigns.drops import DROP_ENV
from sim.runtime.launch import launch_in_thread
from sim.runtime.runner import run_inproc

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"
# (what is lost, who sends it again)
DROPS = {"truth/f2@5": "sim", "meas/f3@5": "sim", "manifest/sim@5": "sim",
         "input/f4@5": "f4", "traj/f5@5": "f5", "link/f2@6": "shaper",
         "manifest/shaper@6": "shaper"}


def _lose(tmp_path: Path, monkeypatch, drop: str):
    monkeypatch.setenv(DROP_ENV, drop)
    cfg = load_config(PAPER, seed=0)
    th, box = launch_in_thread(cfg, [str(PAPER), "--seed", "0"], tmp_path / "run",
                               "lost", free_port(), timeout_s=300, step_timeout_s=3.0)
    th.join(timeout=320)
    assert not th.is_alive()
    assert "err" not in box, box.get("err")
    res = box["res"]
    monkeypatch.delenv(DROP_ENV)
    ref = run_inproc(cfg).record
    for name in ("x", "xl", "fine_p", "plans", "landed", "modes"):
        np.testing.assert_array_equal(res.record[name], ref[name], err_msg=name)
    assert res.record["landed"][-1].all()
    assert res.runtime["resent"].get(DROPS[drop], 0) > 0, res.runtime["resent"]
    logs = "".join(p.read_text() for p in (tmp_path / "run" / "procs").glob("*.log"))
    assert f"{DROP_ENV}:" in logs  # the hook did leave it out


@pytest.mark.parametrize("drop", ["truth/f2@5", "traj/f5@5"])
def test_a_lost_message_is_sent_again_and_the_run_is_the_clean_one(tmp_path, monkeypatch,
                                                                   drop):
    _lose(tmp_path, monkeypatch, drop)


@pytest.mark.slow
@pytest.mark.parametrize("drop", sorted(set(DROPS) - {"truth/f2@5", "traj/f5@5"}))
def test_every_kind_lost_once_is_recovered(tmp_path, monkeypatch, drop):
    _lose(tmp_path, monkeypatch, drop)
