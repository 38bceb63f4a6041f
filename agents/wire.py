"""Wire messages between agent processes and their msgpack codec, validated on receipt.

Pure: no I/O, no Zenoh, no clocks. Frame: ENU everywhere (NED only at the MAVLink edge).
Units: SI, stated in field names (``_m``, ``_mps``, ``_mps2``, ``_rad``, ``_s``) or docstrings.

Encoding (``SCHEMA_VERSION`` 3): a msgpack map
``{"k": <kind tag>, "h": [version, sender, seq, step, stamp], <fields>...}``; numpy arrays as
``{"shape": [...], "data": <raw little-endian float64 bytes>}``; a list of names as a msgpack
array of strings. :func:`decode` never raises
anything but :class:`WireError`, whose ``reason`` is one of :data:`REASONS`, so a daemon can
count rejections (:class:`RejectCounter`) and never let a bad value reach the EKF, the OCP or a
setpoint.

Key space (Zenoh key expressions; ``run`` and agent names must match :data:`NAME_RE`)::

    rdv/<run>/traj/<agent>              Trajectory published by <agent>
    rdv/<run>/link/<dst>/<src>/traj     Trajectory from <src> delivered to <dst> by the shaper
    rdv/<run>/setpoint/<agent>          Setpoint for the bridge of <agent> (sent by <agent>)
    rdv/<run>/telemetry/<agent>         Telemetry of <agent>'s vehicle (sent by the bridge)
    rdv/<run>/status/<agent>            Status of <agent>'s last step (for live views)
    rdv/<run>/meas/<observer>           Measurement(s) made by <observer>, of all its targets
    rdv/<run>/truth/<agent>             Truth (simulator state) of <agent>
    rdv/<run>/clock                     Clock (the step master)
    rdv/<run>/ack/<process>             StepAck from <process>
    rdv/<run>/alive/<process>           liveliness token of <process> (no payload)
    rdv/<run>/shaper/config             queryable to change a link model while running
"""

from __future__ import annotations

import math
import os
import re
import time
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from agents.collection import PLAN_DIMS, ReceivedPlan

__all__ = [
    "AGENT_KINDS",
    "CLOCK_OFFSET_ENV",
    "KIND_TAGS",
    "NAME_RE",
    "REASONS",
    "SCHEMA_VERSION",
    "Clock",
    "Header",
    "Limits",
    "Measurement",
    "Message",
    "RejectCounter",
    "SeqGuard",
    "Setpoint",
    "Status",
    "StepAck",
    "Telemetry",
    "Trajectory",
    "Truth",
    "WireError",
    "agent_of_key",
    "check_age",
    "decode",
    "decode_for_key",
    "encode",
    "first_seq",
    "key_ack",
    "key_alive",
    "key_clock",
    "key_link",
    "key_meas",
    "key_setpoint",
    "key_shaper_config",
    "key_status",
    "key_telemetry",
    "key_traj",
    "key_truth",
    "kind_of_key",
    "trajectory_to_plan",
    "validate",
    "wallclock",
]

# 2: a Measurement carries every sample of its step (z (k, 3), stamps_s (k,)), not one
# 3: a Measurement carries every target of its observer (targets, counts), not one
SCHEMA_VERSION = 3

REASONS: tuple[str, ...] = (
    "malformed",   # not msgpack, not a map, missing/extra fields, wrong types, trailing bytes
    "oversized",   # payload longer than Limits.max_bytes (checked before unpacking)
    "version",     # header version != SCHEMA_VERSION
    "kind",        # unknown message kind, or not the expected one
    "sender",      # header sender != the agent the key implies
    "shape",       # array shape not allowed, or data length != prod(shape) * 8
    "nonfinite",   # NaN / Inf in an array or a float
    "range",       # value outside the physical limits in Limits
    "replay",      # seq <= last seen for (sender, kind)
    "stale",       # message step too old
    "future",      # message step more than one step ahead
)

