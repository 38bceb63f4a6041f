"""Restart and rejoin: a follower's process killed mid-run is started again by the launcher
(`runtime.restarts`); it picks up its vehicle's state, waits for fresh data from its
neighbours before it plans with them, and lands; the run's record keeps both its lives."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np

from agents import wire
from agents.bus import free_port, open_client
from agents.config import load_config
from sim.analysis.metrics import compute_metrics
from sim.runtime.launch import launch_in_thread

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"
# real-time pace, so that the killed follower's restart (a second or two of start-up) comes
# back while the others are still descending; long enough for it to land after
OVERRIDES = ["scenario.max_steps=80", "runtime.restarts=1", "runtime.min_step_s=0.2"]


def _kill_and_wait(tmp_path: Path, run: str, who: str, at_step: int):
    """Launch the paper scenario (seed 2) with restarts, SIGKILL `who` once the clock reaches
    `at_step`, wait for the run; (result, step killed at, first pid, procs dir)."""
    cfg = load_config(PAPER, OVERRIDES, seed=2)
    args = [str(PAPER), "--seed", "2"] + [a for o in OVERRIDES for a in ("--set", o)]
    port = free_port()
    th, box = launch_in_thread(cfg, args, tmp_path / "run", run, port)
    steps: list[int] = []
    procs = tmp_path / "run" / "procs"
    with open_client(f"tcp/127.0.0.1:{port}") as bus:
        bus.subscribe(wire.key_clock(run), lambda k, p: steps.append(wire.decode(p).header.step))
        end = time.monotonic() + 180
        # the highest tick heard: a stalled step's sim sends older ticks again
        while (not steps or max(steps) < at_step) and time.monotonic() < end and th.is_alive():
            time.sleep(0.02)
        first_pid = json.loads((procs / "pids.json").read_text())[who]
        os.kill(first_pid, signal.SIGKILL)
        killed_at = max(steps)
        th.join(timeout=300)
    assert not th.is_alive(), "the run did not end"
    assert "err" not in box, box.get("err")
    return box["res"], killed_at, first_pid, procs


def test_a_killed_follower_is_restarted_rejoins_and_lands(tmp_path):
    res, killed_at, first_pid, procs = _kill_and_wait(tmp_path, "restart", "f3", 12)
    cfg = res.config
    # the launcher restarted it once, as a new process
    assert json.loads((procs / "restarts.json").read_text()) == {"f3": [-signal.SIGKILL]}
    assert json.loads((procs / "pids.json").read_text())["f3"] != first_pid
    log = (procs / "f3.log").read_text()
    assert "joining a run under way" in log and "rejoined at step" in log
    # the sim saw it go and come back, and took its inputs again (no replay rejections:
    # the new life numbers its messages above the old one)
    events = [str(e) for e in np.load(procs / "sim.npz")["events"]]
    gone = [int(e.split(":")[2]) for e in events if e.startswith("f3:gone")]
    back = [int(e.split(":")[2]) for e in events if e.startswith("f3:back")]
    assert gone and back and killed_at <= gone[0] < back[0]
    assert res.rejects["sim"].get("replay", 0) == 0
    # both lives are in the record: decisions before the kill, "dead" while it was gone,
    # decisions again after, then landed
    modes = [str(m) for m in res.record["modes"][:, 2]]
    a3 = np.load(procs / "agent_f3.npz")  # its second life's own record
    rejoined = int(a3["step"][0])
    assert all(m not in ("", "dead") for m in modes[:gone[0]])
    assert set(modes[gone[0] + 1:rejoined]) == {"dead"}
    assert all(m not in ("", "dead") for m in modes[rejoined:])
    # it planned with its neighbours' fresh plans, and they took its new plans
    assert {str(s) for s in a3["sources"][0][1:] if s} <= {"plan", "shift", "deck", "ekf"}
    f2 = np.load(procs / "agent_f2.npz")
    after = [str(src[3]) for st, src, mode in zip(f2["step"], f2["sources"], f2["mode"],
                                                  strict=True)
             if st > back[0] + 1 and mode != "landed"]
    assert "brake" not in after
    m = compute_metrics(res.record, cfg.to_dict(), res.messages)
    assert all(a["landed"] for a in m["agents"].values()), m["agents"]
    assert m["outcome"] == "landed"
    assert m["min_pair_distance_m"] >= m["R"]
    assert m["min_hc"] >= -0.05


def test_a_killed_shaper_is_restarted_and_the_run_goes_on(tmp_path):
    """The shaper lost the plans of the step under way: every agent sends its last two again
    when it hears the new shaper's first marker, and the run lands as a whole."""
    res, _, first_pid, procs = _kill_and_wait(tmp_path, "rshaper", "shaper", 10)
    assert json.loads((procs / "restarts.json").read_text()) == {"shaper": [-signal.SIGKILL]}
    assert json.loads((procs / "pids.json").read_text())["shaper"] != first_pid
    for n in ("leader", "f1", "f6"):
        assert "my last 2 plans sent again" in (procs / f"{n}.log").read_text(), n
    # the record holds both lives' accounts of the network: the killed life's running one
    # and the new life's, merged
    assert len(list(procs.glob("shaper.*.partial.json"))) == 1
    totals = res.messages
    first = json.loads(next(procs.glob("shaper.*.partial.json")).read_text())["totals"]
    assert totals["sent"] > first["sent"] > 0
    m = compute_metrics(res.record, res.config.to_dict(), totals)
    assert all(a["landed"] for a in m["agents"].values()), m["agents"]
    assert m["min_pair_distance_m"] >= m["R"]
    assert m["min_hc"] >= -0.05


def test_a_killed_sim_is_restarted_and_resumes_from_its_checkpoint(tmp_path):
    """The sim (the world, the clock and the run's router) killed mid-run: the launcher starts
    it again, it resumes from the checkpoint of the last step it completed, the others
    reconnect to its router and send their last inputs again, and the record is whole."""
    res, killed_at, first_pid, procs = _kill_and_wait(tmp_path, "rsim", "sim", 10)
    assert json.loads((procs / "restarts.json").read_text()) == {"sim": [-signal.SIGKILL]}
    assert json.loads((procs / "pids.json").read_text())["sim"] != first_pid
    assert not (procs / "sim.ckpt").exists()  # the finished run leaves none behind
    events = [str(e) for e in np.load(procs / "sim.npz")["events"]]
    resumed = [int(e.split(":")[2]) for e in events if e.startswith("sim:resumed")]
    assert len(resumed) == 1 and killed_at - 1 <= resumed[0] <= killed_at + 1
    for n in ("leader", "f1", "f6"):
        assert "the sim was restarted" in (procs / f"{n}.log").read_text(), n
    # one state per step from 0 to the end, the world continuous across the restart
    x = res.record["x"]
    steps = res.record["modes"].shape[0]
    assert x.shape[0] == steps + 1
    # every step's displacement is its velocities' (trapezoid): no jump at the resume
    dt = float(res.record["dt"])
    flown = np.diff(x[:, :, :3], axis=0) - 0.5 * dt * (x[:-1, :, 3:6] + x[1:, :, 3:6])
    assert np.abs(flown).max() < 0.1
    m = compute_metrics(res.record, res.config.to_dict(), res.messages)
    assert all(a["landed"] for a in m["agents"].values()), m["agents"]
    assert m["min_pair_distance_m"] >= m["R"]
    assert m["min_hc"] >= -0.05
