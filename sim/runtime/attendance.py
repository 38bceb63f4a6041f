"""Whom the sim waits for at a step, and what flies for those it does not wait for.

A follower whose liveliness token is gone is not waited for; one that is back and keeps up
(it sent an input of the last step: it has rejoined and planned) is waited for again. On the
realtime clock an input of the last step proves a process runs, whatever its token says (a
token can flap as a session reconnects), and nobody is waited for past the deadline.

What flies for a missing follower, late or gone: its vehicle flies its last plan out (it
holds the whole plan; agents/fallback.py `flyout_input` tracks the plan's states, rolled out
from where the vehicle was when the plan was made), then brakes to a hover: the plan its
neighbours avoid is the path it keeps to. Never a plan from before a brake: a vehicle that
braked is off that plan (a follower back from a long freeze and late with its first input
brakes on). Pure bookkeeping: the liveliness set, the times and the states are passed in.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from agents import wire
from agents.config import FollowerCfg
from agents.fallback import brake_input, flyout_input, rollout
from agents.follower import LEADER
from agents.models import QuadParams

log = logging.getLogger(__name__)

__all__ = ["Attendance"]


class Attendance:
    """The sim's account of the agents' inputs: who is gone, what each last planned."""

    def __init__(self, names: list[str], realtime: bool, dt: float) -> None:
        self.names, self.dt = names, dt
        self.agents = [LEADER, *names]
        self.realtime = realtime
        self.gone_now: set[str] = set()
        self.dead: dict[str, int] = {}  # process -> step it was first seen gone
        self.gone_step: dict[str, int] = {}  # follower -> step it was last seen gone
        self.events: list[str] = []  # "<agent>:gone:<step>" / "<agent>:back:<step>"
        self.last_plan: dict[str, tuple[int, np.ndarray]] = {}  # agent -> (step, u_plan)
        self.late = dict.fromkeys(self.agents, 0)  # inputs that came after their deadline
        self.braked: dict[str, int] = {}  # follower -> the last step its vehicle braked
        self._flown: dict[str, tuple[int, np.ndarray]] = {}  # follower -> (step, plan states)

    def _planned_at(self, name: str) -> int:
        return self.last_plan.get(name, (-1, None))[0]

    def heard_up_to(self, name: str) -> int:
        """The step of ``name``'s newest input heard (-1: none yet)."""
        return self._planned_at(name)

    def update(self, t: int, alive: set[str], inputs: dict) -> None:
        """Who is gone or back while step t's inputs are collected."""
        for n in self.names:
            running = self.realtime and self._planned_at(n) >= t - 1
            if n not in alive and n not in self.gone_now and n not in inputs and not running:
                self.gone_now.add(n)
                self.dead.setdefault(n, t)
                self.gone_step[n] = t
                self.events.append(f"{n}:gone:{t}")
                log.warning("sim: %s is gone at step %d; its vehicle flies its last plan out", n, t)
            elif n in self.gone_now and (
                    (self.realtime and (n in alive or running))
                    or (n in alive and self._planned_at(n) >= max(t - 1, 0)
                        and self.gone_step[n] < t)):
                self.gone_now.discard(n)
                self.events.append(f"{n}:back:{t}")
                log.warning("sim: %s is back at step %d", n, t)

    def bridge_check(self, t: int, alive: set[str]) -> None:
        """The bridge's token lost: the vehicles' failsafes act (noted once)."""
        if wire.BRIDGE not in alive and wire.BRIDGE not in self.dead:
            self.dead[wire.BRIDGE] = t
            self.events.append(f"{wire.BRIDGE}:gone:{t}")
            log.warning("sim: the bridge is gone at step %d; the vehicles' failsafes act", t)

    def complete(self, inputs: dict) -> bool:
        """Every agent waited for has sent its input."""
        return set(self.agents) - self.gone_now <= set(inputs)

    def missing(self, inputs: dict) -> list[str]:
        return sorted(set(self.agents) - set(inputs) - self.gone_now)

    def heard(self, msg: wire.Input, t: int) -> bool:
        """An input came: keep its plan (the newest); True when it is step t's."""
        who, step = msg.header.sender, msg.header.step
        if step >= self._planned_at(who):
            self.last_plan[who] = (step, msg.u_plan)
        if step < t:
            self.late[who] += 1
        return step == t

    def stand_in(self, name: str, t: int, x: np.ndarray | None, qp: QuadParams,
                 fc: FollowerCfg, x_at: Callable[[int], np.ndarray] | None = None
                 ) -> np.ndarray:
        """A missing agent's input: the leader's last plan shifted to t, else thrusters off;
        a follower's (at state ``x``; ``x_at(s)``: its vehicle's state at step s) last plan
        flown out, else the brake."""
        s_u = self.last_plan.get(name)
        usable = s_u is not None and s_u[0] >= self.braked.get(name, -1)
        if name == LEADER:
            ok = usable and 0 <= t - s_u[0] < len(s_u[1])
            return s_u[1][t - s_u[0]] if ok else np.zeros(2)
        if not usable or x_at is None or not 0 <= t - s_u[0] < len(s_u[1]):
            self.braked[name] = t
            return brake_input(x, qp, fc)
        step, u_plan = s_u
        if self._flown.get(name, (None,))[0] != step:
            self._flown[name] = (step, rollout(x_at(step), u_plan, self.dt, qp))
        return flyout_input(x, self._flown[name][1], u_plan, t - step, qp, fc)

    def follower_input(self, i: int, t: int, inputs: dict, x: np.ndarray, qp: QuadParams,
                       fc: FollowerCfg, x_at: Callable[[int], np.ndarray]) -> np.ndarray:
        """What follower i's vehicle flies over step t (state ``x``; ``x_at(s)`` its state
        at step s)."""
        n = self.names[i]
        if n in inputs:
            return inputs[n].u
        return self.stand_in(n, t, x, qp, fc, x_at)

    # ------------------------------------------------------------------ checkpoint

    def state(self) -> dict:
        return {"dead": self.dead, "gone_step": self.gone_step, "gone_now": self.gone_now,
                "events": self.events, "last_plan": self.last_plan, "late": self.late,
                "braked": self.braked}

    def restore(self, state: dict) -> None:
        self.dead, self.gone_step, self.gone_now = (state["dead"], state["gone_step"],
                                                    state["gone_now"])
        self.events[:] = state["events"]
        self.last_plan.update(state["last_plan"])
        self.late.update(state["late"])
        self.braked.update(state.get("braked", {}))
