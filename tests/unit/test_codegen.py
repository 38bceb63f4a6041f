"""Compiled NLP functions: built once, cached on disk, reused, and numerically the same."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from agents import codegen
from agents.config import load_config
from agents.ocp import LeaderOCP, leader_reference

CONFIGS = Path(__file__).resolve().parents[2] / "config"

pytestmark = pytest.mark.skipif(codegen.compiler() is None, reason="no C compiler")


def test_compiled_solver_is_cached_and_matches_the_interpreted_one(tmp_path, monkeypatch):
    monkeypatch.setenv("RDV_CACHE_DIR", str(tmp_path))
    over = ["scenario.horizon=5", "predictor.max_age=4", "leader.speed=1.0"]
    plain = LeaderOCP(load_config(overrides=over))
    built = LeaderOCP(load_config(overrides=[*over, "solver.codegen=true"]))
    assert built.compiled is not None and built.compiled.parent == tmp_path
    libs = list(tmp_path.glob("nlp_*.so"))
    assert libs == [built.compiled]
    mtime = built.compiled.stat().st_mtime_ns
    again = LeaderOCP(load_config(overrides=[*over, "solver.codegen=true"]))
    assert again.compiled == built.compiled and built.compiled.stat().st_mtime_ns == mtime
    cfg = load_config(overrides=over)
    x0 = np.array([0.2, -0.1, 0.05, 0.5, 0.0, 0.0])
    ref = leader_reference(cfg, 0.0)
    a, b = plain.solve(x0, ref), again.solve(x0, ref)
    assert a.status == b.status == "optimal"
    np.testing.assert_allclose(b.u0, a.u0, atol=1e-8)
    np.testing.assert_allclose(b.states, a.states, atol=1e-8)
    # a different problem gets its own library
    LeaderOCP(load_config(overrides=["scenario.horizon=6", "predictor.max_age=4",
                                     "solver.codegen=true"]))
    assert len(list(tmp_path.glob("nlp_*.so"))) == 2


def test_without_a_compiler_the_functions_stay_interpreted(tmp_path, monkeypatch):
    monkeypatch.setenv("RDV_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(codegen, "compiler", lambda: None)
    ocp = LeaderOCP(load_config(overrides=["scenario.horizon=5", "predictor.max_age=4",
                                           "solver.codegen=true"]))
    assert ocp.compiled is None and not list(tmp_path.iterdir())
    sol = ocp.solve(np.zeros(6), np.zeros((6, 6)))
    assert sol.status == "optimal"


def test_prebuild_builds_each_problem_of_a_fleet_once(monkeypatch):
    """Twelve followers with five slots: the slots' problem and the full one (11
    neighbours), and the leader's (building the NLPs is real; compiling them, recorded
    by key, is left out: it would take minutes)."""
    from agents import ocp as ocp_mod
    from agents.prebuild import prebuild

    keys: list[str] = []
    monkeypatch.setattr(ocp_mod, "compiled_library", lambda make, key: keys.append(key))
    cfg = load_config(CONFIGS / "scale12.toml", ["safety.neighbour_slots=5"])
    built = prebuild(cfg)
    assert [(b.what, len(b.libraries)) for b in built] == [("follower", 2), ("leader", 1)]
    assert len(keys) == len(set(keys)) == 3


def test_rdv_compile_builds_then_finds_the_paper_problems_cached(capsys):
    """The real compile (or the cache this session's first run filled): every problem is a
    library, and a second call compiles nothing."""
    from sim.cli.main import main

    assert main(["compile", str(CONFIGS / "paper.toml")]) == 0
    assert main(["compile", str(CONFIGS / "paper.toml")]) == 0
    second = capsys.readouterr().out.split("cache:")[1]
    assert second.count("cached") == 2 and "compiled now" not in second


def test_rdv_compile_without_a_compiler_says_so(monkeypatch, capsys):
    from sim.cli.main import main

    monkeypatch.setattr(codegen, "compiler", lambda: None)
    assert main(["compile", str(CONFIGS / "paper.toml")]) == 1
    assert "no C compiler" in capsys.readouterr().err
    assert main(["compile", str(CONFIGS / "paper.toml"), "--set", "solver.codegen=false"]) == 0
