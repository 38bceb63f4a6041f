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


def _step_of(work: Path) -> int:
    """The steps the sim has completed (its checkpoint's), -1 before the first."""
    from sim.runtime.sim_record import CHECKPOINT, load_checkpoint

    try:
        ckpt = load_checkpoint(work / CHECKPOINT, None)
    except (OSError, EOFError, ValueError):  # being replaced
        return -1
    return -1 if ckpt is None else int(ckpt["t_next"])


@pytest.mark.slow
def test_a_follower_cut_off_past_its_lease_comes_back_and_lands(tmp_path):
    """f3 frozen (SIGSTOP) for 2.5 s in lockstep, longer than its session's 1 s lease: the
    world goes on without it (its vehicle held). Woken, it writes off the measurements put
    while it was cut off, skips to the world's step, and the shaper waits for its plans again
    from there, not for those of the steps it missed: the run lands, every follower."""
    import os
    import signal
    import time

    ov = ["runtime.min_step_s=0.3"]
    cfg = load_config(PAPER, ov, seed=0)
    out = tmp_path / "run"
    th, box = launch_in_thread(cfg, [str(PAPER), "--seed", "0", "--set", ov[0]], out, "cut",
                               free_port(), timeout_s=300, step_timeout_s=20.0)
    end = time.monotonic() + 240
    while _step_of(out / "procs") < 6 and th.is_alive() and time.monotonic() < end:
        time.sleep(0.05)
    pid = json.loads((out / "procs" / "pids.json").read_text())["f3"]
    os.kill(pid, signal.SIGSTOP)
    time.sleep(2.5)
    os.kill(pid, signal.SIGCONT)
    th.join(timeout=300)
    assert not th.is_alive()
    assert "err" not in box, box.get("err")
    res = box["res"]
    assert res.record["landed"][-1].all()
    assert "f3" in res.dead  # seen gone, and back
    logs = {p.stem: p.read_text() for p in (out / "procs").glob("*.log")}
    assert "f3 is back" in logs["sim"]
    assert "are not waited for" in logs["f3"] and "skipped steps" in logs["f3"]
