"""The one place the project reads the wall clock, so a test can give a process a skewed one.

Nothing judges staleness by it (stamps are run time, ages are steps); it seeds the numbering
of a process's messages and MAVLink signing timestamps.
"""

from __future__ import annotations

import os
import time

__all__ = ["CLOCK_OFFSET_ENV", "first_seq", "wallclock"]

CLOCK_OFFSET_ENV = "RDV_CLOCK_OFFSET_S"


def wallclock() -> float:
    """This process's wall clock, s since the epoch, plus ``$RDV_CLOCK_OFFSET_S`` (default 0)."""
    try:
        offset = float(os.environ.get(CLOCK_OFFSET_ENV, "0") or 0.0)
    except ValueError as exc:
        raise ValueError(f"{CLOCK_OFFSET_ENV} must be a number of seconds, got "
                         f"{os.environ[CLOCK_OFFSET_ENV]!r}") from exc
    return time.time() + offset


def first_seq() -> int:
    """Where a process starts numbering its messages: its wall clock in microseconds. A
    restarted process so carries on above its earlier life's seq (receivers keep their
    replay guards) with no state kept between the two; 2**53 is reached in the year 2255.
    (A clock set back between the two lives is covered by receivers forgetting a sender's
    seq when its liveliness token comes back.)"""
    return int(wallclock() * 1e6)
