"""`rdv campaign`: a parameter sweep over seeds in parallel processes, its table and plot."""

from __future__ import annotations

import json
from pathlib import Path

from sim.campaigns.campaign import Case, parse_seeds, run_case
from sim.cli.main import main

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


def test_parse_seeds():
    assert parse_seeds("0-3") == [0, 1, 2, 3] and parse_seeds("1,5") == [1, 5]


def test_a_loss_sweep_writes_the_table_the_json_and_the_plot(tmp_path):
    out = tmp_path / "sweep"
    rc = main(["campaign", str(PAPER), "--seeds", "0", "--sweep", "comm.loss=0.0,0.6",
               "--jobs", "2", "--out", str(out), "-q"])
    assert rc in (0, 3)
    results = json.loads((out / "campaign.json").read_text())
    rows = json.loads((out / "sweep.json").read_text())
    assert [r["label"] for r in results] == ["comm.loss=0.0", "comm.loss=0.6"]
    assert [r["value"] for r in rows] == ["0.0", "0.6"]
    assert (out / "sweep.png").stat().st_size > 10_000
    md = (out / "campaign.md").read_text()
    for r in results:  # the table carries the runs' own numbers
        assert f"{r['min_pair_distance_m']:.3f}" in md
        assert r["outcome"] in ("landed", "safe_hold", "in_flight")
    # a worker's summary is the same run as one made here
    again = run_case(Case("x", str(PAPER), ("comm.loss=0.6",), 0))
    assert again["min_pair_distance_m"] == results[1]["min_pair_distance_m"]
    assert rc == (3 if any(r["violations"] for r in results) else 0)


def test_a_broken_sweep_value_is_refused_before_any_run(tmp_path, capsys):
    rc = main(["campaign", str(PAPER), "--seeds", "0", "--sweep", "comm.loss=0.2,1.5",
               "--out", str(tmp_path / "bad"), "-q"])
    assert rc == 2 and "comm.loss" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
