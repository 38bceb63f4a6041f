"""The fuzz campaign's genuine messages lost, duplicated and delayed.

Losses are made by the daemons' own test hook (sim/campaigns/drops.py): the schedule names one
message of each kind in turn every few steps, and its publisher leaves it out, so the process
waiting for it must ask for it again (docs/RUNTIME.md). Delayed copies are genuine messages
the fuzzer saw, put again a while later (the receivers hold them already: ``duplicate``).
Nothing here changes what a genuine process computes, so the run must stay the clean one.
"""

from __future__ import annotations

import heapq
import threading
from pathlib import Path

import numpy as np

from sim.campaigns.drops import DROP_ENV

__all__ = ["LOST_KINDS", "Later", "loss_schedule", "losses_done"]

# every kind a process of the run waits for (and the clock, which nobody waits on)
LOST_KINDS = ("truth", "meas", "manifest/sim", "clock", "input", "traj", "link",
              "manifest/shaper")


def loss_schedule(rng: np.random.Generator, steps: int, names: list[str],
                  every: int = 5) -> list[str]:
    """One genuine message lost every ``every`` steps from step 2 on, the kinds in turn, each
    of a subject drawn at random (an agent; an observer for measurements; for the delivered
    copies the first of the step to anyone), and the world's end; as ``RDV_TEST_DROP``
    items."""
    agents = ["leader", *names]
    out = []
    for i, t in enumerate(range(2, steps - 1, every)):
        kind = LOST_KINDS[i % len(LOST_KINDS)]
        if kind == "meas":
            kind = f"meas/{rng.choice(names)}"
        elif kind == "link":  # the first copy of the step to anyone (a link may be down)
            kind = "link/*"
        elif kind in ("truth", "input", "traj"):
            kind = f"{kind}/{rng.choice(agents)}"
        out.append(f"{kind}@{t}")
    return [*out, "ack/sim@*"]


def losses_done(procs: Path) -> int:
    """How many scheduled losses the daemons did make (each logs the one it left out)."""
    return sum(p.read_text(errors="replace").count(f"test hook {DROP_ENV}:")
               for p in procs.glob("*.log"))


class Later:
    """Genuine messages put again a while after they were seen: each one seen is kept with
    probability ``p`` for a delay drawn up to ``max_delay_s``. Offered on the bus's thread,
    taken by the fuzzer's loop."""

    def __init__(self, seed: int, p: float = 0.05, max_delay_s: float = 2.0) -> None:
        self.rng = np.random.default_rng(seed)
        self.p, self.max_delay_s = p, max_delay_s
        self._due: list[tuple[float, int, str, bytes]] = []
        self._n = 0
        self._lock = threading.Lock()

    def offer(self, key: str, payload: bytes, now: float) -> None:
        with self._lock:
            if self.rng.random() < self.p and len(self._due) < 10_000:
                self._n += 1
                at = now + float(self.rng.uniform(0.05, self.max_delay_s))
                heapq.heappush(self._due, (at, self._n, key, payload))

    def due(self, now: float) -> list[tuple[str, bytes]]:
        """The copies whose time has come, oldest first."""
        out = []
        with self._lock:
            while self._due and self._due[0][0] <= now:
                _, _, key, payload = heapq.heappop(self._due)
                out.append((key, payload))
        return out
