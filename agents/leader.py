"""The leader's (boat's) controller: track its own reference; hold the last plan on failure."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agents.config import Config
from agents.fallback import shifted_plan
from agents.ocp import LeaderOCP, leader_reference

__all__ = ["LeaderAgent", "LeaderOutput"]


@dataclass
class LeaderOutput:
    mode: str
    u: np.ndarray  # (2,) [tau_X N, tau_N N m]
    plan: np.ndarray  # (N+1, 6)
    solve_ms: float
    iterations: int
    inputs: np.ndarray | None = None  # (N, 2) planned inputs from this step on (row 0 is u)


class LeaderAgent:
    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.ocp = LeaderOCP(cfg)
        self.prev: tuple[int, np.ndarray, np.ndarray] | None = None
        self.u_last: np.ndarray | None = None  # the input of the last step (its rate is costed)

    def step(self, t: int, x: np.ndarray) -> LeaderOutput:
        """One step at step index t from the measured boat state x (6,)."""
        out = self._step(t, x)
        self.u_last = np.asarray(out.u, float).copy()
        return out

    def _step(self, t: int, x: np.ndarray) -> LeaderOutput:
        ref = leader_reference(self.cfg, t * self.cfg.scenario.dt)
        # (at the first step None: the boat was cruising at its initial state)
        sol = self.ocp.solve(x, ref, self.u_last)
        if sol.ok and np.all(np.isfinite(sol.u0)):
            self.prev = (t, sol.states, sol.inputs)
            return LeaderOutput(sol.status, np.clip(sol.u0, self.ocp.ulo, self.ocp.uhi),
                                sol.states, sol.solve_s * 1e3, sol.iterations,
                                np.clip(sol.inputs, self.ocp.ulo, self.ocp.uhi))
        if self.prev is not None:
            shifted = shifted_plan(self.prev[1], self.prev[2], t - self.prev[0])
            if shifted is not None:
                st, ui = shifted
                ui = np.clip(ui, self.ocp.ulo, self.ocp.uhi)
                return LeaderOutput("fallback_shifted", ui[0], st, sol.solve_s * 1e3,
                                    sol.iterations, ui)
        # No usable plan: cut the thrusters; the boat's damping brings it to rest.
        plan = np.repeat(np.asarray(x, float)[None, :], self.cfg.scenario.horizon + 1, 0)
        return LeaderOutput("fallback_idle", np.zeros(2), plan, sol.solve_s * 1e3, sol.iterations)
