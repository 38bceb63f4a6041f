"""The arguments every command that loads a scenario takes, and the two things done with them:
the configuration loaded, and the arguments that make another process load the same."""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

from agents.config import DEFAULT_SCENARIO, Config, load_config

__all__ = ["UsageError", "add_config_args", "check_out_dir", "config_argv", "load"]


class UsageError(Exception):
    """A path or an option the command cannot use: reported in one line, exit code 2."""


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


def check_out_dir(out: Path, what: str = "--out") -> Path:
    """``out`` made and written to once, before a run starts: UsageError naming the path and
    what is wrong (a file, below a file, not writable) instead of a traceback at the end."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"{what} {out}: is a file, not a directory")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UsageError(f"{what} {out}: {parent} is a file, not a directory")
            break
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".rdv-probe-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise UsageError(f"{what} {out}: cannot write there ({exc.strerror or exc})") from exc
    return out
