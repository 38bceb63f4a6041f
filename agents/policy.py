"""The control policy around a follower's core step, shared by the one-process runner and the
agent daemon: how its measurements are fused (each target's samples in time order, none fused
twice), the state a step starts from under the autopilot plant (the attitude is the MPC's own),
and what goes to the vehicle afterwards (the setpoint x̂*(1|t), withheld after too many
fallbacks in a row so that the autopilot's own failsafe acts; on the external plant, once
landed, the deck's own motion, so that a vehicle over a virtual deck rides it). Pure: no
I/O, no clocks.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from agents.config import Config
from agents.follower import FALLBACK_MODES, MODE_LANDED, FollowerAgent, StepOutput
from agents.layout import Q_PSI, QATT, QPOS, QVEL, Group
from agents.models import QuadParams, quad_rhs_np

log = logging.getLogger(__name__)

STAMP_TOL_S = 1e-6  # a sample stamped at the step's own time belongs to it (float sums)


__all__ = ["Decision", "FollowerPolicy", "MeasurementFeed", "setpoint_of"]

# a setpoint's fields: position m, velocity m/s, acceleration m/s^2 (ENU), yaw rad
SetpointFields = tuple[np.ndarray, np.ndarray, np.ndarray, float]


def setpoint_of(plan: np.ndarray, u_plan: np.ndarray, qp: QuadParams) -> SetpointFields:
    """x̂*(1|t) for the bridge: position, velocity, the model's acceleration there, yaw.

    (Tried on the autopilot plant: the step's mean acceleration, or the one joining x̂*(0|t)
    to x̂*(1|t), tracked the plan worse than the model's own acceleration at x̂*(1|t).)
    """
    x1 = plan[1]
    u1 = u_plan[min(1, len(u_plan) - 1)]
    acc = quad_rhs_np(x1, u1, qp)[QVEL]
    return x1[QPOS].copy(), x1[QVEL].copy(), acc, float(x1[Q_PSI])


class MeasurementFeed:
    """Fuses measurement groups into a follower's filters: each target's samples in time
    order (groups sorted by their first stamp; stable, so a group split across an observer's
    chunks stays in order), and a sample no later than one already fused is not fused again
    (a restarted sim publishes the step it resumes again; a group's stamps do not decrease)."""

    def __init__(self) -> None:
        self.fused: dict[str, float] = {}  # target -> stamp of the newest sample fused
        self.duplicates = 0
        self.held: list[Group] = []  # samples newer than the step being planned, for later
        self.deferred = 0  # samples that arrived before their step and were held back

    def feed(self, agent: FollowerAgent, groups: Iterable[Group],
             until: float = float("inf")) -> None:
        """Fuse the samples stamped no later than ``until`` (the time of the step about to be
        planned; on a wall clock a late step may find the next steps' samples already in, and
        a filter cannot predict back from them); later ones are held for the next call."""
        ready: list[Group] = []
        held, self.held = self.held, []
        for k, (target, zs, stamps) in enumerate([*held, *groups]):
            now = stamps <= until + STAMP_TOL_S
            if now.any():
                ready.append((target, zs[now], stamps[now]))
            if not now.all():
                self.held.append((target, zs[~now], stamps[~now]))
                self.deferred += int((~now).sum()) if k >= len(held) else 0
        self._fuse(agent, ready)

    def _fuse(self, agent: FollowerAgent, groups: list[Group]) -> None:
        for target, zs, stamps in sorted(groups, key=lambda g: g[2][0]):
            before = np.maximum.accumulate(np.concatenate(
                ([self.fused.get(target, -np.inf)], stamps[:-1])))
            new = stamps > before
            self.duplicates += int(new.size - new.sum())
            if not new.any():
                continue
            self.fused[target] = float(stamps[new][-1])
            agent.observe_many(target, stamps[new], zs[new])


@dataclass
class Decision:
    """What a follower does after its step: the core's output, the input it applies (zeros
    once landed: the deck carries it) and the inputs it planned, and whether a setpoint goes
    to its vehicle."""

    out: StepOutput
    u: np.ndarray  # (4,)
    u_plan: np.ndarray  # (K, 4), row 0 is u
    landed: bool
    withhold: bool  # on the fallback ladder's last rung: no setpoints
    rides: bool = False  # landed on a virtual deck: its setpoints ride the deck

    @property
    def sends_setpoint(self) -> bool:
        return (not self.landed or self.rides) and not self.withhold


class FollowerPolicy:
    """One follower's policy around its core step (``agent``). ``attitude_from_plan``: the
    autopilot plant, where the state's attitude is the MPC's own x̂*(1|t-1): the autopilot's
    inner loops fly the feed-forward their own way, so the measured angles would feed back an
    attitude the model never commanded."""

    def __init__(self, agent: FollowerAgent, cfg: Config, attitude_from_plan: bool,
                 ride_deck: bool = False) -> None:
        """``ride_deck``: the external plant, whose deck is virtual: nothing carries a landed
        vehicle, so its setpoints go on, the deck's motion at its touchdown offset."""
        self.agent = agent
        self.attitude_from_plan = attitude_from_plan
        self.ride_deck = ride_deck
        self.max_fallback_steps = cfg.solver.max_fallback_steps
        self.measurements = MeasurementFeed()
        self.att_plan: np.ndarray | None = None  # [phi, theta, psi] of x̂*(1|t-1)
        self.in_fallback = 0  # fallbacks in a row
        self.withheld = 0  # steps whose setpoint was withheld

    def fuse(self, groups: Iterable[Group], until: float = float("inf")) -> None:
        """The measurements up to ``until`` (s) into the filters (MeasurementFeed.feed)."""
        self.measurements.feed(self.agent, groups, until)

    def state(self, x: np.ndarray) -> np.ndarray:
        """The state step t starts from, given the measured (or true) one."""
        if not self.attitude_from_plan or self.att_plan is None:
            return x
        x = x.copy()
        x[QATT] = self.att_plan
        return x

    def step(self, t: int, x: np.ndarray) -> Decision:
        """The core's step at t from ``x`` (see :meth:`state`), and what follows from it."""
        out = self.agent.step(t, x)
        landed = out.mode == MODE_LANDED
        u = np.zeros(4) if out.u is None else out.u
        u_plan = out.inputs if out.inputs is not None else u[None, :]
        if self.attitude_from_plan and out.plan is not None and not landed:
            self.att_plan = np.asarray(out.plan[1, QATT], float).copy()
        # the ladder's last rung: after max_fallback_steps fallbacks in a row no more
        # setpoints, so that the autopilot's own failsafe acts (the bridge goes stale)
        self.in_fallback = self.in_fallback + 1 if out.mode in FALLBACK_MODES else 0
        limit = self.max_fallback_steps
        withhold = 0 < limit < self.in_fallback
        if withhold and self.in_fallback == limit + 1:
            log.warning("%s: step %d: %d fallbacks in a row; setpoints withheld so that the "
                        "autopilot's failsafe acts", self.agent.name, t, limit)
        self.withheld += int(withhold and not landed)
        return Decision(out, u, u_plan, landed, withhold, landed and self.ride_deck)

    def setpoint(self, d: Decision) -> SetpointFields:
        """The bridge's reference of a step that sends one: x̂*(1|t), due at t+1; once
        landed on a virtual deck, the deck's point of x̂*(1|t) (its touchdown offset on the
        platform estimate) with the deck's velocity and no acceleration (the landed plan has
        no inputs)."""
        if d.landed:
            x1 = d.out.plan[1]
            return (x1[QPOS].copy(), x1[QVEL].copy(), np.zeros(3),
                    float(self.att_plan[2]) if self.att_plan is not None else 0.0)
        return setpoint_of(d.out.plan, d.u_plan, self.agent.ocp.quad)
