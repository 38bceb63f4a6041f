"""Network model of the shaper daemon: per directed link, the fate of one message. Pure, seeded.

Generalises `agents.links.CommModel` (the one-process runner's schedule) for the shaper process
that sits in front of the agents. For every message offered on a directed link ``src -> dst``
the `Shaper` decides whether it is lost (blackout, Bernoulli, Gilbert–Elliott) and, if not,
after which delay(s) it is delivered (delay + jitter, netem-style reordering, duplication).

No I/O, clocks or threads here: the daemon passes the step and the time, and owns the sockets.

Reproducibility: every directed link has its own random stream, derived from one base seed
and a stable hash (CRC-32) of the link name, and every offer draws the same fixed number of
uniforms whatever the outcome. So one link's traffic never shifts another link's draws, and a
run is reproducible regardless of how messages on different links interleave.
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.fields import Checked, ConfigError, build, check_keys, setting

__all__ = [
    "JITTER_DISTS", "Blackout", "DeliveryQueue", "LinkModel", "LinkStats", "Shaper", "ShaperModel",
    "ge_from_loss_and_burst", "ge_stationary_loss", "link_name", "parse_link", "stable_hash",
]

JITTER_DISTS = ("uniform", "normal", "pareto")

# Uniforms drawn per offer (always all of them): Bernoulli loss, GE loss, GE transition,
# reorder, duplicate, and two per delay sample (two delay samples: first copy, duplicate).
_N_DRAWS = 9

# Pareto (type I) shape for the "pareto" jitter; standardised to mean 0 and std 1.
_PARETO_A = 3.0
_PARETO_MEAN = _PARETO_A / (_PARETO_A - 1.0)
_PARETO_STD = math.sqrt(_PARETO_A / ((_PARETO_A - 1.0) ** 2 * (_PARETO_A - 2.0)))


def ge_from_loss_and_burst(loss_rate: float, mean_burst: float) -> tuple[float, float]:
    """(p, r) of the simple 2-state Gilbert–Elliott model (1-h = 1, 1-k = 0).

    Every message in the bad state is lost and none in the good state, so the mean burst
    (run of consecutive losses) is 1/r and the stationary loss rate is p/(p+r).
    """
    if not 0.0 <= loss_rate < 1.0:
        raise ValueError(f"loss_rate: must be in [0, 1), got {loss_rate!r}")
    if not mean_burst >= 1.0:
        raise ValueError(f"mean_burst: must be >= 1, got {mean_burst!r}")
    r = 1.0 / mean_burst
    p = loss_rate * r / (1.0 - loss_rate)
    if p > 1.0:
        raise ValueError(
            f"loss_rate: {loss_rate} with mean_burst {mean_burst} needs ge_p = {p:.3f} > 1"
        )
    return p, r


def ge_stationary_loss(p: float, r: float, one_h: float = 1.0, one_k: float = 0.0) -> float:
    """Stationary loss rate of the Gilbert–Elliott chain (netem parameters)."""
    if p + r == 0.0:
        return one_k
    pi_bad = p / (p + r)
    return pi_bad * one_h + (1.0 - pi_bad) * one_k


# --------------------------------------------------------------------------- link model


@dataclass(frozen=True)
class LinkModel(Checked):
    """Impairments of one directed link. Probabilities in [0, 1], delays in ms, >= 0.

    Gilbert–Elliott (active when ``ge_p > 0``) uses netem's ``loss gemodel p r 1-h 1-k``:
    ``ge_p`` good->bad, ``ge_r`` bad->good, ``ge_1h`` loss probability in the bad state,
    ``ge_1k`` loss probability in the good state. It combines with ``loss`` (either loses).
    """

    loss: float = setting(0.0, lo=0, hi=1, doc="Bernoulli loss probability")
    ge_p: float = setting(0.0, lo=0, hi=1, doc="Gilbert-Elliott good -> bad probability")
    ge_r: float = setting(0.0, lo=0, hi=1, doc="Gilbert-Elliott bad -> good probability")
    ge_1h: float = setting(1.0, lo=0, hi=1, doc="loss probability in the bad state")
    ge_1k: float = setting(0.0, lo=0, hi=1, doc="loss probability in the good state")
    delay_ms: float = setting(0.0, lo=0, doc="mean delay, ms")
    jitter_ms: float = setting(0.0, lo=0, doc="delay jitter, ms")
    jitter_dist: str = setting("uniform", choices=JITTER_DISTS, doc="jitter distribution")
    reorder: float = setting(0.0, lo=0, hi=1, doc="probability a copy skips the delay")
    duplicate: float = setting(0.0, lo=0, hi=1, doc="probability of a second copy")

    @property
    def ge_active(self) -> bool:
        return self.ge_p > 0.0

    @classmethod
    def fields(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LinkModel:
        """Build from a plain dict (TOML table, JSON object); unknown keys are errors."""
        return build(cls, d)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def merged(self, d: Mapping[str, Any]) -> LinkModel:
        """A copy with the fields in `d` changed (validated like `from_dict`)."""
        return LinkModel.from_dict({**self.to_dict(), **d})


# --------------------------------------------------------------------------- blackouts


@dataclass(frozen=True)
class Blackout(Checked):
    """Every message on the matching links is dropped inside the window.

    Links: ``src``/``dst`` restrict the direction (None = any); ``agent`` matches every link
    to and from that agent. Window: ``from_step <= step < until_step`` and
    ``from_s <= t_s < until_s``; a None bound is open, so all None = permanent.
    """

    src: str | None = setting(None, doc="only links from this agent")
    dst: str | None = setting(None, doc="only links to this agent")
    agent: str | None = setting(None, doc="every link to and from this agent")
    from_step: int | None = setting(None, doc="first step of the window")
    until_step: int | None = setting(None, doc="the window ends before this step")
    from_s: float | None = setting(None, doc="start of the window, s")
    until_s: float | None = setting(None, doc="the window ends before this time, s")

    def check(self) -> None:
        for name in ("src", "dst", "agent"):
            if getattr(self, name) == "":
                raise ConfigError(f"{name}: must be a non-empty agent name or None, got ''")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Blackout:
        return build(cls, d, "blackout")

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}

    def matches_link(self, src: str, dst: str) -> bool:
        if self.src is not None and src != self.src:
            return False
        if self.dst is not None and dst != self.dst:
            return False
        return self.agent is None or self.agent in (src, dst)

    def active(self, step: int, t_s: float) -> bool:
        if self.from_step is not None and step < self.from_step:
            return False
        if self.until_step is not None and step >= self.until_step:
            return False
        if self.from_s is not None and t_s < self.from_s:
            return False
        return self.until_s is None or t_s < self.until_s

    def applies(self, src: str, dst: str, step: int, t_s: float) -> bool:
        return self.matches_link(src, dst) and self.active(step, t_s)


# --------------------------------------------------------------------------- network model


def link_name(src: str, dst: str) -> str:
    return f"{src}->{dst}"


def parse_link(name: str) -> tuple[str, str]:
    """``"f1->f2"`` -> ``("f1", "f2")``."""
    parts = name.split("->") if isinstance(name, str) else []
    if len(parts) != 2 or not parts[0].strip() or not parts[1].strip():
        raise ValueError(f"links: link names are 'src->dst', got {name!r}")
    return parts[0].strip(), parts[1].strip()


_MODEL_KEYS = ("default", "links", "blackouts")
_UPDATE_KEYS = (*_MODEL_KEYS, "add_blackouts")


@dataclass(frozen=True, eq=True)
class ShaperModel:
    """The whole network: a default link, per-link overrides and blackouts.

    A per-link override is a complete `LinkModel`; in `from_dict`/`updated` its table is
    layered over the default (or, in `updated`, over the link's current model). Changing the
    default later does not touch existing overrides.
    """

    default: LinkModel = field(default_factory=LinkModel)
    links: Mapping[tuple[str, str], LinkModel] = field(default_factory=dict)
    blackouts: tuple[Blackout, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "links", dict(self.links))
        object.__setattr__(self, "blackouts", tuple(self.blackouts))

    def link(self, src: str, dst: str) -> LinkModel:
        return self.links.get((src, dst), self.default)

    def blacked_out(self, src: str, dst: str, step: int, t_s: float) -> bool:
        return any(b.applies(src, dst, step, t_s) for b in self.blackouts)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ShaperModel:
        """``{"default": {...}, "links": {"f1->f2": {...}}, "blackouts": [{...}]}``."""
        check_keys("shaper model", d, _MODEL_KEYS)
        return cls().updated(d)

    def updated(self, d: Mapping[str, Any]) -> ShaperModel:
        """A new model with a JSON-style change applied.

        ``default``: fields changed on the default link; ``links``: per link, fields changed
        on its current model (a new override starts from the new default), ``null`` removes
        the override; ``blackouts``: replaces the list; ``add_blackouts``: appends to it.
        """
        check_keys("shaper model update", d, _UPDATE_KEYS)
        default = self.default.merged(d["default"]) if "default" in d else self.default
        links = dict(self.links)
        if "links" in d:
            if not isinstance(d["links"], Mapping):
                raise ValueError("links: expected a table of 'src->dst' = {...}")
            for name, sub in d["links"].items():
                key = parse_link(name)
                if sub is None:
                    links.pop(key, None)
                else:
                    links[key] = links.get(key, default).merged(sub)
        blackouts = list(self.blackouts)
        for key in ("blackouts", "add_blackouts"):
            if key not in d:
                continue
            items = d[key]
            if not isinstance(items, list | tuple):
                raise ValueError(f"{key}: expected a list of blackout tables")
            new = [b if isinstance(b, Blackout) else Blackout.from_dict(b) for b in items]
            blackouts = new if key == "blackouts" else [*blackouts, *new]
        return ShaperModel(default=default, links=links, blackouts=tuple(blackouts))

    def replace(self, **changes: Any) -> ShaperModel:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return {
            "default": self.default.to_dict(),
            "links": {link_name(s, t): m.to_dict() for (s, t), m in self.links.items()},
            "blackouts": [b.to_dict() for b in self.blackouts],
        }


# --------------------------------------------------------------------------- shaper


def stable_hash(src: str, dst: str) -> int:
    """Stable (across processes and Python versions) 32-bit hash of a directed link."""
    return zlib.crc32(link_name(src, dst).encode("utf-8"))


@dataclass
class LinkStats:
    offered: int = 0
    delivered: int = 0  # copies, so a duplicated message counts twice
    dropped_loss: int = 0
    dropped_blackout: int = 0
    duplicated: int = 0
    reordered: int = 0
    delay_sum_s: float = 0.0
    delay_max_s: float = 0.0

    def to_dict(self) -> dict[str, float | int]:
        # vars(), not dataclasses.asdict: the fields are plain numbers, and asdict's recursive
        # deep copy made the shaper's running account (every link, four times a second) cost
        # more than relaying a 24-follower fleet's plans
        d: dict[str, float | int] = dict(vars(self))
        d["delay_mean_s"] = self.delay_sum_s / self.delivered if self.delivered else 0.0
        return d


@dataclass
class _LinkState:
    rng: np.random.Generator
    ge_bad: bool = False


class Shaper:
    """Decides the fate of each offered message, per directed link.

    ``rng`` only provides the base seed (one draw at construction); each link then gets its
    own stream ``default_rng([base_seed, stable_hash(src, dst)])``.
    """

    def __init__(self, model: ShaperModel, rng: np.random.Generator) -> None:
        self.model = model
        self.base_seed = int(rng.integers(0, 2**63 - 1))
        self._links: dict[tuple[str, str], _LinkState] = {}
        self.stats: dict[tuple[str, str], LinkStats] = {}

    @classmethod
    def from_seed(cls, model: ShaperModel, seed: int) -> Shaper:
        return cls(model, np.random.default_rng(seed))

    def set_model(self, model: ShaperModel) -> None:
        """Swap the model at run time; GE states, random streams and stats are kept."""
        self.model = model

    def update(self, d: Mapping[str, Any]) -> ShaperModel:
        """Apply a JSON-style change (see `ShaperModel.updated`); returns the new model."""
        self.set_model(self.model.updated(d))
        return self.model

    def _state(self, src: str, dst: str) -> _LinkState:
        st = self._links.get((src, dst))
        if st is None:
            rng = np.random.default_rng([self.base_seed, stable_hash(src, dst)])
            st = self._links[(src, dst)] = _LinkState(rng=rng)
        return st

    def ge_bad(self, src: str, dst: str) -> bool:
        """Whether the link's Gilbert–Elliott chain is in the bad state."""
        return self._state(src, dst).ge_bad

    @staticmethod
    def _delay_s(m: LinkModel, u1: float, u2: float) -> float:
        if m.jitter_ms == 0.0:
            j = 0.0
        elif m.jitter_dist == "uniform":
            j = m.jitter_ms * (2.0 * u1 - 1.0)
        elif m.jitter_dist == "normal":  # Box–Muller
            z = math.sqrt(-2.0 * math.log(1.0 - u1)) * math.cos(2.0 * math.pi * u2)
            j = m.jitter_ms * z
        else:  # pareto: heavy right tail, standardised to mean 0 and std jitter_ms
            x = (1.0 - u1) ** (-1.0 / _PARETO_A)
            j = m.jitter_ms * (x - _PARETO_MEAN) / _PARETO_STD
        return max(0.0, m.delay_ms + j) / 1000.0

    def offer(self, src: str, dst: str, step: int, t_s: float) -> list[float]:
        """Decide one message on ``src -> dst``: delivery delays in seconds.

        ``[]`` = lost, one entry = delivered once (``[0.0]`` immediately), two = duplicated.
        The same number of draws is made whatever the outcome, and the GE chain advances
        on every offer (also during blackouts).
        """
        st = self._state(src, dst)
        stats = self.stats.setdefault((src, dst), LinkStats())
        stats.offered += 1
        m = self.model.link(src, dst)
        u = st.rng.random(_N_DRAWS)

        lost = bool(u[0] < m.loss)
        if m.ge_active:
            # netem order: the loss is decided by the state the message finds, then the
            # chain moves.
            if st.ge_bad:
                lost = lost or bool(u[1] < m.ge_1h)
                if u[2] < m.ge_r:
                    st.ge_bad = False
            else:
                lost = lost or bool(u[1] < m.ge_1k)
                if u[2] < m.ge_p:
                    st.ge_bad = True
        else:
            st.ge_bad = False

        if self.model.blacked_out(src, dst, step, t_s):
            stats.dropped_blackout += 1
            return []
        if lost:
            stats.dropped_loss += 1
            return []

        if u[3] < m.reorder:
            stats.reordered += 1
            delays = [0.0]
        else:
            delays = [self._delay_s(m, float(u[5]), float(u[6]))]
        if u[4] < m.duplicate:
            stats.duplicated += 1
            delays.append(self._delay_s(m, float(u[7]), float(u[8])))
        stats.delivered += len(delays)
        stats.delay_sum_s += sum(delays)
        stats.delay_max_s = max(stats.delay_max_s, *delays)
        return delays

    def stats_dict(self) -> dict[str, dict[str, float | int]]:
        """JSON-friendly stats, keys ``"src->dst"``."""
        return {link_name(s, t): v.to_dict() for (s, t), v in sorted(self.stats.items())}

    def totals(self) -> dict[str, int]:
        s = list(self.stats.values())
        keys = (
            "offered",
            "delivered",
            "dropped_loss",
            "dropped_blackout",
            "duplicated",
            "reordered",
        )
        return {k: sum(getattr(x, k) for x in s) for k in keys}


# --------------------------------------------------------------------------- queue


class DeliveryQueue:
    """Messages waiting for their delivery time; equal times pop in push order."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Any]] = []
        self._count = 0

    def push(self, deliver_at_s: float, item: Any) -> None:
        heapq.heappush(self._heap, (float(deliver_at_s), self._count, item))
        self._count += 1

    def pop_due(self, now_s: float) -> list[Any]:
        out = []
        while self._heap and self._heap[0][0] <= now_s:
            out.append(heapq.heappop(self._heap)[2])
        return out

    def next_due(self) -> float | None:
        return self._heap[0][0] if self._heap else None

    def __len__(self) -> int:
        return len(self._heap)
