"""The launcher (`rdv run`, the default): sim, shaper and every agent as separate processes
on loopback, one Zenoh router (inside the sim process) and every other process its client.
It waits for the run, stops everything by PID, and merges the per-process records into the
same record, metrics and plots as the one-process runner."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents import wire
from agents.bus import free_port
from agents.config import Config
from agents.follower import LEADER
from agents.rendezvous import follower_names, landing_spots, theorem2

log = logging.getLogger(__name__)


class LaunchError(RuntimeError):
    """A process of the run failed or did not finish in time."""


@dataclass
class _Totals:
    """Stands in for the runner's CommModel in write_results."""

    report: dict

    def totals(self) -> dict[str, int]:
        return self.report["totals"]

    def link_report(self) -> dict[str, dict]:
        return self.report["links"]


@dataclass
class LaunchResult:
    record: dict[str, np.ndarray]
    comm: _Totals
    config: Config
    rejects: dict[str, dict[str, int]]
    dead: dict[str, int]  # follower -> step its process was seen gone
    runtime: dict  # the clock's account: deadlines, latencies, process events


def _cmd(role: list[str], config_args: list[str], run: str, port: int, out: Path) -> list[str]:
    return [sys.executable, "-m", "sim.cli", *role, *config_args, "--run-id", run,
            "--router-port", str(port), "--work", str(out)]


def launch(cfg: Config, config_args: list[str], out: Path, timeout_s: float = 600.0,
           step_timeout_s: float = 60.0, run: str | None = None,
           port: int | None = None) -> LaunchResult:
    """Run the scenario with every role in its own process; raise LaunchError on failure.

    `run` (the key prefix) and `port` (the router's, on 127.0.0.1) default to fresh ones.
    """
    work = out / "procs"
    work.mkdir(parents=True, exist_ok=True)
    run = run or f"r{os.getpid()}"
    port = port or free_port()
    roles = [["sim"], *([["shaper"]] if cfg.runtime.shaper else []), ["agent", LEADER]] + \
        [["agent", n] for n in follower_names(cfg.scenario.followers)]
    procs: dict[str, subprocess.Popen] = {}
    logs = []
    extra = ["--step-timeout", str(step_timeout_s)]
    try:
        for role in roles:
            label = role[-1]
            logf = open(work / f"{label}.log", "w")  # noqa: SIM115 (closed below)
            logs.append(logf)
            procs[label] = subprocess.Popen(
                _cmd(role, config_args + extra, run, port, work), stdout=logf,
                stderr=subprocess.STDOUT, start_new_session=True)
            if label == "sim":
                time.sleep(0.3)  # the router listens before its clients connect
        (work / "pids.json").write_text(json.dumps({k: p.pid for k, p in procs.items()}))
        end = time.monotonic() + timeout_s
        followers = set(follower_names(cfg.scenario.followers))
        while any(p.poll() is None for p in procs.values()):
            failed = {k: p.returncode for k, p in procs.items()
                      if p.poll() is not None and p.returncode != 0}
            # a follower that dies is the fleet's problem, not the run's: the others treat
            # it as silent; the sim, the shaper or the leader dying ends the run
            if set(failed) - followers:
                raise LaunchError(f"process failed: {failed}; logs in {work}")
            if time.monotonic() > end:
                raise LaunchError(f"run did not finish within {timeout_s} s; logs in {work}")
            time.sleep(0.05)
        failed = {k: p.returncode for k, p in procs.items() if p.returncode != 0}
        if set(failed) - followers:
            raise LaunchError(f"process failed: {failed}; logs in {work}")
        for k, rc in failed.items():
            log.warning("follower %s exited with %s during the run", k, rc)
            print(f"rdv: follower {k} exited with code {rc} during the run", file=sys.stderr)
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for f in logs:
            f.close()
    return _merge(cfg, work)


