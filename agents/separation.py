"""The separation budget: every radius a follower's constraints use, derived from bounds.

Two followers replanning in parallel each avoid the other's *last received* plan, not the
plan the other flies. Three things make the distance they actually keep provable (the
argument, its assumptions and what happens when a plan is lost: docs/CONCEPTS.md, "Why two
followers keep R"):

1. **Compatibility.** A follower's new plan stays within `compat(tau)` of the plan it
   broadcast one step before, at every constraint point. The radius is what the plant can
   force on it: the start state's drift from the plan over one step (the disturbance bound),
   flown out with the old inputs, so that the old plan itself, flown from the drifted start,
   always keeps the promise (the constraint can always be met).
2. **Inflation.** A neighbour's plan of age a may have moved, by the time it is flown, by the
   sum of a compatibility radii along the way (`inflation`): it is avoided by that much more.
3. **What lies between the samples.** Each follower's constraint points are approximations
   of its true path (the OCP's Taylor points; the neighbours' cubic Hermite points), and the
   distance between two constraint points can dip below its value at both (`dip`).

Every term is a bound computed from the configuration (disturbance bound, input and tilt
limits, time constants); none is a tuned margin. `safety.margin` is added on top, for a user
who wants more.

Times `tau` are in control steps from the current step (the constraint points of step k lie
at k + fraction). All distances are in the C-scaled space of the collision constraint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agents import models
from agents.config import Config

__all__ = ["Budget", "budget"]


@dataclass(frozen=True)
class Budget:
    """The terms of the separation budget (m, m/s, s)."""

    R: float  # the distance to keep
    dt: float  # control step
    h: float  # time between two constraint points
    drift_p: float  # a vehicle's position drift from its plan over one step
    drift_v: float  # its velocity drift over one step
    point: float  # the OCP's inner constraint point to the model path
    hermite: float  # a plan's Hermite points (what the neighbours draw) to the model path
    same_points: bool  # the OCP's inner points are the Hermite points themselves
    curvature: float  # a pair's relative path to its chord between two constraint points
    track: float  # an autopilot's vehicle to its plan at rest (0: the direct plant: drift)
    track_per_acc: float  # and per m/s^2 of the plan's acceleration (s^2)
    nested: int  # lookahead steps over which every replanning still to come is counted
    settle: float  # steps after which a drifted start's velocity error is nulled
    margin: float  # safety.margin, on top
    enabled: bool = True  # safety.compat: false gives the paper's radius R + margin alone

    def slip(self, acc: np.ndarray | float = 0.0) -> np.ndarray | float:
        """An autopilot's tracking error: how far its vehicle may be from the plan it
        flies, growing with the acceleration `acc` (m/s^2) the plan asks for (0 on the
        direct plant)."""
        return self.track + self.track_per_acc * np.abs(acc) if self.track > 0 else 0.0 * acc

    def compat(self, tau: np.ndarray) -> np.ndarray:
        """How far a new plan may be from the last broadcast one at tau (> 0), m.

        The old plan flown from the drifted start, its velocity error nulled once the
        attitude has turned (`settle` steps: a correction of drift_v over that time, a few
        hundredths of the tilt authority), stays within drift_p + drift_v min(tau, settle)
        dt of it (so that path keeps the promise); under an autopilot the new plan starts on
        the old one (`FollowerAgent._start`), so the old one shifted keeps it exactly and
        the tracking error is the vehicle's alone (`flown`), not the plan's; with Taylor
        inner points, their error and the Hermite points' come on top at the inner points.
        """
        tau = np.asarray(tau, float)
        extra = 0.0 if self.same_points else self.point + self.hermite
        return (self.drift_p + self.drift_v * np.minimum(tau, self.settle)
                * self.dt + np.where(_inner(tau), extra, 0.0))

    def flown(self, tau: np.ndarray, acc: np.ndarray | float = 0.0) -> np.ndarray:
        """A vehicle's true position to the plan it flies, at tau within the step: the
        drift from the step's start, or an autopilot's tracking bound, which grows with the
        acceleration `acc` (m/s^2) the plan asks for there."""
        f = _frac(tau)
        return self.slip(acc) + f * 0.0 if self.track > 0 else self.drift_p * f * f

    def own(self, tau: np.ndarray, acc: np.ndarray | float = 0.0) -> np.ndarray:
        """A follower's true position to its own constraint point at tau."""
        tau = np.asarray(tau, float)
        return self.flown(tau, acc) + np.where(_inner(tau), self.point, 0.0)

    def spread(self, age: int, tau: np.ndarray, acc: np.ndarray | float = 0.0) -> np.ndarray:
        """How far a neighbour's true position at tau may be from its plan of `age` steps.

        The point lies in step s (= ceil(tau) - 1) at fraction f (a node ends its step, f =
        1). Between the plan's making and the flight of step s the neighbour plans anew
        age + s times, each time with the point f + m steps ahead (m = age + s - 1 ... 0),
        and each new plan stays within compat(f + m) of the one before; then it flies the
        last one, off it by its drift and its point's error. Over the first `nested` steps
        every replanning to come is counted, so the set a point must avoid only shrinks as
        it comes closer (the plan flown one step later still keeps it); beyond, as many as
        at step `nested`.
        """
        tau = np.asarray(tau, float)
        f = _frac(tau)
        s = np.ceil(tau - 1e-9) - 1.0
        n = age + np.minimum(s, self.nested)
        inner = _inner(tau)
        # the plans in between: the sum over m < n of compat(f + m), in closed form (compat
        # is affine in tau); with Taylor inner points each plan's Taylor and Hermite points
        # differ too, once more per plan but the first
        # sum over m < n of min(f + m, settle) in closed form: the first k terms below it
        k = np.clip(np.ceil(self.settle - f), 0, n)
        lead = k * f + k * (k - 1) / 2.0 + (n - k) * self.settle
        between = n * self.drift_p + self.drift_v * self.dt * lead
        # under an autopilot too: each plan starts on the one before (not where the vehicle
        # is), so the tracking error does not pile up over the replannings; it is counted
        # once, for the plan flown (`flown`)
        if not self.same_points:
            between = between + np.where(inner, (2 * n - 1).clip(0) * (self.point
                                                                         + self.hermite), 0)
        # the plan it flies, to its true path: its drift, and the error of the point it
        # constrained (the Hermite point of a plan it flies unchanged, n = 0)
        last = np.where(n > 0, self.point, self.hermite)
        return between + self.flown(tau, acc) + np.where(inner, last, 0.0)

    def dip(self, rho: np.ndarray, chord: np.ndarray) -> np.ndarray:
        """How far the distance may dip between two constraint points that both keep rho,
        for a relative displacement `chord` between them: the straight chord's sag plus
        the curvature of both paths."""
        rho = np.asarray(rho, float)
        half = np.minimum(0.5 * np.asarray(chord, float), rho)
        return rho - np.sqrt(rho * rho - half * half) + self.curvature

    def radius(self, age: int | None, tau: np.ndarray, chord: np.ndarray,
               acc_own: np.ndarray | float = 0.0, acc_nb: np.ndarray | float = 0.0
               ) -> np.ndarray:
        """The collision radius against a neighbour's plan of `age` at tau; age None: a
        predicted point, whose spread the caller adds (the EKF's tightening). acc_own and
        acc_nb: the accelerations both plans ask for there (an autopilot's tracking bound
        grows with them)."""
        tau = np.asarray(tau, float)
        if not self.enabled:
            return np.full(np.broadcast_shapes(tau.shape, np.shape(chord)), self.R + self.margin)
        other = self.spread(age, tau, acc_nb) if age is not None else np.zeros_like(tau)
        rho = self.R + self.margin + self.own(tau, acc_own) + other
        return rho + self.dip(rho, chord)

    def cell_buffer(self) -> float:
        """A buffered Voronoi cell's half-width without the EKF's share: half the distance
        to keep, plus how far this follower's true path may stray from its constraint
        points towards the plane (its worst point's drift and approximation, and its own
        path's curvature between two points). The neighbour keeps the same to its side."""
        if not self.enabled:
            return 0.5 * (self.R + self.margin)
        worst = float(np.max(self.own(np.array([0.5, 1.0]))))
        return 0.5 * (self.R + self.margin) + worst + 0.5 * self.curvature