NAME_RE = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,31}$")
_RUN_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
AGENT_KINDS: tuple[str, ...] = tuple(PLAN_DIMS)  # ("follower", "leader")
_INT_MAX = 2**53
_ARRAY_KEYS = frozenset(("shape", "data"))


class WireError(Exception):
    """A rejected message: ``reason`` in :data:`REASONS`, ``detail`` human readable."""

    def __init__(self, reason: str, detail: str = "") -> None:
        if reason not in REASONS:
            raise ValueError(f"unknown wire rejection reason {reason!r}")
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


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


@dataclass(frozen=True)
class Header:
    """On every message. ``seq``: per (sender, kind) monotonic; ``step``: control step;
    ``stamp``: seconds on the sender's clock."""

    sender: str
    seq: int
    step: int
    stamp: float
    version: int = SCHEMA_VERSION


def _f64(value: Any, ndim: int) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)
    if arr.ndim != ndim:
        raise WireError("shape", f"expected a {ndim}-d array, got shape {arr.shape}")
    arr.flags.writeable = False
    return arr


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

    def groups(self) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
        """``(target, z_i (k_i, 3), stamps_i (k_i,))`` per target, in message order (read-only
        views; assumes a validated message)."""
        end = np.cumsum(self.counts.astype(np.int64))
        start = end - self.counts.astype(np.int64)
        for g, a, b in zip(self.targets, start.tolist(), end.tolist(), strict=True):
            yield g, self.z[a:b], self.stamps_s[a:b]


@dataclass(frozen=True, eq=False)
class Truth:
    """The simulated true state of ``header.sender``: (9,) follower or (6,) leader, laid out as
    one row of :class:`Trajectory`."""

    header: Header
    agent_kind: str
    state: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "state", _f64(self.state, 1))


@dataclass(frozen=True)
class Clock:
    """The step master's tick: step ``header.step`` begins; control period ``dt_s`` seconds."""

    header: Header
    dt_s: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "dt_s", float(self.dt_s))


@dataclass(frozen=True)
class StepAck:
    """``header.sender`` finished step ``ack_step``."""

    header: Header
    ack_step: int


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


INPUT_DIMS = {"follower": 4, "leader": 2}


@dataclass(frozen=True, eq=False)
class Manifest:
    """The shaper's account of what it delivered, so receivers need no ordering across keys:
    ``totals[i]`` is the number of plan copies sent to follower i so far. ``handshake`` is -1
    for "everything due at step ``header.step`` is sent", else the index of the follower
    whose first-iteration handshake is done."""

    header: Header
    handshake: int
    totals: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "totals", _f64(self.totals, 1))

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


Message = (Trajectory | Setpoint | Measurement | Truth | Clock | StepAck | Input | Manifest
           | Telemetry | Status)

# kind tag -> (class, {field: type code}); type codes: "a1"/"a2" array ndim, "f" float,
# "i" int, "s" name string, "sl" list of unique names, "ak" agent kind.
_SPECS: dict[str, tuple[type, dict[str, str]]] = {
    "traj": (Trajectory, {"agent_kind": "ak", "states": "a2"}),
    "setpoint": (Setpoint, {"pos_m": "a1", "vel_mps": "a1", "acc_mps2": "a1", "yaw_rad": "f"}),
    "meas": (Measurement, {"targets": "sl", "counts": "a1", "z": "a2", "stamps_s": "a1"}),
    "truth": (Truth, {"agent_kind": "ak", "state": "a1"}),
    "clock": (Clock, {"dt_s": "f"}),
    "ack": (StepAck, {"ack_step": "i"}),
    "input": (Input, {"agent_kind": "ak", "u": "a1", "landed": "i", "u_plan": "a2"}),
    "manifest": (Manifest, {"handshake": "i", "totals": "a1"}),
    "telemetry": (Telemetry, {"state": "a1", "armed": "i", "mode": "s",
                              "vehicle_time_s": "f"}),
    "status": (Status, {"mode": "s", "solve_ms": "f", "iterations": "i",
                        "spot_distance_m": "f"}),
}
KIND_TAGS: dict[type, str] = {cls: tag for tag, (cls, _) in _SPECS.items()}


