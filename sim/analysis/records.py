"""A run's record: the one type both paths give (the one-process runner and the launcher,
which merges the processes' records), written into a run directory, loaded back (metrics,
resolved config, record arrays) and flattened into long tables, so a run can be analysed
without knowing how it was written.

The tables are dicts of equal-length lists: ``pandas.DataFrame(steps_table(run))`` works, and
nothing here needs pandas. The layout of every file is described in docs/RECORDS.md.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from agents.config import Config
from agents.layout import B_NU, B_NX, Q_NU, Q_NX
from agents.rendezvous import follower_names, landing_spots, theorem2

__all__ = ["OUTCOMES", "RUN_FILES", "Run", "RunDirError", "RunResult", "agents_table",
           "empty_record", "ending_reason", "finish_record", "load_run", "steps_table",
           "write_ending", "write_results"]

#: every outcome metrics.json can carry: the three of a run that ran to its end (the metrics'
#: own), and those of a run that was ended (a step that could not complete, a process that
#: died, the run's time out; a signal)
OUTCOMES: tuple[str, ...] = ("landed", "safe_hold", "in_flight", "aborted", "interrupted")

#: The files every run directory holds, in the order they are checked.
RUN_FILES: tuple[str, ...] = ("metrics.json", "config.json", "record.npz")

#: Column 0 of ``record["sources"]`` is the leader, then the followers in ``record["names"]``.
LEADER_NAME = "leader"


@dataclass
class RunResult:
    """A finished run, as either path gives it: the record (shapes in docs/RECORDS.md), its
    configuration, the network's counts (``messages``: sent, delivered, dropped; ``links``: per
    directed link) and, through processes, the messages each process refused by reason, the
    processes seen gone (name -> step) and the clock's account."""

    record: dict[str, np.ndarray]
    config: Config
    messages: dict[str, int]
    links: dict[str, dict]
    rejects: dict[str, dict[str, int]] = field(default_factory=dict)
    dead: dict[str, int] = field(default_factory=dict)
    runtime: dict[str, Any] = field(default_factory=lambda: {"clock": "inproc"})
    # how a run that did not end by itself ended: {"outcome": "aborted" | "interrupted",
    # "reason": ...}; empty when it ran to its end (all landed, or its last step)
    ending: dict[str, str] = field(default_factory=dict)


def empty_record(cfg: Config, steps: int) -> dict[str, np.ndarray]:
    """The per-step arrays of a run of ``steps`` steps, before anything is filled in: NaN for
    the numbers, 0 for iterations and slack, "" for the modes and sources, not landed."""
    M, N, sub = cfg.scenario.followers, cfg.scenario.horizon, cfg.plant.substeps
    S, K = steps, cfg.safety.predicted_steps
    return {
        "x": np.full((S + 1, M, Q_NX), np.nan), "xl": np.full((S + 1, B_NX), np.nan),
        "fine_p": np.full((S * sub + 1, M, 3), np.nan),
        "fine_pl": np.full((S * sub + 1, 3), np.nan),
        "plans": np.full((S, M, N + 1, Q_NX), np.nan),
        "leader_plans": np.full((S, N + 1, B_NX), np.nan),
        "u": np.full((S, M, Q_NU), np.nan), "ul": np.full((S, B_NU), np.nan),
        "landed": np.zeros((S + 1, M), bool), "solve_ms": np.full((S, M), np.nan),
        "solve_cpu_ms": np.full((S, M), np.nan),
        "iterations": np.zeros((S, M), int), "max_slack": np.zeros((S, M)),
        "compat_slack": np.zeros((S, M)),
        # each follower's honest prediction of every other over the constrained lookaheads
        "pred_pos": np.full((S, M, M, K + 1, 3), np.nan),
        "pred_lam": np.full((S, M, M, K + 1), np.nan),
        "lam_P": np.full((S, M), np.nan), "lam_P0": np.full((S, M), np.nan),
        "landing_error_est": np.full((S, M), np.nan),
        "leader_solve_ms": np.full(S, np.nan),
        "modes": np.full((S, M), "", dtype="<U20"),
        "sources": np.full((S, M, M + 1), "", dtype="<U6"),  # column 0: leader, then f1..fM
    }


