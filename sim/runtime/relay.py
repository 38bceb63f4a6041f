"""The shaper's relay: every published plan becomes one copy per receiver, delayed, lost or
duplicated as the scenario's link model decides (agents/links.py over agents/shaper.py), put
on that directed link's own key.

Lockstep: once every live agent's plan of step t is in, what is due at t+1 goes out, then the
manifest "step t+1 delivered" (the same FIFO stream) counting the copies sent to each
follower; at step 0 each follower's plan is a handshake (the sequential first iteration) sent
at once with its own manifest. A restarted shaper joins a run under way: the world's first
tick it hears is past 0, and a step it has not seen whole is closed when the world's next
tick shows that every plan of it has been published. A follower seen gone that plans again
(restarted, or its session back after its lease ran out) is waited for from the step it plans
again at. Realtime: each copy leaves after its
link's drawn delay (no manifests).
"""

from __future__ import annotations

import logging
import time

import numpy as np

from agents import wire
from agents.bus import Bus
from agents.follower import LEADER
from agents.links import CommModel, arrival_step
from agents.runtime.recovery import Kept
from agents.shaper import DeliveryQueue
from agents.wallclock import first_seq

log = logging.getLogger(__name__)

__all__ = ["Deliveries", "LockstepRelay", "ModelSteps", "RealtimeRelay"]


class Deliveries:
    """What the shaper puts: a copy on its directed link's key, and its manifests.

    A manifest counts the distinct plans delivered to each follower, not the copies: a
    receiver holds a plan once (a second copy, the link model's duplicate or anyone's, is
    ignored there), so only what it holds can be counted against it."""

    def __init__(self, bus: Bus, run: str, names: list[str], dt: float,
                 keep: bool = True) -> None:
        self.bus, self.run, self.names, self.dt = bus, run, names, dt
        self.seq = first_seq()
        self.sent = np.zeros(len(names))  # distinct plans sent to each follower so far
        self.copies = 0  # every copy put, duplicates included
        self.batch: list[tuple[str, bytes]] = []  # the step's puts, to send again
        self.batch_step = 0  # the step of the manifest that will count them
        self.resent = 0
        # lockstep: the last batches, served to a follower that asks for what it lacks,
        # each under the step of its manifest (the realtime clock counts nothing)
        self.kept: Kept | None = Kept() if keep else None
        self._delivered: set[tuple[str, str, int]] = set()  # (dst, src, step)
        bus.prepare([wire.key_link(run, d, s) for s in [LEADER, *names] for d in names
                     if d != s] + [wire.key_manifest(run, wire.SHAPER)])

    def new_batch(self, step: int) -> None:
        """What is put from now on is for ``step`` (what :meth:`again` puts)."""
        self.batch, self.batch_step = [], step

    def _put(self, key: str, data: bytes, step: int) -> None:
        self.bus.put(key, data)
        self.batch.append((key, data))
        if self.kept is not None:
            self.kept.add(step, key, data)

    def again(self) -> int:
        """Put the step's copies and manifests once more, byte for byte (a follower that lost
        one takes it, the others ignore the copy); how many."""
        for key, data in self.batch:
            self.bus.put(key, data)
        self.resent += len(self.batch)
        return len(self.batch)

    def copy(self, dst: str, src: str, step: int, data: bytes) -> None:
        self._put(wire.key_link(self.run, dst, src), data, self.batch_step)
        self.copies += 1
        if (dst, src, step) not in self._delivered:
            self._delivered.add((dst, src, step))
            self.sent[self.names.index(dst)] += 1

    def manifest(self, step: int, handshake: int) -> None:
        """Everything due at ``step`` is sent (``handshake`` -1), or follower ``handshake``'s
        first-iteration plan is."""
        key = wire.key_manifest(self.run, wire.SHAPER)
        data = wire.encode(wire.Manifest(wire.Header(wire.SHAPER, self.seq, step,
                                                     step * self.dt), handshake,
                                         self.sent.copy()))
        self._put(key, data, step)
        self.seq += 1


class ModelSteps:
    """The link model's changes (scheduled, and asked for on the control key) applied for
    every step up to the one a plan belongs to, once and in order, so that a run with a change
    at a given step stays reproducible."""

    def __init__(self, comm: CommModel, control) -> None:
        self.comm, self.control = comm, control
        self.applied = -1

    def to(self, t: int) -> None:
        self.control.drain()
        while self.applied < t:
            self.applied += 1
            self.comm.at_step(self.applied)
            self.control.step = self.applied + 1


