"""Property tests of the wire decoders: whatever arrives, `decode` either returns a valid
message or raises WireError with a known reason; valid messages round-trip exactly."""

from __future__ import annotations

import msgpack
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agents import wire

KEYS = ["rdv/r/traj/f1", "rdv/r/link/f2/f1/traj", "rdv/r/truth/f1", "rdv/r/meas/f1",
        "rdv/r/manifest/sim", "rdv/r/input/f1", "rdv/r/ack/sim", "rdv/r/setpoint/f1",
        "rdv/r/telemetry/f1", "rdv/r/status/f1", "rdv/r/clock"]


def _decode_any(key: str, data: bytes) -> None:
    try:
        msg = wire.decode_for_key(key, data)
    except wire.WireError as exc:
        assert exc.reason in wire.REASONS
    else:
        wire.validate(msg)  # whatever is accepted is valid


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(KEYS), st.binary(max_size=4096))
def test_random_bytes_never_escape_as_anything_but_wire_errors(key, data):
    _decode_any(key, data)


_leaf = st.one_of(st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1),
                  st.floats(allow_nan=True), st.text(max_size=20), st.binary(max_size=64))
_obj = st.recursive(_leaf, lambda c: st.lists(c, max_size=6)
                    | st.dictionaries(st.text(max_size=8), c, max_size=6), max_leaves=30)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(KEYS), _obj)
def test_arbitrary_msgpack_objects_are_refused_cleanly(key, obj):
    _decode_any(key, msgpack.packb(obj, use_bin_type=True))


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["k", "h", "states", "shape", "data", "agent_kind"]), _obj)
def test_a_valid_trajectory_with_one_field_replaced_is_refused_or_valid(field, value):
    good = wire.encode(wire.Trajectory(wire.Header("f1", 1, 2, 0.4), "follower",
                                       np.zeros((21, 9))))
    obj = msgpack.unpackb(good, raw=False)
    if field in ("shape", "data"):
        obj["states"][field] = value
    else:
        obj[field] = value
    _decode_any("rdv/r/traj/f1", msgpack.packb(obj, use_bin_type=True))


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 1582), st.integers(0, 255), st.integers(1, 40))
def test_flipped_or_cut_bytes_of_a_valid_message(pos, byte, cut):
    good = wire.encode(wire.Trajectory(wire.Header("f1", 1, 2, 0.4), "follower",
                                       np.ones((21, 9))))
    flipped = bytearray(good)
    flipped[pos % len(good)] = byte
    _decode_any("rdv/r/link/f2/f1/traj", bytes(flipped))
    _decode_any("rdv/r/link/f2/f1/traj", good[:-cut])


_finite = st.floats(-50.0, 50.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 30), st.lists(_finite, min_size=9, max_size=9),
       st.integers(0, 2**40), st.integers(0, 10**6), st.floats(-1e6, 1e6))
def test_valid_messages_round_trip_exactly(n, row, seq, step, stamp):
    h = wire.Header("f3", seq, step, stamp)
    states = np.tile(np.array(row), (n + 1, 1))
    for msg in (wire.Trajectory(h, "follower", states),
                wire.Truth(h, "follower", states[0]),
                wire.Input(h, "follower", states[0, :4], 0, states[:, :4]),
                wire.Setpoint(h, states[0, :3], states[0, 3:6], states[0, 6:9], row[0]),
                wire.Status(h, "optimal", abs(row[0]), 7, abs(row[1]))):
        back = wire.decode(wire.encode(msg))
        assert type(back) is type(msg) and back.header == msg.header
        for name in vars(msg):
            a, b = getattr(msg, name), getattr(back, name)
            if isinstance(a, np.ndarray):
                np.testing.assert_array_equal(a, b)
            else:
                assert a == b
