"""What a refused message is, and which names the wire accepts.

Every check of the wire raises :class:`WireError` with a ``reason`` out of :data:`REASONS`, so
a receiver can count what it refused (:class:`agents.wire.guards.RejectCounter`) and never
crash on it. Pure.
"""

from __future__ import annotations

import re
from typing import Any

__all__ = ["NAME_RE", "REASONS", "RUN_RE", "WireError", "check_name", "check_names", "check_run"]

REASONS: tuple[str, ...] = (
    "malformed",   # not msgpack, not a map, missing/extra fields, wrong types, trailing bytes
    "oversized",   # payload longer than Limits.max_bytes (checked before unpacking)
    "version",     # header version != SCHEMA_VERSION
    "kind",        # unknown message kind, or not the expected one
    "sender",      # header sender != the agent the key implies
    "shape",       # array shape not allowed, or data length != prod(shape) * 8
    "nonfinite",   # NaN / Inf in an array or a float
    "range",       # value outside the physical limits in Limits
    "replay",      # seq <= last seen for (sender, kind)
    "stale",       # message step too old
    "future",      # message step more than one step ahead
    "duplicate",   # Ledger: a copy of a message already held (ignored)
    "conflict",    # Ledger: another content for a message already held (the first stays)
    "seq_jump",    # Ledger: seq beyond what its sender can have numbered since its last
    "step_jump",   # Ledger: step outside the run (past its last step, or ahead of the clock)
    "stamp",       # Ledger: stamp (s of run time) outside its own step
)

#: an agent or process name (a key segment, a message's sender, a mode name)
NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,31}$")
#: a run id (the second segment of every key)
RUN_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


class WireError(Exception):
    """A rejected message: ``reason`` in :data:`REASONS`, ``detail`` human readable."""

    def __init__(self, reason: str, detail: str = "") -> None:
        if reason not in REASONS:
            raise ValueError(f"unknown wire rejection reason {reason!r}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def check_name(x: Any, what: str) -> str:
    """``x`` if it is a valid name (:data:`NAME_RE`), else WireError("malformed")."""
    if not isinstance(x, str) or NAME_RE.fullmatch(x) is None:
        raise WireError("malformed", f"{what} {x!r} is not a valid name")
    return x


def check_names(x: Any, what: str, most: int) -> tuple[str, ...]:
    """A list of 1..``most`` distinct valid names; anything else is "malformed" (a list of
    names is the codec's structure, not a physical value)."""
    if not isinstance(x, list | tuple) or not 1 <= len(x) <= most:
        raise WireError("malformed", f"{what}: expected a list of 1..{most} names")
    for v in x:
        check_name(v, what)
    if len(set(x)) != len(x):
        raise WireError("malformed", f"{what}: duplicate names")
    return tuple(x)


def check_run(run: Any) -> str:
    """``run`` if it is a valid run id (:data:`RUN_RE`), else WireError("malformed")."""
    if not isinstance(run, str) or RUN_RE.fullmatch(run) is None:
        raise WireError("malformed", f"run {run!r} is not a valid run name")
    return run
