"""Every ending of `rdv run` through processes leaves its results: metrics.json with the
outcome and the reason, and the record of the steps flown. A step that cannot complete ends
the run as aborted within its deadline, naming who it waited for; a sim killed mid-run leaves
the steps of its last checkpoint; Ctrl-C stops the run with exit code 130; a run whose steps
run out exits 3 with the followers still flying named."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from agents import wire
from agents.bus import free_port, open_client
from agents.config import load_config
from sim.analysis.records import write_results
from sim.cli.main import main
from sim.runtime.launch import LaunchError, launch_in_thread

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"
ROOT = PAPER.parents[1]


def _pids(work: Path, budget_s: float = 120.0) -> dict[str, int]:
    end = time.monotonic() + budget_s
    f = work / "procs" / "pids.json"
    while not f.exists() and time.monotonic() < end:
        time.sleep(0.05)
    return json.loads(f.read_text())


def _launch_until(tmp_path: Path, run: str, at_step: int, step_timeout_s: float):
    """A paper run through processes, held at ``at_step`` (its tick seen): the run's thread,
    its box, the client that watched it and the ticks seen."""
    over = ["scenario.max_steps=30", "runtime.min_step_s=0.1"]
    cfg = load_config(PAPER, over, seed=0)
    args = [str(PAPER), "--seed", "0"] + [a for o in over for a in ("--set", o)]
    port = free_port()
    th, box = launch_in_thread(cfg, args, tmp_path / "run", run, port, timeout_s=240,
                               step_timeout_s=step_timeout_s)
    ticks: list[int] = []
    bus = open_client(f"tcp/127.0.0.1:{port}")
    bus.subscribe(wire.key_clock(run), lambda k, p: ticks.append(wire.decode(p).header.step))
    end = time.monotonic() + 180
    while (not ticks or ticks[-1] < at_step) and th.is_alive() and time.monotonic() < end:
        time.sleep(0.02)
    return cfg, th, box, bus, ticks


def _written(tmp_path: Path, res) -> dict:
    out = tmp_path / "results"
    m = write_results(res, out, 1.0, plots=False)
    assert (out / "record.npz").exists()
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk["outcome"] == m["outcome"] and on_disk["reason"] == m["reason"]
    return m


def test_a_dead_leader_aborts_the_run_with_the_steps_flown(tmp_path):
    """The run cannot lose its leader: the sim ends the run as aborted at once, naming it."""
    _cfg, th, box, bus, _ticks = _launch_until(tmp_path, "lead", 4, step_timeout_s=5.0)
    pids = _pids(tmp_path / "run")
    os.kill(pids["leader"], signal.SIGKILL)
    killed = time.monotonic()
    th.join(timeout=120)
    ended_s = time.monotonic() - killed
    bus.close()
    assert not th.is_alive()
    err = box.get("err")
    assert isinstance(err, LaunchError), box
    assert err.ending["outcome"] == "aborted"
    assert "leader" in err.ending["reason"], err.ending
    assert ended_s < 5.0 + 15.0, ended_s
    res = err.result
    assert res is not None and res.record["x"].shape[0] - 1 >= 4
    m = _written(tmp_path, res)
    assert m["outcome"] == "aborted" and "leader" in m["reason"]
    assert np.isfinite(res.record["x"]).all()


def test_a_step_that_cannot_complete_aborts_within_its_deadline_naming_what_is_missing(
        tmp_path):
    """The shaper frozen for good: no follower gets its plan copies, so none can step; the
    sim ends the run within its 3 s deadline (not 60), naming the followers it waited for,
    and each of them says what it lacks, from whom."""
    _cfg, th, box, bus, _ticks = _launch_until(tmp_path, "frozen", 4, step_timeout_s=3.0)
    pids = _pids(tmp_path / "run")
    os.kill(pids["shaper"], signal.SIGSTOP)
    stopped = time.monotonic()
    th.join(timeout=120)
    ended_s = time.monotonic() - stopped
    bus.close()
    assert not th.is_alive()
    err = box.get("err")
    assert isinstance(err, LaunchError), box
    reason = err.ending["reason"]
    assert err.ending["outcome"] == "aborted" and "no input from f" in reason, reason
    assert "from shaper" in reason, reason  # the culprit, in the waiting follower's words
    assert ended_s < 3.0 + 5.0 + 15.0, ended_s  # its deadline, the end, one SIGKILL
    assert err.result is not None and err.result.record["x"].shape[0] - 1 >= 4


def test_a_killed_sim_leaves_the_steps_of_its_last_checkpoint(tmp_path):
    _cfg, th, box, bus, _ticks = _launch_until(tmp_path, "simkill", 5, step_timeout_s=5.0)
    pids = _pids(tmp_path / "run")
    os.kill(pids["sim"], signal.SIGKILL)
    th.join(timeout=120)
    bus.close()
    assert not th.is_alive()
    err = box.get("err")
    assert isinstance(err, LaunchError), box
    assert err.ending["outcome"] == "aborted" and "sim" in err.ending["reason"]
    res = err.result
    assert res is not None and res.record["x"].shape[0] - 1 >= 4
    m = _written(tmp_path, res)
    assert m["outcome"] == "aborted" and "killed" in m["reason"]


def test_ctrl_c_stops_the_run_and_keeps_its_results(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "sim.cli", "run", str(PAPER), "--out", str(out), "-q",
           "--no-plots", "--set", "runtime.min_step_s=0.2"]
    # Ctrl-C at a terminal: SIGINT as the launcher's default, even where this test runs in
    # the background of a shell (which starts its jobs with SIGINT ignored, and a Python
    # started so never turns SIGINT into KeyboardInterrupt)
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        ckpt = out / "procs" / "sim.ckpt"  # written after every step the world flew
        end = time.monotonic() + 180
        while not ckpt.exists() and p.poll() is None and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.5)
        os.kill(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 130, err
    assert "Traceback" not in err
    m = json.loads((out / "metrics.json").read_text())
    assert m["outcome"] == "interrupted" and "Ctrl-C" in m["reason"]
    assert m["steps"] >= 1 and (out / "record.npz").exists()


def test_a_run_whose_steps_run_out_exits_3_naming_those_still_flying(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", str(PAPER), "--out", str(out), "-q", "--no-plots",
               "--set", "scenario.max_steps=3"])
    assert rc == 3
    m = json.loads((out / "metrics.json").read_text())
    assert m["outcome"] == "in_flight" and "f1, f2" in m["reason"] and m["steps"] == 3
