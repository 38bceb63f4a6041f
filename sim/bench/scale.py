"""Follower solve times against 0, 5, 11 and 23 neighbours, and the leader's: the default solver
and ipopt side by side on the very same problems.

Each fleet (6, 12, 24 followers) is flown closed loop once with every neighbour in a slot
(`safety.neighbour_slots` = M - 1), recording the numbers of every solve of its first
followers (six by default). Those sequences are then replayed, in one process, on a fresh
OCP of each solver, each warm-starting from its own previous solution as in the loop
(0 neighbours: the paper fleet's problems without them; the leader: its solves in that run).
Then each fleet is flown as it is configured, in one process and as processes in lockstep
(`closed_loops`; `--no-loops` skips it). Writes JSON and a markdown table.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from agents.config import Config, SolverCfg, load_config
from agents.ocp import FollowerOCP, LeaderOCP
from sim.bench.common import machine, write_figures

__all__ = [
    "FLEETS", "PACE_24", "ROOT", "TARGETS", "bench", "closed_loops", "main", "markdown", "record",
    "replay", "suite", "verdicts", "verdicts_markdown",
]

ROOT = Path(__file__).resolve().parents[2]
FLEETS = {5: "config/paper.toml", 11: "config/scale12.toml", 23: "config/scale24.toml"}
TARGETS = {"median_ms_5": 3.0, "p99_ms_5": 10.0, "speedup_5": 4.0, "median_ratio_23_5": 2.0}
PACE_24 = 1.0  # 24 followers as processes in lockstep: at least real time


def verdicts(res: dict, startup: dict | None = None) -> list[dict]:
    """Each target of the performance issue against this run's figures: what, limit,
    measured, met (targets whose figures the run did not make are left out)."""
    s, nb, t = res["solver"], res.get("neighbours", {}), res.get("targets", TARGETS)
    out: list[dict] = []

    def add(what: str, limit: float, value: float, at_most: bool) -> None:
        out.append({"target": what, "limit": limit, "measured": value,
                    "met": bool(value <= limit if at_most else value >= limit)})

    if "5" in nb:
        five = nb["5"]
        add("5 neighbours: median solve, ms", t["median_ms_5"], five[s]["all"]["median"], True)
        add("5 neighbours: p99 solve, ms", t["p99_ms_5"], five[s]["all"]["p99"], True)
        add("5 neighbours: ipopt median / ours", t["speedup_5"], five["ratio_median"], False)
        if "23" in nb:
            add("23 neighbours' median / 5 neighbours'", t["median_ratio_23_5"],
                nb["23"][s]["all"]["median"] / five[s]["all"]["median"], True)
    loop = res.get("closed_loop", {}).get("24")
    if loop:
        add("24 followers as processes, lockstep pace, x real time", PACE_24,
            loop["lockstep_steady_realtime_factor"], False)
    if startup:
        ts = startup["targets"]
        rows = startup["fleets"].values()
        add("agent start-up, s (max over fleets)", ts["startup_s"],
            max(r["startup_s"]["max"] for r in rows), True)
        add("agent resident memory, MB (max over fleets)", ts["rss_mb"],
            max(r["rss_mb_max"] for r in rows), True)
    return out


def verdicts_markdown(rows: list[dict]) -> str:
    """The verdicts as the markdown section that ends a benchmark's table."""
    lines = ["Targets, this run:", "", "| target | limit | measured | met |", "|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['target']} | {r['limit']:g} | {r['measured']:.2f} | "
                     f"{'yes' if r['met'] else 'NO'} |")
    return "\n".join(lines)


class _Recorder:
    """An OCP that keeps the arguments of every solve (and solves as usual)."""

    def __init__(self, main: FollowerOCP, log: list):
        self._main, self._log = main, log

    def __getattr__(self, name):
        return getattr(self._main, name)

    def solve(self, *args, **kwargs):
        self._log.append((args, kwargs))
        return self._main.solve(*args, **kwargs)


def record(cfg: Config, followers: int, leader: list | None = None) -> list[list]:
    """Closed loop with all neighbours constrained; the solve arguments of f1..f`followers`
    (and of the leader's solves into `leader`, when given)."""
    from sim.runtime import runner

    logs: dict[str, list] = {}

    def make(c, name, spot, neighbours):
        agent = runner.FollowerAgent(c, name, spot, neighbours)
        if int(name[1:]) <= followers:
            logs[name] = []
            agent.ocp = _Recorder(agent.ocp, logs[name])
        return agent

    def make_leader(c):
        agent = runner.LeaderAgent(c)
        if leader is not None:
            agent.ocp = _Recorder(agent.ocp, leader)
        return agent

    runner.run_inproc(cfg, make_follower=make, make_leader=make_leader)
    return list(logs.values())