def _frac(tau: np.ndarray) -> np.ndarray:
    """A point's fraction of its step, in (0, 1] (a node ends its step)."""
    tau = np.asarray(tau, float)
    return tau - (np.ceil(tau - 1e-9) - 1.0)


def _inner(tau: np.ndarray) -> np.ndarray:
    return _frac(tau) < 1.0 - 1e-9


def _acc_bounds(cfg: Config) -> tuple[float, float]:
    """(|acceleration|, |jerk|) bounds of the OCP's quadrotor model, m/s^2 and m/s^3."""
    fc, qp = cfg.follower, models.QuadParams()
    t_max = fc.thrust_max_g * qp.g
    tilt = math.acos(math.cos(fc.tilt_max) ** 2)  # roll and pitch both at their bound
    thrusts = (fc.thrust_min_g * qp.g, t_max)
    acc = max(math.sqrt(T * T - 2 * T * qp.g * math.cos(tilt) + qp.g * qp.g) for T in thrusts)
    acc += max(qp.drag) * max(fc.vxy_max, -fc.vz_min, fc.vz_max)
    # the thrust is held through a step, so the jerk is the thrust vector's turning: the
    # attitude's first-order response to its reference, and the yaw rate
    rate = (max(qp.k_phi, qp.k_theta) * fc.tilt_max + fc.tilt_max) / min(qp.tau_phi,
                                                                          qp.tau_theta)
    turn = math.sqrt(2.0) * rate + fc.yaw_rate_max * math.sin(tilt)
    return acc, t_max * turn


