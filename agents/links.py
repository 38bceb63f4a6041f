"""Communication model: per directed link and step, is a plan delivered? Pure and seeded.

The paper's scenario: the leader is never heard, and listed agents go silent (lose every
link in both directions) from a step on. Bernoulli loss can be added on every link.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agents.config import CommCfg


@dataclass
class LinkStats:
    sent: int = 0
    delivered: int = 0
    dropped: int = 0


@dataclass
class CommModel:
    cfg: CommCfg
    rng: np.random.Generator
    stats: dict[tuple[str, str], LinkStats] = field(default_factory=dict)

    def silent(self, agent: str, step: int) -> bool:
        """Whether `agent` has lost all its links at `step`."""
        for item in self.cfg.silent:
            if item["agent"] != agent:
                continue
            start = item.get("from_step", 0)
            stop = item.get("until_step")
            if step >= start and (stop is None or step < stop):
                return True
        return False

    def up(self, src: str, dst: str, step: int) -> bool:
        """Deterministic part of the link state (schedules, the unheard leader)."""
        if src == "leader" and not self.cfg.leader_heard:
            return False
        return not (self.silent(src, step) or self.silent(dst, step))

    def deliver(self, src: str, dst: str, step: int) -> bool:
        """Decide one transmission of src's plan computed at `step` to dst; counts it."""
        st = self.stats.setdefault((src, dst), LinkStats())
        st.sent += 1
        # Draw for every transmission, up or not, so one link's schedule never shifts the
        # random stream another link sees.
        lost = self.rng.random() < self.cfg.loss
        ok = self.up(src, dst, step) and not lost
        if ok:
            st.delivered += 1
        else:
            st.dropped += 1
        return ok

    def totals(self) -> dict[str, int]:
        s = [v for v in self.stats.values()]
        return {"sent": sum(x.sent for x in s), "delivered": sum(x.delivered for x in s),
                "dropped": sum(x.dropped for x in s)}
