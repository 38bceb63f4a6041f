"""The world of a run (the direct plant): the boat and quadrotor plants with seeded bounded
disturbances, and the position sensors (sim/world/sensors.py). The plant integrates the same
model as the OCP (numpy twin) with RK4 at `plant.substeps` per control step, so the
between-step true states exist for the metrics.
"""

from __future__ import annotations

import numpy as np

from agents import models
from agents.config import Config
from agents.layout import B_SURGE, Q_VZ, Q_Z, QVEL_XY
from agents.rendezvous import follower_names, start_positions
from sim.world.sensors import Measurements, Sweep

__all__ = ["OUProcess", "World"]


class OUProcess:
    """Bounded Ornstein-Uhlenbeck process, exact discretisation, clipped to +-bound.

    `shape` (M, 3) is M independent processes drawn in one call: the same stream as M
    processes of shape 3 advanced one after the other on the same generator."""

    def __init__(self, shape: int | tuple[int, ...], sigma: float, tau: float, bound: float,
                 rng: np.random.Generator):
        self.value = np.zeros(shape)
        self.sigma, self.tau, self.bound, self.rng = sigma, tau, bound, rng

    def advance(self, h: float) -> np.ndarray:
        a = np.exp(-h / self.tau)
        sd = self.sigma * np.sqrt(self.tau / 2.0 * (1.0 - a * a))
        self.value = np.clip(a * self.value + sd * self.rng.standard_normal(self.value.shape),
                             -self.bound, self.bound)
        return self.value