# ----------------------------------------------------------------------------- encoding


def encode(msg: Message, *, limits: Limits | None = None) -> bytes:
    """msgpack bytes of ``msg``; validates first (raises :class:`WireError`), so a sender
    cannot publish what a receiver would reject. ``limits=None`` uses the defaults."""
    lim = limits if limits is not None else Limits()
    validate(msg, lim)
    tag = KIND_TAGS[type(msg)]
    h = msg.header
    out: dict[str, Any] = {
        "k": tag,
        "h": [int(h.version), h.sender, int(h.seq), int(h.step), float(h.stamp)],
    }
    for name, code in _SPECS[tag][1].items():
        value = getattr(msg, name)
        if code in ("a1", "a2"):
            arr = np.ascontiguousarray(value, dtype="<f8")
            out[name] = {"shape": list(arr.shape), "data": arr.tobytes()}
        elif code == "f":
            out[name] = float(value)
        elif code == "i":
            out[name] = int(value)
        elif code == "sl":
            out[name] = [str(v) for v in value]
        else:
            out[name] = str(value)
    data = msgpack.packb(out, use_bin_type=True)
    if len(data) > lim.max_bytes:
        raise WireError("oversized", f"{len(data)} bytes > {lim.max_bytes}")
    return data


# ----------------------------------------------------------------------------- decoding


def _is_int(x: Any) -> bool:
    return isinstance(x, int | np.integer) and not isinstance(x, bool)


def _check_name(x: Any, what: str) -> str:
    if not isinstance(x, str) or NAME_RE.fullmatch(x) is None:
        raise WireError("malformed", f"{what} {x!r} is not a valid name")
    return x


def _check_names(x: Any, what: str, lim: Limits) -> tuple[str, ...]:
    """A list of 1..max_targets distinct valid names; anything else is "malformed" (a list of
    names is the codec's structure, not a physical value)."""
    if not isinstance(x, list | tuple) or not 1 <= len(x) <= lim.max_targets:
        raise WireError("malformed", f"{what}: expected a list of 1..{lim.max_targets} names")
    for v in x:
        _check_name(v, what)
    if len(set(x)) != len(x):
        raise WireError("malformed", f"{what}: duplicate names")
    return tuple(x)


def _parse_array(x: Any, name: str, ndim: int) -> np.ndarray:
    if not isinstance(x, dict) or x.keys() != _ARRAY_KEYS:
        raise WireError("malformed", f"{name}: expected {{shape, data}}")
    shape, data = x["shape"], x["data"]
    if not isinstance(shape, list) or not isinstance(data, bytes):
        raise WireError("malformed", f"{name}: shape must be a list and data bytes")
    if not all(_is_int(s) for s in shape):
        raise WireError("malformed", f"{name}: shape entries must be ints")
    if len(shape) != ndim or any(s < 0 for s in shape):
        raise WireError("shape", f"{name}: shape {shape} is not a {ndim}-d shape")
    if len(data) != math.prod(shape) * 8:
        raise WireError("shape", f"{name}: {len(data)} data bytes for shape {shape}")
    return np.frombuffer(data, dtype="<f8").reshape(shape)


def _unpack(data: bytes, limits: Limits) -> Any:
    try:
        return msgpack.unpackb(
            data, raw=False, use_list=True, strict_map_key=True, max_bin_len=limits.max_bytes,
            max_str_len=256, max_array_len=max(16, limits.max_targets), max_map_len=16,
            max_ext_len=0,
        )
    except Exception as err:  # msgpack raises many types: ExtraData, ValueError, StackError..
        raise WireError("malformed", f"not a single msgpack object ({type(err).__name__})") \
            from None


