"""Lockstep that recovers by asking: every publisher keeps the messages of its last steps and
serves them on its own key (``rdv/<run>/kept/<process>``), and a process whose step lacks an
expected message asks that publisher for it instead of waiting for a timed resend.

What an answer holds goes through the asker's inbox like any sample, so the ledger takes what
it lacked and ignores the rest: a recovered message is the lost one, byte for byte, and the
run stays the clean one. Each side counts: the publisher what it answered, the asker the
requests it made and the messages it recovered, by key family.
"""

from __future__ import annotations

import logging
import threading
from collections import Counter
from collections.abc import Callable
from typing import Any

from agents import wire
from agents.bus import Bus, key_matches

log = logging.getLogger(__name__)

__all__ = ["ASK_AFTER_S", "ASK_TIMEOUT_S", "KEEP_STEPS", "Asker", "Kept", "add_recovery",
           "ask_after"]

ASK_AFTER_S = 1.0  # a step's message this late is asked for (a fraction of short deadlines)
ASK_TIMEOUT_S = 0.5  # how long one request waits for its answers (a frozen publisher's)
KEEP_STEPS = 4  # the steps a publisher keeps: those a receiver may still wait on


def ask_after(timeout_s: float) -> float:
    """How late a lockstep step's message is before it is asked for: a second, or a sixth of
    the step timeout, so that a few asks fit in before the timed resends and the deadline."""
    return min(ASK_AFTER_S, timeout_s / 6)


def _matches(expr: str, key: str) -> bool:
    try:
        return key_matches(expr, key)
    except ValueError:
        return False


class Kept:
    """A publisher's messages of its last ``steps`` steps, each under the step a receiver
    waits on it for (its header's; the shaper's copies, the step of the manifest counting
    them). Added to by the main loop, read by the queryable on the bus's thread."""

    def __init__(self, steps: int = KEEP_STEPS) -> None:
        self.steps = steps
        self.answered = 0  # messages put in answers
        self._by_step: dict[int, list[tuple[str, bytes]]] = {}
        self._lock = threading.Lock()

    def add(self, step: int, key: str, data: bytes) -> None:
        with self._lock:
            self._by_step.setdefault(step, []).append((key, data))
            while len(self._by_step) > self.steps:
                del self._by_step[min(self._by_step)]

    def answer(self, _key: str, payload: bytes | None) -> bytes:
        """The kept messages a request asks for (none for a request that is not one)."""
        try:
            since, exprs = wire.decode_ask(payload)
        except wire.WireError as exc:
            log.debug("refused a request for kept messages: %s", exc)
            return wire.encode_answer([])
        with self._lock:
            pairs = [(k, d) for s in sorted(self._by_step) if s >= since
                     for k, d in self._by_step[s] if any(_matches(e, k) for e in exprs)]
            self.answered += len(pairs)
        return wire.encode_answer(pairs)

    def serve(self, bus: Bus, run: str, name: str) -> Any:
        """Answer requests on ``name``'s kept key; the handle."""
        return bus.declare_queryable(wire.key_kept(run, name), self.answer)


class Asker:
    """Asks a publisher for the messages a step lacks and hands each one of the keys asked
    for to ``take(key, payload) -> bool`` (the inbox: True when it was lacking)."""

    def __init__(self, bus: Bus, run: str, take: Callable[[str, bytes], bool]) -> None:
        self.bus, self.run, self.take = bus, run, take
        self.asked = 0
        self.recovered: Counter[str] = Counter()  # key family -> messages recovered
        self.bad_answers = 0

    def ask(self, process: str, since: int, keys: list[str]) -> int:
        """Ask ``process`` for its kept messages on ``keys`` of the steps from ``since``; how
        many were recovered."""
        self.asked += 1
        try:
            answers = self.bus.get(wire.key_kept(self.run, process),
                                   wire.encode_ask(max(since, 0), keys), ASK_TIMEOUT_S)
        except Exception as exc:  # a closing session or a broken link: nothing recovered
            log.debug("asking %s failed: %s", process, exc)
            return 0
        n = 0
        for a in answers:
            try:
                pairs = wire.decode_answer(a)
            except wire.WireError:
                self.bad_answers += 1
                continue
            for key, data in pairs:
                if any(_matches(e, key) for e in keys) and self.take(key, data):
                    self.recovered[key.split("/")[2]] += 1
                    n += 1
        if n:
            log.info("asked %s for %s from step %d: %d recovered", process, ", ".join(keys),
                     since, n)
        return n

    def counts(self) -> dict[str, Any]:
        """What was asked and recovered (the record's ``recovery``)."""
        return {"asked": self.asked, "recovered": dict(sorted(self.recovered.items())),
                "bad_answers": self.bad_answers}


def add_recovery(a: dict, b: dict) -> dict:
    """Two lives' recovery counts as one (a restarted process counts anew)."""
    out: dict[str, Any] = {}
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k, {} if k == "recovered" else 0), b.get(k, {} if k == "recovered" else 0)
        out[k] = ({f: x.get(f, 0) + y.get(f, 0) for f in sorted(set(x) | set(y))}
                  if isinstance(x, dict) or isinstance(y, dict) else int(x) + int(y))
    return out
