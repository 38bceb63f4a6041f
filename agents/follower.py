"""One follower's controller: data collection, predictors, OCP and fallback ladder. Pure.

A caller (the one-process runner or the agent daemon) feeds it measurements and received
plans, then calls `step(t, x)` once per control step; the result says what to apply and
what to broadcast. Nothing here sleeps, reads a clock or does I/O.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
import zlib
from dataclasses import dataclass, field

import numpy as np

from agents import models
from agents.calibration import Calibration
from agents.collection import DataCollection, ReceivedPlan, Track
from agents.config import Config
from agents.constraints import cell_sphere, chi2_scale, h_c, hermite_point, plane_sphere
from agents.fallback import brake_plan, rollout, shifted_plan
from agents.ocp import FAR, STATUS_FAILED, UNBOUND, FollowerOCP, Solution
from agents.predictor import BoatPredictor, Prediction, QuadPredictor
from agents.rendezvous import follower_names, follower_reference, landing_error, landing_spots
from agents.separation import budget

log = logging.getLogger(__name__)

LEADER = "leader"
DECK_HEIGHT = 0.0  # m: the platform is at sea level (paper: heave neglected)
DECK_HEIGHT_MAX = 0.15  # m above the deck: a neighbour this low over the platform has landed
DECK_SPEED_MAX = 0.3  # m/s relative to the deck
# ... as the displacement of its estimated place on the deck over this long: a velocity
# averaged over 25 measurements (the EKF's own velocity of a vehicle at rest on a moving deck
# wandered 0.07-0.81 m/s from one step to the next)
DECK_REST_WINDOW_S = 1.0

MODE_OPTIMAL = "optimal"
MODE_ACCEPTABLE = "acceptable"
MODE_SHIFTED = "fallback_shifted"
MODE_BRAKE = "fallback_brake"
MODE_ITERATE = "fallback_iterate"  # the failed solve's inputs, flown out: the clearest plan
FALLBACK_MODES = (MODE_SHIFTED, MODE_BRAKE, MODE_ITERATE)
MODE_LANDED = "landed"
# a dead controller's vehicle under an autopilot (the emulated autopilot's defaults, those of
# ArduCopter): it reaches its last target in about this time constant, s; BRAKE holds this
# long after the setpoint-loss failsafe, s, then LAND descends at this speed, m/s
FAILSAFE_APPROACH_S = 0.5
FAILSAFE_BRAKE_HOLD_S = 2.0
FAILSAFE_LAND_SPEED = 0.5
# realtime: a failed solve is retried cold only if it took less than this fraction of the
# time from the tick to the input's deadline, so that a retry as long still ends before it
RETRY_BUDGET_FRAC = 0.5


@dataclass
class StepOutput:
    """What a follower decided at one step."""

    mode: str
    u: np.ndarray | None  # (4,) input to apply, None once landed (the deck carries it)
    plan: np.ndarray  # (N+1, 9) trajectory to broadcast
    solve_ms: float = float("nan")  # wall time of the step's solves
    solve_cpu_ms: float = float("nan")  # their CPU time (the rest was spent waiting for a core)
    iterations: int = 0
    solver_status: str = ""
    max_slack: float = 0.0
    compat_slack: float = 0.0  # how far the plan left the promise of the last one, m
    lam_leader: float = 0.0  # lambda_max of the leader-prediction position covariance, max over k
    lam_leader0: float = 0.0  # the same at k = 0
    landing_error: float = float("nan")
    # neighbour -> plan / shift / ekf / deck / brake / naive (where its track came from)
    sources: dict[str, str] = field(default_factory=dict)
    inputs: np.ndarray | None = None  # (N, 4) planned inputs from this step on (row 0 is u)
    relevant: int = 0  # neighbours whose constraints can bind at this step
    slots: int = 0  # neighbour slots of the OCP that solved (grows past safety.neighbour_slots)
    # the EKF's honest prediction of every other follower (rows f1..fM, NaN for itself) over
    # the lookaheads whose sets constrain, k = 0..safety.predicted_steps: positions
    # (M, K+1, 3) m and the claimed lambda_max (M, K+1) m^2 (what the consistency figure checks)
    pred_pos: np.ndarray | None = None
    pred_lam: np.ndarray | None = None


@dataclass
class SelectionStats:
    """What the neighbour selection did over a run (it never drops a relevant neighbour)."""

    steps: int = 0
    relevant_max: int = 0
    skipped: int = 0  # neighbour-steps left out: proven unable to bind
    grown: int = 0  # steps solved on the full-size OCP because more than K were relevant
    ranked: int = 0  # steps more than K were relevant but the K nearest my plan sufficed
    escalated: int = 0  # ranked steps whose plan came too near a neighbour left out


def boat_velocity_noise(cfg: Config) -> tuple[float, float]:
    """The boat filter's surge and sway process noise densities (m^2/s^3): the hull's own
    manoeuvres (predictor.q_u, q_v) plus the current's. The current is a world-frame velocity
    whose increments have density disturbance.boat_sigma^2, the same in every direction, so
    in body axes too: the design bound the separation budget takes from the same section.
    Without it a filter sized for one sea state lags a rougher one by more than it claims
    (0.02-0.04 m in common to every follower of the random campaign's landings outside eps,
    where each claimed sigma 0.024 m)."""
    dc, pr = cfg.disturbance, cfg.predictor
    current = dc.boat_sigma ** 2 if dc.enabled else 0.0
    return pr.q_u + current, pr.q_v + current


def hermite_points(track_pos: np.ndarray, track_vel: np.ndarray, fractions: tuple[float, ...],
                   dt: float) -> np.ndarray:
    """Positions inside every step by cubic Hermite interpolation: (..., N, nf, 3) from
    (..., N+1, 3) (a batch of tracks at once)."""
    p0, p1 = track_pos[..., :-1, None, :], track_pos[..., 1:, None, :]
    v0, v1 = track_vel[..., :-1, None, :], track_vel[..., 1:, None, :]
    return hermite_point(p0, v0, p1, v1, np.asarray(fractions)[:, None], dt)


def reach_box(x: np.ndarray, cfg: Config, taus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the OCP can put the follower at times `taus` (T,): boxes (lo, hi), (T, 3) each, m.

    Every trajectory of the OCP's model from state x (9,) stays inside: per axis the position
    is bounded by accelerating at the most the model allows (thrust at its maximum, tilted to
    the bound on either angle; for z, free fall and full thrust) up to the velocity bound,
    which between the stage points may be exceeded by a quarter of a step's acceleration on
    average. Inflated by `safety.selection_margin` for the RK4 and Taylor-point errors.
    """
    fc, g = cfg.follower, models.QuadParams().g
    dt = cfg.scenario.dt
    t_max = fc.thrust_max_g * g
    a_h = t_max * np.sqrt(2.0) * np.sin(fc.tilt_max) + 0.01 * fc.vxy_max
    a_hi = np.array([a_h, a_h, t_max - g])
    a_lo = np.array([a_h, a_h, g])  # magnitudes of the deceleration bounds
    v0 = np.asarray(x[models.QVEL], float)
    v_hi = np.maximum(np.array([fc.vxy_max, fc.vxy_max, fc.vz_max]) + a_hi * dt / 4, v0)
    v_lo = np.minimum(np.array([-fc.vxy_max, -fc.vxy_max, fc.vz_min]) - a_lo * dt / 4, v0)
    tau = np.asarray(taus, float)[:, None]

    def travel(v0, vcap, a):  # furthest displacement with |dv/dt| <= a and v towards vcap
        t1 = np.abs(vcap - v0) / a
        sgn = np.sign(vcap - v0)
        ramp = v0 * tau + 0.5 * sgn * a * tau**2
        capped = v0 * t1 + 0.5 * sgn * a * t1**2 + vcap * (tau - t1)
        return np.where(tau <= t1, ramp, capped)

    p0, m = np.asarray(x[models.QPOS], float), cfg.safety.selection_margin
    lo = p0 + travel(v0, v_lo, a_lo) - m
    hi = p0 + travel(v0, v_hi, a_hi) + m
    lo[:, 2] = np.maximum(lo[:, 2], -m)  # p_z >= 0 in the OCP
    return lo, hi