class World:
    """True states of every agent; `advance` integrates one control step."""

    def __init__(self, cfg: Config, rng: np.random.Generator):
        self.cfg = cfg
        self.rng = rng
        sc, dc = cfg.scenario, cfg.disturbance
        self.names = follower_names(sc.followers)
        self.qp, self.bp = models.QuadParams(), models.BoatParams()
        self.xl = np.zeros(models.B_NX)
        self.xl[models.B_PSI] = cfg.leader.heading
        self.xl[B_SURGE] = cfg.leader.speed
        self.x = np.zeros((sc.followers, models.Q_NX))
        self.x[:, models.QPOS] = start_positions(cfg)
        self.t = 0.0
        self.step_index = 0
        self.landed_offset: dict[int, np.ndarray] = {}
        on = dc.enabled
        self.boat_dist = OUProcess(2, dc.boat_sigma if on else 0.0, dc.boat_tau,
                                   dc.boat_bound if on else 0.0, rng)
        # (M, 3): one process per follower, drawn in follower order
        self.quad_dist = OUProcess((sc.followers, 3), dc.quad_sigma if on else 0.0,
                                   dc.quad_tau, dc.quad_bound if on else 0.0, rng)
        self.sub = cfg.plant.substeps
        per = sc.dt * cfg.predictor.meas_rate
        self.meas_every = self.sub // round(per)  # substeps between measurements

    def platform_centre(self) -> np.ndarray:
        return np.array([self.xl[0], self.xl[1], 0.0])

    def land(self, i: int) -> None:
        """Follower i touched down: from now on the deck carries it at its touchdown offset."""
        if i not in self.landed_offset:
            self.landed_offset[i] = self.x[i, models.QPOS] - self.platform_centre()

    def measure(self, observers: list[str]) -> Measurements:
        """Noisy measurements at the current time, one independent draw per observer."""
        pr = self.cfg.predictor
        own = [self.names.index(o) if o in self.names else -1 for o in observers]
        if min(own, default=0) < 0:
            raise ValueError(f"observers must be followers of the fleet, got {observers}")
        n = len(self.names)
        pose = np.array([self.xl[0], self.xl[1], self.xl[2]])
        scale = np.array([pr.sigma_p, pr.sigma_p, pr.sigma_psi])
        # per observer the boat's x, y, psi, then each other follower's x, y, z: one draw for
        # every observer, the same stream as one per observer (or per sample)
        noise = self.rng.standard_normal(len(observers) * 3 * n).reshape(len(observers), n, 3)
        # follower j is observer i's sample 1 + j before its own index, j after it
        j = np.arange(n)
        row = np.where(j[None, :] < np.array(own)[:, None], j + 1, j)
        quads = self.x[:, models.QPOS][None, :, :] + pr.sigma_p * np.take_along_axis(
            noise, row[:, :, None], axis=1)
        return Measurements(tuple(self.names), [Sweep(self.t, tuple(observers),
                                                      pose + scale * noise[:, 0], quads)])

    def warmup_measurements(self, observers: list[str]) -> Measurements:
        """Measurements the sensors streamed before t = 0 (predictor.warmup seconds).

        The fleet hovers at its start and the boat keeps its initial velocity, so the
        filters start the run with a converged estimate rather than a 1 m/s velocity prior.
        """
        pr = self.cfg.predictor
        n = round(pr.warmup * pr.meas_rate)
        x0, xl0, t0 = self.x.copy(), self.xl.copy(), self.t
        vw = models.boat_world_velocity(self.xl)
        meas = Measurements()
        for k in range(n, 0, -1):
            self.t = t0 - k / pr.meas_rate
            self.xl = xl0.copy()
            self.xl[models.BPOS] = xl0[models.BPOS] + vw * (self.t - t0)
            meas.extend(self.measure(observers))
        self.x, self.xl, self.t = x0, xl0, t0
        return meas

    def _boat_substep(self, u_leader: np.ndarray, h: float) -> None:
        """The boat over one substep h: RK4 of its model, then the current's drift (a
        bounded world-frame velocity)."""
        wb = self.boat_dist.advance(h)
        self.xl = models.rk4_np(models.boat_rhs_np, self.xl, u_leader, h, self.bp)
        self.xl[models.BPOS] += wb * h

    def advance(self, u_leader: np.ndarray, u_followers: dict[int, np.ndarray],
                observers: list[str]) -> tuple[np.ndarray, np.ndarray, Measurements]:
        """Integrate one control step holding the inputs (zero-order hold).

        Returns the fine follower positions (substeps, M, 3) and platform centres
        (substeps, 3) at the end of every substep, and the measurements taken in the step
        (every 1/meas_rate s, the last one at the end of the step) in time order.
        """
        dt = self.cfg.scenario.dt
        h = dt / self.sub
        fine_p = np.zeros((self.sub, len(self.names), 3))
        fine_pl = np.zeros((self.sub, 3))
        meas = Measurements()
        for s in range(self.sub):
            self._boat_substep(u_leader, h)
            wq = self.quad_dist.advance(h)  # (M, 3), in follower order
            flying = [i for i in range(len(self.names)) if i not in self.landed_offset]
            if flying:  # every flying follower in one RK4 step (the model is elementwise)
                u = np.array([u_followers[i] for i in flying]).T
                xf = models.rk4_np(models.quad_rhs_np, self.x[flying].T, u, h, self.qp).T
                xf[:, models.QPOS] += 0.5 * wq[flying] * h * h
                xf[:, models.QVEL] += wq[flying] * h
                xf[:, Q_Z] = np.maximum(xf[:, Q_Z], 0.0)  # the sea (or deck) is a floor
                self.x[flying] = xf
            for i, off in self.landed_offset.items():
                self.x[i, models.QPOS] = self.platform_centre() + off
                self.x[i, QVEL_XY] = models.boat_world_velocity(self.xl)
                self.x[i, Q_VZ:] = 0.0  # no vertical speed, level
            self.t = (self.step_index + (s + 1) / self.sub) * dt
            fine_p[s] = self.x[:, models.QPOS]
            fine_pl[s] = self.platform_centre()
            if (s + 1) % self.meas_every == 0:
                meas.extend(self.measure(observers))
        self.step_index += 1
        return fine_p, fine_pl, meas
