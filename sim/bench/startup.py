"""Agent process start-up and memory (`rdv bench startup`): how long a follower process takes
from its launch to its liveliness token (imports, config, its OCP built; the token is
declared once it can plan), and its resident memory then and while it waits; for the paper
fleet and the 12- and 24-follower fleets. Real processes on a loopback router.

Figures go to bench/startup.json and .md (the issue's targets: <= 3 s, < 250 MB).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from agents import wire
from sim.bench.common import machine, rss_kb, write_figures
from sim.runtime.launch import stop_group

__all__ = ["FLEETS", "ROOT", "TARGETS", "bench", "main", "markdown", "measure"]

ROOT = Path(__file__).resolve().parents[2]
FLEETS = {"paper (6 followers)": "config/paper.toml",
          "scale12 (12 followers)": "config/scale12.toml",
          "scale24 (24 followers)": "config/scale24.toml"}
TARGETS = {"startup_s": 3.0, "rss_mb": 250.0}


def _rss_mb(pid: int) -> float | None:
    kb = rss_kb(pid)
    return None if kb is None else kb / 1024.0


def measure(config: str, agent: str, repeats: int, hold_s: float = 2.0) -> dict:
    """Start `rdv agent <agent>` `repeats` times against a router in this process; per
    start: seconds to its token, and its RSS then and `hold_s` later (the largest seen)."""
    from agents.bus import BusConfig, ZenohBus, free_port

    startup, rss_up, rss_max = [], [], []
    for k in range(repeats):
        port, run = free_port(), f"bs{os.getpid()}x{k}"
        up = threading.Event()
        with ZenohBus(BusConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",))) as bus, \
                tempfile.TemporaryDirectory() as work:
            bus.watch_liveliness(wire.key_alive(run, agent),
                                 lambda _k, alive, up=up: alive and up.set())
            t0 = time.monotonic()
            p = subprocess.Popen([sys.executable, "-m", "sim.cli", "agent", agent,
                                  str(ROOT / config), "--run-id", run, "--router-port",
                                  str(port), "--work", work], cwd=ROOT,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                 start_new_session=True)
            try:
                if not up.wait(120.0):
                    raise RuntimeError(f"{agent} of {config} did not come up in 120 s")
                startup.append(time.monotonic() - t0)
                rss = [_rss_mb(p.pid) or 0.0]
                end = time.monotonic() + hold_s
                while time.monotonic() < end:
                    time.sleep(0.1)
                    rss.append(_rss_mb(p.pid) or 0.0)
                rss_up.append(rss[0])
                rss_max.append(max(rss))
            finally:
                stop_group(p, 10.0)
    return {"startup_s": {"median": float(np.median(startup)), "max": float(max(startup)),
                          "all": [round(v, 3) for v in startup]},
            "rss_mb_at_up": float(np.median(rss_up)), "rss_mb_max": float(max(rss_max))}


def bench(repeats: int = 3) -> dict:
    """Every fleet's last follower (the most neighbours), started `repeats` times; the first
    start of each fleet also builds (or loads) its compiled solver."""

    rows = {}
    for label, config in FLEETS.items():
        from agents.config import load_config

        n = load_config(ROOT / config).scenario.followers
        rows[label] = {"config": config, "agent": f"f{n}", "neighbours": n - 1,
                       **measure(config, f"f{n}", repeats)}
    return {"fleets": rows, "targets": TARGETS, "repeats": repeats,
            "machine": machine()}


def markdown(res: dict) -> str:
    t = res["targets"]
    rows = ["| fleet | agent | start-up median s | max s | RSS at start MB | RSS max MB |",
            "|---|---|---|---|---|---|"]
    for label, r in res["fleets"].items():
        rows.append(f"| {label} | {r['agent']} | {r['startup_s']['median']:.2f} | "
                    f"{r['startup_s']['max']:.2f} | {r['rss_mb_at_up']:.0f} | "
                    f"{r['rss_mb_max']:.0f} |")
    rows.append(f"\nStart-up: launch to liveliness token (imports, config, OCP built); "
                f"{res['repeats']} starts per fleet. Targets: <= {t['startup_s']} s, "
                f"< {t['rss_mb']} MB.")
    return "\n".join(rows)


def main(args) -> int:
    """`rdv bench startup`: figures printed and written to args.out (.json and .md)."""

    res = bench(args.repeats)
    write_figures(res, markdown(res), Path(args.out))
    return 0
