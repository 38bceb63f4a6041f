"""Ctrl-C during a one-process run: the steps flown are its record, and its ending says so."""

from __future__ import annotations

import json

from agents.config import load_config
from sim.analysis.records import write_results
from sim.runtime.runner import run_inproc


def test_ctrl_c_keeps_the_steps_flown(tmp_path):
    cfg = load_config(overrides=["scenario.followers=2", "scenario.max_steps=20",
                                 "solver.codegen=false"])

    def progress(k: int, _total: int) -> None:
        if k == 2:
            raise KeyboardInterrupt

    res = run_inproc(cfg, progress)
    assert res.ending == {"outcome": "interrupted", "reason": "stopped by Ctrl-C after 2 steps"}
    assert res.record["x"].shape[0] == 3  # steps 0 and 1 flown, and the state they led to
    m = write_results(res, tmp_path, 1.0, plots=False)
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert m["outcome"] == on_disk["outcome"] == "interrupted"
    assert on_disk["reason"] == "stopped by Ctrl-C after 2 steps" and on_disk["steps"] == 2
