"""The network fault rows through real processes: sim, shaper and seven agents over Zenoh on
loopback, in lockstep. Row 10's changes go to the running shaper's control key.

The default run takes seed 0 of the rows whose path through the runtime differs (the shaper's
delay, reordering and duplication, a partition, silent agents, changes on the control key, and
the paper's losses); the plain loss rows' seed 0, and seed 1 of every row, are slow (CI runs
them in a step of their own), and `pytest -m slow` runs seeds 2-9 as well. Every row and seed
also runs in one process (tests/runs/test_faults.py).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from support import fault_cases

from agents import wire
from agents.bus import free_port, open_client
from agents.config import load_config
from sim.campaigns.faults import LIVE, LIVE_CHANGES, ROWS, run_row_processes, violations
from sim.runtime.launch import launch
from sim.runtime.runner import run_inproc

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


def run_row(row: str, seed: int, out: Path):
    return run_row_processes(PAPER, row, seed, out)


#: the rows whose seed 0 the default run takes through processes
THROUGH = ("2_paper", "6_delay_300_100", "7_reorder_20_dup_5", "8_partition_5s",
           "9_two_silent", "10_changed_live")


@pytest.mark.parametrize(("row", "seed"),
                         fault_cases((0,), rows=THROUGH)
                         + fault_cases((0,), (pytest.mark.slow,),
                                       rows=sorted(set(ROWS) - set(THROUGH)))
                         + fault_cases((1,), (pytest.mark.slow,)))
def test_fault_row_through_processes(row: str, seed: int, tmp_path) -> None:
    m, res, _ = run_row(row, seed, tmp_path)
    assert not violations(m)
    # a clean network carries no rejected message anywhere; the link model's duplicates are
    # copies of a plan already held, ignored and counted where they arrive
    assert sum(n for c in res.rejects.values() for r, n in c.items() if r != "duplicate") == 0
    duplicates = sum(c.get("duplicate", 0) for c in res.rejects.values())
    assert duplicates <= sum(link.get("duplicated", 0) for link in res.links.values())


@pytest.mark.slow
@pytest.mark.parametrize(("row", "seed"), fault_cases(range(2, 10)))
def test_fault_row_through_processes_full_campaign(row: str, seed: int, tmp_path) -> None:
    m, _, _ = run_row(row, seed, tmp_path)
    assert not violations(m)


def test_a_live_change_on_the_control_key_is_the_scheduled_change(tmp_path) -> None:
    """Changing the model through the running shaper's control key at steps 6 and 14 gives
    exactly the run whose config schedules the same changes (one process)."""
    m, res, replies = run_row(LIVE, 0, tmp_path)
    assert [r.get("at_step") for r in replies] == [at for at, _ in LIVE_CHANGES], replies
    shaper = json.loads((tmp_path / "procs" / "shaper.json").read_text())
    assert [(c["at_step"], c["source"]) for c in shaper["changes"]] == \
        [(at, "control") for at, _ in LIVE_CHANGES]
    ref = run_inproc(load_config(PAPER, ROWS[LIVE], seed=0)).record
    np.testing.assert_allclose(res.record["x"], ref["x"], rtol=0, atol=1e-9)
    assert m["messages"]["dropped"] > 0


def test_a_bad_control_request_is_refused_with_the_reason(tmp_path) -> None:
    """A malformed change is answered with an error naming what is wrong and never applied."""
    cfg = load_config(PAPER, ["scenario.max_steps=6"], seed=0)
    args = [str(PAPER), "--seed", "0", "--set", "scenario.max_steps=6"]
    port, run = free_port(), "badctl"
    box: dict = {}
    th = threading.Thread(target=lambda: box.update(res=launch(
        cfg, args, tmp_path, timeout_s=240, run=run, port=port)))
    th.start()
    answers = []
    with open_client(f"tcp/127.0.0.1:{port}") as bus:
        end = time.monotonic() + 60
        while not answers and time.monotonic() < end and th.is_alive():
            answers = bus.get(wire.key_shaper_config(run), json.dumps(
                {"network": {"default": {"loss": 1.5}}}).encode(), timeout_s=1.0)
        state = bus.get(wire.key_shaper_config(run), None, timeout_s=2.0)
    th.join(timeout=240)
    assert answers and state
    reply = json.loads(answers[0])
    assert reply["ok"] is False and "loss" in reply["error"]
    assert json.loads(state[0])["model"]["default"]["loss"] == 0.0
    shaper = json.loads((tmp_path / "procs" / "shaper.json").read_text())
    assert shaper["changes"] == [] and shaper["control_refused"] == 1
