"""A vehicle's start phase: before its follower's first setpoint, the bridge flies the vehicle
to its start and holds it there, so that a run's clock starts with every vehicle where the
scenario begins (docs/BRIDGE.md, "The start phase").

Its setpoint is the start itself, always fresh, so the profile's start-up machine arms, takes
off and streams it as it would a follower's. The phase ends for good at the follower's first
setpoint (a follower that falls silent later is a stale one, handled as such, not sent back to
its start). "At the start" is latched the first time the vehicle's telemetry is within the
tolerance and slower than ``SETTLED_MPS`` (passing through it on the climb is not being
there): a vehicle that was there once has reached it, whatever a gust does after. Positions
are the world frame's (the bridge's frame map converts the setpoint it sends). Pure:
positions and times are passed in.
"""

from __future__ import annotations

import numpy as np

from agents import wire

__all__ = ["SETTLED_MPS", "StartPhase"]

SETTLED_MPS = 0.3  # at the start means there and about still


class StartPhase:
    """One vehicle's start: its target (world frame), whether the phase runs, and when the
    vehicle first got there."""

    def __init__(self, agent: str, target: np.ndarray, tol_m: float) -> None:
        self.agent = agent
        self.target = np.asarray(target, float).reshape(3)
        self.tol_m = float(tol_m)
        self.active = True  # until the follower's first setpoint
        self.reached_at: float | None = None
        self.error_m: float | None = None  # distance to the start at the latest sample
        self.reached_error_m: float | None = None  # ... when it was first there

    @property
    def reached(self) -> bool:
        return self.reached_at is not None

    def setpoint(self, now: float) -> wire.Setpoint | None:
        """The start as a setpoint stamped ``now`` while the phase runs, else None."""
        if not self.active:
            return None
        zero = np.zeros(3)
        return wire.Setpoint(wire.Header(self.agent, 0, 0, float(now)), self.target.copy(),
                             zero, zero, 0.0)

    def observe(self, pos: np.ndarray, vel: np.ndarray, now: float) -> bool:
        """The vehicle's position and velocity at ``now``; True once it has reached its
        start."""
        self.error_m = float(np.linalg.norm(np.asarray(pos, float) - self.target))
        slow = float(np.linalg.norm(vel)) <= SETTLED_MPS
        if self.reached_at is None and self.error_m <= self.tol_m and slow:
            self.reached_at, self.reached_error_m = now, self.error_m
        return self.reached

    def follower_began(self) -> None:
        """The follower's first setpoint came: the phase is over."""
        self.active = False
