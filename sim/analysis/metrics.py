"""Metrics of a run from its record: landing, true separation and funnel margins between the
control steps (every plant substep), Theorem 2, solve times, messages. Pure."""

from __future__ import annotations

from itertools import combinations
from typing import Any

import numpy as np

from agents.constraints import chi2_scale, h_c, scaled_distance
from agents.follower import (
    FALLBACK_MODES,
    MODE_ACCEPTABLE,
    MODE_BRAKE,
    MODE_ITERATE,
    MODE_OPTIMAL,
    MODE_SHIFTED,
)

HOLD_SPEED = 0.5  # m/s: a follower slower than this at the end, above the funnel, is holding
# the funnel's tolerance below h_C = 0 (issue of record: a violation is never silent); the
# separation's is none: the true distance must stay >= R
FUNNEL_TOL = 0.05


def _pct(values: np.ndarray) -> dict[str, float | None]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"median": None, "p95": None, "p99": None, "max": None, "count": 0}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max()), "count": int(v.size)}


def solve_cpu_ms(rec: dict[str, np.ndarray]) -> np.ndarray:
    """The record's solve CPU times (S, M), ms; all NaN in a record written before they
    were kept."""
    return np.asarray(rec.get("solve_cpu_ms", np.full_like(rec["solve_ms"], np.nan)), float)


def pair_distance_series(rec: dict[str, np.ndarray]) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """||C (p_i - p_j)|| at every fine sample: (K, pairs) and the pair list."""
    fp = rec["fine_p"]
    pairs = list(combinations(range(fp.shape[1]), 2))
    cz = float(rec.get("c_z", 1.0))
    if not pairs:
        return np.zeros((fp.shape[0], 0)), pairs
    d = np.stack([scaled_distance(fp[:, i], fp[:, j], cz) for i, j in pairs], -1)
    return d, pairs


def hc_series(rec: dict[str, np.ndarray]) -> np.ndarray:
    """True h_C of every follower at every fine sample: (K, M)."""
    fp, pl = rec["fine_p"], rec["fine_pl"]
    return h_c(fp, pl[:, None, :2], float(rec["h_s"]), float(rec["beta"]),
               float(rec["r_platform"]))


def _agent_metrics(rec: dict[str, np.ndarray], names: list[str], d: np.ndarray,
                   pairs: list[tuple[int, int]], hc: np.ndarray) -> dict[str, dict]:
    """Per follower: its landing, margins, solve times and fallbacks."""
    M, landed, spots = len(names), rec["landed"], rec["spots"]
    cpu = solve_cpu_ms(rec)
    agents = {}
    for i, n in enumerate(names):
        hit = np.flatnonzero(landed[:, i])
        step = int(hit[0]) if hit.size else None
        err = None
        if step is not None:
            p, pl = rec["x"][step, i, :3], rec["xl"][step, :2]
            err = float(np.linalg.norm(p - (np.array([pl[0], pl[1], 0.0]) + spots[i])))
        modes = rec["modes"][:, i]
        agents[n] = {
            "landed": step is not None, "landing_step": step,
            "landing_time_s": None if step is None else step * float(rec["dt"]),
            "landing_error_m": err, "min_hc": float(np.min(hc[:, i])),
            "min_distance_m": float(np.min(d[:, [k for k, pr in enumerate(pairs) if i in pr]]))
            if M > 1 else None,
            "solve_ms": _pct(rec["solve_ms"][:, i]),
            "solve_cpu_ms": _pct(cpu[:, i]),
            "fallbacks": int(np.isin(modes, FALLBACK_MODES).sum()),
            "softened_steps": int((rec["max_slack"][:, i] > 1e-4).sum()),
            # steps with no decision of its controller (frozen, dead): its vehicle flew its
            # last plan out, then braked
            "no_controller_steps": int((modes == "dead").sum()),
        }
    return agents


