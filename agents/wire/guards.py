"""Receiver-side guards: the ledger of a run's lockstep data (what each message is, held once),
the replay filter on sequence numbers the bridge keeps, the age check on steps, and the counter
of refused messages by reason. Pure (no clocks: ages are judged by step).

Why a ledger and not the highest seq seen: a single forged copy of a genuine message with a
raised seq once made a receiver refuse every later genuine one as a replay, and stalled the
fleet. The ledger orders nothing by seq. It keeps each message by what it is (its key, its
step and, where a step has several, which one), ignores a second copy, never lets a second
content replace the first, and refuses only what no genuine sender of the run can put: a step
past the run's last (or ahead of the receiver's clock), a stamp outside its step, a seq beyond
what its sender can have numbered since its last. A refused message moves nothing, so a forger
can at most inject one plausible message of its own; it cannot make the genuine stream be
refused.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import Counter
from dataclasses import dataclass, fields

import numpy as np

from agents.wire.codec import KIND_TAGS
from agents.wire.errors import REASONS, WireError
from agents.wire.messages import Manifest, Measurement, Message, Setpoint, Status, Telemetry

__all__ = ["STAMP_EPS_S", "Ledger", "RejectCounter", "SeqGuard", "Window", "check_age",
           "identity", "puts_per_step"]

# the bridge's telemetry carries its vehicle's clock and is keyed by vehicle time (the gate);
# setpoints are the bridge's to order, a status is for live views: none is lockstep data
UNLEDGERED = (Telemetry, Setpoint, Status)
STAMP_EPS_S = 1e-6  # stamps are step * dt computed on another host: float rounding only


def puts_per_step(followers: int, dt: float, meas_rate_hz: float, warmup_s: float,
                  max_samples: int) -> int:
    """The most messages one process of a run puts in one step: the world's measurement
    messages (every follower observes, and step 0 carries the warm-up, split past
    ``max_samples``), a true state per agent, the clock, the tick and the end; an agent's
    four kinds, sent again once after a restart; the shaper's handshake manifests."""
    samples = math.ceil(meas_rate_hz * (dt + warmup_s)) * (followers + 1)
    chunks = math.ceil(samples / max_samples) + 1
    world = followers * chunks + (followers + 1) + 3
    return max(world, 2 * 4 + 4, followers + 1)


@dataclass(frozen=True)
class Window:
    """Where a genuine message of one run lies, from the run itself (never tuned).

    ``max_steps``: no genuine message carries a later step; ``puts_per_step``: a sender's seq
    moves by at most this much a step (:func:`puts_per_step`); ``dt``, ``warmup_s``: a stamp
    is run time within its own step (a measurement's first step reaches back over the
    warm-up); ``hold_steps``: how long behind the receiver's step a message is held (None:
    the whole run, as lockstep counts need; the realtime clock counts nothing and holds the
    horizon + 1, the oldest plan still of use)."""

    max_steps: int
    puts_per_step: int
    dt: float | None = None
    warmup_s: float = 0.0
    hold_steps: int | None = None


def identity(key: str, msg: Message) -> tuple:
    """What a message is: its key (which names its sender and subject), its step, and for a
    step with several messages which one (a manifest's handshake, a measurement chunk's
    first sample)."""
    extra: object = None
    if isinstance(msg, Manifest):
        extra = int(msg.handshake)
    elif isinstance(msg, Measurement):
        extra = (msg.targets[0], float(msg.stamps_s[0]))
    return (key, int(msg.header.step), extra)


def _digest(msg: Message) -> bytes:
    """The content of a message, all but its seq and stamp (a copy may differ in those)."""
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((type(msg).__name__, msg.header.sender, msg.header.step,
                   msg.header.version)).encode())
    for f in fields(msg):
        if f.name == "header":
            continue
        v = getattr(msg, f.name)
        h.update(v.tobytes() if isinstance(v, np.ndarray) else repr(v).encode())
    return h.digest()


