"""An agent's view of the run's processes, from their liveliness tokens: who is up, who was
seen go (a follower's controller gone: its vehicle is in failsafe), and who came back (a new
life: its seq numbering starts anew, and a restarted shaper or sim asks for plans and inputs
again). The callbacks run on the bus's thread; the main loop reads and takes the flags."""

from __future__ import annotations

import logging
import time
from typing import Any

from agents import wire

log = logging.getLogger(__name__)

__all__ = ["Liveness"]


class Liveness:
    """Tokens of the run's processes as one agent (``me``) sees them."""

    def __init__(self, me: str, ledger: wire.Ledger) -> None:
        self.me, self._ledger = me, ledger
        self.alive: set[str] = set()
        self.ever_alive: set[str] = set()
        self.gone_seen: list[tuple[str, float]] = []  # (process, CLOCK_MONOTONIC s) seen lost
        self.back_pending: set[str] = set()  # restarted neighbours not heard from since
        # the shaper's or the sim's token came back: counts taken across its gap can be off
        self.lives_changed = 0
        self.changed_at = 0.0  # when (CLOCK_MONOTONIC s) it last did
        self.shaper_restarted = False  # its counts start again from 0
        self.sim_restarted = False  # it resumes from its checkpoint: my last inputs again
        self.bridge_seen = False
        self.bridge_gone = False
        self._down_since: dict[str, int] = {}  # neighbour -> my step its token was seen down

    def on_alive(self, key: str, up: bool) -> None:
        """A token of the run appeared (``up``) or vanished."""
        who = wire.process_of(key)
        (self.alive.add if up else self.alive.discard)(who)
        if up and who in self.ever_alive:  # restarted: a new life numbers anew, and it is
            self._ledger.forget(who)       # not waited for before it is heard again
            self.back_pending.add(who)
            if who in (wire.SHAPER, wire.WORLD):
                self.lives_changed += 1
                self.changed_at = time.monotonic()
            if who == wire.SHAPER:
                self.shaper_restarted = True
                self._ledger.forget_section("link")  # it delivers and counts them anew
            if who == wire.WORLD:
                self.sim_restarted = True
        if up:
            self.ever_alive.add(who)
        elif who in self.ever_alive:
            self.gone_seen.append((who, time.monotonic()))
            log.warning("%s: %s is gone (its liveliness token was lost)", self.me, who)

    def on_bridge(self, up: bool) -> bool:
        """The bridge's token; True when it was just lost (someone may wait for it)."""
        if up:
            self.bridge_seen, self.bridge_gone = True, False
            return False
        if self.bridge_seen:
            self.bridge_gone = True
            return True
        return False

    def take_shaper_restart(self) -> bool:
        was, self.shaper_restarted = self.shaper_restarted, False
        return was

    def take_sim_restart(self) -> bool:
        was, self.sim_restarted = self.sim_restarted, False
        return was

    def heard_from(self, who: str) -> None:
        """A plan of ``who`` came: a restarted neighbour is waited for again."""
        self.back_pending.discard(who)

    def is_down(self, who: str) -> bool:
        return who in self.ever_alive and who not in self.alive

    def mark_gone(self, agent: Any, t: int, heard: dict[str, int]) -> None:
        """Tell ``agent`` which of its neighbours are gone at step ``t``: their token down,
        and no plan of theirs computed after it went (a token can flap while a session
        reconnects; a copy in flight from before proves nothing)."""
        for n in agent.neighbours:
            down = self.is_down(n)
            if not down:
                self._down_since.pop(n, None)
            elif n not in self._down_since:
                self._down_since[n] = t
            agent.set_gone(n, down and heard.get(n, -1) < self._down_since.get(n, t), t)