def replay(cfg: Config, n: int | None, seqs: list[list]) -> dict:
    """Solve every recorded sequence on a fresh OCP (n neighbours; None: the leader's);
    times (ms), iterations, success."""
    ocp = LeaderOCP(cfg) if n is None else FollowerOCP(cfg, n)
    ms, its, ok, cold = [], [], [], []
    for seq in seqs:
        ocp.reset_warm_start()
        for i, (args, kwargs) in enumerate(seq):
            sol = ocp.solve(*args, **kwargs)
            ms.append(sol.solve_s * 1e3)
            its.append(sol.iterations)
            ok.append(sol.ok)
            cold.append(i == 0)
    return {"ms": np.array(ms), "iters": np.array(its), "ok": np.array(ok),
            "cold": np.array(cold)}


def closed_loops(seed: int) -> dict:
    """Each fleet flown closed loop as it is configured, in one process and as processes in
    lockstep on loopback (`bench_runtime.multi_vs_inproc`), with its landings."""
    from sim.analysis.metrics import compute_metrics
    from sim.bench.runtime import multi_vs_inproc

    rows = {}
    for n, path in FLEETS.items():
        cfg = load_config(ROOT / path, seed=seed)
        row, multi = multi_vs_inproc(cfg, [str(ROOT / path), "--seed", str(seed)])
        m = compute_metrics(multi.record, cfg.to_dict(), multi.messages)
        rows[str(n + 1)] = {"config": path, **row, "all_landed": bool(m["all_landed"]),
                            "min_pair_distance_m": float(m["min_pair_distance_m"])}
    return rows


def _stats(v: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max()), "count": int(v.size)}


def bench(neighbours: list[int], seed: int, followers: int, max_steps: int,
          solver: str = "fatrop", overrides: tuple[str, ...] = ()) -> dict:
    """Record each fleet's solves and replay them on `solver` and on ipopt (same numbers)."""
    rows: dict[str, dict] = {}
    paper: tuple[Config, list, list] | None = None  # the 6-follower recording, for 0 and leader

    def compare(cfg: Config, n: int | None, seqs: list[list], config: str) -> dict:
        row = {"config": config, "followers_replayed": len(seqs),
               "solves": sum(len(s) for s in seqs)}
        for name in (solver, "ipopt"):
            sv = dataclasses.replace(cfg.solver, name=name)
            if name == "ipopt":  # ipopt does not use mu_init: its compiled NLP is shared
                sv = dataclasses.replace(sv, mu_init=SolverCfg().mu_init)
            r = replay(dataclasses.replace(cfg, solver=sv), n, seqs)
            warm = ~r["cold"]
            row[name] = {"all": _stats(r["ms"]), "warm": _stats(r["ms"][warm]),
                         "iterations_median": float(np.median(r["iters"])),
                         "success": float(r["ok"].mean())}
        row["ratio_median"] = row["ipopt"]["all"]["median"] / row[solver]["all"]["median"]
        row["ratio_p99"] = row["ipopt"]["all"]["p99"] / row[solver]["all"]["p99"]
        return row

    def load(n: int) -> Config:
        over = [*overrides, f"safety.neighbour_slots={n}", f"scenario.max_steps={max_steps}",
                f"solver.name={solver}"]
        return load_config(ROOT / FLEETS[n], over, seed=seed)

    for n in sorted(set(neighbours) - {0}) + ([0] if 0 in neighbours else []):
        if n in (0, 5) and paper is None:
            cfg, lead = load(5), []
            paper = (cfg, record(cfg, followers, lead), lead)
        if n == 0:  # the paper fleet's problems without their neighbours
            rows["0"] = compare(paper[0], 0, paper[1], FLEETS[5])
            continue
        cfg = load(n)
        seqs = paper[1] if n == 5 else record(cfg, followers)
        rows[str(n)] = compare(cfg, n, seqs, FLEETS[n])
    rows = {k: rows[k] for k in sorted(rows, key=int)}
    res = {"solver": solver, "reference": "ipopt", "seed": seed, "horizon": 20,
           "followers": followers,
           "overrides": list(overrides), "neighbours": rows, "targets": TARGETS,
           "machine": machine()}
    if paper is not None:
        res["leader"] = compare(paper[0], None, [paper[2]], FLEETS[5])
    return res