def neighbour_gaps(lo: np.ndarray, hi: np.ndarray, nb_pos: np.ndarray, nb_rad: np.ndarray,
                   c_z: float) -> np.ndarray:
    """Per neighbour (n,): least (C-scaled distance from the reach box to its point - radius).

    lo, hi: (T, 3) reach boxes at the T = N nf constraint points; nb_pos: (n, N, nf, 3),
    nb_rad: (n, N, nf). A neighbour with a gap > 0 cannot bind: no trajectory of the OCP comes
    within its radius at any point, so leaving it out does not change the optimum. inf: no
    active point at all.
    """
    n = nb_pos.shape[0]
    q = nb_pos.reshape(n, -1, 3)
    e = np.maximum(np.maximum(lo[None] - q, q - hi[None]), 0.0)
    e[..., 2] *= c_z
    gap = np.linalg.norm(e, axis=-1) - nb_rad.reshape(n, -1)
    gap = np.where(nb_rad.reshape(n, -1) > 0, gap, np.inf)
    return gap.min(axis=1, initial=np.inf)


def select_neighbours(gaps: np.ndarray, slots: int) -> tuple[list[int], bool]:
    """(indices to constrain against, in their given order; whether they exceed `slots`).

    Every neighbour that can bind (gap <= 0) is selected, closest approach first; none is ever
    dropped: with more than `slots` of them the caller solves a larger OCP.
    """
    idx = [int(j) for j in np.argsort(gaps, kind="stable") if gaps[j] <= 0.0]
    return sorted(idx), len(idx) > slots


def neighbour_clearances(states: np.ndarray, nb_pos: np.ndarray, nb_rad: np.ndarray,
                         fractions: tuple[float, ...], dt: float, c_z: float) -> np.ndarray:
    """Per neighbour (n,), the least (C-scaled distance - radius) of a plan (N+1, 9) to its
    constraint points nb_pos (n, N, nf, 3) with radii nb_rad (n, N, nf); inf where it has no
    active point."""
    pts = hermite_points(states[:, models.QPOS], states[:, models.QVEL], fractions, dt)
    e = pts[None] - nb_pos
    e[..., 2] *= c_z
    gap = np.where(nb_rad > 0, np.linalg.norm(e, axis=-1) - nb_rad, np.inf)
    return gap.min(axis=(1, 2), initial=np.inf)


def clearance(states: np.ndarray, nb_pos: np.ndarray, nb_rad: np.ndarray,
              fractions: tuple[float, ...], dt: float, c_z: float) -> float:
    """Least clearance of a plan to every neighbour (see `neighbour_clearances`); inf when
    nothing constrains. >= 0: the plan keeps every collision constraint of this step."""
    return float(neighbour_clearances(states, nb_pos, nb_rad, fractions, dt, c_z)
                 .min(initial=np.inf))


SETTLED_SPEED = 0.2  # m/s: a failsafe's vehicle this slow has settled into its hover


def _after(first: Solution, sol: Solution) -> Solution:
    """`sol`, solved after `first` in the same step: the step's time and iterations are both's."""
    return dataclasses.replace(sol, solve_s=sol.solve_s + first.solve_s,
                               cpu_s=sol.cpu_s + first.cpu_s,
                               iterations=sol.iterations + first.iterations)


def _settled_lam(lam: np.ndarray, vel: np.ndarray, vz_known: float = 0.0) -> np.ndarray:
    """Tightening for a vehicle flown by its failsafe: the EKF's constant-velocity spread
    while it still moves, then held once it has settled (its failsafe holds it there; a
    descent at the known land speed `vz_known` is not a motion of unknown course)."""
    lam = np.asarray(lam, float).copy()
    v = np.array(vel, float)
    v[:, 2] = np.where(np.abs(v[:, 2] + vz_known) < SETTLED_SPEED, 0.0, v[:, 2])
    settled = np.flatnonzero(np.linalg.norm(v, axis=1) < SETTLED_SPEED)
    if settled.size:
        lam[settled[0]:] = lam[settled[0]]
    return lam


