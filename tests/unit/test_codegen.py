"""Compiled NLP functions: built once, cached on disk, reused, and numerically the same."""

from __future__ import annotations

import numpy as np
import pytest

from agents import codegen
from agents.config import load_config
from agents.ocp import LeaderOCP, leader_reference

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
