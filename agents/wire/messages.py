"""The messages between the processes of a run, each checking itself against named limits.

Frame: ENU everywhere (NED only at the MAVLink edge). Units: SI, stated in field names
(``_m``, ``_mps``, ``_mps2``, ``_rad``, ``_s``) or docstrings. A message's ``check(limits)``
and :func:`validate` raise only :class:`~agents.wire.errors.WireError`; both ends run them (a
sender cannot publish what a receiver would refuse). Pure.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.collection import PLAN_DIMS, ReceivedPlan
from agents.layout import B_UV, BPOS, QPOS, QVEL, Group
from agents.wire.errors import WireError, check_name, check_names

__all__ = [
    "AGENT_KINDS",
    "INPUT_DIMS",
    "MAX_INT",
    "SCHEMA_VERSION",
    "Clock",
    "Header",
    "Input",
    "Limits",
    "Manifest",
    "Measurement",
    "Message",
    "Setpoint",
    "Status",
    "StepAck",
    "Telemetry",
    "Trajectory",
    "Truth",
    "is_int",
    "trajectory_to_plan",
    "validate",
]

# 2: a Measurement carries every sample of its step (z (k, 3), stamps_s (k,)), not one
# 3: a Measurement carries every target of its observer (targets, counts), not one
SCHEMA_VERSION = 3

AGENT_KINDS: tuple[str, ...] = tuple(PLAN_DIMS)  # ("follower", "leader")
INPUT_DIMS = {"follower": 4, "leader": 2}
MAX_INT = 2**53  # seq, step and counts: whole numbers a float64 holds exactly


@dataclass(frozen=True)
class Limits:
    """Receiver-side limits. Positions are checked per component, speeds as vector norms."""

    max_bytes: int = 65536
    max_horizon: int = 200          # N; trajectories have 2 <= N+1 <= max_horizon + 1 rows
    max_pos_m: float = 1e4
    max_speed_mps: float = 100.0
    max_acc_mps2: float = 1e3
    max_dt_s: float = 3600.0
    max_samples: int = 1024         # measurement samples in one message
    max_targets: int = 256          # measurement targets in one message
    max_input_norm: float = 1e4     # |u| of an input, any unit (thrust m/s^2, torques N, N m)
    max_agents: int = 1024          # agents a manifest counts
    max_figure: float = 1e6         # a status figure (ms, m); -1 means "none"


@dataclass(frozen=True)
class Header:
    """On every message. ``seq``: per (sender, kind) monotonic; ``step``: control step;
    ``stamp``: seconds on the sender's clock."""

    sender: str
    seq: int
    step: int
    stamp: float
    version: int = SCHEMA_VERSION


# every message passes these on both ends (a plan is checked by the shaper and by each of its
# 23 recipients): array methods, not the numpy functions' dispatch, keep them cheap


def is_int(x: Any) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


def _f64(value: Any, ndim: int) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.ndim != ndim:
        raise WireError("shape", f"expected a {ndim}-d array, got shape {arr.shape}")
    arr.flags.writeable = False
    return arr


def _finite(arr: np.ndarray | float, what: str) -> None:
    ok = math.isfinite(arr) if isinstance(arr, float | int) else np.isfinite(arr).all()
    if not ok:
        raise WireError("nonfinite", f"{what} has NaN/Inf")


def _pos(arr: np.ndarray, what: str, lim: Limits) -> None:
    if arr.size and np.abs(arr).max() > lim.max_pos_m:
        raise WireError("range", f"{what}: |position| > {lim.max_pos_m} m")


def _speed(arr: np.ndarray, what: str, lim: Limits) -> None:
    _norm_le(arr, lim.max_speed_mps, f"{what}: speed > {lim.max_speed_mps} m/s")


def _norm_le(arr: np.ndarray, bound: float, detail: str) -> None:
    """Raise WireError("range") unless every row norm <= bound; components are bounded first
    so the norm of a huge finite value cannot overflow."""
    if arr.size and (np.abs(arr).max() > bound
                     or (arr * arr).sum(axis=-1).max() > bound * bound):
        raise WireError("range", detail)


def _state_rows(states: np.ndarray, kind: str, what: str, lim: Limits) -> None:
    """Range checks on (..., n) plan/truth states of ``kind`` (finiteness checked before):
    a follower row is [p(3), v(3), ...], a leader row [x, y, psi, u, v, r]."""
    if kind == "follower":
        _pos(states[..., QPOS], what, lim)
        _speed(states[..., QVEL], what, lim)
    else:
        _pos(states[..., BPOS], what, lim)
        _speed(states[..., B_UV], what, lim)


def _int_range(x: int, what: str) -> None:
    if not 0 <= x < MAX_INT:
        raise WireError("range", f"{what} {x} outside [0, 2**53)")


