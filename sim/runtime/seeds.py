"""A run's two random streams, spawned from its seed: the world's (disturbances, sensor noise)
and the network's (the link models' draws). The one-process runner, the sim daemon and the
shaper daemon all draw them so, which is why a lockstep run through processes gives the same
trajectories as one process."""

from __future__ import annotations

import numpy as np

__all__ = ["comm_stream", "world_stream"]


def _spawn(seed: int) -> tuple[np.random.SeedSequence, np.random.SeedSequence]:
    world, comm = np.random.SeedSequence(seed).spawn(2)
    return world, comm


def world_stream(seed: int) -> np.random.Generator:
    """The world's stream of a run."""
    return np.random.default_rng(_spawn(seed)[0])


def comm_stream(seed: int) -> np.random.Generator:
    """The network's stream of a run."""
    return np.random.default_rng(_spawn(seed)[1])