def decode(
    data: bytes,
    *,
    expect_kind: str | None = None,
    expect_sender: str | None = None,
    limits: Limits | None = None,
) -> Message:
    """Parse and validate ``data``; raises only :class:`WireError`.

    ``expect_kind``: a kind tag (see :data:`KIND_TAGS`, e.g. "traj"); ``expect_sender``: the
    agent the key implies (:func:`agent_of_key`). ``limits=None`` uses the defaults.
    """
    lim = limits if limits is not None else Limits()
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError("malformed", f"payload is {type(data).__name__}, not bytes")
    if len(data) > lim.max_bytes:
        raise WireError("oversized", f"{len(data)} bytes > {lim.max_bytes}")
    obj = _unpack(bytes(data), lim)
    if not isinstance(obj, dict) or "k" not in obj or "h" not in obj:
        raise WireError("malformed", "not a map with 'k' and 'h'")
    h = obj["h"]
    if not isinstance(h, list) or len(h) != 5:
        raise WireError("malformed", "header must be [version, sender, seq, step, stamp]")
    version, sender, seq, step, stamp = h
    if not _is_int(version):
        raise WireError("malformed", f"header version {version!r} is not an int")
    if version != SCHEMA_VERSION:
        raise WireError("version", f"schema version {version}, expected {SCHEMA_VERSION}")
    tag = obj["k"]
    if not isinstance(tag, str) or tag not in _SPECS:
        raise WireError("kind", f"unknown message kind {tag!r}")
    if expect_kind is not None and tag != expect_kind:
        raise WireError("kind", f"got {tag!r}, expected {expect_kind!r}")
    _check_name(sender, "sender")
    if not (_is_int(seq) and _is_int(step) and isinstance(stamp, float)):
        raise WireError("malformed", "header seq/step must be ints and stamp a float")
    if expect_sender is not None and sender != expect_sender:
        raise WireError("sender", f"header sender {sender!r} on {expect_sender!r}'s key")
    cls, fields = _SPECS[tag]
    if obj.keys() != {"k", "h", *fields}:
        extra = sorted(map(str, obj.keys() - {"k", "h", *fields}))
        missing = sorted(set(fields) - obj.keys())
        raise WireError("malformed", f"{tag}: extra fields {extra}, missing {missing}")
    kwargs: dict[str, Any] = {}
    for name, code in fields.items():
        x = obj[name]
        if code in ("a1", "a2"):
            kwargs[name] = _parse_array(x, name, int(code[1]))
        elif code == "f":
            if not isinstance(x, float):
                raise WireError("malformed", f"{name} must be a float")
            kwargs[name] = x
        elif code == "i":
            if not _is_int(x):
                raise WireError("malformed", f"{name} must be an int")
            kwargs[name] = x
        elif code == "sl":
            kwargs[name] = _check_names(x, name, lim)
        elif code == "ak":
            if x not in AGENT_KINDS:
                raise WireError("malformed", f"{name} {x!r} not in {AGENT_KINDS}")
            kwargs[name] = x
        else:
            kwargs[name] = _check_name(x, name)
    msg = cls(header=Header(sender, seq, step, stamp, version), **kwargs)
    validate(msg, lim)
    return msg


# ----------------------------------------------------------------------------- validation


# every message passes these on both ends (a plan is checked by the shaper and by each of its
# 23 recipients): array methods, not the numpy functions' dispatch, keep them cheap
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
    """Range checks on (..., n) plan/truth states of ``kind`` (finiteness checked before)."""
    if kind == "follower":
        _pos(states[..., 0:3], what, lim)
        _speed(states[..., 3:6], what, lim)
    else:
        _pos(states[..., 0:2], what, lim)
        _speed(states[..., 3:5], what, lim)


def _int_range(x: int, what: str) -> None:
    if not 0 <= x < _INT_MAX:
        raise WireError("range", f"{what} {x} outside [0, 2**53)")


