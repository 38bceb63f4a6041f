"""The shaper process (`rdv shaper`): the network as the agents experience it.

It takes every published trajectory and delivers one copy per receiver on that directed
link's own key, as the scenario's link model decides (agents/links.py over agents/shaper.py,
seeded exactly as in the one-process runner). In lockstep, once it has every agent's plan of
step t it sends what is due at t+1, then the marker "step t+1 delivered" (same FIFO stream).
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from pathlib import Path

import numpy as np

from agents import wire
from agents.bus import Bus
from agents.config import Config
from agents.follower import LEADER
from agents.links import CommModel, arrival_step
from agents.rendezvous import follower_names
from agents.runtime.inbox import STARTUP_S, AgentTimeoutError, Inbox, wait_for, watch_alive
from agents.shaper import DeliveryQueue
from agents.wallclock import first_seq


def _comm_rng(seed: int) -> np.random.Generator:
    """The network's stream, spawned from the run's seed as in sim.runtime.runner."""
    _, comm = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(comm)


log = logging.getLogger(__name__)
# the running account a killed life leaves: written on a tick at most this often, since
# writing it on every tick held the relay of that step's plans up by a few ms
ACCOUNT_EVERY_S = 0.25


class Control:
    """The shaper's control key: a put or a query on ``rdv/<run>/shaper/config`` changes the
    link model while the run goes on.

    Request (JSON): ``{"network": {<a shaper model update, docs/NETWORK.md>}, "at_step": k}``;
    without ``at_step`` the change applies at the next step the shaper processes. A query
    without a payload asks for the state. The reply (JSON) is ``{"ok": true, "at_step": k,
    "model": ...}`` or ``{"ok": false, "error": "..."}``. Requests are checked here, on the
    bus thread, and applied by the main loop at step boundaries, so a run with a change at a
    given step stays reproducible.
    """

    def __init__(self, comm: CommModel) -> None:
        self.comm = comm
        self.pending: queue.Queue = queue.Queue()
        self.step = 0  # the next step whose changes the main loop will apply
        self.refused = 0

    def __call__(self, _key: str, payload: bytes | None) -> bytes:
        if not payload:
            return self._reply(ok=True, step=self.step, model=self.comm.shaper.model.to_dict())
        try:
            req = json.loads(payload)
            if not isinstance(req, dict) or set(req) - {"network", "at_step"} \
                    or not isinstance(req.get("network"), dict):
                raise ValueError('expected {"network": {...}, "at_step": k (optional)}')
            at = req.get("at_step")
            if at is not None and (not isinstance(at, int) or isinstance(at, bool) or at < 0):
                raise ValueError(f"at_step must be an int >= 0, got {at!r}")
            self.comm.shaper.model.updated(req["network"])  # refuse a bad change now
        except ValueError as exc:  # json.JSONDecodeError is a ValueError
            self.refused += 1
            log.warning("shaper: refused control request: %s", exc)
            return self._reply(ok=False, error=str(exc))
        at = max(self.step, at if at is not None else self.step)
        self.pending.put((req["network"], at))
        log.info("shaper: model change scheduled at step %d: %s", at, req["network"])
        return self._reply(ok=True, at_step=at)

    def on_put(self, key: str, payload: bytes) -> None:
        self(key, payload)

    def drain(self) -> None:
        """Main loop: hand the accepted requests to the model."""
        while True:
            try:
                network, at = self.pending.get_nowait()
            except queue.Empty:
                return
            self.comm.schedule(network, max(at, self.step), source="control")

    @staticmethod
    def _reply(**kw) -> bytes:
        return json.dumps(kw).encode()


def run_shaper(cfg: Config, bus: Bus, run: str, out_dir: Path, timeout_s: float = 60.0) -> int:
    sc = cfg.scenario
    names = follower_names(sc.followers)
    agents = [LEADER, *names]
    comm = CommModel(cfg.comm, _comm_rng(sc.seed), sc.dt)
    control = Control(comm)
    inbox = Inbox(targets=set(agents))
    subs = [bus.subscribe(wire.any_traj(run), inbox),
            bus.subscribe(wire.key_ack(run, wire.WORLD), inbox),
            bus.subscribe(wire.key_manifest(run, wire.WORLD), inbox),
            bus.subscribe(wire.key_shaper_config(run), control.on_put),
            bus.declare_queryable(wire.key_shaper_config(run), control)]
    token = bus.declare_token(wire.key_alive(run, wire.SHAPER))
    seq = {"n": first_seq()}
    sent = np.zeros(len(names))  # plan copies sent to each follower so far

    def forward(dst: str, src: str, data: bytes) -> None:
        bus.put(wire.key_link(run, dst, src), data)
        sent[names.index(dst)] += 1

    def marker(step: int, handshake: int) -> None:
        bus.put(wire.key_manifest(run, wire.SHAPER), wire.encode(wire.Manifest(
            wire.Header(wire.SHAPER, seq["n"], step, step * sc.dt), handshake, sent.copy())))
        seq["n"] += 1

    inflight: dict[int, list[tuple[str, str, bytes]]] = {}
    got: dict[int, set[str]] = {}
    gone: set[str] = set()

    def complete(t: int) -> None:
        """Once every live agent's plan of step t is in, deliver what is due at t+1."""
        if t not in got or not got[t] | gone >= set(agents):
            return
        for at in sorted(k for k in inflight if k <= t + 1):
            for dst, s, d in inflight.pop(at):
                if dst in alive:  # a restarted follower is delivered to again at once
                    forward(dst, s, d)
        marker(t + 1, -1)
        del got[t]
    applied = -1
    bus.prepare([wire.key_link(run, d, s) for s in agents for d in names if d != s]
                + [wire.key_manifest(run, wire.SHAPER)])
    alive, watch = watch_alive(bus, run, inbox)
    subs.append(watch)
    # the world ticks only once the shaper is up: a tick heard now means this is a restart
    # into a run under way, where some agents may be gone for good
    under_way = threading.Event()

    def on_tick(key: str, payload: bytes) -> None:
        try:  # only a well-formed tick of the world counts (garbage is the inbox's to count)
            if isinstance(wire.decode_for_key(key, payload), wire.Manifest):
                under_way.set()
        except wire.WireError:
            pass

    subs.append(bus.subscribe(wire.key_manifest(run, wire.WORLD), on_tick))
    try:
        wait_for(lambda: set(agents) <= alive or under_way.is_set(),
                 max(timeout_s, STARTUP_S), "every agent to come up")
    except AgentTimeoutError:
        for s in subs:
            s.undeclare()
        token.undeclare()
        raise
    if cfg.runtime.clock == "realtime":
        try:
            _serve_realtime(cfg, comm, control, inbox, forward, names, timeout_s)
        finally:
            for s in subs:
                s.undeclare()
            token.undeclare()
        _write(out_dir, comm, inbox, control)
        return 0
    marker(0, -1)  # nothing is due at step 0 but the handshake
    # a restarted shaper joins a run under way: the world's first tick it hears is past 0.
    # It missed some plans of the step it joined in, so a step it has not seen whole is
    # closed when the world's next tick shows that every plan of it has been published
    joined: dict[str, int | None] = {"first_tick": None}
    partial = out_dir / f"shaper.{os.getpid()}.partial.json"
    written = -float("inf")  # when the running account was last written (monotonic s)
    try:
        last_heard = time.monotonic()
        while True:
            try:
                _key, msg = inbox.q.get(timeout=0.05)
                last_heard = time.monotonic()
            except queue.Empty as exc:
                if time.monotonic() - last_heard > timeout_s:
                    raise AgentTimeoutError(f"shaper: no plans for {timeout_s} s") from exc
                msg = None
            gone |= {a for a in names if a not in alive}  # dead followers send no more plans
            if isinstance(msg, wire.StepAck):
                break  # the sim ended the run
            if isinstance(msg, wire.Manifest):  # the world's tick
                tick = msg.header.step
                if joined["first_tick"] is None:
                    joined["first_tick"] = tick
                    if tick > 0:
                        log.warning("shaper: joining a run under way at step %d (restarted)",
                                    tick)
                if joined["first_tick"] > 0:
                    for t_open in [k for k in sorted(got) if k < tick]:
                        log.warning("shaper: step %d closed with the plans of %s only "
                                    "(joined during it)", t_open, ", ".join(sorted(got[t_open])))
                        got[t_open] |= set(agents)
                        complete(t_open)
                if time.monotonic() - written >= ACCOUNT_EVERY_S:  # a killed life's account
                    _write(out_dir, comm, inbox, control, partial)
                    written = time.monotonic()
                continue
            for t_open in sorted(got):
                complete(t_open)
            if msg is None:
                continue
            src, t = msg.header.sender, msg.header.step
            if src in gone and src in alive:
                gone.discard(src)  # restarted and planning again: its plans are waited for
            control.drain()
            while applied < t:  # network changes of every step up to t, once, in order
                applied += 1
                comm.at_step(applied)
                control.step = applied + 1
            data = wire.encode(msg)
            handshake = t == 0 and cfg.comm.sequential_first and src != LEADER
            for dst in names:
                if dst == src:
                    continue
                if handshake:
                    if comm.handshake(src, dst, t):
                        forward(dst, src, data)
                    continue
                for delay in comm.delays(src, dst, t):
                    at = arrival_step(t, delay, sc.dt, same_step=False)
                    inflight.setdefault(at, []).append((dst, src, data))
            if handshake:
                marker(0, names.index(src))
            got.setdefault(t, set()).add(src)
            complete(t)
    finally:
        for s in subs:
            s.undeclare()
        token.undeclare()
    _write(out_dir, comm, inbox, control)
    partial.unlink(missing_ok=True)
    return 0


