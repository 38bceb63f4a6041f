"""The `rdv` command: results written, broken configs refused with the key."""

from __future__ import annotations

import json

import numpy as np

from sim.cli.main import main

REQUIRED = {"scenario", "seed", "followers", "dt", "horizon", "steps", "all_landed", "agents",
            "min_pair_distance_m", "min_hc", "lambda_max_P", "theorem2_bound", "theorem2_holds",
            "solve_ms", "solver_failures", "messages"}


def test_run_writes_metrics_record_and_plots(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", "--out", str(out), "--seed", "5", "-q", "--set", "scenario.max_steps=4"])
    assert rc == 3  # four steps are not enough to land: reported, not hidden
    m = json.loads((out / "metrics.json").read_text())
    assert set(m) >= REQUIRED
    assert m["seed"] == 5 and m["steps"] == 4 and m["followers"] == 6
    assert set(m["agents"]) == {f"f{i}" for i in range(1, 7)}
    assert {"landed", "landing_step", "landing_error_m", "min_hc"} <= set(m["agents"]["f1"])
    assert {"median", "p95", "p99", "max"} <= set(m["solve_ms"])
    # every solve's CPU time is kept beside its wall time, and never exceeds it
    assert m["solve_cpu_ms"]["count"] == m["solve_ms"]["count"] > 0
    assert m["messages"]["sent"] == m["messages"]["delivered"] + m["messages"]["dropped"] > 0
    rec = dict(np.load(out / "record.npz"))
    assert rec["x"].shape == (5, 6, 9) and rec["fine_p"].shape[0] == 4 * int(rec["substeps"]) + 1
    solved = np.isfinite(rec["solve_ms"])
    assert np.array_equal(solved, np.isfinite(rec["solve_cpu_ms"]))
    assert np.all(rec["solve_cpu_ms"][solved] > 0.0)
    assert np.all(rec["solve_cpu_ms"][solved] <= rec["solve_ms"][solved] + 0.5)
    assert m["R"] <= m["min_pair_distance_m"] < 5.0  # closing in from the 5 m start hexagon
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["digest"] == m["config_digest"] and cfg["config"]["scenario"]["max_steps"] == 4
    for png in ("snapshots_3d", "top_view", "pair_distances", "hc_margins", "lambda_P",
                "solve_times"):
        assert (out / f"{png}.png").stat().st_size > 10_000
    assert "NOT landed" in capsys.readouterr().out


def test_broken_config_is_refused_with_the_key(tmp_path, capsys):
    rc = main(["run", "--out", str(tmp_path / "x"), "--set", "safety.R=-1"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "safety.R" in err and "allowed range" in err
    assert not (tmp_path / "x").exists()
    bad = tmp_path / "bad.toml"
    bad.write_text("[scenario]\nfollowers = 'six'\n")
    assert main(["run", str(bad), "--out", str(tmp_path / "y")]) == 2
    assert "scenario.followers" in capsys.readouterr().err