def validate(msg: Message, limits: Limits | None = None) -> None:
    """Check a message object's header, shapes, finiteness and ranges; raise WireError."""
    lim = limits if limits is not None else Limits()
    if type(msg) not in KIND_TAGS:
        raise WireError("kind", f"not a wire message: {type(msg).__name__}")
    h = msg.header
    if not isinstance(h, Header):
        raise WireError("malformed", "header is not a Header")
    if h.version != SCHEMA_VERSION:
        raise WireError("version", f"schema version {h.version}, expected {SCHEMA_VERSION}")
    _check_name(h.sender, "sender")
    if not (_is_int(h.seq) and _is_int(h.step)) or isinstance(h.stamp, bool) \
            or not isinstance(h.stamp, float | int):
        raise WireError("malformed", "header seq/step must be ints and stamp a number")
    _int_range(h.seq, "seq")
    _int_range(h.step, "step")
    _finite(h.stamp, "stamp")
    if isinstance(msg, Trajectory):
        if msg.agent_kind not in AGENT_KINDS:
            raise WireError("malformed", f"agent_kind {msg.agent_kind!r}")
        rows, cols = msg.states.shape
        n = PLAN_DIMS[msg.agent_kind]
        if cols != n or not 2 <= rows <= lim.max_horizon + 1:
            raise WireError("shape", f"{msg.agent_kind} states shape {msg.states.shape}, "
                            f"expected (N+1, {n}) with 2 <= N+1 <= {lim.max_horizon + 1}")
        _finite(msg.states, "states")
        _state_rows(msg.states, msg.agent_kind, "states", lim)
    elif isinstance(msg, Truth):
        if msg.agent_kind not in AGENT_KINDS:
            raise WireError("malformed", f"agent_kind {msg.agent_kind!r}")
        n = PLAN_DIMS[msg.agent_kind]
        if msg.state.shape != (n,):
            raise WireError("shape", f"{msg.agent_kind} state shape {msg.state.shape}, "
                            f"expected ({n},)")
        _finite(msg.state, "state")
        _state_rows(msg.state, msg.agent_kind, "state", lim)
    elif isinstance(msg, Setpoint):
        for name in ("pos_m", "vel_mps", "acc_mps2"):
            if getattr(msg, name).shape != (3,):
                raise WireError("shape", f"{name} shape {getattr(msg, name).shape}, not (3,)")
        for name in ("pos_m", "vel_mps", "acc_mps2", "yaw_rad"):
            _finite(getattr(msg, name), name)
        _pos(msg.pos_m, "pos_m", lim)
        _speed(msg.vel_mps, "vel_mps", lim)
        _norm_le(msg.acc_mps2, lim.max_acc_mps2, f"acc_mps2: norm > {lim.max_acc_mps2} m/s^2")
    elif isinstance(msg, Measurement):
        if not isinstance(msg.targets, tuple):
            raise WireError("malformed", "targets must be a tuple of names")
        m = len(_check_names(msg.targets, "targets", lim))
        k = msg.stamps_s.shape[0]
        if msg.z.shape != (k, 3) or not 1 <= k <= lim.max_samples:
            raise WireError("shape", f"z shape {msg.z.shape} with {k} stamps, expected (k, 3) "
                            f"with 1 <= k <= {lim.max_samples}")
        if msg.counts.shape != (m,):
            raise WireError("shape", f"counts shape {msg.counts.shape} for {m} targets")
        _finite(msg.counts, "counts")
        _finite(msg.z, "z")
        _finite(msg.stamps_s, "stamps_s")
        c = msg.counts
        if np.any(c < 1) or np.any(c > lim.max_samples) or np.any(c != np.round(c)):
            raise WireError("range", f"counts must be whole numbers in [1, {lim.max_samples}]")
        if int(c.sum()) != k:
            raise WireError("shape", f"counts sum to {int(c.sum())}, not the {k} samples")
        _pos(msg.z, "z", lim)
        if k > 1:  # time order within each group; a group may start before the last ended
            later = np.ones(k - 1, bool)
            later[np.cumsum(c[:-1]).astype(np.int64) - 1] = False
            if np.any(np.diff(msg.stamps_s)[later] < 0):
                raise WireError("range", "stamps_s of a target not in time order")
    elif isinstance(msg, Clock):
        _finite(msg.dt_s, "dt_s")
        if not 0.0 < msg.dt_s <= lim.max_dt_s:
            raise WireError("range", f"dt_s {msg.dt_s} outside (0, {lim.max_dt_s}]")
    elif isinstance(msg, Input):
        if msg.agent_kind not in AGENT_KINDS:
            raise WireError("malformed", f"agent_kind {msg.agent_kind!r}")
        n = INPUT_DIMS[msg.agent_kind]
        if msg.u.shape != (n,):
            raise WireError("shape", f"{msg.agent_kind} u shape {msg.u.shape}, expected ({n},)")
        _finite(msg.u, "u")
        _norm_le(msg.u, 1e4, "u: norm > 1e4")
        rows, cols = msg.u_plan.shape
        if cols != n or not 1 <= rows <= lim.max_horizon:
            raise WireError("shape", f"u_plan shape {msg.u_plan.shape}, expected (K, {n}) "
                            f"with 1 <= K <= {lim.max_horizon}")
        _finite(msg.u_plan, "u_plan")
        _norm_le(msg.u_plan, 1e4, "u_plan: norm > 1e4")
        if msg.landed not in (0, 1):
            raise WireError("range", f"landed {msg.landed!r} not 0 or 1")
    elif isinstance(msg, Manifest):
        if not _is_int(msg.handshake) or msg.handshake < -1:
            raise WireError("range", f"handshake {msg.handshake!r} < -1")
        if not 1 <= msg.totals.shape[0] <= 1024:
            raise WireError("shape", f"totals shape {msg.totals.shape}")
        _finite(msg.totals, "totals")
        if np.any(msg.totals < 0) or np.any(msg.totals >= _INT_MAX) \
                or np.any(msg.totals != np.round(msg.totals)):
            raise WireError("range", "totals must be whole numbers >= 0")
    elif isinstance(msg, Telemetry):
        if msg.state.shape != (PLAN_DIMS["follower"],):
            raise WireError("shape", f"telemetry state shape {msg.state.shape}, "
                            f"expected ({PLAN_DIMS['follower']},)")
        _finite(msg.state, "state")
        _state_rows(msg.state, "follower", "state", lim)
        if msg.armed not in (0, 1):
            raise WireError("range", f"armed {msg.armed!r} not 0 or 1")
        _check_name(msg.mode, "mode")
        _finite(msg.vehicle_time_s, "vehicle_time_s")
        if msg.vehicle_time_s < 0:
            raise WireError("range", f"vehicle_time_s {msg.vehicle_time_s} < 0")
    elif isinstance(msg, Status):
        _check_name(msg.mode, "mode")
        for name in ("solve_ms", "spot_distance_m"):
            _finite(getattr(msg, name), name)
            if not -1.0 <= getattr(msg, name) <= 1e6:
                raise WireError("range", f"{name} {getattr(msg, name)} outside [-1, 1e6]")
        if not _is_int(msg.iterations) or not -1 <= msg.iterations < _INT_MAX:
            raise WireError("range", f"iterations {msg.iterations!r}")
    elif isinstance(msg, StepAck):
        if not _is_int(msg.ack_step):
            raise WireError("malformed", "ack_step must be an int")
        _int_range(msg.ack_step, "ack_step")


