"""Tests for agents.wire: codec round trips, every rejection reason, fuzzing, guards, keys."""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from agents import wire as w
from agents.collection import ReceivedPlan


def hdr(sender: str = "f1", seq: int = 0, step: int = 5, stamp: float = 12.25) -> w.Header:
    return w.Header(sender=sender, seq=seq, step=step, stamp=stamp)


def follower_states(rows: int = 21, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    s = rng.normal(size=(rows, 9))
    s[:, 0:3] *= 50.0
    return s


def samples() -> list[w.Message]:
    rng = np.random.default_rng(1)
    return [
        w.Trajectory(hdr(), "follower", follower_states()),
        w.Trajectory(hdr("boat"), "leader", rng.normal(size=(21, 6))),
        w.Setpoint(hdr(), [1.0, 2.0, -3.0], [0.5, 0.0, 0.1], [0.0, 0.0, 9.81], 0.3),
        w.Measurement(hdr(w.WORLD), ("boat",), [1.0], [[10.0, -4.0, 1.2]], [0.5]),
        w.Truth(hdr(w.WORLD), "follower", rng.normal(size=9)),
        w.Truth(hdr(w.WORLD), "leader", rng.normal(size=6)),
        w.Clock(hdr(w.WORLD), 0.1),
        w.StepAck(hdr("f1"), 5),
        w.Input(hdr("f2"), "follower", [9.81, 0.1, -0.2, 0.0], 0),
        w.Input(hdr("f2"), "follower", [9.81, 0.1, -0.2, 0.0], 0, np.ones((20, 4))),
        w.Manifest(hdr("shaper"), -1, [3.0, 0.0, 12.0]),
        w.Measurement(hdr(w.WORLD), ("f2",), [5.0], rng.normal(size=(5, 3)),
                      0.04 * np.arange(5)),
        w.Measurement(hdr(w.WORLD), ("leader", "f3", "f4"), [2.0, 1.0, 3.0],
                      rng.normal(size=(6, 3)), [0.1, 0.2, 0.0, 0.3, 0.3, 0.4]),
    ]


def raw(msg: w.Message) -> dict:
    return msgpack.unpackb(w.encode(msg), raw=False)


def pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def traj_raw() -> dict:
    return raw(w.Trajectory(hdr(), "follower", follower_states()))


def reason(data: bytes, **kw) -> str:
    with pytest.raises(w.WireError) as exc:
        w.decode(data, **kw)
    assert exc.value.reason in w.REASONS
    return exc.value.reason


def assert_same(a: w.Message, b: w.Message) -> None:
    assert type(a) is type(b)
    assert a.header == b.header
    for name in w.fields_of(w.KIND_TAGS[type(a)]):
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype == np.float64 and x.shape == y.shape
            assert x.tobytes() == y.tobytes()  # bit for bit
        else:
            assert x == y and type(x) is type(y)


def assert_valid(msg: w.Message) -> None:
    w.validate(msg)
    for value in vars(msg).values():
        if isinstance(value, np.ndarray):
            assert np.all(np.isfinite(value))
    if isinstance(msg, w.Trajectory):
        assert msg.states.shape[1] == {"follower": 9, "leader": 6}[msg.agent_kind]


# ----------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_round_trip_every_kind(msg):
    data = w.encode(msg)
    out = w.decode(data, expect_kind=w.KIND_TAGS[type(msg)], expect_sender=msg.header.sender)
    assert_same(msg, out)


def test_trajectory_size_and_readonly():
    msg = w.Trajectory(hdr(), "follower", follower_states())
    data = w.encode(msg)
    assert 1000 <= len(data) <= 2500
    out = w.decode(data)
    assert not out.states.flags.writeable


def test_encode_refuses_invalid():
    bad = follower_states()
    bad[3, 4] = np.nan
    with pytest.raises(w.WireError) as exc:
        w.encode(w.Trajectory(hdr(), "follower", bad))
    assert exc.value.reason == "nonfinite"


# ----------------------------------------------------------------------------- rejections


def test_reason_malformed_truncated():
    data = w.encode(samples()[0])
    assert reason(data[:-10]) == "malformed"


def test_reason_malformed_trailing_byte():
    assert reason(w.encode(samples()[0]) + b"\x00") == "malformed"


def test_reason_malformed_extra_key():
    d = traj_raw()
    d["extra"] = 1
    assert reason(pack(d)) == "malformed"


def test_reason_malformed_missing_key_and_types():
    d = traj_raw()
    del d["agent_kind"]
    assert reason(pack(d)) == "malformed"
    d = traj_raw()
    d["h"][2] = "zero"
    assert reason(pack(d)) == "malformed"
    d = traj_raw()
    d["h"][4] = 3  # stamp must be a float
    assert reason(pack(d)) == "malformed"
    d = traj_raw()
    d["h"][1] = "9bad name"
    assert reason(pack(d)) == "malformed"
    assert reason(pack([1, 2, 3])) == "malformed"
    assert reason(b"") == "malformed"
    assert reason(b"\xc1") == "malformed"


def test_reason_version():
    for v in (w.SCHEMA_VERSION - 1, w.SCHEMA_VERSION + 1):  # the previous layout too
        d = traj_raw()
        d["h"][0] = v
        assert reason(pack(d)) == "version"
    with pytest.raises(w.WireError) as exc:
        w.encode(w.Truth(w.Header("sim", 0, 1, 0.2, version=2), "leader", np.zeros(6)))
    assert exc.value.reason == "version"


def test_schema_2_measurement_is_refused_as_version():
    """A schema-2 sender (one target per message, on meas/<observer>/<target>) is refused by
    its version, before its layout is looked at."""
    old = {"k": "meas", "h": [2, w.WORLD, 0, 5, 0.5], "target": "f2",
           "z": {"shape": [1, 3], "data": np.zeros((1, 3)).tobytes()},
           "stamps_s": {"shape": [1], "data": np.array([0.5]).tobytes()}}
    assert w.SCHEMA_VERSION == 3
    assert reason(pack(old)) == "version"
    assert reason(pack(old), expect_kind="meas", expect_sender=w.WORLD) == "version"


def test_measurement_batches_are_checked_whole():
    def meas(z, stamps):
        return w.Measurement(hdr(w.WORLD), ("f2",), [float(len(stamps))], z, stamps)

    ok = meas(np.zeros((3, 3)), [0.1, 0.14, 0.18])
    assert_same(ok, w.decode(w.encode(ok)))
    for z, stamps, why in ((np.zeros((3, 3)), [0.1, 0.14], "shape"),   # a stamp missing
                       (np.zeros((2, 2)), [0.1, 0.14], "shape"),   # not positions
                       (np.zeros((0, 3)), np.zeros(0), "shape"),   # no sample
                       (np.zeros((1025, 3)), np.arange(1025.0), "shape"),  # too many
                       (np.zeros((2, 3)), [0.14, 0.1], "range"),   # not in time order
                       (np.zeros((2, 3)), [0.1, np.nan], "nonfinite"),
                       (np.full((2, 3), 1e5), [0.1, 0.14], "range")):
        with pytest.raises(w.WireError) as exc:
            w.validate(meas(z, stamps))
        assert exc.value.reason == why, (z.shape, stamps)


def test_reason_kind():
    d = traj_raw()
    d["k"] = "bogus"
    assert reason(pack(d)) == "kind"
    assert reason(w.encode(samples()[0]), expect_kind="setpoint") == "kind"


def test_reason_sender():
    assert reason(w.encode(samples()[0]), expect_sender="f2") == "sender"


def test_reason_nonfinite():
    d = traj_raw()
    s = follower_states()
    s[0, 0] = np.nan
    d["states"]["data"] = s.astype("<f8").tobytes()
    assert reason(pack(d)) == "nonfinite"
    d = traj_raw()
    d["h"][4] = float("inf")
    assert reason(pack(d)) == "nonfinite"


def test_reason_shape():
    d = traj_raw()
    d["states"] = {"shape": [21, 8], "data": np.zeros((21, 8)).tobytes()}
    assert reason(pack(d)) == "shape"
    d = traj_raw()
    d["states"]["data"] = d["states"]["data"][:-8]
    assert reason(pack(d)) == "shape"
    d = traj_raw()
    d["agent_kind"] = "leader"  # 9 columns do not fit a leader
    assert reason(pack(d)) == "shape"
    d = traj_raw()
    d["states"] = {"shape": [1, 9], "data": np.zeros((1, 9)).tobytes()}
    assert reason(pack(d)) == "shape"
    d = traj_raw()
    d["states"] = {"shape": [2**40, 9], "data": b"\x00" * 72}
    assert reason(pack(d)) == "shape"


def test_reason_range():
    d = traj_raw()
    s = follower_states()
    s[4, 1] = 1e6
    d["states"]["data"] = s.tobytes()
    assert reason(pack(d)) == "range"
    s = follower_states()
    s[4, 3:6] = [100.0, 50.0, 0.0]
    d["states"]["data"] = s.tobytes()
    assert reason(pack(d)) == "range"
    d = traj_raw()
    d["h"][2] = -1
    assert reason(pack(d)) == "range"
    d["h"][2] = 2**53
    assert reason(pack(d)) == "range"
    d = raw(samples()[6])
    d["dt_s"] = -0.1
    assert reason(pack(d)) == "range"


def test_reason_oversized():
    data = w.encode(samples()[0])
    assert reason(data, limits=w.Limits(max_bytes=len(data) - 1)) == "oversized"
    assert reason(b"\x00" * 70000) == "oversized"


def test_huge_array_header_rejected_quickly():
    genuine = w.encode(samples()[0])
    t0 = time.perf_counter()
    for _ in range(20):
        w.decode(genuine)
    decode_s = (time.perf_counter() - t0) / 20  # a genuine message's decode, here and now
    for prefix in (b"\xdd", b"\xdf", b"\xc6", b"\xdb"):  # array32, map32, bin32, str32
        data = prefix + (2**31).to_bytes(4, "big")
        t0 = time.perf_counter()
        assert reason(data) == "malformed"
        # refused before anything of its announced 2**31 entries is made (that takes seconds)
        assert time.perf_counter() - t0 < 1000 * decode_s
    # nested inside a valid-looking map
    data = b"\x83\xa1k\xa4traj\xa1h\xdd" + (2**31).to_bytes(4, "big")
    assert reason(data) == "malformed"


def test_wire_error_reason_checked():
    with pytest.raises(ValueError):
        w.WireError("nope", "x")


# ----------------------------------------------------------------------------- properties


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=4096))
def test_arbitrary_bytes_only_wire_error(data):
    try:
        msg = w.decode(data)
    except w.WireError as err:
        assert err.reason in w.REASONS
    else:
        assert_valid(msg)


finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(
    kind=st.sampled_from(["follower", "leader"]),
    rows=st.integers(2, 40),
    data=st.data(),
    seq=st.integers(0, 2**53 - 1),
    step=st.integers(0, 2**53 - 1),
    stamp=st.floats(allow_nan=False, allow_infinity=False),
    sender=st.from_regex(w.NAME_RE, fullmatch=True),
)
def test_random_trajectories_round_trip(kind, rows, data, seq, step, stamp, sender):
    n = 9 if kind == "follower" else 6
    states = data.draw(hnp.arrays(np.float64, (rows, n), elements=finite))
    msg = w.Trajectory(w.Header(sender, seq, step, stamp), kind, states)
    out = w.decode(w.encode(msg), expect_kind="traj", expect_sender=sender)
    assert_same(msg, out)


_VALID = [w.encode(m) for m in samples()]


@settings(max_examples=300, deadline=None)
@given(
    which=st.integers(0, len(_VALID) - 1),
    ops=st.lists(
        st.tuples(st.sampled_from(["flip", "insert", "delete"]), st.integers(0, 10**6),
                  st.integers(0, 255)),
        min_size=1, max_size=4,
    ),
)
def test_mutations_only_wire_error(which, ops):
    data = bytearray(_VALID[which])
    for op, pos, byte in ops:
        i = pos % (len(data) + 1)
        if op == "insert":
            data.insert(i, byte)
        elif data:
            i = min(i, len(data) - 1)
            if op == "flip":
                data[i] ^= 1 << (byte % 8)
            else:
                del data[i]
    try:
        msg = w.decode(bytes(data))
    except w.WireError as err:
        assert err.reason in w.REASONS
    else:
        assert_valid(msg)


