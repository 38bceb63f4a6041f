"""Solve-time benchmark: the default solver and ipopt on the very same follower problems.

Runs the scenario closed loop with the configured solver; every follower problem is also
handed, with identical numbers, to an ipopt twin of the OCP (warm-started from its own
previous solution). Prints the figures and writes them to a JSON file and a markdown table.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from agents.config import Config
from agents.ocp import FollowerOCP
from sim.bench.common import machine, write_figures

__all__ = ["bench_solvers", "main", "markdown"]


class _Shadowed:
    """An OCP that also solves every problem with a reference twin and logs both."""

    def __init__(self, main: FollowerOCP, twin: FollowerOCP, log: list):
        self._main, self._twin, self._log = main, twin, log
        self.cold = True  # the first solve of a follower starts from nothing

    def __getattr__(self, name):
        return getattr(self._main, name)

    def solve(self, *args, **kwargs):
        sol = self._main.solve(*args, **kwargs)
        ref = self._twin.solve(*args, **kwargs)
        self._log.append((sol.solve_s * 1e3, sol.status, sol.iterations,
                          ref.solve_s * 1e3, ref.status, ref.iterations, self.cold))
        self.cold = False
        return sol


def _stats(v: np.ndarray) -> dict[str, float]:
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)),
            "p99": float(np.percentile(v, 99)), "max": float(v.max()), "count": int(v.size)}


def bench_solvers(cfg: Config, seeds: list[int]) -> dict:
    from sim.runtime import runner

    twin_cfg = dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, name="ipopt"))
    log: list = []

    def make_follower(c, name, spot, neighbours):
        agent = runner.FollowerAgent(c, name, spot, neighbours)
        agent.ocp = _Shadowed(agent.ocp, FollowerOCP(twin_cfg, agent.slots), log)
        return agent

    for seed in seeds:
        c = dataclasses.replace(cfg, scenario=dataclasses.replace(cfg.scenario, seed=seed))
        runner.run_inproc(c, make_follower=make_follower)
    a = np.array([(r[0], r[2], r[3], r[5]) for r in log])
    ok_main = np.mean([r[1] != "failed" for r in log])
    ok_ref = np.mean([r[4] != "failed" for r in log])
    main, ref = _stats(a[:, 0]), _stats(a[:, 2])
    warm = np.array([not r[6] for r in log])
    main_w, ref_w = _stats(a[warm, 0]), _stats(a[warm, 2])
    return {
        "scenario": cfg.scenario.name, "seeds": seeds, "solves": len(log),
        "neighbours": cfg.scenario.followers - 1, "horizon": cfg.scenario.horizon,
        "solver": cfg.solver.name, "reference": "ipopt",
        "solve_ms": {cfg.solver.name: main, "ipopt": ref},
        "solve_ms_warm": {cfg.solver.name: main_w, "ipopt": ref_w},
        "iterations_median": {cfg.solver.name: float(np.median(a[:, 1])),
                              "ipopt": float(np.median(a[:, 3]))},
        "success_rate": {cfg.solver.name: float(ok_main), "ipopt": float(ok_ref)},
        "ratio_median": ref["median"] / main["median"],
        "ratio_p99": ref["p99"] / main["p99"],
        "targets": {"median_ms": 5.0, "p99_ms": 15.0},
        "machine": machine(),
        "solver_settings": dataclasses.asdict(cfg.solver),
    }


def markdown(res: dict) -> str:
    s, r = res["solver"], res["reference"]
    rows = ["| solver | median ms | p95 | p99 | max | median iters | success |",
            "|---|---|---|---|---|---|---|"]
    for key, label in (("solve_ms", "all"), ("solve_ms_warm", "warm (not the first)")):
        for name in (s, r):
            v = res[key][name]
            rows.append(f"| {name}, {label} | {v['median']:.2f} | {v['p95']:.2f} | "
                        f"{v['p99']:.2f} | {v['max']:.2f} | "
                        f"{res['iterations_median'][name]:.0f} | "
                        f"{100 * res['success_rate'][name]:.1f}% |")
    rows.append(f"\n{res['solves']} follower solves ({res['neighbours']} neighbours, "
                f"N = {res['horizon']}), seeds {res['seeds']}; ipopt / {s}: "
                f"median x{res['ratio_median']:.2f}, p99 x{res['ratio_p99']:.2f}.")
    return "\n".join(rows)


def main(args, cfg: Config) -> int:
    """`rdv bench solve`: the scenario `cfg` over args.seeds seeds, figures at args.out."""
    res = bench_solvers(cfg, list(range(args.seeds)))
    write_figures(res, markdown(res), Path(args.out))
    return 0
