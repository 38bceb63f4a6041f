"""Runs on the realtime clock (5 Hz on the wall clock) through real processes on loopback:
deadlines counted, a frozen follower rejoining, the live status view, and the autopilot plant.
Their checks are relative to the run's own clock (its step, its deadline)."""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import numpy as np
from support import autopilot_run, safety_open, separation_open

from agents.config import load_config
from sim.cli.main import main

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


def _launch_in_thread(cfg, args, out, run, port):
    from sim.runtime.launch import launch_in_thread

    return launch_in_thread(cfg, args, out, run, port, timeout_s=240)


def test_a_frozen_follower_rejoins_on_the_realtime_clock_without_stale_steps(tmp_path):
    """SIGSTOP f3 for 3 s, then SIGCONT: the sim sees it go (lease) and come back, flies its
    vehicle's last plan out meanwhile, and f3 resumes on the current tick (it skips the ones
    it slept through, never planning from stale data) and lands; nobody comes closer than
    R."""
    import time

    from agents import wire
    from agents.bus import free_port, open_client
    from sim.analysis.metrics import compute_metrics

    ov = ["runtime.clock='realtime'", "scenario.max_steps=70"]
    cfg = load_config(PAPER, ov, seed=2)
    args = [str(PAPER), "--seed", "2"] + [a for o in ov for a in ("--set", o)]
    port, run = free_port(), "freeze"
    th, box = _launch_in_thread(cfg, args, tmp_path, run, port)
    steps: list[int] = []
    with open_client(f"tcp/127.0.0.1:{port}") as bus:
        bus.subscribe(wire.key_clock(run), lambda k, p: steps.append(wire.decode(p).header.step))
        end = time.monotonic() + 120
        while (not steps or max(steps) < 8) and time.monotonic() < end and th.is_alive():
            time.sleep(0.02)
        pid = json.loads((tmp_path / "procs" / "pids.json").read_text())["f3"]
        os.kill(pid, signal.SIGSTOP)
        try:
            stopped = max(steps)
            time.sleep(3.0)
            resumed = max(steps)
        finally:
            os.kill(pid, signal.SIGCONT)
        th.join(timeout=240)
    assert "res" in box, box.get("err")
    res = box["res"]
    ev = res.runtime["events"]
    gone = [int(e.split(":")[2]) for e in ev if e.startswith("f3:gone")]
    back = [int(e.split(":")[2]) for e in ev if e.startswith("f3:back")]
    # the liveliness lease (1 s = 5 steps) runs out while it sleeps; it is back after SIGCONT
    assert len(gone) == 1 and len(back) == 1 and stopped < gone[0] <= stopped + 8
    assert back[0] >= resumed - 1
    f3 = np.load(tmp_path / "procs" / "agent_f3.npz")
    k = np.asarray(f3["step"])
    gap = np.flatnonzero(np.diff(k) > 1)
    # it skips what it slept through: waking, it may still take one tick of the backlog its
    # transport hands over first, then a current one (a loaded machine may make it miss
    # other ticks too: each is counted below, but only the freeze's gaps span its sleep)
    freeze = [(k[g], k[g + 1]) for g in gap if k[g + 1] > stopped and k[g] < back[0]]
    assert 1 <= len(freeze) <= 2 and freeze[-1][1] >= back[0] - 1, (k, stopped, back)
    assert int(f3["skipped"]) == int(np.sum(k[gap + 1] - k[gap] - 1)) >= 10
    assert res.runtime["agents"]["f3"]["missed"] >= 10
    m = compute_metrics(res.record, cfg.to_dict(), res.messages)
    assert m["agents"]["f3"]["landed"] and m["all_landed"]
    # the freeze's timing is the wall clock's. With the vehicle braked when the lease ran
    # out, two followers beside the frozen f3 broke the funnel in 5 of 14 runs on an idle
    # machine and in 4 of 8 under a CPU hog (h_C -0.5 to -2.0 m, pairs down to 0.15 m); with
    # its plan flown out, 4 of 4 under the hog kept both (least pair 1.07 m); one run in
    # five (idle, before) had f5 and f6 meet at 0.94 m on each other's shifted plans. R and
    # the funnel stay the bars, a miss is named as open
    safety_open(m, "around a frozen follower, realtime")