# ----------------------------------------------------------------------------- guards


def test_seq_guard_replay_and_out_of_order():
    g = w.SeqGuard()
    g.check(w.StepAck(hdr(seq=3), 1))
    for seq in (3, 2):
        with pytest.raises(w.WireError) as exc:
            g.check(w.StepAck(hdr(seq=seq), 1))
        assert exc.value.reason == "replay"
    g.check(w.StepAck(hdr(seq=7), 1))
    g.check(w.Clock(hdr(seq=0), 0.1))  # other kind, own counter
    g.check(w.StepAck(hdr("f2", seq=0), 1))  # other sender, own counter
    assert g.last("f1", "ack") == 7


def test_check_age():
    msg = w.StepAck(hdr(step=10), 10)
    w.check_age(msg, now_step=10, max_age_steps=3)
    w.check_age(msg, now_step=13, max_age_steps=3)
    w.check_age(msg, now_step=9, max_age_steps=3)  # one step ahead is tolerated
    for now, code in ((14, "stale"), (8, "future")):
        with pytest.raises(w.WireError) as exc:
            w.check_age(msg, now_step=now, max_age_steps=3)
        assert exc.value.reason == code


def test_reject_counter():
    c = w.RejectCounter()
    c.record("shape")
    c.record(w.WireError("shape", "x"))
    c.record("replay")
    assert c.count("shape") == 2 and c.count("replay") == 1 and c.count("range") == 0
    assert c.total == 3
    d = c.as_dict()
    assert set(d) == set(w.REASONS) and d["shape"] == 2
    with pytest.raises(ValueError):
        c.record("nope")


