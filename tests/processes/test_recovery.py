"""A message of each kind lost once mid-run (the test hook RDV_TEST_DROP, sim/campaigns/
drops.py: its publisher leaves it out), through real processes: the step waits, the process
that lacks the message asks its publisher for it (each keeps its last steps' messages and
serves them, agents/runtime/recovery.py), its ledger takes what was missing and ignores the
rest, and the run lands with the clean run's trajectories and link counts, bit for bit, the
recovery counted where it happened."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents.bus import free_port
from agents.config import load_config
from sim.campaigns.drops import DROP_ENV
from sim.runtime.launch import launch_in_thread
from sim.runtime.runner import run_inproc

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"
# what is lost -> (a process that lacks it and asks, the key family it recovers)
DROPS = {"truth/f2@5": ("f2", "truth"), "meas/f3@5": ("f3", "meas"),
         "manifest/sim@5": ("f1", "manifest"), "clock@5": (None, None),
         "input/f4@5": ("sim", "input"), "traj/f5@5": ("shaper", "traj"),
         "link/f2@6": ("f2", "link"), "manifest/shaper@6": ("f3", "manifest"),
         "ack/sim@*": ("f6", "ack")}
CLEAN_LINKS = {"sent": 972, "delivered": 640, "dropped": 332}  # paper, seed 0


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
    who, family = DROPS[drop]
    if who is not None:  # nobody waits on the clock: its loss costs nothing
        got = res.runtime["recovery"].get(who, {}).get("recovered", {})
        assert got.get(family, 0) >= 1, res.runtime["recovery"]
    shaper = json.loads((tmp_path / "run" / "procs" / "shaper.json").read_text())
    assert {k: shaper["totals"][k] for k in CLEAN_LINKS} == CLEAN_LINKS
    logs = "".join(p.read_text() for p in (tmp_path / "run" / "procs").glob("*.log"))
    assert f"{DROP_ENV}:" in logs  # the hook did leave it out


@pytest.mark.parametrize("drop", ["truth/f2@5", "ack/sim@*"])
def test_a_lost_message_is_sent_again_and_the_run_is_the_clean_one(tmp_path, monkeypatch,
                                                                   drop):
    _lose(tmp_path, monkeypatch, drop)


@pytest.mark.slow
@pytest.mark.parametrize("drop", sorted(set(DROPS) - {"truth/f2@5", "ack/sim@*"}))
def test_every_kind_lost_once_is_recovered(tmp_path, monkeypatch, drop):
    _lose(tmp_path, monkeypatch, drop)
