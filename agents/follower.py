"""One follower's controller: data collection, predictors, OCP and fallback ladder. Pure.

A caller (the one-process runner or the agent daemon) feeds it measurements and received
plans, then calls `step(t, x)` once per control step; the result says what to apply and
what to broadcast. Nothing here sleeps, reads a clock or does I/O.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from agents import models
from agents.collection import DataCollection, ReceivedPlan, Track
from agents.config import Config
from agents.constraints import cell_sphere, chi2_scale, tightened_radius
from agents.fallback import brake_plan, shifted_plan
from agents.ocp import FollowerOCP, Solution
from agents.predictor import BoatPredictor, Prediction, QuadPredictor
from agents.rendezvous import follower_reference, landing_error

LEADER = "leader"
DECK_HEIGHT = 0.0  # m: the platform is at sea level (paper: heave neglected)
DECK_HEIGHT_MAX = 0.15  # m above the deck: a neighbour this low over the platform has landed
DECK_SPEED_MAX = 0.3  # m/s relative to the deck

MODE_OPTIMAL = "optimal"
MODE_ACCEPTABLE = "acceptable"
MODE_SHIFTED = "fallback_shifted"
MODE_BRAKE = "fallback_brake"
MODE_LANDED = "landed"


@dataclass
class StepOutput:
    """What a follower decided at one step."""

    mode: str
    u: np.ndarray | None  # (4,) input to apply, None once landed (the deck carries it)
    plan: np.ndarray  # (N+1, 9) trajectory to broadcast
    solve_ms: float = float("nan")
    iterations: int = 0
    solver_status: str = ""
    max_slack: float = 0.0
    lam_leader: float = 0.0  # lambda_max of the leader-prediction position covariance, max over k
    lam_leader0: float = 0.0  # the same at k = 0
    landing_error: float = float("nan")
    sources: dict[str, str] = field(default_factory=dict)  # neighbour -> plan/shift/ekf/naive
    inputs: np.ndarray | None = None  # (N, 4) planned inputs from this step on (row 0 is u)


def hermite_points(track_pos: np.ndarray, track_vel: np.ndarray, fractions: tuple[float, ...],
                   dt: float) -> np.ndarray:
    """Positions inside every step by cubic Hermite interpolation: (N, nf, 3) from (N+1, 3)."""
    p0, p1 = track_pos[:-1, None, :], track_pos[1:, None, :]
    v0, v1 = track_vel[:-1, None, :] * dt, track_vel[1:, None, :] * dt
    s = np.asarray(fractions)[None, :, None]
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * p0 + h10 * v0 + h01 * p1 + h11 * v1


class FollowerAgent:
    """Follower `name` landing on spot `spot` (offset from the platform centre, (3,))."""

    def __init__(self, cfg: Config, name: str, spot: np.ndarray, neighbours: list[str]):
        self.cfg, self.name, self.spot = cfg, name, np.asarray(spot, float)
        self.neighbours = list(neighbours)
        sc, pr = cfg.scenario, cfg.predictor
        self.N, self.dt = sc.horizon, sc.dt
        self.ocp = FollowerOCP(cfg, len(self.neighbours))
        self.collection = DataCollection(name, self.N, max_age=pr.max_age)
        self.boat = BoatPredictor(sigma_p=max(pr.sigma_p, 1e-3), sigma_psi=max(pr.sigma_psi, 1e-3),
                                  q_u=pr.q_u, q_v=pr.q_v, q_r=pr.q_r)
        self.quads = {n: QuadPredictor(sigma_p=max(pr.sigma_p, 1e-3), q_acc=pr.q_acc)
                      for n in self.neighbours}
        self.last_meas: dict[str, np.ndarray] = {}
        self.prev: tuple[int, np.ndarray, np.ndarray] | None = None  # (step, states, inputs)
        self.landed_step: int | None = None
        self.deck_offset: np.ndarray | None = None
        self._lead_cache: tuple[int, Prediction] | None = None

    # -- inputs -------------------------------------------------------------------------
    def observe_leader(self, t_s: float, z: np.ndarray) -> None:
        """Boat pose measurement [x, y, psi] taken at time t_s (s)."""
        self.boat.update(t_s, z)
        self.last_meas[LEADER] = np.array([z[0], z[1], DECK_HEIGHT])

    def observe(self, name: str, t_s: float, z: np.ndarray) -> None:
        """Position measurement (3,) of follower `name` at time t_s (s)."""
        self.quads[name].update(t_s, z)
        self.last_meas[name] = np.asarray(z, float).copy()

    def receive(self, plan: ReceivedPlan) -> bool:
        return self.collection.receive(plan)

    # -- what the follower believes -----------------------------------------------------
    def _constant_track(self, pos: np.ndarray) -> Track:
        n = self.N + 1
        return Track(pos=np.repeat(pos[None, :], n, 0), vel=np.zeros((n, 3)),
                     lam=np.zeros(n), predicted=np.zeros(n, bool), age=None)

    def _naive_track(self, name: str, t: int) -> Track:
        """Baseline without the EKF: the last received plan unshifted, else the last measurement."""
        plan = self.collection.latest(name)
        if plan is not None:
            track = self.collection.track(name, plan.step, None)  # age 0: the plan as it was
            return Track(track.pos, track.vel, track.lam, track.predicted,
                         age=t - plan.step)
        return self._constant_track(self.last_meas[name])

    def leader_prediction(self, t: int) -> Prediction:
        """The boat's N-step prediction at step t (computed once per step)."""
        if self._lead_cache is None or self._lead_cache[0] != t:
            self._lead_cache = (t, self.boat.predict(t * self.dt, self.dt, self.N))
        return self._lead_cache[1]

    def track(self, name: str, t: int) -> tuple[Track, str]:
        """Neighbour (or leader) track and where it came from: plan / shift / ekf / naive."""
        if not self.cfg.predictor.use_ekf:
            return self._naive_track(name, t), "naive"
        pred, src_pred = None, "ekf"
        if self.collection.needs_prediction(name, t):
            if name == LEADER:
                pred = self.leader_prediction(t)
            else:
                pred = self.quads[name].predict(t * self.dt, self.dt, self.N)
                deck = self._on_deck(pred, self.leader_prediction(t))
                if deck is not None:
                    pred, src_pred = deck, "deck"
        tr = self.collection.track(name, t, pred)
        src = src_pred if tr.age is None else ("plan" if tr.age == 0 else "shift")
        return tr, src

    def _on_deck(self, pred: Prediction, lead: Prediction) -> Prediction | None:
        """A neighbour seen resting on the deck rides with it: predict it so.

        A silent follower that has landed keeps its place on the platform; predicting it
        with a free constant-velocity model would inflate its uncertainty over the horizon
        and keep the followers beside it from settling on their spots.
        """
        rel = pred.pos[0] - lead.pos[0]
        on_deck = (rel[2] <= DECK_HEIGHT_MAX
                   and np.hypot(rel[0], rel[1]) <= self.cfg.platform.radius
                   and np.linalg.norm(pred.vel[0] - lead.vel[0]) <= DECK_SPEED_MAX)
        if not on_deck:
            return None
        n = pred.pos.shape[0]
        return Prediction(pos=lead.pos + rel, vel=lead.vel.copy(),
                          pos_cov=np.repeat(pred.pos_cov[:1], n, 0),
                          lam=np.full(n, float(pred.lam_max[0])))

    # -- the step -----------------------------------------------------------------------
    def step(self, t: int, x: np.ndarray) -> StepOutput:
        """Algorithm 1 for this follower at step t with measured own state x (9,)."""
        cfg, N = self.cfg, self.N
        lead, lsrc = self.track(LEADER, t)
        lam_pred = self.leader_prediction(t).lam_max if cfg.predictor.use_ekf else np.zeros(N + 1)
        out_common = {"lam_leader": float(np.max(lam_pred)), "lam_leader0": float(lam_pred[0])}
        err = landing_error(x, lead.pos[0], self.spot)
        # The test is on the estimated platform position, whose error is horizontal only (the
        # deck height is known): keep eps_sigmas standard deviations of the estimate inside
        # epsilon so that the true error is within epsilon too.
        sigma = float(np.sqrt(lam_pred[0])) if cfg.predictor.use_ekf else 0.0
        d = x[:3] - (lead.pos[0] + self.spot)
        err_conf = float(np.hypot(np.hypot(d[0], d[1]) + cfg.follower.eps_sigmas * sigma, d[2]))
        if self.landed_step is not None or err_conf <= cfg.follower.eps:
            if self.landed_step is None:
                self.landed_step = t
                self.deck_offset = x[:3] - lead.pos[0]
            plan = np.zeros((N + 1, models.Q_NX))
            plan[:, models.QPOS] = lead.pos + self.deck_offset
            plan[:, models.QVEL] = lead.vel
            return StepOutput(MODE_LANDED, None, plan, landing_error=err,
                              sources={LEADER: lsrc}, **out_common)

        sources = {LEADER: lsrc}
        nf = len(self.ocp.fractions)
        fr = self.ocp.fractions
        centre = hermite_points(lead.pos, lead.vel, fr, self.dt)[..., :2]
        nb_pos = np.zeros((len(self.neighbours), N, nf, 3))
        nb_rad = np.zeros((len(self.neighbours), N, nf))
        sf = cfg.safety
        for j, name in enumerate(self.neighbours):
            tr, src = self.track(name, t)
            sources[name] = src
            if src == "ekf" and sf.unheard == "cell":
                # known from measurements only: keep to my side of our buffered bisector
                buffer = 0.5 * (sf.R + sf.margin) + np.sqrt(chi2_scale(sf.p) * tr.lam[0])
                c_cell, rad = cell_sphere(x[:3], tr.pos[0], buffer, sf.c_z, sf.keep_right)
                nb_pos[j] = c_cell
                # over the first steps only: the cell is redrawn at every step, and holding
                # the whole horizon inside today's cell would stall the approach
                nb_rad[j] = np.where(np.arange(N) < sf.predicted_steps, rad, 0.0)[:, None]
                continue
            nb_pos[j] = hermite_points(tr.pos, tr.vel, fr, self.dt)
            # a step is predicted when either of its end points comes from the EKF
            pred = np.logical_or(tr.predicted[:-1], tr.predicted[1:])
            lam = np.where(pred & sf.tighten, np.maximum(tr.lam[:-1], tr.lam[1:]), 0.0)
            rad = tightened_radius(sf.R, lam, sf.p, sf.margin)
            # Beyond predicted_steps an EKF prediction is too uncertain to constrain against
            # (its tightened set would swallow the platform); the receding horizon replans.
            far = pred & (np.arange(N) >= sf.predicted_steps)
            nb_rad[j] = np.where(far, 0.0, rad)[:, None]
        xref = follower_reference(lead.pos, lead.vel, self.spot,
                                  cfg.follower.reference_velocity == "leader")
        u_prev = self.prev[2][min(t - self.prev[0], N - 1)] if self.prev is not None else None
        sol = self.ocp.solve(x, xref, centre, nb_pos, nb_rad, u_prev=u_prev)
        if not sol.ok:
            # A warm start can mislead the solver after the constraints moved (a cell turns,
            # a neighbour swerves): its shifted multipliers belong to another problem. One
            # cold retry recovers most of these before the fallback ladder is needed.
            first = sol
            self.ocp.reset_warm_start()
            sol = self.ocp.solve(x, xref, centre, nb_pos, nb_rad, u_prev=u_prev)
            sol = dataclasses.replace(sol, solve_s=sol.solve_s + first.solve_s,
                                      iterations=sol.iterations + first.iterations)
        return self._decide(t, x, sol, err, sources, out_common)

    def _decide(self, t: int, x: np.ndarray, sol: Solution, err: float,
                sources: dict[str, str], common: dict) -> StepOutput:
        """The fallback ladder: solution, else the shifted previous plan, else brake."""
        stats = {"solve_ms": sol.solve_s * 1e3, "iterations": sol.iterations,
                 "solver_status": sol.solver_status, "max_slack": sol.max_slack,
                 "landing_error": err, "sources": sources, **common}
        if sol.ok and np.all(np.isfinite(sol.u0)):
            self.prev = (t, sol.states, sol.inputs)
            return StepOutput(sol.status, self._clip(sol.u0), sol.states,
                              inputs=self._clip(sol.inputs), **stats)
        limit = self.cfg.solver.max_shift_steps
        if any(v == "ekf" for k, v in sources.items() if k != LEADER):
            # a plan is checked against a neighbour known only from measurements over its
            # first predicted_steps: past those it is not flown blind, the vehicle brakes
            limit = min(limit, self.cfg.safety.predicted_steps - 1)
        if self.prev is not None and t - self.prev[0] <= limit:
            shifted = shifted_plan(self.prev[1], self.prev[2], t - self.prev[0])
            if shifted is not None:
                states, inputs = shifted
                states = states.copy()
                states[0] = x
                return StepOutput(MODE_SHIFTED, self._clip(inputs[0]), states,
                                  inputs=self._clip(inputs), **stats)
        states, inputs = brake_plan(x, self.N, self.dt, self.ocp.quad, self.cfg.follower)
        self.prev = (t, states, inputs)
        return StepOutput(MODE_BRAKE, self._clip(inputs[0]), states,
                          inputs=self._clip(inputs), **stats)

    def _clip(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.ocp.ulo, self.ocp.uhi)
