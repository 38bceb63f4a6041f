"""Receiver-side guards: the replay filter on sequence numbers, the age check on steps, and the
counter of refused messages by reason. Pure (no clocks: ages are judged by step)."""

from __future__ import annotations

from collections import Counter

from agents.wire.codec import KIND_TAGS
from agents.wire.errors import REASONS, WireError
from agents.wire.messages import Message

__all__ = ["RejectCounter", "SeqGuard", "check_age"]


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
