"""The msgpack codec of the wire messages.

Encoding (``SCHEMA_VERSION`` 3): a msgpack map
``{"k": <kind tag>, "h": [version, sender, seq, step, stamp], <fields>...}``; numpy arrays as
``{"shape": [...], "data": <raw little-endian float64 bytes>}``; a list of names as a msgpack
array of strings. :func:`decode` never raises anything but
:class:`~agents.wire.errors.WireError`, whose ``reason`` is one of ``REASONS``, so a daemon can
count rejections and never let a bad value reach the EKF, the OCP or a setpoint. Pure.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

from agents.wire.errors import WireError, check_name, check_names
from agents.wire.keys import agent_of_key, kind_of_key
from agents.wire.messages import (
    AGENT_KINDS,
    SCHEMA_VERSION,
    Clock,
    Header,
    Input,
    Limits,
    Manifest,
    Measurement,
    Message,
    Setpoint,
    Status,
    StepAck,
    Telemetry,
    Trajectory,
    Truth,
    is_int,
    validate,
)

__all__ = ["KIND_TAGS", "decode", "decode_for_key", "encode", "fields_of"]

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
_ARRAY_KEYS = frozenset(("shape", "data"))


def fields_of(tag: str) -> tuple[str, ...]:
    """The payload fields of a message kind, in encoding order."""
    return tuple(_SPECS[tag][1])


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


def _parse_array(x: Any, name: str, ndim: int) -> np.ndarray:
    if not isinstance(x, dict) or x.keys() != _ARRAY_KEYS:
        raise WireError("malformed", f"{name}: expected {{shape, data}}")
    shape, data = x["shape"], x["data"]
    if not isinstance(shape, list) or not isinstance(data, bytes):
        raise WireError("malformed", f"{name}: shape must be a list and data bytes")
    if not all(is_int(s) for s in shape):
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


def _header(obj: Any, expect_kind: str | None, expect_sender: str | None) -> tuple[str, list]:
    """The kind tag and the header fields of an unpacked message, checked."""
    if not isinstance(obj, dict) or "k" not in obj or "h" not in obj:
        raise WireError("malformed", "not a map with 'k' and 'h'")
    h = obj["h"]
    if not isinstance(h, list) or len(h) != 5:
        raise WireError("malformed", "header must be [version, sender, seq, step, stamp]")
    version, sender, seq, step, stamp = h
    if not is_int(version):
        raise WireError("malformed", f"header version {version!r} is not an int")
    if version != SCHEMA_VERSION:
        raise WireError("version", f"schema version {version}, expected {SCHEMA_VERSION}")
    tag = obj["k"]
    if not isinstance(tag, str) or tag not in _SPECS:
        raise WireError("kind", f"unknown message kind {tag!r}")
    if expect_kind is not None and tag != expect_kind:
        raise WireError("kind", f"got {tag!r}, expected {expect_kind!r}")
    check_name(sender, "sender")
    if not (is_int(seq) and is_int(step) and isinstance(stamp, float)):
        raise WireError("malformed", "header seq/step must be ints and stamp a float")
    if expect_sender is not None and sender != expect_sender:
        raise WireError("sender", f"header sender {sender!r} on {expect_sender!r}'s key")
    return tag, h


def _field(x: Any, name: str, code: str, lim: Limits) -> Any:
    """One payload field of its type code, parsed (arrays) or checked."""
    if code in ("a1", "a2"):
        return _parse_array(x, name, int(code[1]))
    if code == "f":
        if not isinstance(x, float):
            raise WireError("malformed", f"{name} must be a float")
        return x
    if code == "i":
        if not is_int(x):
            raise WireError("malformed", f"{name} must be an int")
        return x
    if code == "sl":
        return check_names(x, name, lim.max_targets)
    if code == "ak":
        if x not in AGENT_KINDS:
            raise WireError("malformed", f"{name} {x!r} not in {AGENT_KINDS}")
        return x
    return check_name(x, name)


def decode(
    data: bytes,
    *,
    expect_kind: str | None = None,
    expect_sender: str | None = None,
    limits: Limits | None = None,
) -> Message:
    """Parse and validate ``data``; raises only :class:`WireError`.

    ``expect_kind``: a kind tag (see :data:`KIND_TAGS`, e.g. "traj"); ``expect_sender``: the
    agent the key implies (:func:`~agents.wire.keys.agent_of_key`). ``limits=None`` uses the
    defaults.
    """
    lim = limits if limits is not None else Limits()
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError("malformed", f"payload is {type(data).__name__}, not bytes")
    if len(data) > lim.max_bytes:
        raise WireError("oversized", f"{len(data)} bytes > {lim.max_bytes}")
    obj = _unpack(bytes(data), lim)
    tag, (version, sender, seq, step, stamp) = _header(obj, expect_kind, expect_sender)
    cls, fields = _SPECS[tag]
    if obj.keys() != {"k", "h", *fields}:
        extra = sorted(map(str, obj.keys() - {"k", "h", *fields}))
        missing = sorted(set(fields) - obj.keys())
        raise WireError("malformed", f"{tag}: extra fields {extra}, missing {missing}")
    kwargs = {name: _field(obj[name], name, code, lim) for name, code in fields.items()}
    msg = cls(header=Header(sender, seq, step, stamp, version), **kwargs)
    validate(msg, lim)
    return msg


def decode_for_key(key: str, data: bytes, *, limits: Limits | None = None) -> Message:
    """:func:`decode` with expect_kind and expect_sender taken from the key."""
    kind = kind_of_key(key)
    if kind is None:
        raise WireError("kind", f"key {key!r} carries no message")
    return decode(data, expect_kind=kind, expect_sender=agent_of_key(key), limits=limits)