def compute_metrics(rec: dict[str, np.ndarray], cfg_dict: dict[str, Any],
                    messages: dict[str, int], links: dict[str, dict[str, int]] | None = None
                    ) -> dict[str, Any]:
    """The run's metrics.json content."""
    names = [str(n) for n in rec["names"]]
    M = len(names)
    steps = int(rec["solve_ms"].shape[0])
    landed = rec["landed"]
    d, pairs = pair_distance_series(rec)
    hc = hc_series(rec)
    fine_t = rec["fine_t"]
    agents = _agent_metrics(rec, names, d, pairs, hc)
    safety = safety_verdict(rec, names, d, pairs, hc)
    safety["consistency"] = consistency(rec, float(cfg_dict["safety"]["p"]))
    k_min = int(np.argmin(d.min(axis=1))) if d.size else None
    pair_min = None
    if k_min is not None:
        pi, pj = pairs[int(np.argmin(d[k_min]))]
        pair_min = [names[pi], names[pj]]
    lam = rec["lam_P"]
    bound = float(rec["theorem2_bound"])
    # Theorem 2 per step, over the followers still flying (a landed one needs no prediction).
    flying_lam = np.where(landed[:-1], -np.inf, np.nan_to_num(lam, nan=-np.inf))
    lam_step = flying_lam.max(axis=1) if lam.size else np.zeros(0)
    held = lam_step < bound
    all_modes = rec["modes"]
    # how the run ended: all landed, or the others hovering clear of everything (a safe hold)
    flying_end = ~landed[-1]
    speeds = np.linalg.norm(rec["x"][-1, :, 3:6], axis=1)
    holding = bool(np.all(speeds[flying_end] < HOLD_SPEED) and np.all(hc[-1, flying_end] > 0.0))
    outcome = "landed" if not flying_end.any() else ("safe_hold" if holding else "in_flight")
    safety["hold_reason"] = hold_reason(rec, names, hc, speeds, float(cfg_dict["follower"]["eps"]))
    flying = all_modes != "landed"
    return {
        "scenario": cfg_dict["scenario"]["name"], "seed": cfg_dict["scenario"]["seed"],
        "followers": M, "dt": float(rec["dt"]), "horizon": int(rec["horizon"]), "steps": steps,
        "all_landed": bool(all(a["landed"] for a in agents.values())),
        "outcome": outcome,
        "last_landing_step": max((a["landing_step"] for a in agents.values()
                                  if a["landing_step"] is not None), default=None),
        "agents": agents,
        "R": float(rec["R"]),
        "min_pair_distance_m": float(d.min()) if d.size else None,
        "min_pair_distance_at_s": float(fine_t[k_min]) if k_min is not None else None,
        "min_pair": pair_min,
        "min_hc": float(hc.min()),
        **safety,
        "lambda_max_P": float(np.nanmax(lam)) if np.isfinite(lam).any() else None,
        "theorem2_bound": bound,
        "theorem2_holds": bool(held.all()),
        "theorem2_first_step": int(np.argmax(held)) if held.any() else None,
        "theorem2_failed_steps": int((~held).sum()),
        "solve_ms": _pct(rec["solve_ms"]),
        # without step 0, the cold sequential initialisation (the paper's remark)
        "solve_ms_steady": _pct(rec["solve_ms"][1:]),
        "solve_cpu_ms": _pct(solve_cpu_ms(rec)),
        "leader_solve_ms": _pct(rec["leader_solve_ms"]),
        "solver_failures": int(np.isin(all_modes, FALLBACK_MODES).sum()),
        "modes": {m: int((all_modes == m).sum())
                  for m in (MODE_OPTIMAL, MODE_ACCEPTABLE, MODE_SHIFTED, MODE_BRAKE,
                            MODE_ITERATE, "landed")},
        "softened_solves": int(((rec["max_slack"] > 1e-4) & flying).sum()),
        "messages": messages,
        "links": links or {},
    }


def _step_of(rec: dict[str, np.ndarray], k: int) -> int:
    """The control step a fine sample k falls in."""
    return min(int(float(rec["fine_t"][k]) / float(rec["dt"]) + 1e-9), rec["x"].shape[0] - 1)


def _source(rec: dict[str, np.ndarray], step: int, i: int, j: int) -> str:
    """Where follower i's picture of follower j came from at `step` ('' when not recorded)."""
    src = rec.get("sources")
    if src is None or step >= src.shape[0]:
        return ""
    return str(src[step, i, 1 + j])