def _agent_kind(kind: str) -> None:
    if kind not in AGENT_KINDS:
        raise WireError("malformed", f"agent_kind {kind!r}")


# ----------------------------------------------------------------------------- messages


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A plan computed at ``header.step`` (row 0 is that step), ENU.

    ``agent_kind`` "follower": states (N+1, 9) = [p(3) m, v(3) m/s, phi, theta, psi rad];
    "leader": states (N+1, 6) = boat [x m, y m, psi rad, u m/s, v m/s, r rad/s].
    """

    header: Header
    agent_kind: str
    states: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "states", _f64(self.states, 2))

    def check(self, lim: Limits) -> None:
        _agent_kind(self.agent_kind)
        rows, cols = self.states.shape
        n = PLAN_DIMS[self.agent_kind]
        if cols != n or not 2 <= rows <= lim.max_horizon + 1:
            raise WireError("shape", f"{self.agent_kind} states shape {self.states.shape}, "
                            f"expected (N+1, {n}) with 2 <= N+1 <= {lim.max_horizon + 1}")
        _finite(self.states, "states")
        _state_rows(self.states, self.agent_kind, "states", lim)


@dataclass(frozen=True, eq=False)
class Setpoint:
    """A reference for the flight controller, ENU: position m, velocity m/s, acceleration
    m/s^2, yaw rad."""

    header: Header
    pos_m: np.ndarray
    vel_mps: np.ndarray
    acc_mps2: np.ndarray
    yaw_rad: float

    def __post_init__(self) -> None:
        for name in ("pos_m", "vel_mps", "acc_mps2"):
            object.__setattr__(self, name, _f64(getattr(self, name), 1))
        object.__setattr__(self, "yaw_rad", float(self.yaw_rad))

    def check(self, lim: Limits) -> None:
        for name in ("pos_m", "vel_mps", "acc_mps2"):
            if getattr(self, name).shape != (3,):
                raise WireError("shape", f"{name} shape {getattr(self, name).shape}, not (3,)")
        for name in ("pos_m", "vel_mps", "acc_mps2", "yaw_rad"):
            _finite(getattr(self, name), name)
        _pos(self.pos_m, "pos_m", lim)
        _speed(self.vel_mps, "vel_mps", lim)
        _norm_le(self.acc_mps2, lim.max_acc_mps2, f"acc_mps2: norm > {lim.max_acc_mps2} m/s^2")


@dataclass(frozen=True, eq=False)
class Measurement:
    """The samples one observer took in one step, of each of its ``targets``: row i of z (k, 3)
    = boat [x m, y m, psi rad] or quadrotor position [x, y, z] m, ENU, taken at
    ``stamps_s[i]`` (run time, s). Rows are grouped by target in the order of ``targets``,
    ``counts[i]`` (whole, >= 1) rows for target i, oldest first; k = sum(counts). One message
    per observer and step: one per target cost the sim ~0.1 s a step with 24 followers."""

    header: Header
    targets: tuple[str, ...]
    counts: np.ndarray
    z: np.ndarray
    stamps_s: np.ndarray

    def __post_init__(self) -> None:
        if not isinstance(self.targets, str):  # a bare name stays a str: validate refuses it
            object.__setattr__(self, "targets", tuple(self.targets))
        object.__setattr__(self, "counts", _f64(self.counts, 1))
        object.__setattr__(self, "z", _f64(self.z, 2))
        object.__setattr__(self, "stamps_s", _f64(self.stamps_s, 1))

    @classmethod
    def of_groups(cls, header: Header,
                  groups: Iterable[tuple[str, Any, Any]]) -> Measurement:
        """The message of ``(target, z (k_i, 3), stamps_s (k_i,))`` groups, in that order."""
        gs = [(g, np.asarray(z, dtype=np.float64).reshape(-1, 3),
               np.asarray(st, dtype=np.float64).reshape(-1)) for g, z, st in groups]
        return cls(header, tuple(g for g, _, _ in gs),
                   np.array([len(st) for _, _, st in gs], dtype=np.float64),
                   np.concatenate([z for _, z, _ in gs]) if gs else np.zeros((0, 3)),
                   np.concatenate([st for _, _, st in gs]) if gs else np.zeros(0))

    def groups(self) -> Iterator[Group]:
        """``(target, z_i (k_i, 3), stamps_i (k_i,))`` per target, in message order (read-only
        views; assumes a validated message)."""
        end = np.cumsum(self.counts.astype(np.int64))
        start = end - self.counts.astype(np.int64)
        for g, a, b in zip(self.targets, start.tolist(), end.tolist(), strict=True):
            yield g, self.z[a:b], self.stamps_s[a:b]

    def check(self, lim: Limits) -> None:
        if not isinstance(self.targets, tuple):
            raise WireError("malformed", "targets must be a tuple of names")
        m = len(check_names(self.targets, "targets", lim.max_targets))
        k = self.stamps_s.shape[0]
        if self.z.shape != (k, 3) or not 1 <= k <= lim.max_samples:
            raise WireError("shape", f"z shape {self.z.shape} with {k} stamps, expected (k, 3) "
                            f"with 1 <= k <= {lim.max_samples}")
        if self.counts.shape != (m,):
            raise WireError("shape", f"counts shape {self.counts.shape} for {m} targets")
        _finite(self.counts, "counts")
        _finite(self.z, "z")
        _finite(self.stamps_s, "stamps_s")
        c = self.counts
        if np.any(c < 1) or np.any(c > lim.max_samples) or np.any(c != np.round(c)):
            raise WireError("range", f"counts must be whole numbers in [1, {lim.max_samples}]")
        if int(c.sum()) != k:
            raise WireError("shape", f"counts sum to {int(c.sum())}, not the {k} samples")
        _pos(self.z, "z", lim)
        if k > 1:  # time order within each group; a group may start before the last ended
            later = np.ones(k - 1, bool)
            later[np.cumsum(c[:-1]).astype(np.int64) - 1] = False
            if np.any(np.diff(self.stamps_s)[later] < 0):
                raise WireError("range", "stamps_s of a target not in time order")


@dataclass(frozen=True, eq=False)
class Truth:
    """The simulated true state of ``header.sender``: (9,) follower or (6,) leader, laid out as
    one row of :class:`Trajectory`."""

    header: Header
    agent_kind: str
    state: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "state", _f64(self.state, 1))

    def check(self, lim: Limits) -> None:
        _agent_kind(self.agent_kind)
        n = PLAN_DIMS[self.agent_kind]
        if self.state.shape != (n,):
            raise WireError("shape", f"{self.agent_kind} state shape {self.state.shape}, "
                            f"expected ({n},)")
        _finite(self.state, "state")
        _state_rows(self.state, self.agent_kind, "state", lim)


@dataclass(frozen=True)
class Clock:
    """The step master's tick: step ``header.step`` begins; control period ``dt_s`` seconds."""

    header: Header
    dt_s: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "dt_s", float(self.dt_s))

    def check(self, lim: Limits) -> None:
        _finite(self.dt_s, "dt_s")
        if not 0.0 < self.dt_s <= lim.max_dt_s:
            raise WireError("range", f"dt_s {self.dt_s} outside (0, {lim.max_dt_s}]")


