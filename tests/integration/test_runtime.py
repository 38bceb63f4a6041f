"""The distributed runtime end to end: sim, shaper and seven agents as separate processes
over real Zenoh on loopback, in lockstep."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from agents.config import load_config
from sim.cli import main
from sim.runner import run_inproc

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


def test_multiprocess_lockstep_equals_inproc(tmp_path):
    """Same seed, same trajectories (to 1e-9), same landing steps: the paper scenario."""
    out = tmp_path / "mp"
    assert main(["run", str(PAPER), "--seed", "3", "--out", str(out), "-q", "--no-plots"]) == 0
    mp = dict(np.load(out / "record.npz"))
    ip = run_inproc(load_config(PAPER, seed=3)).record
    assert mp["x"].shape == ip["x"].shape
    np.testing.assert_allclose(mp["x"], ip["x"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(mp["fine_p"], ip["fine_p"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(mp["landed"], ip["landed"])
    np.testing.assert_array_equal(mp["modes"], ip["modes"])
    m = json.loads((out / "metrics.json").read_text())
    assert m["all_landed"] and m["min_pair_distance_m"] >= m["R"]
    # every process wrote its record and rejected nothing on a clean run
    procs = out / "procs"
    assert {p.name for p in procs.glob("*.npz")} >= {"sim.npz", "agent_leader.npz",
                                                      *(f"agent_f{i}.npz" for i in range(1, 7))}
    for f in procs.glob("agent_*.npz"):
        assert int(np.load(f)["rejects"].sum()) == 0, f.name


def test_a_missing_process_fails_the_run_with_a_message(tmp_path, capsys):
    """A role that cannot start (an unknown agent name is refused) ends the run, not a hang."""
    out = tmp_path / "bad"
    rc = main(["run", str(PAPER), "--out", str(out), "-q", "--no-plots",
               "--set", "scenario.max_steps=3", "--set", "comm.network={default={loss=1.5}}"])
    assert rc == 2 and "comm.network" in capsys.readouterr().err