def test_trajectory_to_plan():
    msg = w.decode(w.encode(samples()[1]))
    plan = w.trajectory_to_plan(msg)
    assert isinstance(plan, ReceivedPlan)
    assert (plan.sender, plan.step, plan.kind) == ("boat", 5, "leader")
    assert np.array_equal(plan.states, msg.states)


# ----------------------------------------------------------------------------- keys


def test_keys_and_agent_of_key():
    assert w.key_traj("r1", "f1") == "rdv/r1/traj/f1"
    assert w.key_link("r1", "f2", "f1") == "rdv/r1/link/f2/f1/traj"
    assert w.key_setpoint("r1", "f1") == "rdv/r1/setpoint/f1"
    assert w.key_meas("r1", "f1") == "rdv/r1/meas/f1"
    assert w.key_truth("r1", "boat") == "rdv/r1/truth/boat"
    assert w.key_clock("r1") == "rdv/r1/clock"
    assert w.key_ack("r1", "f3") == "rdv/r1/ack/f3"
    assert w.key_alive("r1", "f3") == "rdv/r1/alive/f3"
    assert w.agent_of_key(w.key_traj("r1", "f1")) == "f1"
    assert w.agent_of_key(w.key_link("r1", "f2", "f1")) == "f1"
    assert w.agent_of_key(w.key_setpoint("r1", "f4")) == "f4"
    assert w.agent_of_key(w.key_truth("r1", "boat")) == w.WORLD
    assert w.agent_of_key(w.key_ack("r1", "f3")) == "f3"
    assert w.agent_of_key(w.key_meas("r1", "f1")) == w.WORLD
    assert w.kind_of_key(w.key_meas("r1", "f1")) == "meas"
    assert w.agent_of_key(w.key_clock("r1")) == w.WORLD
    assert w.kind_of_key(w.key_link("r1", "f2", "f1")) == "traj"


