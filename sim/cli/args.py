"""The arguments every command that loads a scenario takes, and the two things done with them:
the configuration loaded, and the arguments that make another process load the same."""

from __future__ import annotations

import argparse

from agents.config import DEFAULT_SCENARIO, Config, load_config

__all__ = ["add_config_args", "config_argv", "load"]


def add_config_args(p: argparse.ArgumentParser) -> None:
    """CONFIG (a scenario TOML), --seed and --set KEY=VALUE."""
    p.add_argument("config", nargs="?", default=None,
                   help=f"scenario TOML (default: {DEFAULT_SCENARIO.name})")
    p.add_argument("--seed", type=int, default=None, help="seed of every random draw")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a config value, e.g. safety.R=1.2")


def load(args: argparse.Namespace) -> Config:
    """The configuration the arguments give (the default scenario when no file is named)."""
    path = args.config or (DEFAULT_SCENARIO if DEFAULT_SCENARIO.exists() else None)
    return load_config(path, args.overrides, args.seed)


def config_argv(args: argparse.Namespace) -> list[str]:
    """The arguments that make another process load exactly this configuration."""
    argv = [str(args.config or DEFAULT_SCENARIO)]
    if args.seed is not None:
        argv += ["--seed", str(args.seed)]
    for item in args.overrides:
        argv += ["--set", item]
    return argv