class FollowerAgent:
    """Follower `name` landing on spot `spot` (offset from the platform centre, (3,))."""

    def __init__(self, cfg: Config, name: str, spot: np.ndarray, neighbours: list[str]):
        self.cfg, self.name, self.spot = cfg, name, np.asarray(spot, float)
        # every follower's spot (the assignment is the configuration's, known to all)
        names = follower_names(cfg.scenario.followers)
        self._spots = dict(zip(names, landing_spots(cfg), strict=True)) if name in names else {}
        self._spot_pairs: set[str] = set()  # neighbours kept apart by the spots' plane
        self.neighbours = list(neighbours)
        sc, pr = cfg.scenario, cfg.predictor
        self.N, self.dt = sc.horizon, sc.dt
        n = len(self.neighbours)
        # up to K neighbour slots: every neighbour when they all fit (the paper's five),
        # else the relevant ones, and the full-size OCP when more than K are relevant
        self.slots = min(cfg.safety.neighbour_slots, n)
        self.ocp = FollowerOCP(cfg, self.slots)
        self._full: FollowerOCP | None = None
        self._active: tuple = (self.slots, tuple(range(n)))  # the problem last solved
        self.selection = SelectionStats()
        # fault injection (solver.inject_*): its own stream, so the world's draws are untouched
        self._inject = np.random.default_rng([cfg.scenario.seed, zlib.crc32(name.encode())])
        self.injected = {"failure": 0, "timeout": 0}
        self.collection = DataCollection(name, self.N, max_age=pr.max_age)
        q_u, q_v = boat_velocity_noise(cfg)
        self.boat = BoatPredictor(sigma_p=max(pr.sigma_p, 1e-3), sigma_psi=max(pr.sigma_psi, 1e-3),
                                  q_u=q_u, q_v=q_v, q_r=pr.q_r, ekf=pr.ekf)
        self.quads = {n: QuadPredictor(sigma_p=max(pr.sigma_p, 1e-3), q_acc=pr.q_acc, ekf=pr.ekf,
                                       q_range=(pr.q_acc_min, pr.q_acc_max),
                                       q_adapt=pr.q_adapt)
                      for n in self.neighbours}
        self.last_meas: dict[str, np.ndarray] = {}
        # the neighbours' predictions made honest: factors on the filter's covariance from
        # the errors its own predictions made (agents/calibration.py), checked against the
        # measurements that arrive at the predicted times
        sf = cfg.safety
        self.calibration = Calibration(sf.p, chi2_scale(sf.p), sf.predicted_steps)
        self._probes: dict[str, list[tuple[int, np.ndarray, np.ndarray, np.ndarray]]] = {}
        self.gone: set[str] = set()  # neighbours whose controller is known dead
        self._gone_plan: dict[str, tuple[int, ReceivedPlan | None]] = {}
        self.prev: tuple[int, np.ndarray, np.ndarray] | None = None  # (step, states, inputs)
        # the plan broadcast last, (step, states (N+1, 9)): the promise the next plan keeps
        self.sent: tuple[int, np.ndarray] | None = None
        self.reanchored = 0  # steps an autopilot's vehicle was found off its tracking bound
        self.budget = budget(cfg)
        # a neighbour known from measurements only whose cell can bind within the cell's
        # horizon (the pair closing at both horizontal speed bounds): then this follower keeps
        # the cell, not its promise, for reacting is what keeps the two apart
        fc = cfg.follower
        self._free_range = 2.0 * (self.budget.cell_buffer() + math.sqrt(2.0) * fc.vxy_max
                                  * cfg.safety.cell_steps * self.dt)
        fr = self.ocp.fractions
        self._taus = np.arange(self.N)[:, None] + np.asarray(fr)[None, :]  # (N, nf), steps
        self.landed_step: int | None = None
        self.deck_offset: np.ndarray | None = None
        self._lead_cache: tuple[int, Prediction] | None = None
        # every predicted neighbour's estimated place relative to the platform, by step, over
        # the last DECK_REST_WINDOW_S: how far it moved on the deck tells whether it rests
        self._deck_rel: dict[str, dict[int, np.ndarray]] = {}
        self._rest_steps = max(1, round(DECK_REST_WINDOW_S / self.dt))

    # -- inputs -------------------------------------------------------------------------
    def observe_leader(self, t_s: float, z: np.ndarray) -> None:
        """Boat pose measurement [x, y, psi] taken at time t_s (s)."""
        self.boat.update(t_s, z)
        self.last_meas[LEADER] = np.array([z[0], z[1], DECK_HEIGHT])

    def observe(self, name: str, t_s: float, z: np.ndarray) -> None:
        """Position measurement (3,) of follower `name` at time t_s (s)."""
        self._check_probes(name, np.array([t_s]), np.asarray(z, float)[None])
        self.quads[name].update(t_s, z)
        self.last_meas[name] = np.asarray(z, float).copy()

    def observe_many(self, name: str, ts: np.ndarray, zs: np.ndarray) -> None:
        """Measurements zs (k, 3) of `name` at times ts (k,), oldest first (one message's
        group): the boat's poses [x, y, psi] one by one, a follower's positions in one call."""
        if name == LEADER:
            for t, z in zip(np.asarray(ts).tolist(), zs, strict=True):
                self.observe_leader(t, z)
        elif len(ts):
            self._check_probes(name, np.asarray(ts, float), np.asarray(zs, float))
            self.quads[name].update_many(ts, zs)
            self.last_meas[name] = np.array(zs[-1], float)

    # -- honest prediction sets ---------------------------------------------------------
    def _probe(self, t: int) -> None:
        """Predict every flying neighbour at the times whose measurements will tell how
        wrong the prediction was: one sample ahead (k = 0) and k steps ahead (k = 1 ..
        safety.predicted_steps)."""
        live = [n for n in self.neighbours if n not in self.gone and n in self.last_meas
                and self.quads[n].initialised]
        if not live or self.cfg.predictor.ekf != "native":  # (the reference filter: as is)
            return
        k_max = self.calibration.steps
        ahead = np.concatenate([[1.0 / self.cfg.predictor.meas_rate],
                                self.dt * np.arange(1, k_max + 1)])
        lead = self.leader_prediction(t)
        for n in live:
            times, pos, lam = self.quads[n].predict_at(t * self.dt + ahead)
            rel = pos[0] - lead.pos[0]
            if rel[2] <= DECK_HEIGHT_MAX and np.hypot(rel[0], rel[1]) <= self.cfg.platform.radius:
                continue  # resting on the deck: the deck's motion, not a flight to predict
            cls = self.calibration.motion_class(self._speed(n))
            self._probes.setdefault(n, []).append((cls, times, pos, lam))

    def _claims(self, t: int) -> dict[str, np.ndarray]:
        """Every neighbour's honest prediction over the constrained lookaheads (StepOutput's
        pred_pos (M, K+1, 3), pred_lam (M, K+1), rows by follower index f1..fM; NaN for
        itself and for a neighbour not yet measured)."""
        M, K = self.cfg.scenario.followers, self.cfg.safety.predicted_steps
        pos, lam = np.full((M, K + 1, 3), np.nan), np.full((M, K + 1), np.nan)
        names = [nb for nb in self.neighbours if self.quads[nb].initialised]
        if self.cfg.predictor.use_ekf and names:
            rows = [follower_names(M).index(nb) for nb in names]
            p, _, lm = QuadPredictor.predict_many([self.quads[nb] for nb in names],
                                                  t * self.dt, self.dt, self.N)
            pos[rows], lam[rows] = p[:, : K + 1], self._honest(lm, names)[:, : K + 1]
        return {"pred_pos": pos, "pred_lam": lam}

    def _speed(self, name: str) -> float:
        """The estimated speed of neighbour `name`, m/s."""
        return float(np.linalg.norm(self.quads[name].state[3:6]))

    def _check_probes(self, name: str, ts: np.ndarray, zs: np.ndarray) -> None:
        """Score the pending predictions of `name` whose times these measurements meet."""
        probes = self._probes.get(name)
        if not probes or not ts.size:
            return
        var = self.cfg.predictor.sigma_p ** 2
        for cls, times, pos, lam in probes:
            hit = np.abs(times[:, None] - ts[None, :]) < 1e-6
            for k in np.flatnonzero(hit.any(axis=1)):
                z = zs[int(np.argmax(hit[k]))]
                # against a measurement the claimed set widens by its noise
                self.calibration.record(cls, int(k), float(np.sum((z - pos[k]) ** 2)),
                                        float(lam[k] + var))
        # a probe is done once its last time has passed
        self._probes[name] = [p for p in probes if p[1][-1] > ts[-1] + 1e-6]

    def _honest(self, lam: np.ndarray, names: list[str]) -> np.ndarray:
        """The lambda_max (n, N+1) of the predictions of `names` with the calibrated factors
        of each one's motion: the sets the measurements showed hold a share p."""
        lam = np.asarray(lam, float)
        if not self.cfg.predictor.calibrate:
            return lam
        var = self.cfg.predictor.sigma_p ** 2
        cls = np.array([self.calibration.motion_class(self._speed(n)) for n in names])
        c = self.calibration.factors(cls, lam.shape[-1])
        return np.maximum(c * (lam + var) - var, 0.01 * lam)

    def _quad_prediction(self, name: str, t: int) -> Prediction:
        pred = self.quads[name].predict(t * self.dt, self.dt, self.N)
        lam = self._honest(pred.lam_max[None], [name])[0]
        cov = np.asarray(pred.pos_cov) * (lam / np.maximum(pred.lam_max, 1e-12))[:, None, None]
        return Prediction(pos=pred.pos, vel=pred.vel, pos_cov=cov, lam=lam)

    def receive(self, plan: ReceivedPlan) -> bool:
        """Store a neighbour's plan (not one of a neighbour whose controller is gone: a copy
        still in flight is not what its vehicle flies)."""
        if plan.sender in self.gone:
            return False
        return self.collection.receive(plan)

    def set_gone(self, name: str, gone: bool, t: int) -> None:
        """Mark neighbour `name`'s controller dead at step t (its process's liveliness was
        lost) or back.

        A dead controller's vehicle flies its last plan out, then brakes, on the direct plant
        (`_flyout_track`); under an autopilot the failsafe brakes it at once. Copies of its
        plans still in flight are refused (its vehicle flies the one it held); a restarted
        controller's new plans are taken again.
        """
        if name not in self.quads:
            raise ValueError(f"{self.name}: unknown neighbour {name!r}")
        if gone and name not in self.gone:
            self._gone_plan[name] = (int(t), self.collection.latest(name))
            self.collection.forget(name)
        elif not gone and name in self.gone:
            # back: on the direct plant its vehicle still flies its last plan out until its
            # first new one comes (a step or two): believed so, not as a stranger known from
            # measurements only (that would free every follower near it of its promise)
            _, last = self._gone_plan.pop(name, (t, None))
            if self.cfg.plant.kind == "direct" and last is not None \
                    and 0 <= t - last.step < self.N:
                self.collection.receive(last)
        (self.gone.add if gone else self.gone.discard)(name)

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

    def _brake_track(self, name: str, t: int) -> tuple[Track, str]:
        """A neighbour whose controller is dead, as its failsafe flies it: braking to a hover
        (src "brake"), or riding the deck once it rests there ("deck").

        The braking starts from the state its last plan gave it when it died (velocity and
        attitude there are the plan's, better than a constant-velocity filter's lagging
        estimate of a vehicle that is decelerating), rolled out to now and on over the
        horizon, and moved to where the EKF sees it now. Every point is tightened by the
        EKF's covariance.
        """
        pred = self._quad_prediction(name, t)
        deck = self._on_deck(name, t, pred, self.leader_prediction(t))
        if deck is not None:  # it had landed: the deck carries it
            return Track(pos=np.asarray(deck.pos), vel=np.asarray(deck.vel),
                         lam=np.asarray(deck.lam_max, float).copy(),
                         predicted=np.ones(self.N + 1, bool), age=None), "deck"
        t_gone, last = self._gone_plan.get(name, (t, None))
        if self.cfg.plant.kind in ("autopilot", "external") and last is not None \
                and last.kind == "follower":
            return self._failsafe_track(pred, t - t_gone,
                                        np.asarray(last.states)[1, :3]), "brake"
        x0 = np.zeros(models.Q_NX)
        x0[models.QPOS], x0[models.QVEL] = pred.pos[0], pred.vel[0]
        since = 0
        if last is not None and last.kind == "follower" and 0 <= t_gone - last.step <= self.N:
            x0 = np.asarray(last.states, float)[t_gone - last.step].copy()
            since = max(t - t_gone, 0)
        states, _ = brake_plan(x0, since + self.N, self.dt, self.ocp.quad, self.cfg.follower)
        states = states[since:]
        pos = states[:, models.QPOS] + (pred.pos[0] - states[0, models.QPOS])
        vel = states[:, models.QVEL]
        return Track(pos=pos, vel=vel, lam=_settled_lam(pred.lam_max, vel),
                     predicted=np.ones(self.N + 1, bool), age=None), "brake"

    def _flyout_track(self, name: str, t: int) -> Track | None:
        """A dead controller's vehicle on the direct plant: it flies its last plan out
        (`fallback.flyout_input`: within a few cm of it, inside the tube a plan of that age
        is avoided by anyway), then brakes from the plan's end. The plan's points are a
        shifted plan of their age; the braking beyond is predicted, tightened by the EKF's
        covariance (held once it hovers) and avoided over the whole horizon. None when the
        plan is used up (then `_brake_track`), or under an autopilot, which brakes at once."""
        if self.cfg.plant.kind != "direct":
            return None
        _, last = self._gone_plan.get(name, (t, None))
        if last is None or last.kind != "follower" or not 0 <= t - last.step < self.N:
            return None
        pred = self._quad_prediction(name, t)
        if self._on_deck(name, t, pred, self.leader_prediction(t)) is not None:
            return None  # it had landed: the deck carries it (`_brake_track`)
        a = t - last.step
        states = np.asarray(last.states, float)
        brake, _ = brake_plan(states[-1], a, self.dt, self.ocp.quad, self.cfg.follower)
        full = np.vstack([states[a:], brake[1:]])
        predicted = np.arange(self.N + 1) > self.N - a
        vel = full[:, models.QVEL]
        lam = np.where(predicted, _settled_lam(pred.lam_max, vel), 0.0)
        return Track(pos=full[:, models.QPOS], vel=vel, lam=lam, predicted=predicted, age=a)

    def _failsafe_track(self, pred: Prediction, since: int, target: np.ndarray) -> Track:
        """A dead controller's vehicle under an autopilot: it flies to the last setpoint it
        was sent (x̂*(1|t) of the last plan) and holds there; the setpoint-loss failsafe
        brakes it where it is and, after the BRAKE hold, lands it at the land speed."""
        ap = self.cfg.autopilot
        n1 = self.N + 1
        el = self.dt * (since + np.arange(n1))  # time since its stream stopped, s
        approach = np.exp(-self.dt * np.arange(n1) / FAILSAFE_APPROACH_S)[:, None]
        pos = target + (pred.pos[0] - target) * approach
        sink = np.maximum(el - ap.setpoint_timeout_s - FAILSAFE_BRAKE_HOLD_S, 0.0)
        pos[:, 2] = np.maximum(pos[:, 2] - FAILSAFE_LAND_SPEED * sink, DECK_HEIGHT)
        vel = np.gradient(pos, self.dt, axis=0)
        return Track(pos=pos, vel=vel, lam=_settled_lam(pred.lam_max, vel, FAILSAFE_LAND_SPEED),
                     predicted=np.ones(n1, bool), age=None)

    def track(self, name: str, t: int) -> tuple[Track, str]:
        """Neighbour (or leader) track and where it came from: plan / shift / ekf / deck /
        brake / naive."""
        if not self.cfg.predictor.use_ekf:
            return self._naive_track(name, t), "naive"
        if name in self.gone:
            fly = self._flyout_track(name, t)
            if fly is not None:
                return fly, "flyout"
            return self._brake_track(name, t)
        pred, src_pred = None, "ekf"
        if self.collection.needs_prediction(name, t):
            if name == LEADER:
                pred = self.leader_prediction(t)
            else:
                pred = self._quad_prediction(name, t)
                deck = self._on_deck(name, t, pred, self.leader_prediction(t))
                if deck is not None:
                    pred, src_pred = deck, "deck"
        tr = self.collection.track(name, t, pred)
        src = src_pred if tr.age is None else ("plan" if tr.age == 0 else "shift")
        return tr, src

    def _measured(self, name: str, t: int) -> tuple[Track, str]:
        """A follower neighbour as this follower's own measurements predict it, whatever
        plan of it is held: the EKF's N-step prediction (src "ekf"), or riding the deck."""
        pred = self._quad_prediction(name, t)
        src = "ekf"
        deck = self._on_deck(name, t, pred, self.leader_prediction(t))
        if deck is not None:
            pred, src = deck, "deck"
        n = self.N + 1
        return Track(pos=np.asarray(pred.pos), vel=np.asarray(pred.vel),
                     lam=np.asarray(pred.lam_max, float).copy(), predicted=np.ones(n, bool),
                     age=None), src

    def _outlived(self, name: str, track: Track, t: int) -> tuple[Track, str] | None:
        """The measured track of a neighbour whose plan has aged past the point where the
        EKF bounds it more tightly (the plan's spread over the step to fly against the EKF's
        p-set at its end); None while the plan is the tighter bound."""
        if track.age is None or track.age < 2 or not self.cfg.safety.compat:
            return None
        spread = float(self.budget.spread(track.age, np.array(1.0)))
        measured = self._measured(name, t)
        if spread > np.sqrt(chi2_scale(self.cfg.safety.p) * measured[0].lam[1]):
            return measured
        return None

    def neighbour_tracks(self, t: int) -> list[tuple[Track, str]]:
        """`track` of every neighbour, in order: the live ones' EKF predictions and
        shift-and-predict merges in a few array operations for all of them at once (the
        same floats as one `track` each)."""
        out: list[tuple[Track, str] | None] = [None] * len(self.neighbours)
        live = []
        for j, name in enumerate(self.neighbours):
            if not self.cfg.predictor.use_ekf or name in self.gone:
                out[j] = self.track(name, t)
            else:
                live.append(j)
        if live:
            N, col = self.N, self.collection
            names = [self.neighbours[j] for j in live]
            idx = np.stack([col.indices(n, t) for n in names])
            ekf = idx < 0
            need = np.flatnonzero(ekf.any(axis=1))
            pos, vel = np.empty((len(live), N + 1, 3)), np.empty((len(live), N + 1, 3))
            lam = np.zeros((len(live), N + 1))
            src_pred = ["ekf"] * len(live)
            if need.size:
                lead = self.leader_prediction(t)
                p_pos, p_vel, p_lam = QuadPredictor.predict_many(
                    [self.quads[names[i]] for i in need], t * self.dt, self.dt, N)
                p_lam = self._honest(p_lam, [names[i] for i in need])
                rel = p_pos[:, 0] - lead.pos[0]
                # resting on the deck? (the exact test, on the few low over the platform)
                low = (rel[:, 2] <= DECK_HEIGHT_MAX) & (
                    np.hypot(rel[:, 0], rel[:, 1]) <= self.cfg.platform.radius)
                for r in np.flatnonzero(~low):
                    self._deck_sample(names[need[r]], t, rel[r])
                for r in np.flatnonzero(low):
                    pred = Prediction(pos=p_pos[r], vel=p_vel[r],
                                      pos_cov=p_lam[r][:, None, None] * np.eye(3), lam=p_lam[r])
                    deck = self._on_deck(names[need[r]], t, pred, lead)
                    if deck is not None:
                        p_pos[r], p_vel[r], p_lam[r] = deck.pos, deck.vel, deck.lam_max
                        src_pred[need[r]] = "deck"
                pos[need], vel[need], lam[need] = p_pos, p_vel, np.where(ekf[need], p_lam, 0.0)
            ages: list[int | None] = [None] * len(live)
            for i, n in enumerate(names):
                if not ekf[i].all():
                    ppos, pvel = col.plan_pv(n)
                    k = ~ekf[i]
                    pos[i, k], vel[i, k] = ppos[idx[i, k]], pvel[idx[i, k]]
                    ages[i] = col.age(n, t)
            for i, j in enumerate(live):
                a = ages[i]
                out[j] = (Track(pos=pos[i], vel=vel[i], lam=lam[i], predicted=ekf[i], age=a),
                          src_pred[i] if a is None else ("plan" if a == 0 else "shift"))
        return out  # type: ignore[return-value]

    def _on_deck(self, name: str, t: int, pred: Prediction,
                 lead: Prediction) -> Prediction | None:
        """A neighbour seen resting on the deck rides with it: predict it so.

        A silent follower that has landed keeps its place on the platform; predicting it
        with a free constant-velocity model would inflate its uncertainty over the horizon
        and keep the followers beside it from settling on their spots. Resting: low over the
        platform and slow relative to it, judged on how far its estimated place on the deck
        moved over the last `DECK_REST_WINDOW_S` (the instantaneous estimate until there is
        a sample that old).
        """
        rel = pred.pos[0] - lead.pos[0]
        before = self._deck_sample(name, t, rel)
        if not (rel[2] <= DECK_HEIGHT_MAX
                and np.hypot(rel[0], rel[1]) <= self.cfg.platform.radius):
            return None
        speed = (np.hypot(*(rel - before)[:2]) / (self._rest_steps * self.dt)
                 if before is not None else np.linalg.norm(pred.vel[0] - lead.vel[0]))
        if speed > DECK_SPEED_MAX:
            return None
        n = pred.pos.shape[0]
        return Prediction(pos=lead.pos + rel, vel=lead.vel.copy(),
                          pos_cov=np.repeat(pred.pos_cov[:1], n, 0),
                          lam=np.full(n, float(pred.lam_max[0])))

    def _deck_sample(self, name: str, t: int, rel: np.ndarray) -> np.ndarray | None:
        """Keep neighbour `name`'s estimated place relative to the platform at step t; return
        the one kept `_rest_steps` before (None if there is none)."""
        hist = self._deck_rel.setdefault(name, {})
        hist[t] = rel.copy()
        for k in [k for k in hist if k < t - self._rest_steps]:
            del hist[k]
        return hist.get(t - self._rest_steps)

    # -- the step -----------------------------------------------------------------------
    def step(self, t: int, x: np.ndarray) -> StepOutput:
        """Algorithm 1 for this follower at step t with measured own state x (9,)."""
        cfg = self.cfg
        if cfg.predictor.use_ekf:
            self._probe(t)
        lead, lsrc = self.track(LEADER, t)
        lam_pred = (self.leader_prediction(t).lam_max if cfg.predictor.use_ekf
                    else np.zeros(self.N + 1))
        out_common = {"lam_leader": float(np.max(lam_pred)), "lam_leader0": float(lam_pred[0]),
                      **self._claims(t)}
        err = landing_error(x, lead.pos[0], self.spot)
        if self._lands(t, x, lead, lam_pred):
            plan = np.zeros((self.N + 1, models.Q_NX))
            plan[:, models.QPOS] = lead.pos + self.deck_offset
            plan[:, models.QVEL] = lead.vel
            return StepOutput(MODE_LANDED, None, plan, landing_error=err,
                              sources={LEADER: lsrc}, **out_common)

        x_meas, x = x, self._start(t, x)
        own_pos, own_rad = self._promise(t)
        self._t_now = t
        nb_pos, nb_rad, centre, sources, free = self._constraints(t, x, x_meas, lead, own_pos)
        xref = follower_reference(lead.pos, lead.vel, self.spot,
                                  cfg.follower.reference_velocity == "leader")
        u_prev = self.prev[2][min(t - self.prev[0], self.N - 1)] if self.prev is not None else None
        self._nb = (nb_pos, nb_rad, centre)  # what a fallback plan is checked against
        promise = {"own_pos": None, "own_rad": None} if free else \
            {"own_pos": own_pos, "own_rad": own_rad}
        promise["funnel_slip"] = self._funnel_slip()
        sol, ocp, relevant = self._solve(t, x, xref, centre, nb_pos, nb_rad, u_prev, promise)
        sol = self._injected(sol)
        out_common.update(relevant=relevant, slots=ocp.nb)
        out = self._decide(t, x, sol, err, {LEADER: lsrc, **sources}, out_common)
        self.sent = (t, out.plan)
        return out

    def _lands(self, t: int, x: np.ndarray, lead: Track, lam_pred: np.ndarray) -> bool:
        """The landing test (kept landed once passed). It is on the estimated platform
        position, whose error is horizontal only (the deck height is known): eps_sigmas
        standard deviations of the estimate are kept inside epsilon so that the true error is
        within epsilon too."""
        cfg = self.cfg
        sigma = float(np.sqrt(lam_pred[0])) if cfg.predictor.use_ekf else 0.0
        d = x[:3] - (lead.pos[0] + self.spot)
        err_conf = float(np.hypot(np.hypot(d[0], d[1]) + cfg.follower.eps_sigmas * sigma, d[2]))
        if self.landed_step is None and err_conf <= cfg.follower.eps:
            self.landed_step = t
            self.deck_offset = x[:3] - lead.pos[0]
        return self.landed_step is not None

    def _constraints(self, t: int, x: np.ndarray, x_meas: np.ndarray, lead: Track,
                     own_pos: np.ndarray | None) -> tuple:
        """Every neighbour's constraint points and radii (n, N, nf, 3), (n, N, nf), the
        platform centre at the points, each neighbour's source, and whether a neighbour known
        from measurements only is near (then no promise is kept this step)."""
        N, sf = self.N, self.cfg.safety
        nf = len(self.ocp.fractions)
        centre = hermite_points(lead.pos, lead.vel, self.ocp.fractions, self.dt)[..., :2]
        nb_pos = np.zeros((len(self.neighbours), N, nf, 3))
        nb_rad = np.zeros((len(self.neighbours), N, nf))
        sources: dict[str, str] = {}
        tracked: list[tuple[int, Track]] = []  # the neighbours constrained along a track
        # which of them are avoided over the whole horizon: predicted by their failsafe's law,
        # or resting on the deck (a plan's points or an EKF set that far would not be tight)
        whole: list[bool] = []
        free = False
        for j, (name, (tr, src)) in enumerate(zip(self.neighbours, self.neighbour_tracks(t),
                                                  strict=True)):
            spot = None
            if src == "shift" and tr.age is not None and tr.age >= 2:
                # an old plan over the platform: the cell between our spots, if it binds
                # less than the plan's spread
                spot = self._spot_cell(name, x_meas, tr, lead, centre, tr.age)
                if spot is None:
                    tr, src = self._outlived(name, tr, t) or (tr, src)
                else:
                    src = "spot"
            sources[name] = src
            if spot is not None or (src == "ekf" and sf.unheard == "cell"):
                # known from measurements only: keep to my side of our buffered bisector
                cell = spot or self._spot_cell(name, x_meas, tr, lead, centre)
                if cell is None:
                    buffer = self.budget.cell_buffer() + np.sqrt(chi2_scale(sf.p) * tr.lam[0])
                    c_cell, rad = cell_sphere(x_meas[:3], tr.pos[0], buffer, sf.c_z,
                                              sf.keep_right)
                else:
                    c_cell, rad = cell
                nb_pos[j] = c_cell
                # over the first steps only: the cell is redrawn at every step, and holding
                # the whole horizon inside today's cell would stall the approach
                nb_rad[j] = np.where(np.arange(N) < sf.cell_steps, rad, 0.0)[:, None]
                if np.linalg.norm(tr.pos[0] - x_meas[:3]) <= self._free_range:
                    free = True
                continue
            tracked.append((j, tr))
            whole.append(src in ("brake", "flyout", "deck"))
        if tracked:  # all at once: 23 neighbours' points and radii in a few array operations
            idx = [j for j, _ in tracked]
            nb_pos[idx], nb_rad[idx] = self._radii(x, [tr for _, tr in tracked], own_pos,
                                                   np.asarray(whole))
        return nb_pos, nb_rad, centre, sources, free

    def _solve(self, t: int, x: np.ndarray, xref: np.ndarray, centre: np.ndarray,
               nb_pos: np.ndarray, nb_rad: np.ndarray, u_prev: np.ndarray | None,
               promise: dict) -> tuple[Solution, FollowerOCP, int]:
        """The OCP over the selected neighbours (grown to all when one left out would
        bind), solved on or cold while it ran out of iterations and the step has time."""
        cfg = self.cfg
        ocp, s_pos, s_rad, relevant, unverified = self._select(t, x, nb_pos, nb_rad)
        sol = ocp.solve(x, xref, centre, s_pos, s_rad, u_prev=u_prev, **promise)
        if unverified is not None and not (sol.ok and self._keeps(sol.states, unverified[0])):
            # a neighbour left out would bind (or the solve failed): the full problem after all
            self.selection.escalated += 1
            first = sol
            ocp, s_pos, s_rad = self._grow(nb_pos, nb_rad, unverified[1])
            sol = ocp.solve(x, xref, centre, s_pos, s_rad, u_prev=u_prev, **promise)
            sol = _after(first, sol)
        # On a wall clock a retry that cannot finish before the deadline only makes the
        # step late; in lockstep the rule must not depend on time (runs are reproducible).
        retry_budget = (RETRY_BUDGET_FRAC * cfg.runtime.deadline_frac * self.dt
                        if cfg.runtime.clock == "realtime"
                        else float("inf"))

        def again(sol: Solution, cold: bool) -> Solution:
            if cold:
                ocp.reset_warm_start()
            elif not ocp.resume():
                return sol
            return _after(sol, ocp.solve(x, xref, centre, s_pos, s_rad, u_prev=u_prev,
                                         **promise))

        # A solve that ran out of iterations is solved on from where it stopped (the
        # iterations restart the barrier: a stalled dual tail often converges then); then
        # once cold (a warm start can mislead the solver after the constraints moved, a cell
        # turns, a neighbour swerves), solved on too. The sequential first iteration, a
        # handshake before the fleet moves, gets more (a first plan is the promise every
        # later one keeps).
        resumes = cfg.solver.first_resumes if t == 0 else cfg.solver.resumes
        for cold in [False] * resumes + [True] + [False] * resumes:
            if sol.ok or sol.solve_s >= retry_budget:
                break
            sol = again(sol, cold)
        return sol, ocp, relevant

    def _start(self, t: int, x: np.ndarray) -> np.ndarray:
        """The state the OCP plans from: the measured one, or, under an autopilot, the
        plan's own (nominal) state.

        An autopilot flies x̂*(1|t) with its own controllers, and its vehicle is off the
        MPC's model by a tracking error that its controllers keep bounded: planning from
        the plan's own state keeps the plans consistent (the last plan, shifted, is a
        candidate of the next: no start drift), and the bound on how far the vehicle is
        from its plan (`autopilot.tracking_m`) sizes the separation budget. A vehicle found
        farther than that from its plan is planned from where it is (re-anchored, counted).
        """
        if (self.cfg.plant.kind != "autopilot" or self.sent is None
                or not self.cfg.safety.compat):
            return x
        step, states = self.sent
        if t - step != 1:
            return x
        nominal = states[1].copy()
        gap = float(np.linalg.norm(nominal[models.QPOS] - x[models.QPOS]))
        bound = float(self.budget.slip(np.linalg.norm(states[1, models.QVEL]
                                                      - states[0, models.QVEL]) / self.dt))
        if gap > bound:
            self.reanchored += 1
            log.info("%s: step %d: %.2f m from its plan (tracking bound %.2f m): planned "
                     "from its measured state", self.name, t, gap, bound)
            return x
        return nominal

    def _spot_cell(self, name: str, x: np.ndarray, track: Track, lead: Track,
                   centre: np.ndarray, age: int | None = None,
                   own: np.ndarray | None = None) -> tuple[np.ndarray, float] | None:
        """On the deck, a cell between our landing spots instead of between our positions.

        Two followers that cannot hear each other settle side by side on spots 1.5 m apart,
        but a cell drawn between their estimated positions carries both estimates' errors
        and does not leave them room. When both are over the platform and each is on its
        own spot's side of the plane bisecting the two spots, they keep to those sides
        instead: the plane is known to both but for their estimates of the platform, so its
        buffer carries the platform estimate's share alone. It moves with the platform over
        the horizon (centre: (N, nf, 2) platform positions at the constraint points).
        None where the rule does not apply (the positions' cell is used), or, against a plan
        of `age`, where the plan's spread is the tighter bound.
        """
        sf, pc = self.cfg.safety, self.cfg.platform
        other = self._spots.get(name)
        if other is None or not np.any(other != self.spot):
            return None
        axis = (self.spot - other)[:2]
        n = np.array([axis[0], axis[1], 0.0]) / np.linalg.norm(axis)
        mid = 0.5 * (self.spot + other)
        plat = lead.pos[0]
        mine = float(n @ (x[models.QPOS] - plat - mid))
        theirs = float(-n @ (track.pos[0] - plat - mid))
        over = [np.hypot(*(p - plat)[:2]) <= pc.radius for p in (x[models.QPOS], track.pos[0])]
        if mine < 0.0 or theirs < 0.0 or not all(over):
            self._spot_pairs.discard(name)
            return None
        # the platform estimate's share at every constraint point (it grows with the
        # lookahead), the larger of a step's two ends
        lam = np.maximum(lead.lam[:-1], lead.lam[1:])[:, None]
        share = np.sqrt(chi2_scale(sf.p) * lam)
        if age is not None and float(self.budget.spread(age, np.array(1.0))) <= share[0, 0]:
            return None  # the plan's tube is the tighter bound
        buffer = self.budget.cell_buffer() + share
        # The planes keep the pair apart by the sum of the two offsets: a pair enters the
        # rule only when both are beyond the buffer (theirs by my estimate, its error
        # added), so that sum is at least R with the budget's terms; once in, a drift
        # inside the buffer is held where it stands (the budget's own terms cover it)
        if name not in self._spot_pairs:
            seen = float(np.sqrt(chi2_scale(sf.p) * track.lam[0]))
            if mine < buffer[0, 0] or theirs < buffer[0, 0] + seen:
                return None
            self._spot_pairs.add(name)
        pts = np.zeros((*centre.shape[:-1], 3))
        pts[..., :2] = centre
        # already inside the buffer: the plane where I stand, or where I promised to be at
        # each point (I may not come closer; the cell never asks me to break my promise)
        held = mine if own is None else (own - pts - mid) @ n
        offset = np.minimum(buffer, held - 0.01)[..., None]
        return plane_sphere(n, pts + mid + offset * n, sf.c_z)

    def _promise(self, t: int) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The plan broadcast last at this step's constraint points, (N, nf, 3), and how far
        from it the new plan may be, (N, nf) m (the compatibility radius; unbound where the
        old plan ends). None before the first plan."""
        if self.sent is None or not self.cfg.safety.compat:
            return None, None
        step, states = self.sent
        b = t - step
        if b < 0 or b >= self.N:
            return None, None
        old = np.vstack([states[b:], np.repeat(states[-1:], b, 0)])
        pos = hermite_points(old[:, models.QPOS], old[:, models.QVEL], self.ocp.fractions,
                             self.dt)
        # the old plan reaches old step N-1, i.e. this plan's step N-1-b
        covered = self._taus + b <= self.N
        return pos, np.where(covered, self.budget.compat(self._taus), UNBOUND)

    def _radii(self, x: np.ndarray, tracks: list[Track], own_pos: np.ndarray | None,
               whole: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The constraint points (n, N, nf, 3) and collision radii (n, N, nf) against
        neighbours followed along a track (a plan, shifted, or predicted).

        A point from a plan of age a is avoided by the separation budget's radius for that
        age; a point from the EKF by the same budget without the plan terms plus its
        tightening sqrt(s lambda_max(P)), and not at all beyond `safety.predicted_steps`
        (its set would swallow the platform; the receding horizon replans). A neighbour whose
        controller died is predicted by its failsafe's own law, not as a free flight, from a
        settled estimate, and one resting on the deck rides it: those (`whole`) are avoided
        over the whole horizon.
        """
        sf, N, bud = self.cfg.safety, self.N, self.budget
        fr, taus = self.ocp.fractions, self._taus
        pos = hermite_points(np.stack([tr.pos for tr in tracks]),
                             np.stack([tr.vel for tr in tracks]), fr, self.dt)
        predicted = np.stack([tr.predicted for tr in tracks])
        lam_k = np.stack([tr.lam for tr in tracks])
        # a step is predicted when either of its end points comes from the EKF
        pred = np.logical_or(predicted[:, :-1], predicted[:, 1:])
        lam = np.where(pred & sf.tighten, np.maximum(lam_k[:, :-1], lam_k[:, 1:]), 0.0)
        far = pred & (np.arange(N) >= sf.predicted_steps)
        if whole is not None:
            far &= ~np.asarray(whole, bool)[:, None]
        chord = self._chords(x, tracks, pos, own_pos, ~far)
        acc_own, acc_nb = self._accelerations(tracks)
        rad = np.empty(pos.shape[:3])
        for age in {tr.age for tr in tracks}:
            sel = [i for i, tr in enumerate(tracks) if tr.age == age]
            plan = bud.radius(age, taus, chord[sel], acc_own, acc_nb[sel])
            ekf = bud.radius(None, taus, chord[sel], acc_own) + np.sqrt(
                chi2_scale(sf.p) * lam[sel])[:, :, None]
            rad[sel] = np.where(pred[sel][:, :, None], ekf, plan)
        return pos, np.where(far[:, :, None], 0.0, rad)

    def _accelerations(self, tracks: list[Track]) -> tuple[np.ndarray, np.ndarray]:
        """The accelerations (m/s^2) this follower's last plan, (N, 1), and each
        neighbour's track, (n, N, 1), ask for in every step: what an autopilot's tracking
        bound grows with (nothing to compute on the direct plant)."""
        n, N = len(tracks), self.N
        if self.budget.track <= 0.0:
            return np.zeros((N, 1)), np.zeros((n, N, 1))
        vel = np.stack([tr.vel for tr in tracks])
        acc_nb = np.linalg.norm(np.diff(vel, axis=1), axis=-1)[..., None] / self.dt
        return self._own_accelerations(), acc_nb

    def _own_accelerations(self) -> np.ndarray:
        """The accelerations (m/s^2) this follower's last plan asks for in every step of
        this one's horizon, (N, 1) (the last step's repeated past its end; 0 before it)."""
        N = self.N
        if self.sent is None:
            return np.zeros((N, 1))
        step, states = self.sent
        b = min(max(self._t_now - step, 0), N)
        v = np.vstack([states[b:, models.QVEL], np.repeat(states[-1:, models.QVEL], b, 0)])
        return np.linalg.norm(np.diff(v, axis=0), axis=-1)[:, None] / self.dt

    def _funnel_slip(self) -> np.ndarray | None:
        """How far an autopilot's vehicle may be from this plan at every constraint point,
        (N, nf) m, by which the funnel is kept across the ground; None on the direct plant
        (its drift is a few millimetres)."""
        if self.budget.track <= 0.0 or not self.cfg.safety.compat:
            return None
        slip = self.budget.own(self._taus, self._own_accelerations())
        return np.broadcast_to(slip, self._taus.shape).copy()

    def _chords(self, x: np.ndarray, tracks: list[Track], pos: np.ndarray,
                own_pos: np.ndarray | None, steps: np.ndarray) -> np.ndarray:
        """The relative displacement between consecutive constraint points against each
        neighbour, (n, N, nf) m, the larger of a point's two segments (a segment to a point
        of a step that is not constrained, `steps` (n, N) False, does not count).

        From the old plans (this follower's last broadcast one, the neighbour's track),
        widened at both ends by how far each may have left them when the segment is flown
        (the compatibility radius and the neighbour's spread within one step: the dip is
        sized for the step in which it is flown, as every later step sizes its own);
        without an own plan, by this follower's speed bound.
        """
        n, bud, fc = len(tracks), self.budget, self.cfg.follower
        fr = np.asarray(self.ocp.fractions)
        pts = pos.reshape(n, -1, 3)
        start = np.stack([tr.pos[0] for tr in tracks])[:, None]
        nb_path = np.concatenate([start, pts], axis=1)  # (n, 1 + N nf, 3)
        if own_pos is None:
            v_max = math.hypot(fc.vxy_max, fc.vxy_max, max(-fc.vz_min, fc.vz_max))
            seg = np.linalg.norm(np.diff(nb_path, axis=1), axis=-1) + v_max * bud.h
        else:
            own = np.concatenate([x[None, models.QPOS], own_pos.reshape(-1, 3)])
            seg = np.linalg.norm(np.diff(own[None] - nb_path, axis=1), axis=-1)
            seg = seg + 2.0 * float(bud.compat(fr).max())
        wide = np.array([2.0 * float(bud.spread(tr.age, fr).max()) if tr.age is not None
                         else 0.0 for tr in tracks])
        seg = seg + wide[:, None]
        on = np.repeat(steps, pos.shape[2], axis=1)  # (n, N nf) per point
        nxt = np.where(np.concatenate([on[:, 1:], on[:, -1:] & False], axis=1),
                       np.concatenate([seg[:, 1:], seg[:, -1:]], axis=1), 0.0)
        return np.maximum(seg, nxt).reshape(n, self.N, -1)

    def _injected(self, sol: Solution) -> Solution:
        """solver.inject_*: turn this solve into a failure or an overrun (tests of the
        fallback ladder); two draws per solve whatever the outcome, for reproducibility."""
        sc = self.cfg.solver
        u_fail, u_time = self._inject.random(2)
        if u_time < sc.inject_timeouts:
            self.injected["timeout"] += 1
            if self.cfg.runtime.clock == "realtime":
                time.sleep(self.cfg.runtime.deadline_frac * self.dt)  # the overrun is real
            return dataclasses.replace(sol, status=STATUS_FAILED,
                                       solver_status="injected timeout")
        if u_fail < sc.inject_failures:
            self.injected["failure"] += 1
            return dataclasses.replace(sol, status=STATUS_FAILED,
                                       solver_status="injected failure")
        return sol

    def _select(self, t: int, x: np.ndarray, nb_pos: np.ndarray, nb_rad: np.ndarray
                ) -> tuple[FollowerOCP, np.ndarray, np.ndarray, int,
                           tuple[list[int], list[int]] | None]:
        """The OCP to solve, its slots, the number of neighbours whose constraints can bind,
        and (left out, all of those) when only the K nearest of them fill the slots.

        With every neighbour in a slot (n <= K) the problem is the full one, untouched.
        Otherwise the relevant neighbours fill the K slots (unused slots: radius 0). When more
        than K are relevant, the K nearest the previous plan fill them (`selection.ranked`)
        and `step` checks the solution against the others: one that would come within its
        radius (plus the selection margin) sends the step to the full-size OCP
        (`selection.escalated`), as does having no previous plan (`selection.grown`). A
        relevant neighbour is never dropped from a plan it could bind.
        """
        n = nb_pos.shape[0]
        st = self.selection
        st.steps += 1
        if n <= self.slots:
            st.relevant_max = max(st.relevant_max, n)
            return self.ocp, nb_pos, nb_rad, n, None
        nf, dt = len(self.ocp.fractions), self.dt
        taus = dt * (np.arange(self.N)[:, None] + np.asarray(self.ocp.fractions)[None, :])
        lo, hi = reach_box(x, self.cfg, taus.ravel())
        gaps = neighbour_gaps(lo, hi, nb_pos, nb_rad, self.cfg.safety.c_z)
        chosen, over = select_neighbours(gaps, self.slots)
        st.relevant_max = max(st.relevant_max, len(chosen))
        st.skipped += n - len(chosen)
        unverified = None
        if over:
            keep = self._nearest_my_plan(t, chosen, nb_pos, nb_rad)
            if keep is None:
                ocp, pos, rad = self._grow(nb_pos, nb_rad, chosen)
                return ocp, pos, rad, len(chosen), None
            # the K of them nearest my previous plan; the plan is then checked against the
            # others (`_keeps`), and the full problem solved when one of them would bind
            st.ranked += 1
            unverified = ([j for j in chosen if j not in keep], chosen)
        else:
            keep = chosen
        self._switch(self.ocp, (self.slots, tuple(keep)))
        pos = np.full((self.slots, self.N, nf, 3), FAR)
        rad = np.zeros((self.slots, self.N, nf))
        pos[: len(keep)], rad[: len(keep)] = nb_pos[keep], nb_rad[keep]
        return self.ocp, pos, rad, len(chosen), unverified

    def _grow(self, nb_pos: np.ndarray, nb_rad: np.ndarray, chosen: list[int]
              ) -> tuple[FollowerOCP, np.ndarray, np.ndarray]:
        """The full-size OCP with the `chosen` neighbours' constraints (the others radius 0)."""
        n, st = nb_pos.shape[0], self.selection
        if st.grown == 0:
            log.info("%s: %d neighbours can bind, more than safety.neighbour_slots = %d: "
                     "solving the full %d-neighbour OCP", self.name, len(chosen),
                     self.slots, n)
        self.prepare_full()
        st.grown += 1
        # every neighbour keeps its own slot here, so the multipliers stay meaningful as
        # neighbours come into reach or leave it; those out of reach get radius 0
        rad = np.where(np.isin(np.arange(n), chosen)[:, None, None], nb_rad, 0.0)
        self._switch(self._full, (n,))
        assert self._full is not None
        return self._full, nb_pos, rad

    def _nearest_my_plan(self, t: int, chosen: list[int], nb_pos: np.ndarray,
                         nb_rad: np.ndarray) -> list[int] | None:
        """The `slots` of the `chosen` neighbours that come nearest my previous plan (shifted
        to step t), in index order; None without a plan to rank by."""
        shifted = None if self.prev is None else shifted_plan(self.prev[1], self.prev[2],
                                                              t - self.prev[0])
        if shifted is None:
            return None
        gaps = self._clearances(shifted[0], nb_pos[chosen], nb_rad[chosen])
        return sorted(chosen[j] for j in np.argsort(gaps, kind="stable")[: self.slots])

    def _clearances(self, states: np.ndarray, nb_pos: np.ndarray,
                    nb_rad: np.ndarray) -> np.ndarray:
        return neighbour_clearances(states, nb_pos, nb_rad, self.ocp.fractions, self.dt,
                                    self.cfg.safety.c_z)

    def _keeps(self, states: np.ndarray, rest: list[int]) -> bool:
        """Whether a plan keeps clear of the left-out neighbours' constraints by the selection
        margin (which covers the OCP's Taylor points against these Hermite ones): then none of
        them is active and the plan is the full problem's optimum too."""
        nb_pos, nb_rad, _ = self._nb
        gaps = self._clearances(states, nb_pos[rest], nb_rad[rest])
        return bool(np.all(gaps >= self.cfg.safety.selection_margin))

    @property
    def problems(self) -> list[FollowerOCP]:
        """The problems built so far: the slots' one, and the full-size one once built."""
        return [self.ocp] if self._full is None else [self.ocp, self._full]

    def prepare_full(self) -> None:
        """Build the full-size OCP (every neighbour a slot) now, if it can ever be needed;
        otherwise it is built the first time more neighbours can bind than there are
        slots."""
        if self._full is None and len(self.neighbours) > self.slots:
            self._full = FollowerOCP(self.cfg, len(self.neighbours))

    def _switch(self, ocp: FollowerOCP, key: tuple) -> None:
        """Another problem than the last solve's: keep the primal plan, not the multipliers."""
        if key == self._active:
            return
        prev = self.ocp if len(self._active) == 2 else self._full
        guess = None if prev is None else getattr(prev, "_guess", None)
        ocp.reset_warm_start()
        getattr(ocp, "_main", ocp)._guess = guess  # a benchmark's wrapper holds the OCP
        self._active = key

    def _decide(self, t: int, x: np.ndarray, sol: Solution, err: float,
                sources: dict[str, str], common: dict) -> StepOutput:
        """The fallback ladder: the solution, else the shifted previous plan, else brake.

        A fallback plan is checked against this step's collision constraints: the first rung
        that keeps them all is flown. When none does (a neighbour's vehicle has left its
        plan: its autopilot's failsafe took it, two followers are squeezed), the clearest of
        the shifted plan, the braking plan and the failed solve's own inputs flown out is
        taken.
        """
        stats = {"solve_ms": sol.solve_s * 1e3, "solve_cpu_ms": sol.cpu_s * 1e3,
                 "iterations": sol.iterations,
                 "solver_status": sol.solver_status, "max_slack": sol.max_slack,
                 "compat_slack": sol.compat_slack,
                 "landing_error": err, "sources": sources, **common}
        if sol.ok and np.all(np.isfinite(sol.u0)):
            self.prev = (t, sol.states, sol.inputs)
            return StepOutput(sol.status, self._clip(sol.u0), sol.states,
                              inputs=self._clip(sol.inputs), **stats)
        limit = self.cfg.solver.max_shift_steps
        if any(v == "ekf" for k, v in sources.items() if k != LEADER):
            # a plan is checked against a neighbour known only from measurements over its
            # first cell_steps: past those it is not flown blind, the vehicle brakes
            limit = min(limit, self.cfg.safety.cell_steps - 1)
        ladder: list[tuple[str, np.ndarray, np.ndarray]] = []
        if self.prev is not None and t - self.prev[0] <= limit:
            shifted = shifted_plan(self.prev[1], self.prev[2], t - self.prev[0])
            if shifted is not None:
                states, inputs = shifted
                states = states.copy()
                states[0] = x
                ladder.append((MODE_SHIFTED, states, self._clip(inputs)))
        states, inputs = brake_plan(x, self.N, self.dt, self.ocp.quad, self.cfg.follower)
        ladder.append((MODE_BRAKE, states, self._clip(inputs)))
        if np.all(np.isfinite(sol.inputs)):
            inputs = self._clip(sol.inputs)
            ladder.append((MODE_ITERATE, rollout(x, inputs, self.dt, self.ocp.quad), inputs))
        gaps = [self._margin(st) for _, st, _ in ladder]
        safe = [k for k, g in enumerate(gaps) if g >= 0.0 and ladder[k][0] != MODE_ITERATE]
        pick = safe[0] if safe else int(np.argmax(gaps))
        mode, states, inputs = ladder[pick]
        if mode != MODE_SHIFTED:
            self.prev = (t, states, inputs)
        if not safe:
            log.warning("%s: step %d: no fallback keeps the constraints (clearances %s m); "
                        "flying %s", self.name, t,
                        ", ".join(f"{m}={g:.2f}" for (m, _, _), g in zip(ladder, gaps,
                                                                          strict=True)), mode)
        return StepOutput(mode, inputs[0], states, inputs=inputs, **stats)

    def _margin(self, states: np.ndarray) -> float:
        """How well a plan (N+1, 9) keeps this step's constraints, m: the least of its
        collision clearance and its funnel margin h_C (>= 0: both kept)."""
        if not hasattr(self, "_nb"):
            return float("inf")
        nb_pos, nb_rad, centre = self._nb
        fr, pc = self.ocp.fractions, self.cfg.platform
        gap = clearance(states, nb_pos, nb_rad, fr, self.dt, self.cfg.safety.c_z)
        pts = hermite_points(states[:, models.QPOS], states[:, models.QVEL], fr, self.dt)
        funnel = float(np.min(h_c(pts, centre, pc.h_s, pc.beta, pc.radius)))
        return min(gap, funnel)

    def _clip(self, u: np.ndarray) -> np.ndarray:
        return np.clip(u, self.ocp.ulo, self.ocp.uhi)
