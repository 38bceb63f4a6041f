"""`rdv bench <what>`: the benchmarks, each writing its figures as JSON and markdown.

solve (solve times against ipopt on the same problems), scale (per fleet size and neighbour
count, and each fleet's closed loop), suite (scale and startup in one run), startup (agent
processes' start-up and memory), runtime (codec, latency, processes against one process, the
realtime clock), autopilot (the MAVLink path and JSBSim's speed). The earlier spellings
`rdv bench-<what>` (and `rdv bench` alone for solve) still work.
"""

from __future__ import annotations

import argparse

from sim.cli.args import add_config_args, config_argv, load

__all__ = ["WHATS", "add_commands", "compat_argv"]

WHATS = ("solve", "scale", "suite", "startup", "runtime", "autopilot")


def compat_argv(argv: list[str]) -> list[str]:
    """The earlier spellings in today's: `bench-scale ...` is `bench scale ...`, and `bench`
    followed by no benchmark's name is `bench solve ...`."""
    if argv and argv[0].startswith("bench-") and argv[0][6:] in WHATS:
        return ["bench", argv[0][6:], *argv[1:]]
    if argv[:1] == ["bench"] and (len(argv) == 1 or argv[1] not in (*WHATS, "-h", "--help")):
        return ["bench", "solve", *argv[1:]]
    return argv


def cmd_solve(args: argparse.Namespace) -> int:
    from sim.bench.solve import main

    return main(args, load(args))


def cmd_scale(args: argparse.Namespace) -> int:
    from sim.bench.scale import main

    return main(args)


def cmd_suite(args: argparse.Namespace) -> int:
    from sim.bench.scale import suite

    return suite(args)


def cmd_startup(args: argparse.Namespace) -> int:
    from sim.bench.startup import main

    return main(args)


def cmd_runtime(args: argparse.Namespace) -> int:
    from sim.bench.runtime import main

    return main(args, load(args), config_argv(args))


def cmd_autopilot(args: argparse.Namespace) -> int:
    from sim.bench.autopilot import main

    return main(args)


def _fleets(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--followers", type=int, default=6, help="followers recorded per fleet")
    p.add_argument("--max-steps", dest="max_steps", type=int, default=60)
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE")


def add_commands(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help=f"a benchmark: {', '.join(WHATS)}",
                           description="One benchmark by name. The earlier spellings "
                           "(rdv bench-scale ..., and rdv bench with options only for the "
                           "solve benchmark) are the same commands.")
    what = bench.add_subparsers(dest="what", required=True, metavar="WHAT")
    b = what.add_parser("solve", help="solve-time benchmark: default solver vs ipopt")
    add_config_args(b)
    b.add_argument("--out", default="bench/solve_times.json")
    b.add_argument("--seeds", type=int, default=3)
    b.set_defaults(func=cmd_solve)
    bs = what.add_parser("scale", help="solve times (leader; follower with 0, 5, 11, 23 "
                         "neighbours), fatrop vs ipopt, and each fleet's closed loop")
    bs.add_argument("--neighbours", type=int, nargs="+", default=[0, 5, 11, 23],
                    choices=(0, 5, 11, 23))
    _fleets(bs)
    bs.add_argument("--no-loops", dest="no_loops", action="store_true",
                    help="skip the closed-loop runs of each fleet (one process, processes)")
    bs.add_argument("--out", default="bench/scale.json")
    bs.set_defaults(func=cmd_scale)
    su = what.add_parser("suite", help="bench scale and bench startup in one run: "
                         "bench/results.json and .md")
    _fleets(su)
    su.add_argument("--repeats", type=int, default=3, help="agent starts per fleet")
    su.add_argument("--out", default="bench/results.json")
    su.set_defaults(func=cmd_suite)
    bu = what.add_parser("startup",
                         help="agent process start-up time and resident memory per fleet")
    bu.add_argument("--repeats", type=int, default=3, help="starts per fleet")
    bu.add_argument("--out", default="bench/startup.json")
    bu.set_defaults(func=cmd_startup)
    br = what.add_parser("runtime", help="runtime benchmark: codec, multi vs one process")
    add_config_args(br)
    br.add_argument("--out", default="bench/runtime.json")
    br.add_argument("--no-realtime", action="store_true",
                    help="leave out the two 60 s realtime runs")
    br.set_defaults(func=cmd_runtime)
    ba = what.add_parser("autopilot",
                         help="MAVLink bridge latency and rates, JSBSim + autopilot speed")
    ba.add_argument("--out", default="bench/autopilot.json")
    ba.add_argument("--seconds", type=float, default=5.0,
                    help="length of each stream measurement, s")
    ba.set_defaults(func=cmd_autopilot)
