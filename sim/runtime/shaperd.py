"""The shaper process (`rdv shaper`): the network as the agents experience it.

It takes every published trajectory and delivers one copy per receiver on that directed
link's own key, as the scenario's link model decides, seeded exactly as in the one-process
runner (the relay: sim/runtime/relay.py). In lockstep, once it has every agent's plan of step
t it sends what is due at t+1, then the marker "step t+1 delivered" (same FIFO stream). Its
control key changes the link model while the run goes on (:class:`Control`).
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
import time
from pathlib import Path
from typing import Any

from agents import wire
from agents.bus import Bus
from agents.config import Config
from agents.follower import LEADER
from agents.links import CommModel
from agents.rendezvous import follower_names
from agents.runtime.gate import report_after
from agents.runtime.inbox import (
    STARTUP_S,
    AgentTimeoutError,
    Inbox,
    run_window,
    wait_for,
    watch_alive,
)
from agents.runtime.recovery import Asker, add_recovery, ask_after
from sim.runtime.relay import Deliveries, LockstepRelay, ModelSteps, RealtimeRelay
from sim.runtime.seeds import comm_stream

log = logging.getLogger(__name__)

__all__ = ["ACCOUNT_EVERY_S", "Control", "ShaperDaemon", "merge_accounts", "run_shaper"]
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


class ShaperDaemon:
    """The network process of a run: its link model, its relay and its loop."""

    def __init__(self, cfg: Config, bus: Bus, run: str, out_dir: Path,
                 timeout_s: float = 60.0) -> None:
        sc = cfg.scenario
        self.cfg, self.run_id, self.out_dir, self.timeout_s = cfg, run, out_dir, timeout_s
        self.names = follower_names(sc.followers)
        self.agents = [LEADER, *self.names]
        self.comm = CommModel(cfg.comm, comm_stream(sc.seed), sc.dt)
        self.control = Control(self.comm)
        self.inbox = Inbox(targets=set(self.agents), window=run_window(cfg))
        self.subs: list[Any] = [
            bus.subscribe(wire.any_traj(run), self.inbox),
            bus.subscribe(wire.key_ack(run, wire.WORLD), self.inbox),
            bus.subscribe(wire.key_manifest(run, wire.WORLD), self.inbox),
            bus.subscribe(wire.key_shaper_config(run), self.control.on_put),
            bus.declare_queryable(wire.key_shaper_config(run), self.control)]
        self.token = bus.declare_token(wire.key_alive(run, wire.SHAPER))
        self.out = Deliveries(bus, run, self.names, sc.dt,
                              keep=cfg.runtime.clock != "realtime")
        if self.out.kept is not None:  # its last batches, to a follower that asks
            self.subs.append(self.out.kept.serve(bus, run, wire.SHAPER))
        self.asker = Asker(bus, run, self.inbox.recover)
        self.steps = ModelSteps(self.comm, self.control)
        self.alive, watch = watch_alive(bus, run, self.inbox)
        self.subs.append(watch)
        # the world ticks only once the shaper is up: a tick heard now means this is a restart
        # into a run under way, where some agents may be gone for good
        self.under_way = threading.Event()
        self.subs.append(bus.subscribe(wire.key_manifest(run, wire.WORLD), self._on_tick))

    def _on_tick(self, key: str, payload: bytes) -> None:
        try:  # only a well-formed tick of the world counts (garbage is the inbox's to count)
            if isinstance(wire.decode_for_key(key, payload), wire.Manifest):
                self.under_way.set()
        except wire.WireError:
            pass

    def run(self) -> int:
        """Relay until the sim ends the run; write the account to out_dir/shaper.json."""
        partial = self.out_dir / f"shaper.{os.getpid()}.partial.json"
        try:
            wait_for(lambda: set(self.agents) <= self.alive or self.under_way.is_set(),
                     max(self.timeout_s, STARTUP_S), "every agent to come up")
            if self.cfg.runtime.clock == "realtime":
                self._serve_realtime()
            else:
                self._serve_lockstep(partial)
        finally:  # the account on every exit path (it replaces this life's running one)
            for s in self.subs:
                s.undeclare()
            self.token.undeclare()
            self._write()
            partial.unlink(missing_ok=True)
        return 0

    def _next(self, timeout_s: float, last_heard: float) -> tuple[Any, float]:
        """The next message (None: none came in ``timeout_s``) and when the last came."""
        try:
            _key, msg = self.inbox.q.get(timeout=timeout_s)
            return msg, time.monotonic()
        except queue.Empty as exc:
            if time.monotonic() - last_heard > self.timeout_s:
                raise AgentTimeoutError(f"shaper: no plans for {self.timeout_s} s") from exc
            return None, last_heard

    def _serve_lockstep(self, partial: Path) -> None:
        relay = LockstepRelay(self.comm, self.steps, self.out, self.names, self.alive,
                              self.cfg.comm.sequential_first)
        relay.start()
        written = -float("inf")  # when the running account was last written (monotonic s)
        last_heard = again_at = asked_at = time.monotonic()
        end: tuple[int, float] | None = None  # the world's end: its last step, until when
        while True:
            if end is not None and (relay.done >= end[0] or time.monotonic() > end[1]):
                return  # the sim ended the run, and its last step's plans are in
            msg, last_heard = self._next(0.05, last_heard)
            relay.note_gone()
            now = time.monotonic()
            if msg is None and now - max(last_heard, asked_at) >= ask_after(self.timeout_s):
                asked_at = now
                self._ask(relay)
            if msg is None and now - max(last_heard, again_at) > report_after(self.timeout_s):
                again_at = now  # the step stalls: a copy or a manifest may have been lost
                log.warning("shaper: nothing heard for %.1f s; the step's copies and "
                            "manifests sent again (%d)", now - last_heard, self.out.again())
            if isinstance(msg, wire.StepAck):
                # the last step's plans may still be queued behind the end (another callback
                # thread): they are the run's, and counted, so they are waited for a while
                end = (msg.ack_step - 1, now + 2 * ask_after(self.timeout_s))
                continue
            if isinstance(msg, wire.Manifest):  # the world's tick
                relay.on_tick(msg.header.step)
                if time.monotonic() - written >= ACCOUNT_EVERY_S:  # a killed life's account
                    self._write(partial)
                    written = time.monotonic()
                continue
            relay.complete_open()
            if msg is not None:
                relay.on_plan(msg)

    def _ask(self, relay: LockstepRelay) -> None:
        """Nothing heard for a while: the plans the relay waits for, and the world's next
        tick or its end, asked for."""
        run = self.run_id
        for a, t in relay.awaited().items():
            self.asker.ask(a, t, [wire.key_traj(run, a)])
        self.asker.ask(wire.WORLD, 0 if relay.tick is None else relay.tick + 1,
                       [wire.key_manifest(run, wire.WORLD), wire.key_ack(run, wire.WORLD)])

    def _serve_realtime(self) -> None:
        relay = RealtimeRelay(self.comm, self.steps, self.out, self.names)
        last_heard = time.monotonic()
        while True:
            wait = relay.send_due(time.monotonic())
            msg, last_heard = self._next(wait, last_heard)
            if isinstance(msg, wire.Manifest):  # a tick: nothing to relay
                self.inbox.ledger.advance(msg.header.step)
            if msg is None or isinstance(msg, wire.Manifest):
                continue
            if isinstance(msg, wire.StepAck):
                return
            relay.on_plan(msg)

    def _write(self, path: Path | None = None) -> None:
        """The shaper's account (shaper.json; `path`: a life's running account, replaced
        whole so that a kill never leaves half a file)."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        path = path or self.out_dir / "shaper.json"
        tmp = path.with_suffix(".tmp")
        comm = self.comm
        tmp.write_text(json.dumps({
            "totals": comm.totals(), "links": comm.link_report(),
            "rejects": self.inbox.rejects.as_dict(), "refused": self.inbox.refused(),
            "copies_put": self.out.copies, "resent": self.out.resent, "changes": comm.applied,
            "recovery": {**self.asker.counts(), "answered": self.out.kept.answered
                         if self.out.kept is not None else 0},
            "control_refused": self.control.refused}))
        tmp.replace(path)


def run_shaper(cfg: Config, bus: Bus, run: str, out_dir: Path, timeout_s: float = 60.0) -> int:
    """Serve the network of a run until its end; write out_dir/shaper.json."""
    return ShaperDaemon(cfg, bus, run, out_dir, timeout_s).run()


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
        for fam, reasons in a.get("refused", {}).items():
            mine = out.setdefault("refused", {}).setdefault(fam, {})
            for k, v in reasons.items():
                mine[k] = mine.get(k, 0) + v
        out["copies_put"] = out.get("copies_put", 0) + int(a.get("copies_put", 0))
        out["resent"] = out.get("resent", 0) + int(a.get("resent", 0))
        out["recovery"] = add_recovery(out.get("recovery", {}), a.get("recovery", {}))
        out["changes"] += list(a.get("changes", []))
        out["control_refused"] += int(a.get("control_refused", 0))
    for m in out["links"].values():
        m["delay_mean_s"] = m.get("delay_sum_s", 0.0) / m["delivered"] if m.get(
            "delivered") else 0.0
    return out