def _snap_bound(cfg: Config) -> float:
    """|d^4 p / dt^4| of the model within a step, m/s^4 (the Hermite points' error)."""
    fc, qp = cfg.follower, models.QuadParams()
    tau = min(qp.tau_phi, qp.tau_theta)
    rate = (max(qp.k_phi, qp.k_theta) * fc.tilt_max + fc.tilt_max) / tau
    ang_acc = rate / tau
    return fc.thrust_max_g * qp.g * (math.sqrt(2.0) * ang_acc + 2.0 * rate * rate
                                     + fc.yaw_rate_max * rate)


def _settle_steps(cfg: Config) -> float:
    """Steps until a follower has nulled a drifted start's velocity error: its attitude
    turns in two time constants, then one step of a correction of drift_v / dt (a few
    hundredths of the tilt authority)."""
    qp = models.QuadParams()
    return 2.0 * max(qp.tau_phi, qp.tau_theta) / cfg.scenario.dt + 1.0


def budget(cfg: Config) -> Budget:
    """The separation budget of a configuration (module docstring)."""
    sc, sf, dc = cfg.scenario, cfg.safety, cfg.disturbance
    dt, nf = sc.dt, sf.intersample
    h = dt / nf
    # the plant's acceleration disturbance, bounded per axis
    a_d = math.sqrt(3.0) * dc.quad_bound if dc.enabled else 0.0
    acc, jerk = _acc_bounds(cfg)
    hermite = dt ** 4 / 384.0 * _snap_bound(cfg)
    point = {1: 0.5 * acc * h * h, 2: jerk * h ** 3 / 6.0}.get(sf.intersample_order, hermite)
    return Budget(R=sf.R, dt=dt, h=h, drift_p=0.5 * a_d * dt * dt, drift_v=a_d * dt,
                  point=point, hermite=hermite, same_points=sf.intersample_order == 3,
                  curvature=2.0 * (acc + a_d) * h * h / 8.0,
                  track=cfg.autopilot.tracking_m if cfg.plant.kind == "autopilot" else 0.0,
                  track_per_acc=cfg.autopilot.tracking_per_acc_s2,
                  nested=sf.compat_steps, settle=_settle_steps(cfg),
                  margin=sf.margin, enabled=sf.compat)