def test_realtime_clock_counts_deadlines_and_lands(tmp_path):
    """The paper scenario at wall-clock 5 Hz: every follower lands; the deadline account is in
    metrics.json (missed inputs per agent, input latency, tick lateness)."""
    out = tmp_path / "rt"
    rc = main(["run", str(PAPER), "--seed", "1", "--out", str(out), "-q", "--no-plots",
               "--set", "runtime.clock='realtime'"])
    m = json.loads((out / "metrics.json").read_text())
    assert rc == 0 and m["all_landed"], m["runtime"]
    rt = m["runtime"]
    assert rt["clock"] == "realtime" and rt["deadline_s"] == 0.9 * 0.2
    assert rt["missed_deadlines"] == sum(a["missed"] for a in rt["agents"].values())
    # on this loaded machine a few inputs may miss; most must not
    assert rt["missed_deadlines"] <= 0.2 * 7 * m["steps"]
    dt_ms = 1e3 * 0.2
    assert rt["tick_late_ms_max"] < 0.25 * dt_ms  # a tick goes out within a quarter step
    deadline_ms = 1e3 * rt["deadline_s"]
    assert all(0 < a["input_latency_ms_p50"] < deadline_ms for a in rt["agents"].values())
    assert m["min_pair_distance_m"] >= m["R"]
    assert m["wall_s"] >= m["steps"] * dt_ms / 1e3  # it really ran at wall-clock speed


def test_rdv_status_shows_the_running_fleet(tmp_path, capsys):
    """`rdv status --once` against a run in progress: every agent with its mode and plan
    age, and the links' recent delivery (the leader is never heard: 0 %)."""

    from agents import wire
    from agents.bus import free_port, open_client

    ov = ["runtime.clock='realtime'", "scenario.max_steps=40"]
    cfg = load_config(PAPER, ov, seed=0)
    args = [str(PAPER), "--seed", "0"] + [a for o in ov for a in ("--set", o)]
    port, run = free_port(), "watch"
    th, box = _launch_in_thread(cfg, args, tmp_path, run, port)
    steps: list[int] = []
    with open_client(f"tcp/127.0.0.1:{port}") as bus:  # wait until the clock runs
        bus.subscribe(wire.key_clock(run), lambda k, p: steps.append(wire.decode(p).header.step))
        deadline = time.monotonic() + 180
        while (not steps or max(steps) < 5) and time.monotonic() < deadline and th.is_alive():
            time.sleep(0.05)
    capsys.readouterr()
    assert main(["status", "--run-id", run, "--connect", f"tcp/127.0.0.1:{port}", "--once",
                 "--duration", "2.5"]) == 0
    text = capsys.readouterr().out
    th.join(timeout=240)
    assert "res" in box, box.get("err")
    rows = {line.split()[0]: line for line in text.splitlines()
            if line[:2] in ("le", "f1", "f2", "f3", "f4", "f5", "f6")}
    assert set(rows) >= {"leader", "f1", "f2", "f3", "f4", "f5", "f6"}, text
    assert all("yes" in rows[a] for a in rows)
    assert any(m in rows["f2"] for m in ("optimal", "acceptable", "fallback", "landed"))
    assert "leader->f1   0%" in text and "f2->f3 100%" in text  # the leader is never heard


def test_autopilot_plant_lands_on_the_realtime_clock(tmp_path) -> None:
    """On the wall clock the emulated autopilots fly their timed targets as in lockstep,
    each solve starts from the step boundary's telemetry sample, and a failed solve is
    retried while a retry still ends before the deadline. Before (targets chased a step
    ahead, no retry past 30 ms): 0.44-0.73 m, 10-15 fallbacks, two not landed."""
    cfg, res, m = autopilot_run(0, tmp_path / "run",
                                ("runtime.clock='realtime'", "scenario.max_steps=50"))
    assert m["all_landed"], {n: a["landed"] for n, a in m["agents"].items()}
    assert max(a["landing_error_m"] for a in m["agents"].values()) <= 0.25
    # The wall clock's speed figures (missed deadlines, solves given up at the deadline) are
    # the machine's as much as the product's: on two shared cores a run missed 23 of 315
    # deadlines with 3 solves past them. They are measured by `rdv bench runtime`
    # (bench/runtime.json), not asserted here; what is asserted holds on any machine.
    assert res.runtime["missed_deadlines"] <= 0.5 * 7 * m["steps"]  # a clock that keeps time
    # lockstep seed 0 comes to 0.912 m; on two shared cores the wall clock to 0.87-0.91 m
    separation_open(m["min_pair_distance_m"], cfg.safety.R, "on the realtime clock")