def finish_record(rec: dict[str, np.ndarray], cfg: Config, steps: int) -> dict[str, np.ndarray]:
    """The record of a run that ran ``steps`` steps: its arrays cut to them, and what every
    record carries beside (dt, the safety and platform figures, the follower names and their
    spots, the times)."""
    sc, sf, pc, sub = cfg.scenario, cfg.safety, cfg.platform, cfg.plant.substeps
    out = {}
    for k, v in rec.items():
        if k in ("x", "xl", "landed"):
            out[k] = v[: steps + 1]
        elif k.startswith("fine_"):
            out[k] = v[: steps * sub + 1]
        else:
            out[k] = v[:steps]
    _, bound, _ = theorem2(cfg, 0.0)
    out.update({
        "dt": np.array(sc.dt), "substeps": np.array(sub), "horizon": np.array(sc.horizon),
        "R": np.array(sf.R), "c_z": np.array(sf.c_z), "r_platform": np.array(pc.radius),
        "r_safe": np.array(pc.r_safe), "h_s": np.array(pc.h_s), "beta": np.array(pc.beta),
        "theorem2_bound": np.array(bound), "eps": np.array(cfg.follower.eps),
        "names": np.array(follower_names(sc.followers)), "spots": landing_spots(cfg),
        "t": sc.dt * np.arange(steps + 1), "fine_t": sc.dt / sub * np.arange(steps * sub + 1),
    })
    return out


def write_results(result: RunResult, out: Path, wall_s: float, plots: bool = True) -> dict:
    """Write metrics.json, config.json, record.npz and the plots of a run into `out`;
    returns the metrics."""
    from sim.analysis.metrics import compute_metrics

    out.mkdir(parents=True, exist_ok=True)
    cfg = result.config
    metrics = compute_metrics(result.record, cfg.to_dict(), result.messages, result.links)
    metrics["config_digest"] = cfg.digest()
    metrics["dead_processes"] = result.dead
    metrics["rejected_messages"] = result.rejects
    metrics["runtime"] = result.runtime
    metrics["wall_s"] = wall_s
    metrics["realtime_factor"] = metrics["steps"] * metrics["dt"] / max(wall_s, 1e-9)
    metrics["outcome"] = result.ending.get("outcome", metrics["outcome"])
    metrics["reason"] = result.ending.get("reason") or ending_reason(metrics)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    (out / "config.json").write_text(json.dumps(
        {"digest": cfg.digest(), "config": cfg.to_dict()}, indent=2))
    np.savez_compressed(out / "record.npz", **result.record)
    if plots:
        from sim.analysis.plots import plot_all

        plot_all(result.record, out)
    return metrics


def ending_reason(metrics: dict) -> str:
    """Why a run that ran to its end ended, in words, from its metrics."""
    agents = metrics.get("agents", {})
    flying = [n for n, a in agents.items() if not a.get("landed")]
    if metrics["outcome"] == "landed":
        return f"every follower landed by step {metrics['steps']}"
    what = ("holding safely" if metrics["outcome"] == "safe_hold" else "still flying")
    return (f"the run's last step ({metrics['steps']}) came with {', '.join(flying)} not "
            f"landed ({what})")


def write_ending(out: Path, ending: dict[str, str], wall_s: float, steps: int = 0) -> dict:
    """metrics.json of a run that ended before anything of it could be measured (no step
    flown, or a record the metrics cannot read): its outcome, reason and steps only."""
    out.mkdir(parents=True, exist_ok=True)
    metrics = {"outcome": ending["outcome"], "reason": ending["reason"], "steps": steps,
               "all_landed": False, "wall_s": wall_s}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


class RunDirError(FileNotFoundError):
    """The directory is not a run: a file every run writes is missing."""


@dataclass
class Run:
    """One run directory, loaded.

    ``record`` maps the keys of record.npz to arrays (shapes in docs/RECORDS.md). ``procs``
    maps the stem of every ``procs/*.npz`` (``sim``, ``agent_f1``, ...) of a multi-process run
    to its arrays, and is empty for an in-process run.
    """

    path: Path
    config: dict[str, Any]
    digest: str
    metrics: dict[str, Any]
    record: dict[str, np.ndarray]
    procs: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        """Follower names, in record column order."""
        return [str(n) for n in np.asarray(self.record["names"]).reshape(-1)]

    @property
    def steps(self) -> int:
        """Control steps run (S): the length of the per-step arrays."""
        return int(np.asarray(self.record["solve_ms"]).shape[0])

    @property
    def multi_process(self) -> bool:
        return bool(self.procs) or (self.path / "procs").is_dir()


def _npz(path: Path) -> dict[str, np.ndarray]:
    # allow_pickle stays off: every array of a record is numeric, bool or fixed-width text
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def check_run_dir(run_dir: str | Path) -> Path:
    """The directory as a Path, or RunDirError naming the first missing file."""
    p = Path(run_dir)
    if not p.is_dir():
        raise RunDirError(f"{p} is not a run directory: it does not exist")
    for name in RUN_FILES:
        if not (p / name).is_file():
            raise RunDirError(f"{p} is not a run directory: {name} is missing "
                              f"(a run writes {', '.join(RUN_FILES)})")
    return p