def safety_verdict(rec: dict[str, np.ndarray], names: list[str], d: np.ndarray,
                   pairs: list[tuple[int, int]], hc: np.ndarray) -> dict[str, Any]:
    """`separation_ok` (true distance >= R at every substep), `funnel_ok` (h_C >= -FUNNEL_TOL)
    and every violation: the pair or follower, when, by how much, and for a pair the data
    source each used for the other at that step."""
    R = float(rec["R"])
    seps = []
    for c, (i, j) in enumerate(pairs):
        k = int(np.argmin(d[:, c]))
        if d[k, c] < R:
            step = _step_of(rec, k)
            seps.append({"pair": [names[i], names[j]], "min_distance_m": float(d[k, c]),
                         "below_R_m": R - float(d[k, c]), "t_s": float(rec["fine_t"][k]),
                         "step": step, "first_step": _step_of(rec, int(np.argmax(d[:, c] < R))),
                         "sources": {names[i]: _source(rec, step, i, j),
                                     names[j]: _source(rec, step, j, i)}})
    funnel = []
    for i, n in enumerate(names):
        k = int(np.argmin(hc[:, i]))
        if hc[k, i] < -FUNNEL_TOL:
            funnel.append({"agent": n, "min_hc": float(hc[k, i]), "t_s": float(rec["fine_t"][k]),
                           "step": _step_of(rec, k)})
    seps.sort(key=lambda v: v["min_distance_m"])
    funnel.sort(key=lambda v: v["min_hc"])
    return {"separation_ok": not seps, "funnel_ok": not funnel, "funnel_tol_m": FUNNEL_TOL,
            "separation_violations": seps, "funnel_violations": funnel}


def consistency(rec: dict[str, np.ndarray], p: float) -> dict[str, Any] | None:
    """The predictor's honesty: per lookahead k of the constrained steps, the share of the
    true positions of the flying followers inside the set their neighbours claimed for them
    (the ball of radius sqrt(s lambda_max) around the prediction, the set a collision
    constraint is tightened by). `share_inside` counts the claims that constrained (the
    neighbour's track came from the EKF: source `ekf` or `spot`), `share_inside_all` every
    claim (also those of neighbours whose plans were avoided instead); `ok` when every
    share of the first is at least p. None without predictions in the record."""
    pred, lam = rec.get("pred_pos"), rec.get("pred_lam")
    if pred is None or lam is None or not np.isfinite(lam).any():
        return None
    S, K1 = pred.shape[0], pred.shape[3]
    s = chi2_scale(p)
    used, every, counts = [], [], []
    for k in range(K1):
        t = np.arange(max(S - k, 0))
        truth = rec["x"][t + k][:, None, :, :3]  # (T, 1, M, 3): follower j at step t + k
        err2 = np.sum((truth - pred[t, :, :, k]) ** 2, -1)  # (T, M, M): by i, j
        held = (np.isfinite(err2) & np.isfinite(lam[t, :, :, k])
                & ~rec["landed"][t + k][:, None, :])
        inside = err2 <= s * lam[t, :, :, k]
        src = rec["sources"][t, :, 1:]
        constrained = held & np.isin(src, ("ekf", "spot"))
        counts.append(int(constrained.sum()))
        used.append(float(inside[constrained].mean()) if constrained.any() else None)
        every.append(float(inside[held].mean()) if held.any() else None)
    return {"p": p, "share_inside": used, "count": counts, "share_inside_all": every,
            "ok": all(v is None or v >= p for v in used)}


def hold_reason(rec: dict[str, np.ndarray], names: list[str], hc: np.ndarray,
                speeds: np.ndarray, eps: float) -> str | None:
    """Why the followers still flying at the end did not land (None when all did): where
    each is, how fast, and what its landing test saw last."""
    landed = rec["landed"][-1]
    if landed.all():
        return None
    steps = int(rec["solve_ms"].shape[0])
    parts = []
    for i in np.flatnonzero(~landed):
        est = rec["landing_error_est"][:, i]
        seen = est[np.isfinite(est)]
        test = (f"its estimated landing error {seen[-1]:.2f} m vs eps {eps}" if seen.size
                else "no landing estimate")
        parts.append(f"{names[i]} {hc[-1, i]:+.2f} m above the funnel at "
                     f"{speeds[i]:.2f} m/s, {test}, last mode {rec['modes'][-1, i] or '-'}")
    return f"not landed after {steps} steps: " + "; ".join(parts)
