"""What the sensors deliver during a control step: one sweep per sample instant, every
observer's noisy draw of the boat's pose and of every other follower's position, grouped per
observer and target as the measurement messages carry them."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Measurements", "Sweep"]


@dataclass(frozen=True)
class Sweep:
    """One sample instant: every observer's draw of the boat's pose and of every follower's
    position."""

    t: float
    observers: tuple[str, ...]
    boat: np.ndarray  # (n_obs, 3): [x, y, psi]
    quads: np.ndarray  # (n_obs, M, 3), by follower index; an observer's own row is not a sample


@dataclass
class Measurements:
    """Measurements taken during one control step, in time order: one array sweep per sample
    instant (a 24-follower step holds ~3000 samples, which as per-sample tuples cost the sim
    milliseconds a step to build, group and pickle)."""

    names: tuple[str, ...] = ()  # the fleet's followers, the second axis of every sweep's quads
    sweeps: list[Sweep] = field(default_factory=list)

    def extend(self, other: Measurements) -> None:
        if not other.sweeps:
            return
        if self.sweeps and other.names != self.names:
            raise ValueError("measurements of different fleets")
        self.names = other.names
        self.sweeps.extend(other.sweeps)

    def observers(self) -> list[str]:
        """Every observer, in the order of first appearance."""
        return list(dict.fromkeys(o for s in self.sweeps for o in s.observers))

    def _rows(self, obs: str) -> tuple[list[float], list[np.ndarray], list[np.ndarray]]:
        ts, boat, quads = [], [], []
        for s in self.sweeps:
            if obs in s.observers:
                i = s.observers.index(obs)
                ts.append(s.t)
                boat.append(s.boat[i])
                quads.append(s.quads[i])
        return ts, boat, quads

    def by_observer(self, leader: str) -> dict[str, list[tuple[str, np.ndarray, np.ndarray]]]:
        """Per observer, its ``(target, z (k, 3), stamps_s (k,))`` groups: the boat (named
        `leader`) first, then every other follower in fleet order, each group oldest first."""
        out = {}
        for obs in self.observers():
            ts, boat, quads = self._rows(obs)
            stamps, q = np.array(ts), np.array(quads)
            out[obs] = [(leader, np.array(boat), stamps)] + [
                (g, q[:, j], stamps) for j, g in enumerate(self.names) if g != obs]
        return out

    @property
    def leader(self) -> dict[str, list[tuple[float, np.ndarray]]]:
        """observer -> [(t, [x, y, psi])] of the boat, per sample."""
        return {o: [(t, z) for t, z, _ in zip(*self._rows(o), strict=True)]
                for o in self.observers()}

    @property
    def followers(self) -> dict[str, list[tuple[float, str, np.ndarray]]]:
        """observer -> [(t, target follower, position (3,))], per sample, in time order."""
        return {o: [(t, g, q[j]) for t, _, q in zip(*self._rows(o), strict=True)
                    for j, g in enumerate(self.names) if g != o]
                for o in self.observers()}