# ----------------------------------------------------------------------------- guards


CLOCK_OFFSET_ENV = "RDV_CLOCK_OFFSET_S"


def wallclock() -> float:
    """This process's wall clock, s since the epoch, plus ``$RDV_CLOCK_OFFSET_S`` (default 0):
    the one place the project reads the wall clock, so tests can give a process a skewed
    clock. Nothing judges staleness by it; it seeds message numbering and MAVLink signing."""
    try:
        offset = float(os.environ.get(CLOCK_OFFSET_ENV, "0") or 0.0)
    except ValueError as exc:
        raise ValueError(f"{CLOCK_OFFSET_ENV} must be a number of seconds, got "
                         f"{os.environ[CLOCK_OFFSET_ENV]!r}") from exc
    return time.time() + offset


def first_seq() -> int:
    """Where a process starts numbering its messages: its wall clock in microseconds. A
    restarted process so carries on above its earlier life's seq (receivers keep their
    replay guards) with no state kept between the two; 2**53 is reached in the year 2255.
    (A clock set back between the two lives is covered by receivers forgetting a sender's
    seq when its liveliness token comes back.)"""
    return int(wallclock() * 1e6)


class SeqGuard:
    """Receiver-side replay filter: remembers the highest seq per (sender, kind tag)."""

    def __init__(self) -> None:
        self._last: dict[tuple[str, str], int] = {}

    def check(self, msg: Message) -> None:
        """Raise WireError("replay") if seq <= the last accepted one; otherwise record it."""
        key = (msg.header.sender, KIND_TAGS[type(msg)])
        last = self._last.get(key)
        if last is not None and msg.header.seq <= last:
            raise WireError("replay", f"{key}: seq {msg.header.seq} <= last seen {last}")
        self._last[key] = msg.header.seq

    def last(self, sender: str, kind: str) -> int | None:
        return self._last.get((sender, kind))

    def forget(self, sender: str) -> None:
        """Drop what is known of ``sender`` (it was restarted: a new life numbers anew)."""
        for key in [k for k in self._last if k[0] == sender]:
            del self._last[key]