@dataclass(frozen=True)
class StepAck:
    """``header.sender`` finished step ``ack_step``."""

    header: Header
    ack_step: int

    def check(self, lim: Limits) -> None:
        if not is_int(self.ack_step):
            raise WireError("malformed", "ack_step must be an int")
        _int_range(self.ack_step, "ack_step")


@dataclass(frozen=True, eq=False)
class Input:
    """The input an agent applies over step ``header.step`` in the direct plant: follower
    u (4,) = [T m/s^2, phi_ref rad, theta_ref rad, psi_rate_ref rad/s], leader u (2,) =
    [tau_X N, tau_N N m]; ``landed`` 1 once a follower rides on the deck (u ignored).
    ``u_plan`` (K, n): the inputs planned for steps t .. t+K-1 (row 0 is u), which a
    realtime clock shifts in when the next input misses its deadline; None means u alone."""

    header: Header
    agent_kind: str
    u: np.ndarray
    landed: int
    u_plan: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "u", _f64(self.u, 1))
        plan = self.u[None, :] if self.u_plan is None else _f64(self.u_plan, 2)
        object.__setattr__(self, "u_plan", plan)

    def check(self, lim: Limits) -> None:
        _agent_kind(self.agent_kind)
        n = INPUT_DIMS[self.agent_kind]
        if self.u.shape != (n,):
            raise WireError("shape", f"{self.agent_kind} u shape {self.u.shape}, expected ({n},)")
        _finite(self.u, "u")
        bound = lim.max_input_norm
        _norm_le(self.u, bound, f"u: norm > {bound:g}")
        rows, cols = self.u_plan.shape
        if cols != n or not 1 <= rows <= lim.max_horizon:
            raise WireError("shape", f"u_plan shape {self.u_plan.shape}, expected (K, {n}) "
                            f"with 1 <= K <= {lim.max_horizon}")
        _finite(self.u_plan, "u_plan")
        _norm_le(self.u_plan, bound, f"u_plan: norm > {bound:g}")
        if self.landed not in (0, 1):
            raise WireError("range", f"landed {self.landed!r} not 0 or 1")


