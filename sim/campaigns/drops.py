"""A test hook: messages of a run not put, each once, so that a test can check a lost message
is recovered. ``RDV_TEST_DROP="truth/f2@5,input/f4@7"`` makes every daemon of the run (the
launcher's children inherit it) leave out the first message it would put on a key of that
section and subject (``*``: any) whose header step is the one given (``*``: any, as the
world's end ``ack/sim@*``, whose step is the run's length); unset, nothing changes."""

from __future__ import annotations

import logging
import os
from typing import Any

import msgpack

log = logging.getLogger(__name__)

__all__ = ["DROP_ENV", "DropOnce", "dropping", "parse_drops"]

DROP_ENV = "RDV_TEST_DROP"


def parse_drops(spec: str) -> list[tuple[str, str, int]]:
    """"section/subject@step,..." as (section, subject, step) triples, step -1 for "*"
    (pure)."""
    out = []
    for item in filter(None, (x.strip() for x in spec.split(","))):
        where, _, step = item.partition("@")
        section, _, subject = where.partition("/")
        out.append((section, subject or "*", -1 if step.strip() == "*" else int(step)))
    return out


def _matches(key: str, payload: bytes, drop: tuple[str, str, int]) -> bool:
    section, subject, step = drop
    parts = key.split("/")
    if len(parts) < 3 or parts[2] != section:
        return False
    if subject != "*" and (len(parts) < 4 or parts[3] != subject):
        return False
    try:
        return step < 0 or int(msgpack.unpackb(payload, raw=False)["h"][3]) == step
    except (ValueError, KeyError, TypeError, IndexError, msgpack.UnpackException):
        return False


class DropOnce:
    """A bus that leaves out each of ``drops`` once; everything else is the wrapped bus's."""

    def __init__(self, bus: Any, drops: list[tuple[str, str, int]]) -> None:
        self._bus, self.pending, self.dropped = bus, list(drops), []

    def put(self, key: str, payload: bytes) -> None:
        for d in self.pending:
            if _matches(key, payload, d):
                self.pending.remove(d)
                self.dropped.append(key)
                log.warning("test hook %s: %s of step %d not put", DROP_ENV, key, d[2])
                return
        self._bus.put(key, payload)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)


def dropping(bus: Any) -> Any:
    """``bus``, or a DropOnce over it when ``RDV_TEST_DROP`` is set."""
    spec = os.environ.get(DROP_ENV, "")
    return DropOnce(bus, parse_drops(spec)) if spec else bus
