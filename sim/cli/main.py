"""The `rdv` command line: runs, daemons, benchmarks, campaigns, run inspection and SITL
instances. Each group of commands is its own module (run, roles, inspect, campaigns, bench,
sitl); this one assembles the parser and runs a command."""

from __future__ import annotations

import argparse
import logging
import os
import sys
from pathlib import Path

from agents.config import ConfigError
from sim.cli import bench, campaigns, inspect, roles, run, sitl
from sim.cli.args import UsageError

__all__ = ["build_parser", "main"]

#: the groups of commands, in the order `rdv --help` lists them
GROUPS = (run, roles, inspect, campaigns, bench, sitl)


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The `rdv` parser and its subcommands (also the source of docs/CLI.md; the bridge's
    own parser is bridge/daemon.py's)."""
    parser = argparse.ArgumentParser(
        prog="rdv", description="The `rdv` command line: runs, daemons, benchmarks, campaigns "
        "and run inspection.")
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="cmd", required=True)
    for group in GROUPS:
        group.add_commands(sub)
    return parser, {k: v for k, v in sub.choices.items() if k != "bridge"}


def _argv(argv: list[str]) -> list[str]:
    """The command line with the earlier spellings of commands in today's."""
    head = [a for a in argv[:1] if a in ("-v", "--verbose")]
    return head + bench.compat_argv(argv[len(head):])


def _call(args: argparse.Namespace, daemon: bool) -> int:
    prof_dir = os.environ.get("RDV_PROFILE_DIR") if daemon else None
    if not prof_dir:
        return args.func(args)
    import cProfile  # a developer's aid: where a daemon's CPU goes, per process

    with cProfile.Profile() as prof:
        rc = args.func(args)
    Path(prof_dir).mkdir(parents=True, exist_ok=True)
    tag = f"{args.cmd}.{getattr(args, 'name', '')}.{os.getpid()}"
    prof.dump_stats(Path(prof_dir) / f"{tag}.prof")
    return rc


def main(argv: list[str] | None = None) -> int:
    argv = _argv(sys.argv[1:] if argv is None else list(argv))
    if argv[:1] == ["bridge"]:  # its own parser (bridge/daemon.py) takes every option
        from bridge.daemon import main as bridge_main

        return bridge_main(argv[1:])
    parser, _ = build_parser()
    args = parser.parse_args(argv)
    daemon = args.cmd in ("sim", "shaper", "agent")
    logging.basicConfig(level=logging.DEBUG if args.verbose else
                        logging.INFO if daemon else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        return _call(args, daemon)
    except ConfigError as exc:
        print(f"rdv: config error: {exc}", file=sys.stderr)
        return 2
    except UsageError as exc:
        print(f"rdv: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