def _serve_realtime(cfg: Config, comm: CommModel, control: Control, inbox: Inbox, forward,
                    names: list[str], timeout_s: float) -> None:
    """Wall-clock delivery: each copy leaves after its link's drawn delay (no markers)."""
    due = DeliveryQueue()
    applied = -1
    last_heard = time.monotonic()
    while True:
        now = time.monotonic()
        for dst, src, data in due.pop_due(now):
            forward(dst, src, data)
        nxt = due.next_due()
        wait = 0.05 if nxt is None else min(0.05, max(0.0, nxt - time.monotonic()))
        try:
            _key, msg = inbox.q.get(timeout=wait)
            last_heard = time.monotonic()
        except queue.Empty as exc:
            if time.monotonic() - last_heard > timeout_s:
                raise AgentTimeoutError(f"shaper: no plans for {timeout_s} s") from exc
            continue
        if isinstance(msg, wire.StepAck):
            return
        if isinstance(msg, wire.Manifest):  # the world's tick: nothing to relay
            continue
        src, t = msg.header.sender, msg.header.step
        control.drain()
        while applied < t:
            applied += 1
            comm.at_step(applied)
            control.step = applied + 1
        data = wire.encode(msg)
        sent_at = time.monotonic()
        for dst in names:
            if dst != src:
                for delay in comm.delays(src, dst, t):
                    due.push(sent_at + delay, (dst, src, data))