class LockstepRelay:
    """Lockstep delivery to the followers ``names``; ``alive`` is the run's live set."""

    def __init__(self, comm: CommModel, steps: ModelSteps, out: Deliveries, names: list[str],
                 alive: set[str], sequential_first: bool) -> None:
        self.comm, self.steps, self.out, self.alive = comm, steps, out, alive
        self.names, self.agents = names, [LEADER, *names]
        self.sequential_first = sequential_first
        self.inflight: dict[int, list[tuple[str, str, int, bytes]]] = {}  # arrival -> copies
        self.got: dict[int, set[str]] = {}  # step -> whose plans of it are in
        self.gone: set[str] = set()  # dead followers send no more plans
        self.back_at: dict[str, int] = {}  # a follower back: the step it planned again at
        self.first_tick: int | None = None
        self.tick: int | None = None  # the world's latest tick heard
        self.done = -1  # the latest step whose deliveries went out

    def start(self) -> None:
        self.out.manifest(0, -1)  # nothing is due at step 0 but the handshake

    def note_gone(self) -> None:
        self.gone |= {a for a in self.names if a not in self.alive}

    def on_tick(self, tick: int) -> None:
        """The world's tick of ``tick``: joined mid-run, close the steps it saw in part."""
        self.tick = tick if self.tick is None else max(self.tick, tick)
        if self.first_tick is None:
            self.first_tick = tick
            if tick > 0:
                log.warning("shaper: joining a run under way at step %d (restarted)", tick)
        if self.first_tick > 0:
            for t_open in [k for k in sorted(self.got) if k < tick]:
                log.warning("shaper: step %d closed with the plans of %s only (joined during "
                            "it)", t_open, ", ".join(sorted(self.got[t_open])))
                self.got[t_open] |= set(self.agents)
                self.complete(t_open)

    def complete_open(self) -> None:
        for t_open in sorted(self.got):
            self.complete(t_open)

    def complete(self, t: int) -> None:
        """Once every live agent's plan of step t is in, deliver what is due at t+1."""
        excused = self.gone | {a for a, t0 in self.back_at.items() if t < t0}
        if t not in self.got or not self.got[t] | excused >= set(self.agents):
            return
        self.out.new_batch(t + 1)
        for at in sorted(k for k in self.inflight if k <= t + 1):
            for dst, s, step, d in self.inflight.pop(at):
                if dst in self.alive:  # a restarted follower is delivered to again at once
                    self.out.copy(dst, s, step, d)
        self.out.manifest(t + 1, -1)
        del self.got[t]
        self.done = max(self.done, t)

    def awaited(self) -> dict[str, int]:
        """Whose plan of which step the relay waits for (the oldest each lacks): of the steps
        it holds in part, and every live agent's of the world's latest tick not yet closed."""
        steps = set(self.got)
        if self.tick is not None and self.tick > self.done:
            steps.add(self.tick)
        out: dict[str, int] = {}
        for t in sorted(steps):
            for a in self.agents:
                if (a not in self.got.get(t, set()) and a not in self.gone and a in self.alive
                        and t >= self.back_at.get(a, t)):
                    out.setdefault(a, t)
        return out

    def on_plan(self, msg: wire.Trajectory) -> None:
        """A published plan: its copies scheduled (handshakes sent at once)."""
        src, t = msg.header.sender, msg.header.step
        if src in self.gone and src in self.alive and (self.tick is None or t >= self.tick):
            # restarted (or its session back after a gap) and planning again at the world's
            # step: its plans are waited for from this step on; the plans it sends again of
            # the steps it missed are relayed, but nobody waits for the rest of those steps
            self.gone.discard(src)
            self.back_at[src] = t
        self.steps.to(t)
        data = wire.encode(msg)
        handshake = t == 0 and self.sequential_first and src != LEADER
        for dst in self.names:
            if dst == src:
                continue
            if handshake:
                if self.comm.handshake(src, dst, t):
                    self.out.copy(dst, src, t, data)
                continue
            for delay in self.comm.delays(src, dst, t):
                at = arrival_step(t, delay, self.comm.dt, same_step=False)
                self.inflight.setdefault(at, []).append((dst, src, t, data))
        if handshake:
            self.out.manifest(0, self.names.index(src))
        self.got.setdefault(t, set()).add(src)
        self.complete(t)


class RealtimeRelay:
    """Wall-clock delivery: each copy leaves after its link's drawn delay (no manifests)."""

    def __init__(self, comm: CommModel, steps: ModelSteps, out: Deliveries,
                 names: list[str]) -> None:
        self.comm, self.steps, self.out, self.names = comm, steps, out, names
        self.due = DeliveryQueue()

    def send_due(self, now: float) -> float:
        """Put every copy due by ``now``; how long until the next one (at most 0.05 s)."""
        for dst, src, step, data in self.due.pop_due(now):
            self.out.copy(dst, src, step, data)
        nxt = self.due.next_due()
        return 0.05 if nxt is None else min(0.05, max(0.0, nxt - now))

    def on_plan(self, msg: wire.Trajectory) -> None:
        src, t = msg.header.sender, msg.header.step
        self.steps.to(t)
        data = wire.encode(msg)
        sent_at = time.monotonic()
        for dst in self.names:
            if dst != src:
                for delay in self.comm.delays(src, dst, t):
                    self.due.push(sent_at + delay, (dst, src, t, data))
