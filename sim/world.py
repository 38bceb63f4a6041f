"""The world of a run: the boat and quadrotor plants with seeded bounded disturbances, and the
20 Hz position sensors. The plant integrates the same model as the OCP (numpy twin) with RK4
at `plant.substeps` per control step, so the between-step true states exist for the metrics.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from agents import models
from agents.config import Config
from agents.rendezvous import follower_names, start_positions


class OUProcess:
    """Bounded Ornstein-Uhlenbeck process, exact discretisation, clipped to +-bound."""

    def __init__(self, dim: int, sigma: float, tau: float, bound: float,
                 rng: np.random.Generator):
        self.value = np.zeros(dim)
        self.sigma, self.tau, self.bound, self.rng = sigma, tau, bound, rng

    def advance(self, h: float) -> np.ndarray:
        a = np.exp(-h / self.tau)
        sd = self.sigma * np.sqrt(self.tau / 2.0 * (1.0 - a * a))
        self.value = np.clip(a * self.value + sd * self.rng.standard_normal(self.value.shape),
                             -self.bound, self.bound)
        return self.value


@dataclass
class Measurements:
    """Measurements taken during one control step, in time order."""

    # observer -> [(t, [x, y, psi])] of the boat
    leader: dict[str, list[tuple[float, np.ndarray]]] = field(default_factory=dict)
    # observer -> [(t, target follower, position (3,))]
    followers: dict[str, list[tuple[float, str, np.ndarray]]] = field(default_factory=dict)

    def __getstate__(self) -> dict:
        # stacked per observer: a 24-follower step holds ~3000 samples, and pickling them as
        # tuples of small arrays cost the sim's checkpoint ~6 ms a step
        def stack(items: list) -> np.ndarray:  # the samples' (3,) values, (k, 3)
            return np.array([it[-1] for it in items], float).reshape(len(items), 3)

        return {"leader": {o: ([t for t, _ in v], stack(v)) for o, v in self.leader.items()},
                "followers": {o: ([t for t, _, _ in v], [g for _, g, _ in v], stack(v))
                              for o, v in self.followers.items()}}

    def __setstate__(self, state: dict) -> None:
        self.leader = {o: list(zip(ts, zs, strict=True))
                       for o, (ts, zs) in state["leader"].items()}
        self.followers = {o: list(zip(ts, gs, zs, strict=True))
                          for o, (ts, gs, zs) in state["followers"].items()}

    def extend(self, other: Measurements) -> None:
        for k, v in other.leader.items():
            self.leader.setdefault(k, []).extend(v)
        for k, v in other.followers.items():
            self.followers.setdefault(k, []).extend(v)


class World:
    """True states of every agent; `advance` integrates one control step."""

    def __init__(self, cfg: Config, rng: np.random.Generator):
        self.cfg = cfg
        self.rng = rng
        sc, dc = cfg.scenario, cfg.disturbance
        self.names = follower_names(sc.followers)
        self.qp, self.bp = models.QuadParams(), models.BoatParams()
        self.xl = np.zeros(models.B_NX)
        self.xl[2] = cfg.leader.heading
        self.xl[3] = cfg.leader.speed
        self.x = np.zeros((sc.followers, models.Q_NX))
        self.x[:, models.QPOS] = start_positions(cfg)
        self.t = 0.0
        self.step_index = 0
        self.landed_offset: dict[int, np.ndarray] = {}
        on = dc.enabled
        self.boat_dist = OUProcess(2, dc.boat_sigma if on else 0.0, dc.boat_tau,
                                   dc.boat_bound if on else 0.0, rng)
        self.quad_dist = [OUProcess(3, dc.quad_sigma if on else 0.0, dc.quad_tau,
                                    dc.quad_bound if on else 0.0, rng)
                          for _ in range(sc.followers)]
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
        m = Measurements()
        pose = np.array([self.xl[0], self.xl[1], self.xl[2]])
        scale = np.array([pr.sigma_p, pr.sigma_p, pr.sigma_psi])
        pos = self.x[:, models.QPOS]
        for obs in observers:
            others = [j for j, name in enumerate(self.names) if name != obs]
            # one draw per observer: the same stream as a draw per sample (boat x, y, psi,
            # then each other follower's x, y, z), without 24 generator calls per observer
            noise = self.rng.standard_normal(3 * (1 + len(others))).reshape(-1, 3)
            m.leader.setdefault(obs, []).append((self.t, pose + scale * noise[0]))
            zs = pos[others] + pr.sigma_p * noise[1:]
            m.followers.setdefault(obs, []).extend(
                (self.t, self.names[j], zs[i]) for i, j in enumerate(others))
        return m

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
            self.xl[0:2] = xl0[0:2] + vw * (self.t - t0)
            meas.extend(self.measure(observers))
        self.x, self.xl, self.t = x0, xl0, t0
        return meas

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
            wb = self.boat_dist.advance(h)
            xl0 = self.xl
            self.xl = models.rk4_np(models.boat_rhs_np, xl0, u_leader, h, self.bp)
            self.xl[0:2] += wb * h  # current drift: a bounded world-frame velocity
            wq = np.array([d.advance(h) for d in self.quad_dist])  # (M, 3), in follower order
            flying = [i for i in range(len(self.names)) if i not in self.landed_offset]
            if flying:  # every flying follower in one RK4 step (the model is elementwise)
                u = np.array([u_followers[i] for i in flying]).T
                xf = models.rk4_np(models.quad_rhs_np, self.x[flying].T, u, h, self.qp).T
                xf[:, models.QPOS] += 0.5 * wq[flying] * h * h
                xf[:, models.QVEL] += wq[flying] * h
                xf[:, 2] = np.maximum(xf[:, 2], 0.0)  # the sea (or deck) is a floor
                self.x[flying] = xf
            for i, off in self.landed_offset.items():
                self.x[i, models.QPOS] = self.platform_centre() + off
                self.x[i, 3:5] = models.boat_world_velocity(self.xl)
                self.x[i, 5:] = 0.0
            self.t = (self.step_index + (s + 1) / self.sub) * dt
            fine_p[s] = self.x[:, models.QPOS]
            fine_pl[s] = self.platform_centre()
            if (s + 1) % self.meas_every == 0:
                meas.extend(self.measure(observers))
        self.step_index += 1
        return fine_p, fine_pl, meas
