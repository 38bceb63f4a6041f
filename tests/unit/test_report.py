"""sim.analysis.report on a real (short) run: its numbers are metrics.json's, the sections of a
multi-process run appear when present and are left out when absent."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import pytest

from sim.analysis.records import RunDirError
from sim.analysis.report import main, report

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"




def _rows(text: str, section: str) -> dict[str, list[str]]:
    """The rows of a table section, by their first cell."""
    block = text.split(f"\n\n{section}")[1].split("\n\n")[0]
    lines = block.splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.strip().startswith("---")) + 1
    return {ln.split()[0]: ln.split() for ln in lines[start:] if ln.strip()}


def test_report_numbers_are_the_metrics(run_dir: Path) -> None:
    m = json.loads((run_dir / "metrics.json").read_text())
    text = report(run_dir)
    assert m["all_landed"], "the fixture run should land"
    rows = _rows(text, "followers")
    assert list(rows) == list(m["agents"])
    for n, a in m["agents"].items():
        r = rows[n]
        assert r[1] == str(a["landing_step"])
        assert r[3] == f"{a['landing_error_m']:.3f}"
        assert r[4] == f"{a['min_hc']:+.3f}"
        assert r[5] == f"{a['min_distance_m']:.3f}"
        assert r[6] == str(a["fallbacks"])
        assert r[8] == f"{a['solve_ms']['median']:.1f}"
        assert r[9] == f"{a['solve_ms']['p99']:.1f}"
        assert r[10] == f"{a['solve_cpu_ms']['median']:.1f}"
    pi, pj = m["min_pair"]
    assert (f"min pair distance {m['min_pair_distance_m']:.3f} m between {pi} and {pj} "
            f"at t = {m['min_pair_distance_at_s']:.2f} s") in text
    assert (f"lambda_max(P) = {m['lambda_max_P']:.4f} m^2 vs bound "
            f"{m['theorem2_bound']:.3f} m^2: holds") in text
    links = _rows(text, "links")
    assert set(links) == set(m["links"])
    for name, lk in m["links"].items():
        assert links[name][1:4] == [str(lk["sent"]), str(lk["delivered"]), str(lk["dropped"])]
    msg = m["messages"]
    assert (f"sent {msg['sent']}, delivered {msg['delivered']}, dropped {msg['dropped']}"
            in text)
    assert "runtime: clock inproc" in text and "(in-process)" in text
    assert "rejected messages" not in text  # an in-process run has no wire to reject from


def test_report_of_a_multi_process_run(run_dir: Path, tmp_path: Path) -> None:
    d = tmp_path / "mp"
    shutil.copytree(run_dir, d)
    (d / "procs").mkdir()
    m = json.loads((d / "metrics.json").read_text())
    reasons = {"malformed": 0, "stale": 0}
    m["rejected_messages"] = {"f1": dict(reasons), "f3": {**reasons, "stale": 2}}
    m["dead_processes"] = {"f4": 9}
    m["runtime"] = {"clock": "realtime", "deadline_s": 0.18, "missed_deadlines": 45,
                    "tick_late_ms_max": 0.27, "events": ["f4 gone at step 9"],
                    "agents": {"f1": {"missed": 7, "late_inputs": 1, "skipped_steps": 0,
                                      "input_latency_ms_p50": 61.5,
                                      "input_latency_ms_max": 100.9,
                                      "busy_ms_p50": 30.0, "busy_ms_max": 125.5}},
                    "refused_by_family": {
                        "f2": {"link": {"duplicate": 12, "conflict": 1},
                               "truth": {"seq_jump": 3, "stamp": 1, "duplicate": 2}},
                        "shaper": {"traj": {"malformed": 5}}},
                    "recovery": {"f2": {"asked": 4, "recovered": {"link": 1, "truth": 1},
                                        "answered": 0},
                                 "shaper": {"asked": 2, "recovered": {}, "answered": 9}},
                    "resent": {"sim": 16}}
    (d / "metrics.json").write_text(json.dumps(m))
    text = report(d)
    refused = text.split("refused copies")[1].split("\n\n")[0].splitlines()
    assert any(r.split() == ["f2", "link", "12", "1", "0", "-"] for r in refused), refused
    assert any(r.split() == ["f2", "truth", "2", "0", "4", "seq_jump", "3,", "stamp", "1"]
               for r in refused), refused
    assert any(r.split() == ["shaper", "traj", "0", "0", "5", "malformed", "5"]
               for r in refused), refused
    rec = _rows(text, "recovery")
    assert rec["f2"] == ["f2", "4", "2", "link", "1,", "truth", "1", "0", "0"]
    assert rec["shaper"] == ["shaper", "2", "0", "-", "9", "0"]
    assert rec["sim"] == ["sim", "0", "0", "-", "0", "16"]
    assert "(multi-process)" in text
    assert "dead processes: f4 at step 9" in text
    assert "  f3: stale 2" in text and "  f1:" not in text.split("rejected messages")[1]
    assert "runtime: clock realtime" in text
    assert "deadline 180 ms, missed deadlines 45" in text
    assert _rows(text, "runtime")["f1"][1:3] == ["7", "1"]
    assert "event: f4 gone at step 9" in text


def test_missing_sections_are_left_out(run_dir: Path, tmp_path: Path) -> None:
    d = tmp_path / "bare"
    shutil.copytree(run_dir, d)
    m = json.loads((d / "metrics.json").read_text())
    for key in ("links", "messages", "runtime", "rejected_messages", "dead_processes"):
        m.pop(key)
    (d / "metrics.json").write_text(json.dumps(m))
    text = report(d)
    assert "followers" in text and "Theorem 2" in text
    assert "\nlinks" not in text and "runtime" not in text and "dead processes" not in text


def test_not_a_run(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "metrics.json").write_text("{}")
    with pytest.raises(RunDirError, match=r"config\.json is missing"):
        report(tmp_path)
    assert main(argparse.Namespace(dir=str(tmp_path))) == 2
    assert "config.json is missing" in capsys.readouterr().err


def test_main_prints_the_report(run_dir: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argparse.Namespace(dir=str(run_dir))) == 0
    assert capsys.readouterr().out == report(run_dir) + "\n"
