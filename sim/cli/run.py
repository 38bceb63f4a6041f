"""`rdv run`: a scenario in one process or as processes on loopback, and its results."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from sim.analysis.records import write_results
from sim.analysis.report import violation_lines
from sim.cli.args import add_config_args, config_argv, load

__all__ = ["add_commands", "exit_code", "summary"]


def summary(m: dict) -> str:
    """A few lines a reader checks first."""
    lines = [f"scenario {m['scenario']} seed {m['seed']}: {m['followers']} followers, "
             f"{m['steps']} steps of {m['dt']} s"]
    for n, a in m["agents"].items():
        state = (f"landed at step {a['landing_step']:>3} (error {a['landing_error_m']:.3f} m)"
                 if a["landed"] else "NOT landed")
        lines.append(f"  {n:>4}: {state}, min h_C {a['min_hc']:+.3f} m, "
                     f"fallbacks {a['fallbacks']}")
    lines.append(f"  all landed: {m['all_landed']}   min pair distance "
                 f"{m['min_pair_distance_m']:.3f} m (R = {m['R']})   min h_C {m['min_hc']:+.3f} m")
    lines += violation_lines(m)
    lines.append(f"  Theorem 2: lambda_max(P) = {m['lambda_max_P']:.4f} < "
                 f"{m['theorem2_bound']:.3f}: {m['theorem2_holds']}")
    lines += _solve_lines(m)
    msg = m["messages"]
    lines.append(f"  messages: sent {msg['sent']}, delivered {msg['delivered']}, "
                 f"dropped {msg['dropped']}   wall {m['wall_s']:.1f} s")
    return "\n".join(lines)


def exit_code(m: dict) -> int:
    """0 landed and safe; 4 separation below R or the funnel breached; 3 not all landed."""
    if not (m.get("separation_ok", True) and m.get("funnel_ok", True)):
        return 4
    return 0 if m["all_landed"] else 3


def _solve_lines(m: dict) -> list[str]:
    s = m["solve_ms"]
    if not s["count"]:
        return []
    lines = [f"  follower solves: median {s['median']:.1f} ms, p95 {s['p95']:.1f}, "
             f"p99 {s['p99']:.1f}, max {s['max']:.1f}; fallbacks {m['solver_failures']}"]
    c = m.get("solve_cpu_ms", {})
    if c.get("count"):
        # wall time counts the waits for a core (several processes share this machine)
        lines.append(f"    CPU time of the solves: median {c['median']:.1f} ms, "
                     f"p99 {c['p99']:.1f}, max {c['max']:.1f}")
    w = m["solve_ms_steady"]
    if w["count"]:
        lines.append(f"    after the cold first step: median {w['median']:.1f} ms, "
                     f"p99 {w['p99']:.1f}, max {w['max']:.1f}")
    return lines


def cmd_run(args: argparse.Namespace) -> int:
    cfg = load(args)
    out = Path(args.out)
    t0 = time.perf_counter()

    def progress(k: int, total: int) -> None:
        if not args.quiet:
            print(f"\r  step {k}/{total}", end="", file=sys.stderr, flush=True)

    if args.inproc:
        from sim.runtime.runner import run_inproc

        result = run_inproc(cfg, progress)
    else:
        from sim.runtime.launch import LaunchError, launch

        try:
            result = launch(cfg, config_argv(args), out, announce=not args.quiet)
        except LaunchError as exc:
            print(f"rdv: run failed: {exc}", file=sys.stderr)
            return 1
    if not args.quiet:
        print(file=sys.stderr)
    metrics = write_results(result, out, time.perf_counter() - t0, plots=not args.no_plots)
    print(summary(metrics))
    print(f"results in {out}/ (metrics.json, record.npz, plots)")
    return exit_code(metrics)


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run a scenario and write its results")
    add_config_args(p)
    p.add_argument("--out", default="runs/latest", help="results directory")
    p.add_argument("--inproc", action="store_true",
                   help="all agents in this process (default: one process per role)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_run)