def _merge(cfg: Config, work: Path) -> LaunchResult:
    """The one-process runner's record, assembled from the processes' own records."""
    sc, sf, pc = cfg.scenario, cfg.safety, cfg.platform
    names = follower_names(sc.followers)
    sim = dict(np.load(work / "sim.npz"))
    steps, sub = int(sim["steps"]), int(sim["substeps"])
    M, N = len(names), sc.horizon
    rec: dict[str, np.ndarray] = {
        "x": sim["x"], "xl": sim["xl"], "fine_p": sim["fine_p"], "fine_pl": sim["fine_pl"],
        "landed": sim["landed"],
        "plans": np.full((steps, M, N + 1, 9), np.nan), "u": np.full((steps, M, 4), np.nan),
        "solve_ms": np.full((steps, M), np.nan), "iterations": np.zeros((steps, M), int),
        "max_slack": np.zeros((steps, M)), "lam_P": np.full((steps, M), np.nan),
        "lam_P0": np.full((steps, M), np.nan), "landing_error_est": np.full((steps, M), np.nan),
        "modes": np.full((steps, M), "", dtype="<U20"),
        "sources": np.full((steps, M, M + 1), "", dtype="<U6"),
    }
    rejects = {"sim": _rejects(sim["rejects"])}
    dead = {s.split(":")[0]: int(s.split(":")[1]) for s in sim["dead"]}
    for i, n in enumerate(names):
        if not (work / f"agent_{n}.npz").exists():  # the process died: no record of its own
            rec["modes"][:, i] = "dead"
            continue
        a = dict(np.load(work / f"agent_{n}.npz"))
        rejects[n] = _rejects(a["rejects"])
        k = a["step"][a["step"] < steps]
        landed = a["mode"][: len(k)] == "landed"
        for j, t in enumerate(k):
            rec["plans"][t, i] = np.nan if landed[j] else a["plan"][j]
            rec["u"][t, i] = np.nan if landed[j] else a["u"][j]
        for key in ("solve_ms", "iterations", "max_slack", "lam_P", "lam_P0",
                    "landing_error_est"):
            rec[key][k, i] = a[key][: len(k)]
        rec["modes"][k, i] = a["mode"][: len(k)]
        rec["sources"][k, i] = a["sources"][: len(k)]
    lead = dict(np.load(work / f"agent_{LEADER}.npz"))
    k = lead["step"] < steps
    rec["leader_plans"], rec["ul"] = lead["plan"][k], lead["u"][k]
    rec["leader_solve_ms"] = lead["solve_ms"][k]
    rejects[LEADER] = _rejects(lead["rejects"])
    sj = work / "shaper.json"
    shaper = json.loads(sj.read_text()) if sj.exists() else {
        "totals": {"sent": 0, "delivered": 0, "dropped": 0}, "links": {}, "rejects": {}}
    if sj.exists():
        rejects["shaper"] = shaper["rejects"]
    _, bound, _ = theorem2(cfg, 0.0)
    rec.update({
        "dt": np.array(sc.dt), "substeps": np.array(sub), "horizon": np.array(N),
        "R": np.array(sf.R), "c_z": np.array(sf.c_z), "r_platform": np.array(pc.radius),
        "r_safe": np.array(pc.r_safe), "h_s": np.array(pc.h_s), "beta": np.array(pc.beta),
        "theorem2_bound": np.array(bound), "eps": np.array(cfg.follower.eps),
        "names": np.array(names), "spots": landing_spots(cfg),
        "t": sc.dt * np.arange(steps + 1), "fine_t": sc.dt / sub * np.arange(steps * sub + 1),
    })
    return LaunchResult(rec, _Totals(shaper), cfg, rejects, dead,
                        _runtime_report(cfg, sim, work, shaper))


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
            "input_latency_ms_p50": float(np.median(ok) * 1e3) if ok.size else float("nan"),
            "input_latency_ms_max": float(ok.max() * 1e3) if ok.size else float("nan"),
            "busy_ms_p50": float(np.median(busy)) if busy.size else float("nan"),
            "busy_ms_max": float(busy.max()) if busy.size else float("nan"),
        }
    out["changes"] = shaper.get("changes", [])
    return out


def _rejects(counts: np.ndarray) -> dict[str, int]:
    return {r: int(c) for r, c in zip(wire.REASONS, counts, strict=True)}
