"""sim.analysis.records on a real (short) run: load_run gives back what the run wrote, the
tables are long (one row per step and follower), and a directory that is not a run is named as
such."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from sim.analysis.records import RUN_FILES, RunDirError, agents_table, load_run, steps_table

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"




def test_load_run_round_trips_the_record(run_dir: Path) -> None:
    run = load_run(run_dir)
    with np.load(run_dir / "record.npz") as z:
        assert set(run.record) == set(z.files)
        for k in z.files:
            a, b = run.record[k], z[k]
            assert a.shape == b.shape and a.dtype == b.dtype, k
            if a.dtype.kind == "f":
                np.testing.assert_array_equal(a, b, err_msg=k)  # NaNs compare equal here
            else:
                assert np.array_equal(a, b), k
    cfg = json.loads((run_dir / "config.json").read_text())
    assert run.config == cfg["config"]
    assert run.digest == cfg["digest"] == run.metrics["config_digest"]
    assert run.metrics == json.loads((run_dir / "metrics.json").read_text())
    assert run.names == [f"f{i}" for i in range(1, 7)]
    assert run.steps == run.metrics["steps"]
    assert not run.multi_process and run.procs == {}


def test_steps_table_has_a_row_per_step_and_follower(run_dir: Path) -> None:
    run = load_run(run_dir)
    tab = steps_table(run)
    S, M = run.steps, len(run.names)
    assert {len(v) for v in tab.values()} == {S * M}
    for col in ("step", "t", "agent", "x", "y", "z", "vx", "vy", "vz", "mode", "solve_ms",
                "iterations", "max_slack", "lam_P", "landing_error_est", "landed",
                "src_leader", *(f"src_{n}" for n in run.names)):
        assert col in tab, col
    rec = run.record
    row = 7 * M + 2  # step 7, f3
    assert (tab["step"][row], tab["agent"][row]) == (7, "f3")
    assert tab["t"][row] == pytest.approx(7 * float(rec["dt"]))
    assert tab["z"][row] == rec["x"][7, 2, 2] and tab["vx"][row] == rec["x"][7, 2, 3]
    assert tab["mode"][row] == rec["modes"][7, 2]
    assert tab["iterations"][row] == rec["iterations"][7, 2]
    assert tab["src_f3"][row] == ""  # itself
    assert tab["src_leader"][row] == rec["sources"][7, 2, 0] == "ekf"  # the leader is unheard
    assert set(tab["src_f1"]) <= {"", "plan", "shift", "spot", "ekf", "deck", "naive"}
    # plain Python values: the table serialises as it is
    json.loads(json.dumps(tab))
    assert all(isinstance(v, float) for v in tab["solve_ms"])


def test_agents_table_matches_metrics(run_dir: Path) -> None:
    run = load_run(run_dir)
    tab = agents_table(run)
    assert tab["agent"] == run.names
    assert {len(v) for v in tab.values()} == {len(run.names)}
    for i, n in enumerate(run.names):
        a = run.metrics["agents"][n]
        assert tab["landing_step"][i] == a["landing_step"]
        assert tab["landing_error_m"][i] == a["landing_error_m"]
        assert tab["solve_ms_p99"][i] == a["solve_ms"]["p99"]
        heard = tab["heard_plan"][i] + tab["heard_shift"][i] + tab["heard_ekf"][i]
        assert heard <= run.steps * (len(run.names) - 1)


def test_a_directory_that_is_not_a_run_names_the_missing_file(tmp_path: Path,
                                                              run_dir: Path) -> None:
    with pytest.raises(RunDirError, match="does not exist"):
        load_run(tmp_path / "nowhere")
    with pytest.raises(RunDirError, match=r"metrics\.json is missing"):
        load_run(tmp_path)
    for present in range(1, len(RUN_FILES)):
        d = tmp_path / f"partial{present}"
        d.mkdir()
        for name in RUN_FILES[:present]:
            (d / name).write_bytes((run_dir / name).read_bytes())
        with pytest.raises(RunDirError, match=f"{re.escape(RUN_FILES[present])} is missing"):
            load_run(d)