def markdown(res: dict) -> str:
    s = res["solver"]
    rows = ["| neighbours | solves | solver | median ms | p95 | p99 | max | warm p99 | "
            "warm max | iters | success | ipopt/x |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    lead = {"leader": res["leader"]} if "leader" in res else {}
    for n, row in {**res["neighbours"], **lead}.items():
        for name in (s, "ipopt"):
            v, w = row[name]["all"], row[name]["warm"]
            ratio = f"x{row['ratio_median']:.2f}" if name == s else ""
            rows.append(f"| {n} | {v['count']} | {name} | {v['median']:.2f} | "
                        f"{v['p95']:.2f} | {v['p99']:.2f} | {v['max']:.2f} | "
                        f"{w['p99']:.2f} | {w['max']:.2f} | "
                        f"{row[name]['iterations_median']:.0f} | "
                        f"{100 * row[name]['success']:.1f}% | {ratio} |")
    ns = list(res["neighbours"])
    if "5" in res["neighbours"] and ns[-1] != "5":
        a = res["neighbours"]["5"][s]["all"]["median"]
        b = res["neighbours"][ns[-1]][s]["all"]["median"]
        rows.append(f"\n{s} median with {ns[-1]} neighbours / with 5: x{b / a:.2f}.")
    rows.append(f"Every problem solved by both solvers in the same process (seed "
                f"{res['seed']}, overrides {res.get('overrides') or 'none'}); "
                f"N = {res['horizon']}; {res.get('followers', '?')} followers' solves per "
                f"fleet, each follower's cold first solve included (warm: without it).")
    loops = res.get("closed_loop")
    if loops:
        rows += ["", "| followers | simulated s | one process s | processes s | x | "
                 "real time (total) | lockstep step ms | real time (pace) | landed | "
                 "min distance m |", "|---|---|---|---|---|---|---|---|---|---|"]
        for m, r in loops.items():
            rows.append(f"| {m} | {r['simulated_s']:.1f} | {r['inproc_wall_s']:.1f} | "
                        f"{r['multiprocess_wall_s']:.1f} | {r['multi_over_inproc']:.2f} | "
                        f"{r['multiprocess_realtime_factor']:.2f}x | "
                        f"{r['lockstep_step_ms_median']:.0f} | "
                        f"{r['lockstep_steady_realtime_factor']:.2f}x | {r['all_landed']} | "
                        f"{r['min_pair_distance_m']:.3f} |")
        rows.append("Each fleet as configured (selection on), seed as above; processes: "
                    "sim, shaper and every agent on loopback, lockstep. Total includes "
                    "start-up; pace is the median step after it.")
    return "\n".join(rows)


def main(args) -> int:
    """`rdv bench scale`: args.neighbours (5/11/23), seed, followers, max_steps, overrides,
    out."""
    res = bench(list(args.neighbours), args.seed, args.followers, args.max_steps,
                overrides=tuple(getattr(args, "overrides", ()) or ()))
    if not getattr(args, "no_loops", False):
        res["closed_loop"] = closed_loops(args.seed)
        res["targets"] = {**res["targets"], "realtime_factor_24_pace": PACE_24}
    res["verdicts"] = verdicts(res)
    write_figures(res, markdown(res) + "\n\n" + verdicts_markdown(res["verdicts"]),
                  Path(args.out))
    return 0


def suite(args) -> int:
    """`rdv bench suite`: this benchmark (every row, the fleets' closed loops) and agent
    start-up and memory (`bench_startup`), in one run: JSON and markdown at args.out."""
    from sim.bench import startup as bench_startup
    scale = bench([0, *sorted(FLEETS)], args.seed, args.followers, args.max_steps,
                  overrides=tuple(args.overrides))
    scale["closed_loop"] = closed_loops(args.seed)
    start = bench_startup.bench(args.repeats)
    met = verdicts(scale, start)
    write_figures({"solve": scale, "startup": start, "verdicts": met},
                  markdown(scale) + "\n\n" + bench_startup.markdown(start) + "\n\n"
                  + verdicts_markdown(met), Path(args.out))
    return 0


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--neighbours", type=int, nargs="+", default=[0, 5, 11, 23],
                    choices=[0, *sorted(FLEETS)])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--followers", type=int, default=6, help="followers replayed per fleet")
    ap.add_argument("--max-steps", type=int, default=60, dest="max_steps")
    ap.add_argument("--set", action="append", default=[], dest="overrides",
                    metavar="KEY=VALUE", help="config override applied to every fleet")
    ap.add_argument("--no-loops", action="store_true", dest="no_loops",
                    help="skip the closed-loop fleet runs")
    ap.add_argument("--out", default="bench/scale.json")
    raise SystemExit(main(ap.parse_args()))