def check_age(msg: Message, now_step: int, max_age_steps: int) -> None:
    """Raise WireError("stale") if now_step - step > max_age_steps, ("future") if the message
    step is more than one step ahead of now_step."""
    step = msg.header.step
    if step > now_step + 1:
        raise WireError("future", f"step {step} ahead of now {now_step}")
    if now_step - step > max_age_steps:
        raise WireError("stale", f"step {step} older than {max_age_steps} at now {now_step}")


class RejectCounter:
    """Counts rejections by reason: ``record(err)`` to add, ``count(reason)`` to read."""

    def __init__(self) -> None:
        self._counts: Counter[str] = Counter()

    def record(self, err: WireError | str) -> None:
        reason = err.reason if isinstance(err, WireError) else err
        if reason not in REASONS:
            raise ValueError(f"unknown reason {reason!r}")
        self._counts[reason] += 1

    def count(self, reason: str) -> int:
        return self._counts[reason]

    @property
    def total(self) -> int:
        return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """{reason: count} for every reason in REASONS (zeros included)."""
        return {r: self._counts[r] for r in REASONS}


# ----------------------------------------------------------------------------- conversions


def trajectory_to_plan(msg: Trajectory) -> ReceivedPlan:
    """The core's view of a received trajectory (states copied, writeable)."""
    return ReceivedPlan(sender=msg.header.sender, step=int(msg.header.step),
                        kind=msg.agent_kind, states=np.array(msg.states, dtype=float))


# ----------------------------------------------------------------------------- keys


def _run(run: str) -> str:
    if not isinstance(run, str) or _RUN_RE.fullmatch(run) is None:
        raise WireError("malformed", f"run {run!r} is not a valid run name")
    return run


def _n(name: str) -> str:
    return _check_name(name, "name")


def key_traj(run: str, agent: str) -> str:
    return f"rdv/{_run(run)}/traj/{_n(agent)}"


def key_link(run: str, dst: str, src: str) -> str:
    return f"rdv/{_run(run)}/link/{_n(dst)}/{_n(src)}/traj"


