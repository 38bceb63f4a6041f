"""`rdv status`: a live view of a running fleet over Zenoh, refreshed in the terminal.

It only listens. Per agent: whether its process is up (liveliness), its mode, position,
distance to its spot, solve time and iterations (from its `Status`), and the age of its last
plan in steps; per directed link: the share of the source's recent plans that the shaper
delivered. `StatusBoard` is the pure part (fed with key, payload); `main` does the I/O.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from collections import defaultdict, deque

import numpy as np

from agents import wire
from agents.layout import QPOS

__all__ = ["WINDOW", "StatusBoard", "main"]

WINDOW = 10  # steps over which a link's recent delivery is counted


class StatusBoard:
    """What the live view knows, from the messages it has seen (bad ones are counted)."""

    def __init__(self, run: str) -> None:
        self.run = run
        self.lock = threading.Lock()
        self.step: int | None = None
        self.alive: dict[str, bool] = {}
        self.pos: dict[str, np.ndarray] = {}
        self.status: dict[str, wire.Status] = {}
        self.plan_step: dict[str, int] = {}
        self.published: dict[str, deque] = defaultdict(lambda: deque(maxlen=4 * WINDOW))
        self.delivered: dict[tuple[str, str], deque] = defaultdict(
            lambda: deque(maxlen=4 * WINDOW))
        self.rejects = wire.RejectCounter()

    def on_alive(self, key: str, up: bool) -> None:
        with self.lock:
            self.alive[wire.process_of(key)] = up

    def on_sample(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode_for_key(key, payload)
        except wire.WireError as exc:
            self.rejects.record(exc)
            return
        kind = wire.section_of(key)
        with self.lock:
            h = msg.header
            if isinstance(msg, wire.Manifest) and h.sender == wire.WORLD:
                self.step = max(self.step or 0, h.step)
            elif isinstance(msg, wire.Truth):
                self.pos[wire.process_of(key)] = msg.state[QPOS] if msg.agent_kind == \
                    "follower" else np.array([msg.state[0], msg.state[1], 0.0])
            elif isinstance(msg, wire.Status):
                self.status[h.sender] = msg
            elif isinstance(msg, wire.Trajectory) and kind == "traj":
                self.plan_step[h.sender] = max(self.plan_step.get(h.sender, -1), h.step)
                self.published[h.sender].append(h.step)
                if h.sender not in self.pos:
                    self.pos[h.sender] = msg.states[0, :3]
            elif isinstance(msg, wire.Trajectory) and kind == "link":
                dst, _ = wire.link_ends(key)
                self.delivered[(h.sender, dst)].append(h.step)

    def link_delivery(self) -> dict[str, float]:
        """src->dst: delivered copies / plans published, over the last WINDOW steps."""
        out = {}
        with self.lock:
            for (src, dst), got in self.delivered.items():
                pub = [s for s in self.published.get(src, ()) if s > (self.step or 0) - WINDOW]
                if pub:
                    recent = {s for s in got if s > (self.step or 0) - WINDOW}
                    out[f"{src}->{dst}"] = min(1.0, len(recent) / len(set(pub)))
            for src in self.published:  # links with nothing delivered at all
                for dst in self.agents():
                    if dst not in (src, "leader") and (src, dst) not in self.delivered:
                        out.setdefault(f"{src}->{dst}", 0.0)
        return out

    def agents(self) -> list[str]:
        names = set(self.alive) | set(self.status) | set(self.plan_step) | set(self.pos)
        names -= {wire.WORLD, "shaper", wire.BRIDGE}
        return sorted(names, key=lambda n: (n != "leader", len(n), n))

    def render(self) -> str:
        step = "-" if self.step is None else str(self.step)
        lines = [f"rdv status: run {self.run}   step {step}   "
                 f"processes up: {sum(self.alive.values())}   "
                 f"rejected: {sum(self.rejects.as_dict().values())}", "",
                 f"{'agent':<7}{'up':<4}{'mode':<18}{'x':>7}{'y':>7}{'z':>7}"
                 f"{'to spot':>9}{'plan age':>10}{'solve ms':>10}{'iters':>7}"]
        for a in self.agents():
            st = self.status.get(a)
            p = self.pos.get(a)
            age = "" if a not in self.plan_step or self.step is None else \
                str(self.step - self.plan_step[a])
            xyz = "".join(f"{v:7.2f}" for v in p) if p is not None else " " * 21
            spot = "" if st is None or st.spot_distance_m < 0 else f"{st.spot_distance_m:.2f}"
            solve = "" if st is None or st.solve_ms < 0 else f"{st.solve_ms:.1f}"
            lines.append(f"{a:<7}{'yes' if self.alive.get(a) else 'no':<4}"
                         f"{(st.mode if st else ''):<18}{xyz}{spot:>9}{age:>10}{solve:>10}"
                         f"{(str(st.iterations) if st else ''):>7}")
        links = self.link_delivery()
        if links:
            lines += ["", f"links, delivery over the last {WINDOW} steps:"]
            items = [f"{k} {v:4.0%}" for k, v in sorted(links.items())]
            for i in range(0, len(items), 5):
                lines.append("  " + "   ".join(items[i:i + 5]))
        return "\n".join(lines)


def main(args) -> int:
    from agents.bus import BusConfig, ZenohBus

    board = StatusBoard(args.run_id)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    r = args.run_id
    with ZenohBus(BusConfig(mode="client", connect=(args.connect,))) as bus:
        for expr in (wire.key_manifest(r, wire.WORLD), wire.any_truth(r), wire.any_status(r),
                     wire.any_traj(r), wire.any_link(r)):
            bus.subscribe(expr, board.on_sample)
        bus.watch_liveliness(wire.any_alive(r), board.on_alive)
        if args.once:
            stop.wait(args.duration)
            print(board.render())
            return 0
        end = time.monotonic() + args.duration if args.duration else float("inf")
        while not stop.is_set() and time.monotonic() < end:
            sys.stdout.write("\x1b[H\x1b[2J" + board.render() + "\n")
            sys.stdout.flush()
            stop.wait(args.interval)
    return 0