@pytest.mark.parametrize("key", [
    "other/r1/traj/f1", "rdv/r1/traj", "rdv/r1/traj/f1/x", "rdv/r1/link/f2/f1/plan",
    "rdv/r1/bogus/f1", "rdv/r1/traj/*", "rdv/r1/clock/x", "rdv//traj/f1", "",
    "rdv/r1/meas/f1/leader",  # the schema-2 key: one target per key
    "rdv/r1/meas",
])
def test_agent_of_key_rejects_foreign(key):
    with pytest.raises(w.WireError) as exc:
        w.agent_of_key(key)
    assert exc.value.reason == "malformed"


def test_bad_names_in_keys():
    for bad in ("1f", "a/b", "", "x" * 33, "f*"):
        with pytest.raises(w.WireError):
            w.key_traj("r1", bad)


def test_decode_for_key():
    msg = samples()[0]
    data = w.encode(msg)
    assert_same(msg, w.decode_for_key(w.key_link("r1", "f2", "f1"), data))
    with pytest.raises(w.WireError) as exc:
        w.decode_for_key(w.key_traj("r1", "f2"), data)
    assert exc.value.reason == "sender"
    with pytest.raises(w.WireError) as exc:
        w.decode_for_key(w.key_setpoint("r1", "f1"), data)
    assert exc.value.reason == "kind"
    clock = samples()[6]
    assert_same(clock, w.decode_for_key(w.key_clock("r1"), w.encode(clock)))
    truth = samples()[4]
    assert_same(truth, w.decode_for_key(w.key_truth("r1", "f3"), w.encode(truth)))
    with pytest.raises(w.WireError) as exc:  # an agent cannot pose as the world
        w.decode_for_key(w.key_truth("r1", "f3"),
                         w.encode(w.Truth(hdr("f3"), "follower", np.zeros(9))))
    assert exc.value.reason == "sender"


def test_huge_finite_values_rejected_without_overflow():
    d = raw(samples()[1])
    s = np.zeros((21, 6))
    s[3, 3] = 1e300
    d["states"]["data"] = s.tobytes()
    assert reason(pack(d)) == "range"
    d = raw(samples()[2])
    d["acc_mps2"]["data"] = np.array([1e300, 1e300, 0.0]).tobytes()
    assert reason(pack(d)) == "range"


def test_input_and_manifest_checks():
    bad_u = w.Input(hdr("f2"), "follower", [9.81, 0.0], 0)
    with pytest.raises(w.WireError) as exc:
        w.encode(bad_u)
    assert exc.value.reason == "shape"
    with pytest.raises(w.WireError) as exc:
        w.encode(w.Input(hdr("f2"), "leader", [1.0, 2.0], 2))
    assert exc.value.reason == "range"
    with pytest.raises(w.WireError) as exc:
        w.encode(w.Manifest(hdr("shaper"), -1, [1.0, -2.0]))
    assert exc.value.reason == "range"
    with pytest.raises(w.WireError) as exc:
        w.encode(w.Manifest(hdr("shaper"), -1, [1.5]))
    assert exc.value.reason == "range"
    m = w.Manifest(hdr("shaper"), 2, [4.0, 5.0])
    got = w.decode_for_key(w.key_manifest("r1", "shaper"), w.encode(m))
    assert got.handshake == 2 and list(got.totals) == [4.0, 5.0]


# ----------------------------------------------------------------------------- measurements


def multi() -> w.Measurement:
    """f1's samples of the leader (3), f2 (1) and f3 (2), each group oldest first."""
    z = np.arange(18.0).reshape(6, 3)
    return w.Measurement(hdr(w.WORLD), ("leader", "f2", "f3"), [3.0, 1.0, 2.0], z,
                         [0.1, 0.14, 0.18, 0.02, 0.1, 0.18])


def meas_reason(**change) -> str:
    m = multi()
    fields = {"targets": m.targets, "counts": m.counts, "z": m.z, "stamps_s": m.stamps_s}
    fields.update(change)
    bad = w.Measurement(m.header, **fields)
    with pytest.raises(w.WireError) as exc:
        w.validate(bad)
    why = exc.value.reason
    with pytest.raises(w.WireError) as exc:  # and the receiver refuses the same bytes alike
        w.decode(pack(_raw_meas(bad)), expect_kind="meas")
    assert exc.value.reason == why
    return why


