"""What every daemon of a run shares to hear the bus: the inbox that decodes and validates each
sample on the bus thread and hands it to the main loop, the watch of the run's liveliness
tokens, and a bounded wait."""

from __future__ import annotations

import logging
import queue
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from agents import wire
from agents.bus import Bus
from agents.config import Config

log = logging.getLogger(__name__)

__all__ = ["EXIT_ABORTED", "STARTUP_S", "AgentTimeoutError", "Inbox", "run_window", "wait_for",
           "watch_alive"]

# start-up (imports, and the first build of a compiled solver, ~20 s per problem on a loaded
# machine) is allowed longer than a step: a run's first wait uses this, not the step timeout
STARTUP_S = 600.0
# a daemon's exit code when a step's data never came (the run is aborted; its record written)
EXIT_ABORTED = 4


class AgentTimeoutError(RuntimeError):
    """A step's data did not arrive in time (a missing process, or a broken network)."""


def run_window(cfg: Config) -> wire.Window:
    """Where the genuine messages of this run lie (the ledger's limits, agents/wire/guards.py):
    its steps, its senders' numbering rate, its stamps; held for the whole run in lockstep
    (what a step waits for is counted), for the horizon + 1 on the realtime clock."""
    sc, pr = cfg.scenario, cfg.predictor
    per_step = wire.puts_per_step(sc.followers, sc.dt, pr.meas_rate, pr.warmup,
                                  wire.Limits().max_samples)
    hold = sc.horizon + 1 if cfg.runtime.clock == "realtime" else None
    return wire.Window(sc.max_steps, per_step, sc.dt, pr.warmup, hold)


class Inbox:
    """Decodes and validates every sample from the bus thread; the main loop drains it.

    With the run's `dt` (and the sensors' warm-up) it also checks what only a receiver of
    this run can: a measurement is of agents of the run and its stamps lie in the step it came
    with (a stamp is the time the measurement was taken, and the EKF trusts it), and a
    manifest counts every agent. The ledger (``window``: the run's limits, ``ahead``: how far
    past the receiver's step a message may be) holds each message once, by what it is.
    """

    def __init__(self, dt: float | None = None, warmup_s: float = 0.0,
                 manifest_sizes: dict[str, int] | None = None,
                 targets: set[str] | None = None, window: wire.Window | None = None,
                 ahead: int | None = None) -> None:
        self.q: queue.Queue = queue.Queue()
        self.rejects = wire.RejectCounter()
        self.by_section: Counter[tuple[str, str]] = Counter()  # (key section, reason) -> n
        self.ledger = wire.Ledger(window, ahead)
        self.dt, self.warmup_s = dt, warmup_s
        self.manifest_sizes = manifest_sizes or {}
        self.targets = targets  # the agents a measurement may be of, a plan from (None: any)

    def _check_run(self, msg: wire.Message) -> None:
        if isinstance(msg, wire.Measurement) and self.targets is not None:
            unknown = [g for g in msg.targets if g not in self.targets]
            if unknown:
                raise wire.WireError("range", f"measurement of unknown agent {unknown[0]!r}")
        if (isinstance(msg, wire.Trajectory) and self.targets is not None
                and msg.header.sender not in self.targets):
            raise wire.WireError("sender", f"a plan from unknown agent {msg.header.sender!r}")
        if isinstance(msg, wire.Measurement) and self.dt is not None:
            t, eps = msg.header.step, 1e-6
            lo = -self.warmup_s - self.dt if t == 0 else (t - 1) * self.dt
            # every target's group: only the groups are in time order, not the message
            first, last = float(msg.stamps_s.min()), float(msg.stamps_s.max())
            if not (lo - eps <= first and last <= t * self.dt + eps):
                raise wire.WireError("range", f"measurement stamps {first}..{last} s "
                                     f"outside step {t}")
        elif isinstance(msg, wire.Manifest):
            n = self.manifest_sizes.get(msg.header.sender)
            if n is not None and msg.totals.shape != (n,):
                raise wire.WireError("shape", f"manifest of {msg.header.sender} counts "
                                     f"{msg.totals.shape[0]} agents, not {n}")

    def __call__(self, key: str, payload: bytes) -> None:
        self._take(key, payload, asked=False)

    def recover(self, key: str, payload: bytes) -> bool:
        """A message an answer to this process's request holds: taken as a sample is when it
        was lacking (True); a copy of one already held is what most answers are, so it is
        not counted as refused."""
        return self._take(key, payload, asked=True)

    def _take(self, key: str, payload: bytes, asked: bool) -> bool:
        try:
            msg = wire.decode_for_key(key, payload)
            self.ledger.screen(msg)
            self._check_run(msg)
            self.ledger.hold(key, msg)
        except wire.WireError as exc:
            if asked and exc.reason == "duplicate":
                return False
            self.rejects.record(exc)
            self.by_section[(_section(key), exc.reason)] += 1
            log.debug("dropped %s: %s", key, exc)
            return False
        self.q.put((key, msg))
        return True

    def refused(self) -> dict[str, dict[str, int]]:
        """{key section: {reason: count}} of what was refused (honest counters, per family)."""
        out: dict[str, dict[str, int]] = {}
        for (section, reason), n in sorted(self.by_section.items()):
            out.setdefault(section, {})[reason] = n
        return out

    def wake(self) -> None:
        """Hand the main loop an empty item, so that it looks at its state now."""
        self.q.put(("", None))

    def batch(self, timeout_s: float) -> list[tuple[str, Any]]:
        """The next item (waiting at most ``timeout_s``; queue.Empty if none came) and every
        one already behind it, so that a backlog is seen whole."""
        out = [self.q.get(timeout=timeout_s)]
        while True:
            try:
                out.append(self.q.get_nowait())
            except queue.Empty:
                return out


def _section(key: str) -> str:
    try:
        return wire.section_of(key)
    except wire.WireError:
        return "foreign"


def watch_alive(bus: Bus, run: str, inbox: Inbox) -> tuple[set[str], Any]:
    """The run's live processes, by their liveliness tokens (a set kept current), and the
    watch's handle. A process whose token comes back was restarted: `inbox` forgets what it
    held of it, since its new life numbers anew and sends its step again."""
    alive: set[str] = set()
    seen: set[str] = set()

    def on_alive(key: str, up: bool) -> None:
        who = wire.process_of(key)
        if up and who in seen:
            inbox.ledger.forget(who)
        (alive.add if up else alive.discard)(who)
        seen.add(who)

    return alive, bus.watch_liveliness(wire.any_alive(run), on_alive)


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str,
             poll_s: float = 0.005) -> None:
    """Poll `cond()` until true, or raise AgentTimeoutError naming `what`."""
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AgentTimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)
