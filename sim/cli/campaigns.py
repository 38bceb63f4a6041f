"""The campaign commands: `rdv fuzz` (hostile messages during a run), `rdv campaign` (the
fault rows or a sweep over seeds, in parallel) and `rdv reliability` (every fault and attack
class, and the reliability document)."""

from __future__ import annotations

import argparse
import sys

from sim.cli.args import add_config_args, config_argv

__all__ = ["add_commands"]


def cmd_fuzz(args: argparse.Namespace) -> int:
    from sim.campaigns.fuzz import main

    return main(args, config_argv(args))


def cmd_campaign(args: argparse.Namespace) -> int:
    if args.random is not None:
        from pathlib import Path

        from sim.campaigns.campaign import default_jobs
        from sim.campaigns.randomized import main as random_main

        if args.random < 1 or args.config is not None or args.sweep:
            print("rdv: --random N takes N >= 1, its own scenarios (no config file) and no "
                  "--sweep", file=sys.stderr)
            return 2
        return random_main(args.random, args.seed or 0, tuple(args.overrides),
                           args.jobs or default_jobs(), Path(args.out), args.quiet)
    from sim.campaigns.campaign import main

    return main(args)


def cmd_reliability(args: argparse.Namespace) -> int:
    from sim.campaigns.reliability import main

    return main(args)


def add_commands(sub: argparse._SubParsersAction) -> None:
    fz = sub.add_parser("fuzz", help="hostile messages on every key during a run")
    add_config_args(fz)
    fz.add_argument("--messages", type=int, default=100_000)
    fz.add_argument("--out", default="runs/fuzz")
    fz.set_defaults(func=cmd_fuzz)
    cp = sub.add_parser("campaign", help="fault rows or a parameter sweep over seeds")
    add_config_args(cp)
    cp.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 0,3,5 (default %(default)s)")
    cp.add_argument("--sweep", default=None, metavar="KEY=V1,V2,...",
                    help="sweep one config value instead of running the fault rows")
    cp.add_argument("--random", type=int, default=None, metavar="N",
                    help="N scenarios drawn at random (the distribution of sim/campaigns/draws.py) "
                         "from --seed, judged by the safety acceptance")
    cp.add_argument("--jobs", type=int, default=0, help="parallel runs (default: cores)")
    cp.add_argument("--out", default="runs/campaign")
    cp.add_argument("-q", "--quiet", action="store_true")
    cp.set_defaults(func=cmd_campaign)
    rb = sub.add_parser("reliability",
                        help="every fault and attack class; writes the reliability document")
    add_config_args(rb)
    rb.add_argument("--profile", choices=("quick", "full"), default="quick",
                    help="quick: CI's subset; full: the whole campaign (default %(default)s)")
    rb.add_argument("--out", default="runs/reliability",
                    help="directory of reliability.json and RELIABILITY.md")
    rb.add_argument("--doc", default=None, metavar="PATH",
                    help="also write the document here (default: docs/RELIABILITY.md for "
                         "--profile full, none for quick)")
    rb.add_argument("--only", default=None, metavar="KEY,KEY",
                    help="run only these classes (keys of sim/campaigns/reliability.py "
                         "REGISTRY)")
    rb.add_argument("--jobs", type=int, default=0, help="parallel runs (default: cores)")
    rb.set_defaults(func=cmd_reliability)
