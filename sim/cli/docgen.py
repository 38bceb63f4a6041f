"""The config and CLI references, generated from the config schema and the `rdv` parser so
they never drift: `python -m sim.cli.docgen` rewrites docs/CONFIG.md and docs/CLI.md, and a test
checks that the committed files are what this module writes."""

from __future__ import annotations

import argparse
import io
import json
import os
import sys
from contextlib import redirect_stdout, suppress
from pathlib import Path

from agents.config import iter_fields

__all__ = ["DOCS", "cli_reference", "config_reference", "write"]

DOCS = Path(__file__).resolve().parents[2] / "docs"


def _value(v) -> str:
    text = json.dumps(v, ensure_ascii=False) if isinstance(v, list | dict | bool) else repr(v)
    return text.replace("|", "\\|")


def config_reference() -> str:
    lines = ["# Configuration reference", "",
             "Generated from the schema in `agents/config.py` by `python -m sim.cli.docgen`; do",
             "not edit by hand. A scenario file (TOML) sets any of these keys by section, e.g.",
             "`[safety]` then `R = 1.2`; on the command line, `--set safety.R=1.2`. A value",
             "outside its range is refused with the key and the allowed range. [choice] marks",
             "values that are ours, not the paper's.", ""]
    section = None
    for key, typ, default, rule, doc in iter_fields():
        sec = key.split(".", 1)[0]
        if sec != section:
            section = sec
            lines += ["", f"## [{sec}]", "", "| key | type | default | allowed | meaning |",
                      "|---|---|---|---|---|"]
        lines.append(f"| `{key}` | {typ} | `{_value(default)}` | {rule.replace('|', '/')} | "
                     f"{doc.replace('|', '/')} |")
    return "\n".join(lines) + "\n"


def _help(parser: argparse.ArgumentParser) -> str:
    parser.formatter_class = lambda prog: argparse.HelpFormatter(prog, width=100)
    return parser.format_help()


def cli_reference() -> str:
    from sim.cli.main import build_parser

    parser, subs = build_parser()
    out = ["# Command-line reference", "",
           "Generated from the `rdv` parser by `python -m sim.cli.docgen`; do not edit by",
           "hand.", "",
           "```", _help(parser).rstrip(), "```"]
    for name, sp in subs.items():
        out += ["", f"## rdv {name}", "", "```", _help(sp).rstrip(), "```"]
        for what, wp in _nested(sp).items():  # rdv bench <what>
            out += ["", f"### rdv {name} {what}", "", "```", _help(wp).rstrip(), "```"]
    out += ["", "## rdv bridge", "", "```", _bridge_help().rstrip(), "```"]
    return "\n".join(out) + "\n"


def _nested(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """A command's own subcommands (none for most)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def _bridge_help() -> str:
    from bridge.daemon import main as bridge_main

    buf = io.StringIO()
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"  # argparse wraps to the terminal: fix it for stable docs
    try:
        with redirect_stdout(buf), suppress(SystemExit):
            bridge_main(["--help"])
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old
    return buf.getvalue()


def write(docs: Path = DOCS) -> list[Path]:
    paths = [docs / "CONFIG.md", docs / "CLI.md"]
    for p, text in zip(paths, (config_reference(), cli_reference()), strict=True):
        p.write_text(text)
    return paths


if __name__ == "__main__":
    for p in write():
        print(f"wrote {p}", file=sys.stderr)