@dataclass(frozen=True, eq=False)
class Manifest:
    """The shaper's account of what it delivered, so receivers need no ordering across keys:
    ``totals[i]`` is the number of plan copies sent to follower i so far. ``handshake`` is -1
    for "everything due at step ``header.step`` is sent", else the index of the follower
    whose first-iteration handshake is done. (The world's tick is a manifest too: its totals
    count the measurement messages sent to each agent.)"""

    header: Header
    handshake: int
    totals: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "totals", _f64(self.totals, 1))

    def check(self, lim: Limits) -> None:
        if not is_int(self.handshake) or self.handshake < -1:
            raise WireError("range", f"handshake {self.handshake!r} < -1")
        if not 1 <= self.totals.shape[0] <= lim.max_agents:
            raise WireError("shape", f"totals shape {self.totals.shape}")
        _finite(self.totals, "totals")
        t = self.totals
        if np.any(t < 0) or np.any(t >= MAX_INT) or np.any(t != np.round(t)):
            raise WireError("range", "totals must be whole numbers >= 0")


@dataclass(frozen=True, eq=False)
class Telemetry:
    """A vehicle's own estimate as its autopilot reports it over MAVLink, converted to ENU by
    the bridge: state (9,) = [p m, v m/s, phi, theta, psi rad] (one follower row of
    :class:`Trajectory`); ``armed`` 0/1; ``mode`` the autopilot's mode name; ``vehicle_time_s``
    the autopilot's boot time of the sample."""

    header: Header
    state: np.ndarray
    armed: int
    mode: str
    vehicle_time_s: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "state", _f64(self.state, 1))
        object.__setattr__(self, "vehicle_time_s", float(self.vehicle_time_s))

    def check(self, lim: Limits) -> None:
        n = PLAN_DIMS["follower"]
        if self.state.shape != (n,):
            raise WireError("shape", f"telemetry state shape {self.state.shape}, "
                            f"expected ({n},)")
        _finite(self.state, "state")
        _state_rows(self.state, "follower", "state", lim)
        if self.armed not in (0, 1):
            raise WireError("range", f"armed {self.armed!r} not 0 or 1")
        check_name(self.mode, "mode")
        _finite(self.vehicle_time_s, "vehicle_time_s")
        if self.vehicle_time_s < 0:
            raise WireError("range", f"vehicle_time_s {self.vehicle_time_s} < 0")


@dataclass(frozen=True)
class Status:
    """What an agent did at step ``header.step``, for live views (`rdv status`): its mode
    (optimal, acceptable, fallback_shifted, fallback_brake, fallback_iterate, landed), the
    solve time in ms (NaN-free: -1 when it did not solve), the iterations, and its distance
    to its landing spot in m (-1 for the leader)."""

    header: Header
    mode: str
    solve_ms: float
    iterations: int
    spot_distance_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "solve_ms", float(self.solve_ms))
        object.__setattr__(self, "spot_distance_m", float(self.spot_distance_m))

    def check(self, lim: Limits) -> None:
        check_name(self.mode, "mode")
        for name in ("solve_ms", "spot_distance_m"):
            _finite(getattr(self, name), name)
            if not -1.0 <= getattr(self, name) <= lim.max_figure:
                raise WireError("range", f"{name} {getattr(self, name)} outside "
                                f"[-1, {lim.max_figure:g}]")
        if not is_int(self.iterations) or not -1 <= self.iterations < MAX_INT:
            raise WireError("range", f"iterations {self.iterations!r}")


Message = (Trajectory | Setpoint | Measurement | Truth | Clock | StepAck | Input | Manifest
           | Telemetry | Status)
_TYPES = frozenset(Message.__args__)


def validate(msg: Message, limits: Limits | None = None) -> None:
    """Check a message object's header, shapes, finiteness and ranges; raise WireError."""
    lim = limits if limits is not None else Limits()
    if type(msg) not in _TYPES:
        raise WireError("kind", f"not a wire message: {type(msg).__name__}")
    h = msg.header
    if not isinstance(h, Header):
        raise WireError("malformed", "header is not a Header")
    if h.version != SCHEMA_VERSION:
        raise WireError("version", f"schema version {h.version}, expected {SCHEMA_VERSION}")
    check_name(h.sender, "sender")
    if not (is_int(h.seq) and is_int(h.step)) or isinstance(h.stamp, bool) \
            or not isinstance(h.stamp, float | int):
        raise WireError("malformed", "header seq/step must be ints and stamp a number")
    _int_range(h.seq, "seq")
    _int_range(h.step, "step")
    _finite(h.stamp, "stamp")
    msg.check(lim)


def trajectory_to_plan(msg: Trajectory) -> ReceivedPlan:
    """The core's view of a received trajectory (states copied, writeable)."""
    return ReceivedPlan(sender=msg.header.sender, step=int(msg.header.step),
                        kind=msg.agent_kind, states=np.array(msg.states, dtype=float))