def key_setpoint(run: str, agent: str) -> str:
    return f"rdv/{_run(run)}/setpoint/{_n(agent)}"


def key_meas(run: str, observer: str) -> str:
    return f"rdv/{_run(run)}/meas/{_n(observer)}"


def key_truth(run: str, agent: str) -> str:
    return f"rdv/{_run(run)}/truth/{_n(agent)}"


def key_input(run: str, agent: str) -> str:
    return f"rdv/{_run(run)}/input/{_n(agent)}"


def key_status(run: str, agent: str) -> str:
    return f"rdv/{_run(run)}/status/{_n(agent)}"


def key_telemetry(run: str, agent: str) -> str:
    return f"rdv/{_run(run)}/telemetry/{_n(agent)}"


def key_manifest(run: str, process: str) -> str:
    return f"rdv/{_run(run)}/manifest/{_n(process)}"


def key_clock(run: str) -> str:
    return f"rdv/{_run(run)}/clock"


def key_ack(run: str, process: str) -> str:
    return f"rdv/{_run(run)}/ack/{_n(process)}"


def key_alive(run: str, process: str) -> str:
    return f"rdv/{_run(run)}/alive/{_n(process)}"


def key_shaper_config(run: str) -> str:
    return f"rdv/{_run(run)}/shaper/config"


# key type -> (number of segments after "rdv/<run>/", kind tag carried, sender segment index)
_KEY_FORMS: dict[str, tuple[int, str | None, int | None]] = {
    "traj": (2, "traj", 1),
    "link": (4, "traj", 2),
    "setpoint": (2, "setpoint", 1),
    "meas": (2, "meas", None),
    "truth": (2, "truth", None),
    "ack": (2, "ack", 1),
    "input": (2, "input", 1),
    "manifest": (2, "manifest", 1),
    "alive": (2, None, 1),
    "clock": (1, "clock", None),
    "telemetry": (2, "telemetry", None),
    "status": (2, "status", 1),
}
WORLD = "sim"  # the process that owns the world publishes truth, measurements and the clock
BRIDGE = "bridge"  # the MAVLink bridge publishes every vehicle's telemetry


def _split_key(key: str) -> tuple[str, list[str]]:
    parts = key.split("/") if isinstance(key, str) else []
    if len(parts) < 3 or parts[0] != "rdv" or _RUN_RE.fullmatch(parts[1]) is None:
        raise WireError("malformed", f"foreign key {key!r}")
    rest = parts[2:]
    form = _KEY_FORMS.get(rest[0])
    if form is None or len(rest) != form[0] or (rest[0] == "link" and rest[3] != "traj"):
        raise WireError("malformed", f"foreign key {key!r}")
    for i, seg in enumerate(rest[1:], start=1):
        if not (rest[0] == "link" and i == 3):
            _check_name(seg, f"key segment in {key!r}")
    return rest[0], rest


def agent_of_key(key: str) -> str:
    """The sender a key implies: the last segment for traj/setpoint/ack/alive, src for link
    keys, and the world process (`WORLD`) for truth, meas and clock keys, whose segments name
    the subject (the agent measured, the observer), not the publisher."""
    ktype, rest = _split_key(key)
    idx = _KEY_FORMS[ktype][2]
    if ktype == "telemetry":
        return BRIDGE
    return WORLD if idx is None else rest[idx]


def kind_of_key(key: str) -> str | None:
    """The message kind tag carried on a key (None for liveliness keys)."""
    return _KEY_FORMS[_split_key(key)[0]][1]


def decode_for_key(key: str, data: bytes, *, limits: Limits | None = None) -> Message:
    """:func:`decode` with expect_kind and expect_sender taken from the key."""
    kind = kind_of_key(key)
    if kind is None:
        raise WireError("kind", f"key {key!r} carries no message")
    return decode(data, expect_kind=kind, expect_sender=agent_of_key(key), limits=limits)
