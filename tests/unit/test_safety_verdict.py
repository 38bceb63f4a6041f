"""A loss of separation or a funnel breach is never silent: the metrics name the pair or
follower, when and by how much, and the sources each used; `rdv run` exits 4 on either."""

from __future__ import annotations

import numpy as np

from sim.analysis.metrics import FUNNEL_TOL, pair_distance_series, safety_verdict
from sim.analysis.report import violation_lines
from sim.cli.run import exit_code

DT, SUB, S = 0.2, 10, 20


def _record(gap: float) -> dict[str, np.ndarray]:
    """Three followers; f1 and f3 cross with least distance `gap` at t = 1.24 s (step 6)."""
    t = np.arange(S * SUB + 1) * DT / SUB
    fp = np.zeros((t.size, 3, 3))
    fp[:, 0] = np.stack([t - 1.24, 0 * t, 10 + 0 * t], -1)  # f1 along x
    fp[:, 1] = [20.0, 20.0, 10.0]  # f2 far away
    fp[:, 2] = np.stack([0 * t, gap + 0 * t, 10 + 0 * t], -1)  # f3 still, `gap` off the path
    src = np.full((S, 3, 4), "plan", dtype="<U6")
    src[6, 0, 3] = "shift"
    src[6, 2, 1] = "ekf"
    return {"fine_p": fp, "fine_t": t, "dt": np.float64(DT), "R": np.float64(1.0),
            "c_z": np.float64(1.0), "x": np.zeros((S + 1, 3, 9)), "sources": src}


def test_a_pair_below_the_radius_is_named_with_its_step_depth_and_sources():
    rec = _record(0.8)
    d, pairs = pair_distance_series(rec)
    hc = np.ones((d.shape[0], 3))
    v = safety_verdict(rec, ["f1", "f2", "f3"], d, pairs, hc)
    assert not v["separation_ok"] and v["funnel_ok"]
    (lost,) = v["separation_violations"]
    assert lost["pair"] == ["f1", "f3"]
    assert abs(lost["min_distance_m"] - 0.8) < 1e-9 and abs(lost["below_R_m"] - 0.2) < 1e-9
    assert abs(lost["t_s"] - 1.24) < 1e-9
    assert lost["step"] == 6 and lost["first_step"] == 3  # below R from t = 0.66
    assert lost["sources"] == {"f1": "shift", "f3": "ekf"}
    line = violation_lines({**v, "funnel_tol_m": FUNNEL_TOL})[0]
    assert "f1 and f3" in line and "0.800 m" in line and "step 6" in line and "f3 used ekf" in line
    assert exit_code({"all_landed": True, **v}) == 4
    assert exit_code({"all_landed": False, **v}) == 4  # safety before landing


def test_a_pair_at_the_radius_and_a_shallow_dip_are_safe():
    rec = _record(1.0)
    d, pairs = pair_distance_series(rec)
    hc = np.ones((d.shape[0], 3))
    hc[50, 1] = -FUNNEL_TOL + 1e-6  # within the tolerance
    v = safety_verdict(rec, ["f1", "f2", "f3"], d, pairs, hc)
    assert v["separation_ok"] and v["funnel_ok"]
    assert v["separation_violations"] == [] and v["funnel_violations"] == []
    assert violation_lines(v) == []
    assert exit_code({"all_landed": True, **v}) == 0
    assert exit_code({"all_landed": False, **v}) == 3


def test_a_funnel_breach_is_named():
    rec = _record(3.0)
    d, pairs = pair_distance_series(rec)
    hc = np.ones((d.shape[0], 3))
    hc[95, 1], hc[120, 2] = -0.3, -0.06
    v = safety_verdict(rec, ["f1", "f2", "f3"], d, pairs, hc)
    assert v["separation_ok"] and not v["funnel_ok"]
    assert [f["agent"] for f in v["funnel_violations"]] == ["f2", "f3"]  # worst first
    assert v["funnel_violations"][0]["step"] == 9 and v["funnel_violations"][0]["min_hc"] == -0.3
    assert exit_code({"all_landed": True, **v}) == 4
    assert "FUNNEL BREACHED: f2 at h_C -0.300 m" in violation_lines(v)[0]
