"""`rdv run`: a scenario in one process or as processes on loopback, and its results."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from sim.analysis.records import write_ending, write_results
from sim.analysis.report import violation_lines
from sim.cli.args import add_config_args, check_out_dir, config_argv, load

__all__ = ["EXIT_FAILED", "EXIT_INTERRUPTED", "EXIT_LANDED", "EXIT_NOT_LANDED", "EXIT_UNSAFE",
           "EXIT_USAGE", "add_commands", "exit_code", "summary"]


def summary(m: dict) -> str:
    """A few lines a reader checks first."""
    lines = [f"scenario {m['scenario']} seed {m['seed']}: {m['followers']} followers, "
             f"{m['steps']} steps of {m['dt']} s",
             f"  outcome: {m['outcome']} ({m['reason']})"]
    for n, a in m["agents"].items():
        state = (f"landed at step {a['landing_step']:>3} (error {a['landing_error_m']:.3f} m)"
                 if a["landed"] else "NOT landed")
        dead = a.get("no_controller_steps", 0)
        lines.append(f"  {n:>4}: {state}, min h_C {a['min_hc']:+.3f} m, "
                     f"fallbacks {a['fallbacks']}"
                     + (f", no controller for {dead} steps (its plan flown out)" if dead else ""))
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


#: `rdv run`'s exit codes (README, docs/CLI.md)
EXIT_LANDED, EXIT_FAILED, EXIT_USAGE, EXIT_NOT_LANDED, EXIT_UNSAFE, EXIT_INTERRUPTED = \
    0, 1, 2, 3, 4, 130


def exit_code(m: dict) -> int:
    """Of a run that reached its end: 0 landed and safe; 4 a pair below R or the funnel
    breached (before 3); 3 not all landed."""
    if not (m.get("separation_ok", True) and m.get("funnel_ok", True)):
        return EXIT_UNSAFE
    return EXIT_LANDED if m["all_landed"] else EXIT_NOT_LANDED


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


def _fly(args: argparse.Namespace, cfg, out: Path):
    """The run's result and, when it was ended before its end, how (launcher or runner)."""
    def progress(k: int, total: int) -> None:
        if not args.quiet:
            print(f"\r  step {k}/{total}", end="", file=sys.stderr, flush=True)

    if args.inproc:
        from sim.runtime.runner import run_inproc

        result = run_inproc(cfg, progress)
        return result, result.ending
    from sim.runtime.launch import LaunchError, launch

    try:
        result = launch(cfg, config_argv(args), out, step_timeout_s=args.step_timeout,
                        announce=not args.quiet)
        return result, result.ending
    except LaunchError as exc:  # aborted or interrupted: the steps flown, if any
        return exc.result, exc.ending


def _write(result, ending: dict, out: Path, wall: float, plots: bool) -> dict:
    """The run's results; of a run that was ended, at least its outcome, reason and record
    even when its partial record cannot be measured."""
    if result is not None:
        try:
            metrics = write_results(result, out, wall, plots=plots)
            print(summary(metrics))
            return metrics
        except (ValueError, KeyError, IndexError) as exc:
            if not ending:
                raise
            print(f"rdv: the record of the steps flown is written, but cannot be measured: "
                  f"{exc}", file=sys.stderr)
            np.savez_compressed(out / "record.npz", **result.record)
    steps = 0 if result is None else result.record["x"].shape[0] - 1
    write_ending(out, ending, wall, steps)  # nothing measurable: outcome, reason, steps
    return {"outcome": ending["outcome"], "reason": ending["reason"]}


def cmd_run(args: argparse.Namespace) -> int:
    cfg = load(args)
    out = check_out_dir(Path(args.out))  # before anything runs: a bad --out is refused now
    t0 = time.perf_counter()
    result, ending = _fly(args, cfg, out)
    if not args.quiet:
        print(file=sys.stderr)
    wall = time.perf_counter() - t0
    if result is not None and result.record["x"].shape[0] <= 1:
        result = None  # ended before its first step: there is nothing to measure
    metrics = _write(result, ending, out, wall, plots=not args.no_plots)
    print(f"results in {out}/ (metrics.json{', record.npz, plots' if result else ''})")
    if ending:
        what = "interrupted" if ending["outcome"] == "interrupted" else "failed"
        print(f"rdv: run {what}: {ending['reason']}", file=sys.stderr)
        return EXIT_INTERRUPTED if ending["outcome"] == "interrupted" else EXIT_FAILED
    return exit_code(metrics)


def cmd_compile(args: argparse.Namespace) -> int:
    from agents import codegen
    from agents.prebuild import prebuild

    cfg = load(args)
    if not cfg.solver.codegen:
        print("solver.codegen is off: the problems are interpreted, nothing to compile")
        return 0
    if codegen.compiler() is None:
        print("rdv: no C compiler (set CC, or install gcc): the problems stay interpreted",
              file=sys.stderr)
        return 1
    built = prebuild(cfg)
    for b in built:
        state = f"compiled now in {b.seconds:.1f} s" if b.compiled_now else "cached"
        print(f"  {b.what}: {len(b.libraries)} problem(s), {state}")
    print(f"cache: {codegen.cache_dir()}")
    return 0 if all(lib is not None for b in built for lib in b.libraries) else 1


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run a scenario and write its results", epilog=(
        "Every ending writes metrics.json (its outcome and reason) and the record of the "
        "steps flown. Exit codes: 0 every follower landed (outcome landed); 1 the run failed "
        "(aborted: a process it cannot lose died, a step's data did not all come within "
        "--step-timeout, or its time ran out); 2 a bad config, option or path (a directory "
        "or a binary, UTF-16 or non-UTF-8 config file, an --out that is a file, below a file "
        "or not writable), refused before anything runs; 3 the last step came with a "
        "follower not landed (safe_hold or in_flight); 4 safety was lost (a pair below R "
        "or h_C below -0.05 m at some substep; the summary names the pair, step and sources; "
        "4 wins over 0 and 3); 130 stopped by Ctrl-C (interrupted)."))
    add_config_args(p)
    p.add_argument("--out", default="runs/latest", help="results directory")
    p.add_argument("--inproc", action="store_true",
                   help="all agents in this process (default: one process per role)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--step-timeout", type=float, default=60.0, metavar="S",
                   help="through processes: a step whose data has not all come within S "
                        "seconds ends the run as aborted, naming what it lacked")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_run)
    c = sub.add_parser("compile", help="compile a scenario's problems ahead of its runs",
                       epilog=(
        "Builds the compiled problems the scenario's agents load (the followers' and the "
        "leader's) into the solver cache ($RDV_CACHE_DIR, else ~/.cache/rdv), so that a fleet "
        "starts at once. A problem already cached is not built again. Exit codes: 0 every "
        "problem compiled or cached; 1 one stays interpreted (no C compiler, or the build "
        "failed); 2 a bad config."))
    add_config_args(c)
    c.set_defaults(func=cmd_compile)
