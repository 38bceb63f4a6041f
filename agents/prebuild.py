"""The compiled problems a scenario's agents load, built ahead of a run.

A problem is compiled to C the first time an agent builds it (a minute for the paper's
follower problem on one core, about 20 s for the leader's) and cached (agents/codegen.py).
Built ahead, a fleet starts at once, and a first flight on outside vehicles does not wait
for the compiler. Every follower of a fleet builds the same problems (its neighbour slots,
and the full-size one when the fleet has more neighbours than slots), so one follower's and
the leader's are all there is to build.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from agents.config import Config
from agents.follower import FollowerAgent
from agents.leader import LeaderAgent
from agents.ocp import FollowerOCP, LeaderOCP
from agents.rendezvous import follower_names, landing_spots

__all__ = ["Built", "prebuild"]


@dataclass(frozen=True)
class Built:
    what: str  # "follower", "leader"
    libraries: tuple[Path | None, ...]  # one per problem; None: interpreted (codegen off,
    #                                     or no C compiler)
    seconds: float
    compiled_now: int  # how many were compiled now (the rest were in the cache)


def _timed(what: str, build: Callable[[], list[FollowerOCP] | list[LeaderOCP]]) -> Built:
    t0, wall0 = time.perf_counter(), time.time()
    libs = tuple(ocp.compiled for ocp in build())
    now = sum(lib is not None and lib.stat().st_mtime >= wall0 for lib in libs)
    return Built(what, libs, time.perf_counter() - t0, now)


def prebuild(cfg: Config) -> list[Built]:
    """Build (or find in the cache) every compiled problem of `cfg`'s agents: the followers'
    first (the longest, and the one every follower waits for)."""
    names = follower_names(cfg.scenario.followers)

    def followers() -> list[FollowerOCP]:
        agent = FollowerAgent(cfg, names[0], landing_spots(cfg)[0], names[1:])
        agent.prepare_full()
        return agent.problems

    return [_timed("follower", followers), _timed("leader", lambda: [LeaderAgent(cfg).ocp])]