def _raw_meas(m: w.Measurement) -> dict:
    arr = {n: {"shape": list(getattr(m, n).shape), "data": getattr(m, n).tobytes()}
           for n in ("counts", "z", "stamps_s")}
    h = m.header
    return {"k": "meas", "h": [h.version, h.sender, h.seq, h.step, h.stamp],
            "targets": list(m.targets) if not isinstance(m.targets, str) else m.targets, **arr}


def test_multi_target_measurement_round_trip_and_groups():
    m = multi()
    data = w.encode(m)
    out = w.decode_for_key(w.key_meas("r1", "f1"), data)
    assert_same(m, out)
    assert out.targets == ("leader", "f2", "f3") and type(out.targets) is tuple
    got = list(out.groups())
    assert [g for g, _, _ in got] == ["leader", "f2", "f3"]
    assert [st.tolist() for _, _, st in got] == [[0.1, 0.14, 0.18], [0.02], [0.1, 0.18]]
    assert np.array_equal(np.concatenate([z for _, z, _ in got]), m.z)
    assert all(z.shape == (len(st), 3) and not z.flags.writeable for _, z, st in got)
    # of_groups builds the same message from its groups
    again = w.Measurement.of_groups(m.header, got)
    assert_same(m, again)


def test_measurement_refusals_each_with_its_reason():
    assert meas_reason(targets=("leader", "f2", "leader")) == "malformed"  # duplicate
    assert meas_reason(targets=("leader", "f2", "9x")) == "malformed"      # not a name
    assert meas_reason(targets=()) == "malformed", "no target"
    assert meas_reason(targets="leader", counts=[6.0]) == "malformed"    # a bare name
    assert meas_reason(counts=[3.0, 1.0, 1.0]) == "shape"                # sum 5 != 6
    assert meas_reason(counts=[3.0, 2.0, 2.0]) == "shape"                # sum 7 != 6
    assert meas_reason(counts=[3.0, 0.0, 3.0]) == "range"                # a zero count
    assert meas_reason(counts=[3.0, 1.5, 1.5]) == "range"                # not whole
    assert meas_reason(counts=[3.0, -1.0, 4.0]) == "range"
    assert meas_reason(counts=[3.0, np.nan, 2.0]) == "nonfinite"
    assert meas_reason(counts=[4.0, 2.0]) == "shape"                     # 2 counts, 3 targets
    # a group's stamps out of order (the first group's last two swapped)
    assert meas_reason(stamps_s=[0.1, 0.18, 0.14, 0.02, 0.1, 0.18]) == "range"
    assert meas_reason(stamps_s=[0.1, 0.14, 0.18, 0.02, 0.18, 0.1]) == "range"  # the last
    # across groups there is no order: f2's 0.02 after the leader's 0.18 is fine
    w.validate(multi())
    names = tuple(f"f{i}" for i in range(257))  # too many targets
    many = w.Measurement(hdr(w.WORLD), names, np.ones(257), np.zeros((257, 3)),
                         np.zeros(257))
    with pytest.raises(w.WireError) as exc:
        w.encode(many)
    assert exc.value.reason == "malformed"
    assert reason(pack(_raw_meas(many))) == "malformed"


def test_measurement_limits_fit_the_byte_limit():
    """1024 samples of 256 targets with the longest names fit in max_bytes."""
    lim = w.Limits()
    names = tuple(f"f{i:03d}" + "x" * 28 for i in range(lim.max_targets))
    assert all(len(n) == 32 for n in names)
    counts = np.full(lim.max_targets, lim.max_samples // lim.max_targets, dtype=float)
    k = int(counts.sum())
    assert k == lim.max_samples
    rng = np.random.default_rng(0)
    m = w.Measurement(w.Header("sim", 2**52, 2**40, 1e6), names, counts,
                      rng.normal(size=(k, 3)), np.repeat(np.arange(4.0), 256).reshape(4, 256)
                      .T.reshape(-1))
    data = w.encode(m)
    assert len(data) <= lim.max_bytes
    assert_same(m, w.decode(data))
