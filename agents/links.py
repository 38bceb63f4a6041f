"""The network a scenario describes, as the runner and the shaper daemon apply it. Pure, seeded.

`comm` in the config is sugar over the shaper's model (`agents/shaper.py`): the paper's
schedule (the leader never heard, listed agents silent from a step on) becomes blackouts, and
`comm.loss` the default Bernoulli loss; `comm.network` gives the full link model (Gilbert-
Elliott, delay and jitter, reordering, duplication, per-link overrides, more blackouts), and
`comm.network_changes` changes it at given steps while the run goes on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.config import CommCfg
from agents.shaper import Shaper, ShaperModel

__all__ = ["CommModel", "Transmissions", "arrival_step", "network_model"]


@dataclass
class Transmissions:
    """One directed link's transmissions: each counts once, however many copies arrive
    (agents/shaper.py's LinkStats counts the copies)."""

    sent: int = 0
    delivered: int = 0
    dropped: int = 0


def network_model(cfg: CommCfg) -> ShaperModel:
    """The shaper model of a scenario: `comm.network` plus the schedule sugar."""
    net: dict[str, Any] = {k: v for k, v in cfg.network.items()}
    default = dict(net.get("default", {}))
    default.setdefault("loss", cfg.loss)
    net["default"] = default
    blackouts = list(net.get("blackouts", []))
    if not cfg.leader_heard:
        blackouts.append({"src": "leader"})
    for item in cfg.silent:
        blackouts.append({"agent": item["agent"], "from_step": item.get("from_step", 0),
                          "until_step": item.get("until_step")})
    net["blackouts"] = blackouts
    return ShaperModel.from_dict(net)


def arrival_step(step: int, delay_s: float, dt: float, same_step: bool) -> int:
    """The step at which a plan sent at `step` with `delay_s` is first usable.

    Data arriving between t and t+1 is cast as data from t (the paper), so a broadcast is
    usable at t+1 at the earliest; within the sequential first iteration, at t itself.
    """
    k = math.ceil(delay_s / dt - 1e-9)
    return step + (max(k, 0) if same_step else max(k, 1))


@dataclass
class CommModel:
    cfg: CommCfg
    rng: np.random.Generator
    dt: float = 0.2
    stats: dict[tuple[str, str], Transmissions] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.shaper = Shaper(network_model(self.cfg), self.rng)
        self._changes: dict[int, list[tuple[dict, str]]] = {}
        self.applied: list[dict[str, Any]] = []  # every change made, in order, for the record
        for c in self.cfg.network_changes:
            self._changes.setdefault(int(c["at_step"]), []).append((c["network"], "config"))

    def schedule(self, network: dict, at_step: int, source: str = "control") -> None:
        """Queue a model change for `at_step`; raises ValueError now if it is malformed."""
        self.shaper.model.updated(network)
        self._changes.setdefault(int(at_step), []).append((network, source))

    def silent(self, agent: str, step: int) -> bool:
        """Whether `agent` has lost all its links at `step` (the schedule sugar)."""
        for item in self.cfg.silent:
            if item["agent"] != agent:
                continue
            stop = item.get("until_step")
            if step >= item.get("from_step", 0) and (stop is None or step < stop):
                return True
        return False

    def up(self, src: str, dst: str, step: int) -> bool:
        """Deterministic part of the link state: no blackout applies."""
        return not self.shaper.model.blacked_out(src, dst, step, step * self.dt)

    def at_step(self, step: int) -> None:
        """Apply the network changes scheduled for `step`, in the order they came."""
        for network, source in self._changes.pop(step, []):
            try:
                self.shaper.update(network)
            except ValueError as exc:  # valid when queued, but not over the current model
                self.applied.append({"at_step": step, "source": source, "error": str(exc)})
                continue
            self.applied.append({"at_step": step, "source": source, "network": network})

    def delays(self, src: str, dst: str, step: int) -> list[float]:
        """Decide one transmission of src's plan of `step` to dst: delivery delays, s."""
        st = self.stats.setdefault((src, dst), Transmissions())
        out = self.shaper.offer(src, dst, step, step * self.dt)
        st.sent += 1
        if out:
            st.delivered += 1
        else:
            st.dropped += 1
        return out

    def handshake(self, src: str, dst: str, step: int) -> bool:
        """A reliable exchange (retransmitted until received) on a link that is up; counted."""
        st = self.stats.setdefault((src, dst), Transmissions())
        st.sent += 1
        ok = self.up(src, dst, step)
        st.delivered += ok
        st.dropped += not ok
        return ok

    def deliver(self, src: str, dst: str, step: int) -> bool:
        """Whether at least one copy of this transmission gets through."""
        return bool(self.delays(src, dst, step))

    def totals(self) -> dict[str, int]:
        s = list(self.stats.values())
        return {"sent": sum(x.sent for x in s), "delivered": sum(x.delivered for x in s),
                "dropped": sum(x.dropped for x in s)}

    def link_report(self) -> dict[str, dict]:
        """Per directed link: our counts and the shaper's detail (loss, blackout, delay...)."""
        detail = self.shaper.stats_dict()
        return {f"{s}->{d}": {**vars(v), **detail.get(f"{s}->{d}", {})}
                for (s, d), v in sorted(self.stats.items())}