def _write(out_dir: Path, comm: CommModel, inbox: Inbox, control: Control,
           path: Path | None = None) -> None:
    """The shaper's account (shaper.json; `path`: a life's running account, replaced whole
    so that a kill never leaves half a file)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = path or out_dir / "shaper.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({
        "totals": comm.totals(), "links": comm.link_report(),
        "rejects": inbox.rejects.as_dict(), "changes": comm.applied,
        "control_refused": control.refused}))
    tmp.replace(path)


def merge_accounts(accounts: list[dict]) -> dict:
    """The shaper's lives' accounts as one: counts summed per link and reason, the longest
    delay kept and the mean delay recomputed."""
    if len(accounts) == 1:
        return accounts[0]
    out: dict = {"totals": {}, "links": {}, "rejects": {}, "changes": [], "control_refused": 0}
    for a in accounts:
        for k, v in a.get("totals", {}).items():
            out["totals"][k] = out["totals"].get(k, 0) + v
        for link, st in a.get("links", {}).items():
            m = out["links"].setdefault(link, {})
            for k, v in st.items():
                if not isinstance(v, int | float) or k == "delay_mean_s":
                    continue
                m[k] = max(m.get(k, v), v) if k.endswith("_max_s") else m.get(k, 0) + v
        for k, v in a.get("rejects", {}).items():
            out["rejects"][k] = out["rejects"].get(k, 0) + v
        out["changes"] += list(a.get("changes", []))
        out["control_refused"] += int(a.get("control_refused", 0))
    for m in out["links"].values():
        m["delay_mean_s"] = m.get("delay_sum_s", 0.0) / m["delivered"] if m.get(
            "delivered") else 0.0
    return out
