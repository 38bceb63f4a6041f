"""The data collection D_i(t) and the shift-and-predict merge (paper eq. 14, REFERENCE §4).

Agent i keeps the newest trajectory each neighbour j broadcast. At step t, with j's last plan
computed at t_a = t - k, it uses the plan shifted by k steps where the plan still reaches and
the EKF prediction for the tail:

    z_j(l|t) = z_j(l + k | t_a)   for l < N - k
    z_j(l|t) = z_p,j(l | t)       for l >= N - k

(k = 0, a plan from this very step, covers the whole horizon). With k >= N - 1, nothing ever
received, or a plan older than ``max_age``, the EKF prediction is used alone. The tail comes
from the prediction made *now* at the same horizon index l (REFERENCE §4), which is the
freshest estimate available.

Pure computation: no I/O, no clocks.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from agents.predictor import (
    BOAT_POS,
    BOAT_PSI,
    BOAT_U,
    BOAT_V,
    Prediction,
    boat_world_velocity,
)

__all__ = [
    "FOLLOWER_POS",
    "FOLLOWER_VEL",
    "KIND_FOLLOWER",
    "KIND_LEADER",
    "PLAN_DIMS",
    "DataCollection",
    "ReceivedPlan",
    "Track",
    "positions_velocities",
    "shift_indices",
]

KIND_FOLLOWER = "follower"
KIND_LEADER = "leader"
# Follower plan state [p(3), v(3), phi, theta, psi]; leader (boat) plan state [x, y, psi, u, v, r].
PLAN_DIMS: dict[str, int] = {KIND_FOLLOWER: 9, KIND_LEADER: 6}
FOLLOWER_POS = slice(0, 3)
FOLLOWER_VEL = slice(3, 6)


def shift_indices(age: int | None, N: int, max_age: int | None = None) -> np.ndarray:
    """(N+1,) int: entry l is the index into the received plan to use at l, -1 for the EKF.

    ``age`` = k = t - t_a steps since the plan was computed (None: nothing received).
    k = 0 gives the whole plan; 0 < k < N - 1 gives plan[l + k] for l < N - k; k >= N - 1
    (no future points left beyond the current one), None, or k > max_age gives all -1.
    """
    if isinstance(N, bool) or int(N) != N or N < 1:
        raise ValueError(f"N must be a positive integer, got {N}")
    N = int(N)
    if max_age is not None and max_age < 0:
        raise ValueError(f"max_age must be non-negative or None, got {max_age}")
    idx = np.full(N + 1, -1, dtype=int)
    if age is None:
        return idx
    if isinstance(age, bool) or int(age) != age:
        raise ValueError(f"age must be an integer number of steps, got {age!r}")
    k = int(age)
    if k < 0:
        raise ValueError(f"age must be non-negative, got {k} (plan from a future step?)")
    if (max_age is not None and k > max_age) or k >= N - 1:
        return idx
    if k == 0:
        return np.arange(N + 1)
    idx[: N - k] = np.arange(k, N)
    return idx


@dataclass(frozen=True)
class ReceivedPlan:
    """A trajectory broadcast by another agent.

    ``step``: the control step at which the plan was computed (its row 0 is that step).
    ``kind``: "follower" (states (N+1, 9) = [p(3), v(3), phi, theta, psi], ENU m, m/s, rad)
    or "leader" (states (N+1, 6) = boat [x, y, psi, u, v, r], m, rad, m/s, rad/s).
    Validation against the horizon happens in :meth:`DataCollection.receive`.
    """

    sender: str
    step: int
    kind: str
    states: np.ndarray


def _validate_plan(plan: ReceivedPlan, N: int | None) -> np.ndarray:
    """Return plan.states as a float array after checking kind, shape and finiteness."""
    if plan.kind not in PLAN_DIMS:
        raise ValueError(f"plan from {plan.sender!r}: unknown kind {plan.kind!r}, "
                         f"expected one of {sorted(PLAN_DIMS)}")
    if isinstance(plan.step, bool) or not isinstance(plan.step, int | np.integer):
        raise ValueError(f"plan from {plan.sender!r}: step must be an int, got {plan.step!r}")
    try:
        states = np.asarray(plan.states, dtype=float)
    except (TypeError, ValueError) as err:
        raise ValueError(f"plan from {plan.sender!r}: states are not numeric ({err})") from err
    n = PLAN_DIMS[plan.kind]
    rows = states.shape[0] if states.ndim == 2 else -1
    if states.ndim != 2 or states.shape[1] != n or (N is not None and rows != N + 1):
        want = f"({N + 1}, {n})" if N is not None else f"(N+1, {n})"
        raise ValueError(f"plan from {plan.sender!r} ({plan.kind}): states shape "
                         f"{states.shape}, expected {want}")
    if not np.all(np.isfinite(states)):
        raise ValueError(f"plan from {plan.sender!r} (step {plan.step}): non-finite states")
    return states


def positions_velocities(plan: ReceivedPlan,
                         deck_height: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """ENU position (N+1, 3), m, and velocity (N+1, 3), m/s, of a plan's states.

    A boat plan is placed at the deck height with world velocity R(psi) [u, v] and zero
    vertical speed (the paper's z_l = [x_l, y_l, h_platform], REFERENCE §1).
    """
    return _positions_velocities(plan.kind, _validate_plan(plan, None), deck_height)


def _positions_velocities(kind: str, states: np.ndarray,
                          deck_height: float) -> tuple[np.ndarray, np.ndarray]:
    if kind == KIND_FOLLOWER:
        return states[:, FOLLOWER_POS].copy(), states[:, FOLLOWER_VEL].copy()
    n1 = states.shape[0]
    pos = np.empty((n1, 3))
    pos[:, :2] = states[:, BOAT_POS]
    pos[:, 2] = deck_height
    vel = np.zeros((n1, 3))
    vel[:, :2] = boat_world_velocity(states[:, BOAT_PSI], states[:, BOAT_U], states[:, BOAT_V])
    return pos, vel


@dataclass(frozen=True)
class Track:
    """What agent i believes about neighbour j over its horizon, k = 0..N (times t + k*dt).

    ``pos`` (N+1, 3) ENU m; ``vel`` (N+1, 3) ENU m/s; ``lam`` (N+1,) lambda_max of the
    position covariance (m^2) where predicted, 0 where from a received plan (a shared plan is
    what the neighbour will track, so no tightening); ``predicted`` (N+1,) bool, True where
    the point comes from the EKF prediction; ``age``: steps since the plan used was computed,
    None when the EKF alone is used.
    """

    pos: np.ndarray
    vel: np.ndarray
    lam: np.ndarray
    predicted: np.ndarray
    age: int | None


class DataCollection:
    """D_i(t): the newest plan per neighbour, merged with EKF predictions on demand.

    Plans are ordered by their ``step``: a plan that is not newer than the stored one (late
    or duplicated delivery) is rejected and counted in ``stale_rejected``. Plans the owner
    sent itself (pub/sub loops them back) are ignored and counted in ``own_ignored``.
    ``max_age`` (steps) drops a stored plan from use once it is older than that.
    """

    def __init__(self, owner: str, N: int, max_age: int | None = None) -> None:
        if isinstance(N, bool) or int(N) != N or N < 1:
            raise ValueError(f"N must be a positive integer, got {N}")
        if max_age is not None and max_age < 0:
            raise ValueError(f"max_age must be non-negative or None, got {max_age}")
        self.owner = owner
        self.N = int(N)
        self.max_age = max_age
        self._plans: dict[str, ReceivedPlan] = {}
        # per step a follower merges every neighbour's plan: the shift pattern of an age and
        # a stored plan's positions and velocities are worked out once
        self._shifts: dict[int | None, np.ndarray] = {}
        self._pv: dict[str, tuple[ReceivedPlan, float, np.ndarray, np.ndarray]] = {}
        self.stale_rejected = 0
        self.own_ignored = 0

    @property
    def names(self) -> tuple[str, ...]:
        """Neighbours with a stored plan, sorted."""
        return tuple(sorted(self._plans))

    def latest(self, name: str) -> ReceivedPlan | None:
        """The stored plan of ``name`` (None if none)."""
        return self._plans.get(name)

    def receive(self, plan: ReceivedPlan) -> bool:
        """Store ``plan`` if it is newer than the one held for its sender; True if stored.

        Raises ValueError on a malformed plan (unknown kind, shape not (N+1, n), non-finite):
        the runtime layer validates and drops bad messages, so reaching here is a bug.
        """
        states = _validate_plan(plan, self.N)
        if plan.sender == self.owner:
            self.own_ignored += 1
            return False
        held = self._plans.get(plan.sender)
        if held is not None and plan.step <= held.step:
            self.stale_rejected += 1
            return False
        frozen = states.copy()  # the sender's buffer may be reused after delivery
        frozen.setflags(write=False)
        self._plans[plan.sender] = dataclasses.replace(plan, step=int(plan.step), states=frozen)
        return True

    def forget(self, name: str) -> None:
        """Drop the plan of ``name`` (e.g. a neighbour that left); no-op if none is held."""
        self._plans.pop(name, None)
        self._pv.pop(name, None)

    def age(self, name: str, t: int) -> int | None:
        """Steps since ``name``'s stored plan was computed, or None if none is held.

        Raises ValueError if the plan claims a step after t (clock or bookkeeping bug).
        """
        plan = self._plans.get(name)
        if plan is None:
            return None
        k = int(t) - plan.step
        if k < 0:
            raise ValueError(f"plan from {name!r} was computed at step {plan.step}, "
                             f"after the current step {t}")
        return k

    def indices(self, name: str, t: int) -> np.ndarray:
        """(N+1,) plan index per horizon point, -1 where the EKF is needed (shift_indices)."""
        age = self.age(name, t)
        key = age if age is None else min(age, self.N - 1)  # older ones use nothing of it
        idx = self._shifts.get(key)
        if idx is None:
            idx = shift_indices(key, self.N, self.max_age)
            idx.setflags(write=False)
            self._shifts[key] = idx
        return idx

    def plan_pv(self, name: str, deck_height: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """The stored plan's positions and velocities (validated when it was stored)."""
        plan = self._plans[name]
        held = self._pv.get(name)
        if held is None or held[0] is not plan or held[1] != deck_height:
            pos, vel = _positions_velocities(plan.kind, plan.states, deck_height)
            held = (plan, deck_height, pos, vel)
            self._pv[name] = held
        return held[2], held[3]

    def needs_prediction(self, name: str, t: int) -> bool:
        """True if any horizon point must come from the EKF (callers skip predict() if not)."""
        return bool(np.any(self.indices(name, t) < 0))

    def track(self, name: str, t: int, prediction: Prediction | None,
              deck_height: float = 0.0) -> Track:
        """Merge ``name``'s shifted plan with ``prediction`` (made at step t) per eq. 14.

        ``prediction`` must cover the same horizon (N+1 points starting at step t); it may
        be None only when the plan covers every point.
        """
        idx = self.indices(name, t)
        from_plan = idx >= 0
        ekf = ~from_plan
        if np.any(ekf):
            if prediction is None:
                raise ValueError(f"track of {name!r} at step {t} needs an EKF prediction for "
                                 f"{int(ekf.sum())} of {self.N + 1} points, got None")
            if prediction.pos.shape[0] != self.N + 1:
                raise ValueError(f"prediction for {name!r} has {prediction.pos.shape[0]} "
                                 f"points, expected N+1 = {self.N + 1}")
        pos = np.empty((self.N + 1, 3))
        vel = np.empty((self.N + 1, 3))
        lam = np.zeros(self.N + 1)
        age: int | None = None
        if np.any(from_plan):
            ppos, pvel = self.plan_pv(name, deck_height)
            pos[from_plan] = ppos[idx[from_plan]]
            vel[from_plan] = pvel[idx[from_plan]]
            age = self.age(name, t)
        if np.any(ekf):
            assert prediction is not None
            pos[ekf] = prediction.pos[ekf]
            vel[ekf] = prediction.vel[ekf]
            lam[ekf] = prediction.lam_max[ekf]
        return Track(pos=pos, vel=vel, lam=lam, predicted=ekf, age=age)