class Ledger:
    """The lockstep data a receiver holds, by identity; ``check(key, msg)`` raises WireError
    for what must not be taken, and holds what may.

    ``now`` is the receiver's own step (set by its main loop, :meth:`advance`); with
    ``ahead`` a message more than that many steps past it is refused (only a receiver that
    is the clock, or waits for its tick, knows that nothing genuine can be ahead)."""

    def __init__(self, window: Window | None = None, ahead: int | None = None) -> None:
        self.window, self.ahead = window, ahead
        self.now = 0
        # the bus's callback threads check and hold, the main loop advances, the liveliness
        # watch forgets: one at a time
        self._lock = threading.Lock()
        self._high: dict[tuple[str, str], tuple[int, int]] = {}  # (sender, kind) -> seq, step
        self._held: dict[int, dict[tuple, tuple[str, bytes]]] = {}  # step -> id -> sender, digest

    def advance(self, now: int) -> None:
        """The receiver is at step ``now``; with a hold, what is older is let go."""
        hold = self.window.hold_steps if self.window is not None else None
        with self._lock:
            self.now = max(self.now, now)
            if hold is not None:
                for s in [s for s in self._held if s < self.now - hold]:
                    del self._held[s]

    def _check_step_stamp(self, msg: Message) -> None:
        h, w = msg.header, self.window
        if w is not None and h.step > w.max_steps:
            raise WireError("step_jump", f"step {h.step} past the run's last {w.max_steps}")
        if self.ahead is not None and h.step > self.now + self.ahead:
            raise WireError("step_jump", f"step {h.step} ahead of step {self.now}")
        if w is not None and w.dt is not None:
            lo = (h.step - 1) * w.dt - w.warmup_s - STAMP_EPS_S
            hi = (h.step + 1) * w.dt + STAMP_EPS_S
            if not lo <= h.stamp <= hi:
                raise WireError("stamp", f"stamp {h.stamp} s outside step {h.step}")

    def _check_seq(self, msg: Message) -> None:
        h = msg.header
        who = (h.sender, KIND_TAGS[type(msg)])
        high = self._high.get(who)
        if high is None:
            # the first of its kind from a sender already heard: a process numbers all its
            # puts from one counter, so its other kinds bound this one's seq too (else a
            # moved copy that comes first would be held, and the genuine refused after it)
            heard = [v for (sender, _kind), v in self._high.items() if sender == h.sender]
            high = max(heard) if heard else None
        if high is not None and self.window is not None:
            fence = high[0] + self.window.puts_per_step * (max(h.step - high[1], 0) + 2)
            if h.seq > fence:
                raise WireError("seq_jump", f"{who}: seq {h.seq} beyond {fence} (last "
                                f"{high[0]} at step {high[1]})")

    def screen(self, msg: Message) -> None:
        """Raise WireError (step_jump, stamp, seq_jump) for a header no genuine sender of the
        run can put; holds nothing (the receiver's own checks come between)."""
        if not isinstance(msg, UNLEDGERED):
            with self._lock:
                self._check_step_stamp(msg)
                self._check_seq(msg)

    def hold(self, key: str, msg: Message) -> None:
        """Raise WireError (duplicate, conflict) for a message already held; else hold it."""
        if isinstance(msg, UNLEDGERED):
            return
        ident = identity(key, msg)
        step, digest = ident[1], _digest(msg)
        who = (msg.header.sender, KIND_TAGS[type(msg)])
        with self._lock:
            held = self._held.get(step, {}).get(ident)
            if held is not None:
                raise WireError("duplicate" if held[1] == digest else "conflict",
                                f"{key} step {step} already held")
            self._held.setdefault(step, {})[ident] = (msg.header.sender, digest)
            high = self._high.get(who)
            if high is None or msg.header.seq > high[0]:
                self._high[who] = (msg.header.seq, step)

    def check(self, key: str, msg: Message) -> None:
        """:meth:`screen`, then :meth:`hold`."""
        self.screen(msg)
        self.hold(key, msg)

    def forget(self, sender: str) -> None:
        """Drop what is known of ``sender`` (restarted: a new life numbers anew and sends
        its step again)."""
        with self._lock:
            for who in [w for w in self._high if w[0] == sender]:
                del self._high[who]
            for held in self._held.values():
                for ident in [i for i, (s, _) in held.items() if s == sender]:
                    del held[ident]

    def forget_section(self, section: str) -> None:
        """Drop the messages held from keys of ``section`` (a restarted shaper delivers the
        plans it relays again, and counts them anew)."""
        mark = f"/{section}/"
        with self._lock:
            for held in self._held.values():
                for ident in [i for i in held if mark in i[0]]:
                    del held[ident]

    def held(self) -> int:
        with self._lock:
            return sum(len(h) for h in self._held.values())


class SeqGuard:
    """Receiver-side replay filter: remembers the highest seq per (sender, kind tag)."""

    def __init__(self) -> None:
        self._last: dict[tuple[str, str], int] = {}

    def check(self, msg: Message) -> None:
        """Raise WireError("replay") if seq <= the last accepted one; otherwise record it."""
        key = (msg.header.sender, KIND_TAGS[type(msg)])
        last = self._last.get(key)
        if last is not None and msg.header.seq <= last:
            raise WireError("replay", f"{key}: seq {msg.header.seq} <= last seen {last}")
        self._last[key] = msg.header.seq

    def last(self, sender: str, kind: str) -> int | None:
        return self._last.get((sender, kind))

    def forget(self, sender: str) -> None:
        """Drop what is known of ``sender`` (it was restarted: a new life numbers anew)."""
        for key in [k for k in self._last if k[0] == sender]:
            del self._last[key]


def check_age(msg: Message, now_step: int, max_age_steps: int) -> None:
    """Raise WireError("stale") if now_step - step > max_age_steps, ("future") if the message
    step is more than one step ahead of now_step."""
    step = msg.header.step
    if step > now_step + 1:
        raise WireError("future", f"step {step} ahead of now {now_step}")
    if now_step - step > max_age_steps:
        raise WireError("stale", f"step {step} older than {max_age_steps} at now {now_step}")


class RejectCounter:
    """Counts rejections by reason: ``record(err)`` to add, ``count(reason)`` to read."""

    def __init__(self) -> None:
        self._counts: Counter[str] = Counter()

    def record(self, err: WireError | str) -> None:
        reason = err.reason if isinstance(err, WireError) else err
        if reason not in REASONS:
            raise ValueError(f"unknown reason {reason!r}")
        self._counts[reason] += 1

    def count(self, reason: str) -> int:
        return self._counts[reason]

    @property
    def total(self) -> int:
        return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """{reason: count} for every reason in REASONS (zeros included)."""
        return {r: self._counts[r] for r in REASONS}

    def as_array(self) -> list[int]:
        """The counts in the order of REASONS (how records store them)."""
        return [self._counts[r] for r in REASONS]