def load_run(run_dir: str | Path) -> Run:
    """Read a run directory written by ``rdv run`` (in-process or multi-process)."""
    p = check_run_dir(run_dir)
    metrics = json.loads((p / "metrics.json").read_text())
    cfg_file = json.loads((p / "config.json").read_text())
    procs: dict[str, dict[str, np.ndarray]] = {}
    if (p / "procs").is_dir():
        procs = {f.stem: _npz(f) for f in sorted((p / "procs").glob("*.npz"))}
    return Run(path=p, config=cfg_file.get("config", {}), digest=str(cfg_file.get("digest", "")),
               metrics=metrics, record=_npz(p / "record.npz"), procs=procs)


def _col(values: np.ndarray) -> list:
    """Plain Python scalars (NaN kept as float('nan')), so the lists serialise anywhere."""
    return np.asarray(values).reshape(-1).tolist()


def steps_table(run: Run) -> dict[str, list]:
    """One row per control step and follower (S * M rows, step-major).

    Columns: step, t [s], agent, x y z [m] and vx vy vz [m/s] (world ENU, at the start of the
    step, i.e. the state the follower solved from), landed (bool, after its decision at this
    step), mode, solve_ms, solve_cpu_ms, iterations, max_slack, lam_P and lam_P0 [m^2],
    landing_error_est [m], and ``src_<name>`` for the leader and every follower: where this
    follower's picture of that agent came from at this step (plan, shift, ekf, deck, naive; ""
    for itself, and for every follower once it has landed).
    """
    rec = run.record
    names = run.names
    S, M = run.steps, len(names)
    x = np.asarray(rec["x"], float)[:S]
    step = np.repeat(np.arange(S), M)
    table: dict[str, list] = {
        "step": step.tolist(),
        "t": _col(np.repeat(np.asarray(rec["t"], float)[:S], M)),
        "agent": names * S,
    }
    for k, col in enumerate(("x", "y", "z", "vx", "vy", "vz")):
        table[col] = _col(x[:, :, k])
    table["landed"] = _col(np.asarray(rec["landed"], bool)[:S])
    for key in ("modes", "solve_ms", "solve_cpu_ms", "iterations", "max_slack", "lam_P",
                "lam_P0", "landing_error_est"):
        if key in rec:
            table["mode" if key == "modes" else key] = _col(np.asarray(rec[key])[:S])
    if "sources" in rec:
        src = np.asarray(rec["sources"])[:S]
        for j, who in enumerate([LEADER_NAME, *names][: src.shape[2]]):
            table[f"src_{who}"] = _col(src[:, :, j])
    return table


def agents_table(run: Run) -> dict[str, list]:
    """One row per follower (M rows): the per-agent block of metrics.json, flattened.

    Columns: agent, landed, landing_step, landing_time_s, landing_error_m, min_hc [m],
    min_distance_m, fallbacks, softened_steps, solve_ms_median, solve_ms_p99, solve_ms_max,
    solve_cpu_ms_median, solves, and the counts of each ``src_*`` value over the run
    (``heard_plan``, ``heard_shift``, ``heard_ekf``: how often its neighbours' plans reached it).
    """
    agents = run.metrics.get("agents", {})
    names = run.names
    src = np.asarray(run.record.get("sources", np.zeros((0, len(names), 0), "<U1")))
    rows: dict[str, list] = {k: [] for k in (
        "agent", "landed", "landing_step", "landing_time_s", "landing_error_m", "min_hc",
        "min_distance_m", "fallbacks", "softened_steps", "solve_ms_median", "solve_ms_p99",
        "solve_ms_max", "solve_cpu_ms_median", "solves", "heard_plan", "heard_shift", "heard_ekf")}
    for i, n in enumerate(names):
        a = agents.get(n, {})
        sm = a.get("solve_ms", {})
        rows["agent"].append(n)
        for k in ("landed", "landing_step", "landing_time_s", "landing_error_m", "min_hc",
                  "min_distance_m", "fallbacks", "softened_steps"):
            rows[k].append(a.get(k))
        rows["solve_ms_median"].append(sm.get("median"))
        rows["solve_ms_p99"].append(sm.get("p99"))
        rows["solve_ms_max"].append(sm.get("max"))
        rows["solve_cpu_ms_median"].append(a.get("solve_cpu_ms", {}).get("median"))
        rows["solves"].append(sm.get("count"))
        # follower columns only (column 0 is the leader, never heard in the paper's scenario)
        mine = src[:, i, 1:] if src.ndim == 3 and i < src.shape[1] else np.zeros(0, "<U1")
        for kind in ("plan", "shift", "ekf"):
            rows[f"heard_{kind}"].append(int((mine == kind).sum()))
    return rows
