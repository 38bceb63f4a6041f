"""The bridge under test against SITL, as its own process (so a test can SIGKILL it): the
`ardupilot` bridge on one vehicle URL per follower (f1, f2, ...) and stand-in followers, each
publishing a fixed ENU target (in its vehicle's own local frame) at 5 Hz on an in-memory bus,
from ``--start-after`` s on, until SIGUSR1 (then silent, like dead controllers). The bridge's
transitions are its log lines on stderr.

    python sitl_bridge.py URL [URL ...] --target E N U [--start-after S] [--set K=V ...]
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
import time

import numpy as np

from agents import wire
from agents.bus import MemoryBus, MemoryHub
from agents.config import load_config
from bridge.daemon import run_bridge

RUN = "sitl"


def follow(bus: MemoryBus, agent: str, target: np.ndarray, start_after: float,
           silence: threading.Event, stop: threading.Event) -> None:
    """Publish the target at 5 Hz from ``start_after`` (s) until ``silence`` (bounded)."""
    t0 = time.monotonic()
    key = wire.key_setpoint(RUN, agent)
    for step in range(1, 100_000):
        if stop.wait(0.2):
            return
        t = time.monotonic() - t0
        if silence.is_set():
            logging.info("follower silent")
            return
        if t < start_after:
            continue
        h = wire.Header(agent, step, step, t)
        sp = wire.Setpoint(h, target, np.zeros(3), np.zeros(3), 0.0)
        bus.put(key, wire.encode(sp))


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("urls", nargs="+")
    p.add_argument("--target", nargs=3, type=float, required=True, metavar=("E", "N", "U"))
    p.add_argument("--start-after", type=float, default=0.0)
    p.add_argument("--set", dest="sets", action="append", default=[])
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(created).3f %(name)s %(message)s")
    urls = ", ".join(f'"{u}"' for u in args.urls)
    cfg = load_config(None, ['bridge.profile="ardupilot"', f"bridge.vehicles=[{urls}]",
                             *args.sets]).bridge
    agents = [f"f{i}" for i in range(1, len(args.urls) + 1)]
    stop, silence = threading.Event(), threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGUSR1, lambda *_: silence.set())
    hub = MemoryHub()
    followers = [threading.Thread(target=follow, daemon=True, args=(
        MemoryBus(hub), a, np.array(args.target), args.start_after, silence, stop))
        for a in agents]
    for f in followers:
        f.start()
    logging.info("start %.3f", time.monotonic())
    run_bridge(cfg, MemoryBus(hub), RUN, agents, stop)
    stop.set()
    for f in followers:
        f.join(timeout=2.0)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
