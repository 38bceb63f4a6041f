"""The `rdv` parser: one `rdv bench <what>`, the earlier `bench-<what>` spellings still
understood, and every command's options where the docs say."""

from __future__ import annotations

import pytest

from sim.cli import bench
from sim.cli.main import _argv, build_parser


@pytest.mark.parametrize(("old", "new"), [
    (["bench-scale", "--no-loops"], ["bench", "scale", "--no-loops"]),
    (["bench-suite"], ["bench", "suite"]),
    (["bench-startup", "--repeats", "1"], ["bench", "startup", "--repeats", "1"]),
    (["bench-autopilot"], ["bench", "autopilot"]),
    (["bench-runtime", "config/paper.toml"], ["bench", "runtime", "config/paper.toml"]),
    (["bench"], ["bench", "solve"]),
    (["bench", "--out", "x.json"], ["bench", "solve", "--out", "x.json"]),
    (["bench", "config/paper.toml"], ["bench", "solve", "config/paper.toml"]),
    (["bench", "scale"], ["bench", "scale"]),
    (["-v", "bench-scale"], ["-v", "bench", "scale"]),
    (["run", "--inproc"], ["run", "--inproc"]),
])
def test_earlier_spellings_of_the_benchmarks(old, new):
    assert _argv(old) == new


def test_every_benchmark_parses_with_its_defaults():
    parser, subs = build_parser()
    assert "bench" in subs and not any(k.startswith("bench-") for k in subs)
    for what in bench.WHATS:
        args = parser.parse_args(_argv(["bench", what]))
        assert args.cmd == "bench" and args.what == what and callable(args.func)
    assert parser.parse_args(_argv(["bench"])).out == "bench/solve_times.json"
    assert parser.parse_args(_argv(["bench-scale"])).out == "bench/scale.json"
