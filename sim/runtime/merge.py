"""The record of a run through processes, merged from the processes' own: the sim's world
and clock (sim.npz), every agent's decisions (agent_<name>.npz, completed by the step logs of
lives that were killed), the shaper's account of its lives, the bridge's and the fleet's
counters. The merged record is the one-process runner's (sim/analysis/records.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from agents import wire
from agents.config import Config
from agents.follower import LEADER
from agents.rendezvous import follower_names
from agents.runtime.recorder import STEP_KEYS
from agents.steplog import read_steps
from sim.analysis.records import RunResult, empty_record, finish_record
from sim.runtime.shaperd import merge_accounts
from sim.runtime.sim_record import CHECKPOINT, SimRecord, load_checkpoint

__all__ = ["merge_run"]


# the columns a killed life's step log completes (busy time is its own life's)
_STEP_KEYS = tuple(k for k in STEP_KEYS if k != "busy_ms")


def _agent_record(work: Path, name: str) -> dict[str, np.ndarray] | None:
    """A follower's record: its clean exit's .npz, completed by the step logs of any of its
    lives that were killed (a restarted follower's first life); None if there is neither."""
    f = work / f"agent_{name}.npz"
    a = dict(np.load(f)) if f.exists() else None
    logged = read_steps(sorted(work.glob(f"agent_{name}.*.steps")))
    if not logged:
        return a
    if a is None:
        a = {"rejects": np.zeros(len(wire.REASONS), int)}
        have = np.zeros(0, int)
    else:
        have = a["step"]
    extra = ~np.isin(logged["step"], have)
    if not extra.any():
        return a
    for k in _STEP_KEYS:
        new = logged[k][extra]
        a[k] = new if k not in a else np.concatenate([new, a[k]]).astype(
            np.result_type(new, a[k]))
    order = np.argsort(a["step"], kind="stable")
    for k in _STEP_KEYS:
        a[k] = a[k][order]
    return a


def _followers(rec: dict[str, np.ndarray], cfg: Config, work: Path, steps: int,
               gone_at: dict[str, list[tuple[int, int]]]) -> dict[str, dict[str, int]]:
    """Every follower's decisions into the record; the rejections by follower."""
    rejects: dict[str, dict[str, int]] = {}
    for i, n in enumerate(follower_names(cfg.scenario.followers)):
        for lo, hi in gone_at.get(n, []):  # no decision while its process was gone
            rec["modes"][lo:hi, i] = "dead"
        a = _agent_record(work, n)
        if a is None or "mode" not in a:  # the process died before it decided anything
            rec["modes"][:, i] = "dead"
            continue
        rejects[n] = _rejects(a["rejects"])
        k = a["step"][a["step"] < steps]
        landed = a["mode"][: len(k)] == "landed"
        for j, t in enumerate(k):
            rec["plans"][t, i] = np.nan if landed[j] else a["plan"][j]
            rec["u"][t, i] = np.nan if landed[j] else a["u"][j]
        for key in ("solve_ms", "solve_cpu_ms", "iterations", "max_slack", "compat_slack",
                    "pred_pos", "pred_lam", "lam_P", "lam_P0", "landing_error_est"):
            if key not in a:  # a record of a version that did not keep it
                continue
            rec[key][k, i] = a[key][: len(k)]
        rec["modes"][k, i] = a["mode"][: len(k)]
        rec["sources"][k, i] = a["sources"][: len(k)]
    return rejects


def _gone_intervals(events: np.ndarray, steps: int) -> dict[str, list[tuple[int, int]]]:
    """follower -> [(step found gone, step back or the run's end)], from the sim's events."""
    gone_at: dict[str, list[tuple[int, int]]] = {}
    for ev in events:
        who, what, at = str(ev).split(":")
        if what == "gone":
            gone_at.setdefault(who, []).append((int(at), steps))
        elif what == "back" and gone_at.get(who):
            gone_at[who][-1] = (gone_at[who][-1][0], int(at))
    return gone_at


def _shaper_account(work: Path) -> tuple[dict, bool]:
    """The shaper's account: its last life's, plus those of lives that were killed."""
    lives = [work / "shaper.json", *sorted(work.glob("shaper.*.partial.json"))]
    accounts = [json.loads(f.read_text()) for f in lives if f.exists()]
    if not accounts:
        return {"totals": {"sent": 0, "delivered": 0, "dropped": 0}, "links": {},
                "rejects": {}}, False
    return merge_accounts(accounts), True


def _sim_record(cfg: Config, work: Path) -> dict[str, np.ndarray] | None:
    """The sim's record: its own sim.npz (written on every exit path it lives through), or,
    for a sim that was killed, what its last checkpoint holds (the direct plant writes one
    after every step); None when there is neither."""
    f = work / "sim.npz"
    if f.exists():
        return dict(np.load(f))
    ckpt = load_checkpoint(work / CHECKPOINT, None)
    if ckpt is None:
        return None
    rec = SimRecord(ckpt["xs"][0], ckpt["xls"][0], ckpt["fpls"][0])
    rec.restore(ckpt, int(ckpt["t_next"]))
    agents = [LEADER, *follower_names(cfg.scenario.followers)]
    late = ckpt.get("late", {})
    rec.write(f, len(agents), cfg.plant.substeps, cfg.runtime.clock, ckpt.get("dead", {}),
              list(ckpt.get("events", [])), [late.get(a, 0) for a in agents],
              wire.RejectCounter(), "sim: killed (its record is its last checkpoint's)")
    return dict(np.load(f))


def merge_run(cfg: Config, work: Path) -> RunResult:
    """The one-process runner's record, assembled from the processes' own records; of the
    steps flown when the run was ended (its ``ending`` says how). FileNotFoundError when the
    sim left no record at all (it never flew a step)."""
    sim = _sim_record(cfg, work)
    if sim is None:
        raise FileNotFoundError(f"no record of the sim in {work}")
    steps = int(sim["steps"])
    rec = empty_record(cfg, steps)
    for key in ("x", "xl", "fine_p", "fine_pl", "landed"):
        rec[key] = sim[key]
    rejects = {"sim": _rejects(sim["rejects"])}
    dead = {s.split(":")[0]: int(s.split(":")[1]) for s in sim["dead"]}
    rejects.update(_followers(rec, cfg, work, steps, _gone_intervals(sim["events"], steps)))
    lead_f = work / f"agent_{LEADER}.npz"
    if lead_f.exists():  # a leader killed before it wrote its record leaves its rows NaN
        lead = dict(np.load(lead_f))
        k = lead["step"][lead["step"] < steps]
        rec["leader_plans"][k], rec["ul"][k] = (lead["plan"][: len(k)], lead["u"][: len(k)])
        rec["leader_solve_ms"][k] = lead["solve_ms"][: len(k)]
        rejects[LEADER] = _rejects(lead["rejects"])
    shaper, any_life = _shaper_account(work)
    if any_life:
        rejects["shaper"] = shaper["rejects"]
    ended = str(sim.get("ended", ""))
    ending = {"outcome": "aborted", "reason": ended} if ended else {}
    return RunResult(finish_record(rec, cfg, steps), cfg, shaper["totals"], shaper["links"],
                     rejects, dead, _runtime_report(cfg, sim, work, shaper), ending)


def _runtime_report(cfg: Config, sim: dict, work: Path, shaper: dict) -> dict:
    """Deadlines and latencies of the clock, per agent, and what happened to processes."""
    agents = [LEADER, *follower_names(cfg.scenario.followers)]
    lat = np.asarray(sim["latency_s"], float).reshape(-1, len(agents))
    out: dict = {"clock": str(sim["clock"]), "shaper": cfg.runtime.shaper,
                 "events": [str(e) for e in sim["events"]], "agents": {}}
    st = np.asarray(sim["step_s"], float)
    if st.size:  # the clock's own pace, start-up left out
        out["step_ms_median"] = float(np.median(st) * 1e3)
        out["step_ms_max"] = float(st.max() * 1e3)
    if out["clock"] == "realtime":
        tl = np.asarray(sim["tick_late_s"], float)
        out["tick_late_ms_max"] = float(tl.max() * 1e3) if tl.size else 0.0
        out["deadline_s"] = cfg.runtime.deadline_frac * cfg.scenario.dt
        out["missed_deadlines"] = int(np.isnan(lat).sum())
    for j, a in enumerate(agents):
        col = lat[:, j]
        ok = col[np.isfinite(col)]
        f = work / f"agent_{a}.npz"
        ag = dict(np.load(f)) if f.exists() else {}
        busy = np.asarray(ag.get("busy_ms", []), float)
        out["agents"][a] = {
            "missed": int(np.isnan(col).sum()) if out["clock"] == "realtime" else 0,
            "late_inputs": int(sim["late"][j]),
            "skipped_steps": int(ag.get("skipped", 0)),
            "setpoints_withheld": int(ag.get("setpoints_withheld", 0)),
            "input_latency_ms_p50": float(np.median(ok) * 1e3) if ok.size else float("nan"),
            "input_latency_ms_max": float(ok.max() * 1e3) if ok.size else float("nan"),
            "busy_ms_p50": float(np.median(busy)) if busy.size else float("nan"),
            "busy_ms_max": float(busy.max()) if busy.size else float("nan"),
        }
    out["changes"] = shaper.get("changes", [])
    out["refused_by_family"] = _refused(work, agents, shaper)
    out["resent"] = _resent(work, agents, sim, shaper)
    out["recovery"] = _recovery(work, agents, sim, shaper)
    if cfg.plant.kind == "autopilot":
        out["autopilot"] = _autopilot_report(cfg, work)
    if cfg.plant.kind == "external":
        out["external"] = _external_report(cfg, work)
    return out


#: what metrics.json keeps of the bridge's account of each outside vehicle
_EXTERNAL_KEYS = ("url", "state", "transitions", "mode", "armed", "streaming_s",
                  "start_reached_s", "start_error_m", "ended_s", "origin_enu_m",
                  "setpoints_forwarded", "telemetry_published", "stale_events",
                  "stale_requests", "backoffs", "refusal", "latency_ms")


def _external_report(cfg: Config, work: Path) -> dict:
    """The outside vehicles of an external-plant run: the bridge's account of each (when it
    streamed, reached its start, was sent the end) and the telemetry the sim flew on."""
    ej = work / "external.json"
    tel = json.loads(ej.read_text()) if ej.exists() else {}
    bj = work / "bridge.json"
    bridge = json.loads(bj.read_text()) if bj.exists() else {}
    out: dict = {"deck_height_m": cfg.external.deck_height_m,
                 "end_action": cfg.external.end_action, "bridge_stats": bool(bridge),
                 "sample_age_ms": tel.get("sample_age_ms"), "missing": tel.get("missing", []),
                 "vehicles": {}}
    for n, v in bridge.get("vehicles", {}).items():
        row = {k: v.get(k) for k in _EXTERNAL_KEYS}
        row["telemetry_samples"] = tel.get("vehicles", {}).get(n, {}).get("samples")
        out["vehicles"][n] = row
    return out


def _autopilot_report(cfg: Config, work: Path) -> dict:
    """The MAVLink side of an autopilot-plant run: the fleet's and the bridge's counters."""
    ap = work / "autopilot.json"
    fleet = json.loads(ap.read_text()) if ap.exists() else {}
    bj = work / "bridge.json"
    bridge = json.loads(bj.read_text()) if bj.exists() else None
    out: dict = {"state_from": cfg.autopilot.state_from, "signing": cfg.autopilot.signing,
                 "target_wait_ms": fleet.get("target_wait_ms"),
                 "target_misses": fleet.get("target_misses", []),
                 "bridge_stats": bridge is not None, "vehicles": {}}
    for n, v in fleet.get("vehicles", {}).items():
        c = v["counters"]
        row = {"setpoints_accepted": c.get("setpoints_accepted", 0),
               "setpoints_refused": c.get("setpoints_refused", 0),
               "setpoints_invalid": c.get("setpoints_invalid", 0),
               "failsafes": c.get("failsafes", 0), "mode": v["mode"], "armed": v["armed"],
               "on_deck": v["on_deck"], "mode_log": v["mode_log"],
               "motors_cut_s": v["motors_cut_s"]}
        if bridge is not None and n in bridge.get("vehicles", {}):
            b = bridge["vehicles"][n]
            row.update({"bridge_forwarded": b["setpoints_forwarded"],
                        "bridge_mavlink_sent": b["mavlink_sent_total"],
                        "bridge_telemetry": b["telemetry_published"],
                        "bridge_latency_ms": b["latency_ms"],
                        "bridge_controller_lost": b.get("controller_lost", 0),
                        "bridge_lost_to_last_send_ms": b.get("lost_to_last_send_ms")})
        f = work / f"agent_{n}.npz"
        if f.exists():
            src = np.load(f).get("state_src")
            if src is not None:
                row["state_from_telemetry_steps"] = int((src == "telemetry").sum())
                row["state_from_truth_steps"] = int((src == "truth").sum())
        out["vehicles"][n] = row
    return out


def _refused(work: Path, agents: list[str], shaper: dict) -> dict[str, dict]:
    """What each process refused, by key family and reason (only those that refused any)."""
    out: dict[str, dict] = {}
    for who, f in [("sim", work / "sim.npz"), *((a, work / f"agent_{a}.npz") for a in agents)]:
        if f.exists():
            with np.load(f) as z:
                got = json.loads(str(z["refused"])) if "refused" in z.files else {}
            if got:
                out[who] = got
    if shaper.get("refused"):
        out[wire.SHAPER] = shaper["refused"]
    return out


def _resent(work: Path, agents: list[str], sim: dict, shaper: dict) -> dict[str, int]:
    """The messages each process sent again while a step stalled (the recoveries)."""
    out = {"sim": int(sim.get("resent", 0)), wire.SHAPER: int(shaper.get("resent", 0))}
    for a in agents:
        f = work / f"agent_{a}.npz"
        if f.exists():
            with np.load(f) as z:
                out[a] = int(z["resent"]) if "resent" in z.files else 0
    return {k: v for k, v in out.items() if v}


def _recovery(work: Path, agents: list[str], sim: dict, shaper: dict) -> dict[str, dict]:
    """What each process asked for, recovered (by key family) and answered while a step
    waited (only those that did any)."""
    out: dict[str, dict] = {}
    for who, f in [("sim", work / "sim.npz"), *((a, work / f"agent_{a}.npz") for a in agents)]:
        got: dict = {}
        if who == "sim" and "recovery" in sim:
            got = json.loads(str(sim["recovery"]))
        elif who != "sim" and f.exists():
            with np.load(f) as z:
                got = json.loads(str(z["recovery"])) if "recovery" in z.files else {}
        out[who] = got
    out[wire.SHAPER] = shaper.get("recovery", {})
    return {k: v for k, v in out.items()
            if v.get("asked") or v.get("answered") or v.get("recovered")}


def _rejects(counts: np.ndarray) -> dict[str, int]:
    return {r: int(c) for r, c in zip(wire.REASONS, counts, strict=True)}
