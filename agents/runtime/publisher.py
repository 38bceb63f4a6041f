"""How an agent puts its messages: numbered from its first seq, stamped with the step they
belong to, the last two of each key kept to send again to a restarted peer, and the last
steps' messages kept for whoever asks for one it lacks (agents/runtime/recovery.py)."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

from agents import wire
from agents.bus import Bus
from agents.runtime.recovery import Kept
from agents.wallclock import first_seq

__all__ = ["Publisher", "figure"]


class Publisher:
    """Puts ``make(header)`` on a key with this agent's next seq and the step set by
    :meth:`at`."""

    def __init__(self, bus: Bus, name: str) -> None:
        self.bus, self.name, self.seq = bus, name, first_seq()
        self.last: dict[str, deque[bytes]] = {}  # key -> the last payloads put on it
        self.kept = Kept()  # the last steps' messages, served when asked
        self._step, self._stamp = 0, 0.0

    def at(self, step: int, stamp: float) -> Publisher:
        """Set the header's step and stamp (s, run time) of what is put next."""
        self._step, self._stamp = step, stamp
        return self

    def put(self, key: str, make: Callable[[wire.Header], wire.Message]) -> None:
        msg = make(wire.Header(self.name, self.seq, self._step, float(self._stamp)))
        self.seq += 1
        data = wire.encode(msg)
        self.last.setdefault(key, deque(maxlen=2)).append(data)
        self.kept.add(self._step, key, data)
        self.bus.put(key, data)

    def again(self, key: str) -> int:
        """Put the last two payloads of `key` once more, in order (a restarted shaper missed
        them; two, because the leader, which waits for no copies, may be a step ahead)."""
        sent = list(self.last.get(key, ()))
        for data in sent:
            self.bus.put(key, data)
        return len(sent)


def figure(v: float) -> float:
    """A Status figure: finite and within its range, -1 for "none" (NaN)."""
    return float(min(v, 1e6)) if math.isfinite(v) and v >= 0 else -1.0
