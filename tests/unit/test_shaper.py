"""Shaper network model: loss (Bernoulli, Gilbert–Elliott), delay, reordering, duplication,
blackouts, determinism, run-time model changes, validation, the delivery queue."""

from __future__ import annotations

import json
import zlib

import numpy as np
import pytest

from agents.shaper import (
    Blackout,
    DeliveryQueue,
    LinkModel,
    Shaper,
    ShaperModel,
    ge_from_loss_and_burst,
    ge_stationary_loss,
    stable_hash,
)

N = 20_000


def _shaper(seed: int = 0, **link) -> Shaper:
    return Shaper(ShaperModel(default=LinkModel(**link)), np.random.default_rng(seed))


def _offers(sh: Shaper, n: int = N, src: str = "f1", dst: str = "f2", t0: int = 0):
    return [sh.offer(src, dst, t0 + k, 0.1 * (t0 + k)) for k in range(n)]


def _lost(outcomes) -> np.ndarray:
    return np.array([len(o) == 0 for o in outcomes])


def _burst_lengths(lost: np.ndarray) -> list[int]:
    runs, cur = [], 0
    for x in lost:
        if x:
            cur += 1
        elif cur:
            runs.append(cur)
            cur = 0
    if cur:
        runs.append(cur)
    return runs


# --------------------------------------------------------------------------- loss


def test_no_impairment_delivers_everything_immediately():
    sh = _shaper()
    assert all(o == [0.0] for o in _offers(sh, 200))
    st = sh.stats[("f1", "f2")]
    assert (st.offered, st.delivered, st.dropped_loss, st.delay_max_s) == (200, 200, 0, 0.0)


def test_bernoulli_loss_rate():
    sh = _shaper(loss=0.3)
    lost = _lost(_offers(sh))
    assert abs(lost.mean() - 0.3) < 0.015
    st = sh.stats[("f1", "f2")]
    assert st.dropped_loss == lost.sum() and st.delivered == N - lost.sum()
    assert st.dropped_blackout == 0
    # Bernoulli losses are not bursty: mean burst 1/(1-0.3) ~ 1.43.
    assert np.mean(_burst_lengths(lost)) < 1.7


def test_ge_helper():
    p, r = ge_from_loss_and_burst(0.3, 5)
    assert r == pytest.approx(0.2)
    assert p / (p + r) == pytest.approx(0.3)
    assert ge_stationary_loss(p, r) == pytest.approx(0.3)
    with pytest.raises(ValueError, match="loss_rate"):
        ge_from_loss_and_burst(1.0, 5)
    with pytest.raises(ValueError, match="mean_burst"):
        ge_from_loss_and_burst(0.3, 0.5)
    with pytest.raises(ValueError, match="loss_rate"):
        ge_from_loss_and_burst(0.9, 1)  # needs p = 9


@pytest.mark.parametrize(("rate", "burst"), [(0.3, 5.0), (0.5, 4.0)])
def test_gilbert_elliott_rate_and_burst(rate, burst):
    p, r = ge_from_loss_and_burst(rate, burst)
    sh = _shaper(seed=3, ge_p=p, ge_r=r)
    lost = _lost(_offers(sh))
    assert abs(lost.mean() - rate) < 0.03
    mean_burst = np.mean(_burst_lengths(lost))
    assert abs(mean_burst - burst) < 0.15 * burst
    # Much burstier than Bernoulli at the same rate.
    assert mean_burst > 2.0 / (1.0 - rate)


def test_gilbert_elliott_good_state_loss_netem_1k():
    # The chain almost never leaves the good state; losses come from 1-k there.
    sh = _shaper(seed=5, ge_p=1e-9, ge_r=1.0, ge_1k=0.1)
    lost = _lost(_offers(sh))
    assert abs(lost.mean() - 0.1) < 0.015
    assert not sh.ge_bad("f1", "f2")
    # And with 1-h < 1, not every message in the bad state is lost.
    p, r = 0.1, 0.1
    sh = _shaper(seed=6, ge_p=p, ge_r=r, ge_1h=0.6, ge_1k=0.05)
    lost = _lost(_offers(sh))
    assert abs(lost.mean() - ge_stationary_loss(p, r, 0.6, 0.05)) < 0.03  # 0.325


def test_ge_inactive_when_p_zero():
    sh = _shaper(ge_p=0.0, ge_r=0.5, ge_1k=1.0)
    assert not _lost(_offers(sh, 500)).any()


# --------------------------------------------------------------------------- delay


def test_constant_delay():
    sh = _shaper(delay_ms=40.0)
    assert all(o == [pytest.approx(0.04)] for o in _offers(sh, 100))


def test_uniform_jitter_bounds_and_mean():
    sh = _shaper(delay_ms=50.0, jitter_ms=20.0, jitter_dist="uniform")
    d = np.array([o[0] for o in _offers(sh)])
    assert d.min() >= 0.030 - 1e-12 and d.max() <= 0.070 + 1e-12
    assert abs(d.mean() - 0.050) < 0.0005
    assert d.std() == pytest.approx(0.020 / np.sqrt(3), rel=0.05)
    st = sh.stats[("f1", "f2")]
    assert st.delay_max_s == pytest.approx(d.max())
    assert st.delay_sum_s == pytest.approx(d.sum())
    assert sh.stats_dict()["f1->f2"]["delay_mean_s"] == pytest.approx(d.mean())


def test_normal_jitter_clipped_at_zero():
    sh = _shaper(delay_ms=10.0, jitter_ms=20.0, jitter_dist="normal")
    d = np.array([o[0] for o in _offers(sh)])
    assert d.min() == 0.0
    # P(10 + 20 Z < 0) = P(Z < -0.5) ~ 0.309
    assert abs((d == 0.0).mean() - 0.309) < 0.02
    sh = _shaper(delay_ms=100.0, jitter_ms=10.0, jitter_dist="normal")
    d = np.array([o[0] for o in _offers(sh)])
    assert abs(d.mean() - 0.100) < 0.0005
    assert d.std() == pytest.approx(0.010, rel=0.05)


def test_pareto_jitter_heavy_right_tail():
    sh = _shaper(delay_ms=100.0, jitter_ms=10.0, jitter_dist="pareto")
    d = np.array([o[0] for o in _offers(sh)])
    assert d.min() >= 0.0
    assert abs(d.mean() - 0.100) < 0.001
    assert d.max() - 0.100 > 3 * (0.100 - d.min())  # skewed to the right


def test_reorder_fraction_zero_delay():
    sh = _shaper(delay_ms=50.0, reorder=0.25)
    outcomes = _offers(sh)
    zero = np.mean([o == [0.0] for o in outcomes])
    assert abs(zero - 0.25) < 0.015
    assert sh.stats[("f1", "f2")].reordered == sum(o == [0.0] for o in outcomes)
    assert all(o in ([0.0], [pytest.approx(0.05)]) for o in outcomes)


def test_duplicate_fraction_two_copies_own_delays():
    sh = _shaper(delay_ms=50.0, jitter_ms=10.0, duplicate=0.2)
    outcomes = _offers(sh)
    lens = np.array([len(o) for o in outcomes])
    assert set(lens) == {1, 2}
    assert abs((lens == 2).mean() - 0.2) < 0.015
    dups = [o for o in outcomes if len(o) == 2]
    assert all(a != b for a, b in dups)  # independent delay samples
    st = sh.stats[("f1", "f2")]
    assert st.duplicated == len(dups) and st.delivered == lens.sum()


def test_loss_and_duplicate_combine():
    sh = _shaper(loss=0.5, duplicate=1.0)
    lens = np.array([len(o) for o in _offers(sh)])
    assert set(lens) == {0, 2}
    assert abs((lens == 0).mean() - 0.5) < 0.02


# --------------------------------------------------------------------------- blackouts


def _bo_shaper(*blackouts: Blackout, **link) -> Shaper:
    model = ShaperModel(default=LinkModel(**link), blackouts=blackouts)
    return Shaper(model, np.random.default_rng(0))


def test_blackout_per_link_direction_only():
    sh = _bo_shaper(Blackout(src="f1", dst="f2"))
    assert sh.offer("f1", "f2", 0, 0.0) == []
    assert sh.offer("f2", "f1", 0, 0.0) == [0.0]
    assert sh.offer("f1", "f3", 0, 0.0) == [0.0]


def test_blackout_src_only_is_leader_never_heard():
    sh = _bo_shaper(Blackout(src="leader"))
    assert all(sh.offer("leader", f, s, 0.0) == [] for f in ("f1", "f2") for s in range(5))
    assert sh.offer("f1", "leader", 0, 0.0) == [0.0]


def test_blackout_agent_both_directions():
    sh = _bo_shaper(Blackout(agent="f3"))
    assert sh.offer("f3", "f1", 0, 0.0) == []
    assert sh.offer("f1", "f3", 0, 0.0) == []
    assert sh.offer("f1", "f2", 0, 0.0) == [0.0]


def test_blackout_step_window():
    sh = _bo_shaper(Blackout(agent="f3", from_step=10, until_step=20))
    got = [bool(sh.offer("f1", "f3", s, 0.0)) for s in range(30)]
    assert got == [True] * 10 + [False] * 10 + [True] * 10
    # Open upper bound: silent from step 5 on (the paper's schedule).
    sh = _bo_shaper(Blackout(agent="f3", from_step=5))
    assert [bool(sh.offer("f3", "f1", s, 0.0)) for s in range(8)] == [True] * 5 + [False] * 3


def test_blackout_time_window():
    b = Blackout(src="f1", from_s=1.0, until_s=2.5)
    sh = _bo_shaper(b)
    times = [0.0, 0.99, 1.0, 2.0, 2.49, 2.5, 10.0]
    got = [bool(sh.offer("f1", "f2", 0, t)) for t in times]
    assert got == [True, True, False, False, False, True, True]
    assert b.applies("f1", "x", 7, 1.5) and not b.applies("x", "f1", 7, 1.5)


def test_blackout_permanent_and_counted_separately():
    sh = _bo_shaper(Blackout(src="f1", dst="f2"), loss=0.5)
    _offers(sh, 1000)
    st = sh.stats[("f1", "f2")]
    assert st.dropped_blackout == 1000 and st.dropped_loss == 0 and st.delivered == 0
    _offers(sh, 1000, src="f2", dst="f1")
    st = sh.stats[("f2", "f1")]
    assert st.dropped_blackout == 0 and 400 < st.dropped_loss < 600


def test_blackout_step_and_time_bounds_combine():
    b = Blackout(from_step=0, until_step=10, from_s=5.0)
    assert b.applies("a", "b", 3, 6.0)
    assert not b.applies("a", "b", 3, 4.0)
    assert not b.applies("a", "b", 12, 6.0)


# --------------------------------------------------------------------------- determinism


def _decisions(seed: int, interleave: bool, n: int = 2000) -> list[list[float]]:
    model = ShaperModel(
        default=LinkModel(loss=0.2, delay_ms=30, jitter_ms=10, reorder=0.1, duplicate=0.1),
        links={("f2", "f1"): LinkModel(ge_p=0.1, ge_r=0.3, jitter_dist="normal", jitter_ms=5)},
    )
    sh = Shaper(model, np.random.default_rng(seed))
    out = []
    for k in range(n):
        if interleave:
            for _ in range(k % 3):
                sh.offer("f2", "f1", k, 0.0)
                sh.offer("f3", "f1", k, 0.0)
        out.append(sh.offer("f1", "f2", k, 0.0))
    return out


def test_same_seed_same_decisions():
    assert _decisions(7, False) == _decisions(7, False)


def test_other_links_do_not_shift_a_links_stream():
    assert _decisions(7, True) == _decisions(7, False)


def test_different_seed_different_decisions():
    assert _decisions(7, False) != _decisions(8, False)


def test_stable_hash_is_crc32_of_link_name():
    assert stable_hash("f1", "f2") == zlib.crc32(b"f1->f2")
    assert stable_hash("f1", "f2") != stable_hash("f2", "f1")


# --------------------------------------------------------------------------- run-time model


def test_set_model_changes_loss_rate_at_run_time():
    sh = _shaper(seed=1)
    before = _lost(_offers(sh, 5000)).mean()
    sh.set_model(sh.model.updated({"default": {"loss": 0.5}}))
    after = _lost(_offers(sh, 5000, t0=5000)).mean()
    assert before == 0.0
    assert abs(after - 0.5) < 0.03
    assert sh.stats[("f1", "f2")].offered == 10_000


def test_set_model_keeps_ge_state_and_streams():
    model = ShaperModel(default=LinkModel(ge_p=0.5, ge_r=0.01))
    sh = Shaper(model, np.random.default_rng(2))
    _offers(sh, 100)
    assert sh.ge_bad("f1", "f2")
    sh.set_model(model.updated({"default": {"delay_ms": 5.0}}))
    assert sh.ge_bad("f1", "f2")
    # Swapping in an identical model does not perturb the decision sequence.
    a = Shaper(model, np.random.default_rng(2))
    b = Shaper(model, np.random.default_rng(2))
    seq_a = _offers(a, 300)
    seq_b = _offers(b, 150)
    b.set_model(ShaperModel.from_dict(model.to_dict()))
    seq_b += _offers(b, 150, t0=150)
    assert seq_a == seq_b


def test_update_via_shaper_and_blackouts():
    sh = _shaper()
    assert sh.offer("f1", "f2", 0, 0.0) == [0.0]
    sh.update({"add_blackouts": [{"agent": "f2"}]})
    assert sh.offer("f1", "f2", 1, 0.0) == []
    sh.update({"blackouts": []})
    assert sh.offer("f1", "f2", 2, 0.0) == [0.0]


# --------------------------------------------------------------------------- from_dict


def test_model_from_dict_layers_links_over_default():
    m = ShaperModel.from_dict(
        {
            "default": {"loss": 0.1, "delay_ms": 20},
            "links": {"f1->f2": {"loss": 0.9}, " f3 -> f4 ": {"jitter_ms": 5}},
            "blackouts": [{"agent": "f5", "from_step": 3}, {"src": "leader"}],
        }
    )
    assert m.default == LinkModel(loss=0.1, delay_ms=20.0)
    assert m.link("f1", "f2") == LinkModel(loss=0.9, delay_ms=20.0)
    assert m.link("f3", "f4").jitter_ms == 5.0
    assert m.link("f2", "f1") is m.default
    assert m.blackouts == (Blackout(agent="f5", from_step=3), Blackout(src="leader"))
    assert ShaperModel.from_dict(m.to_dict()) == m


def test_updated_returns_new_model_and_removes_links():
    m = ShaperModel.from_dict({"links": {"a->b": {"loss": 0.5}}})
    m2 = m.updated({"links": {"a->b": {"delay_ms": 3}}})
    assert m.link("a", "b") == LinkModel(loss=0.5)
    assert m2.link("a", "b") == LinkModel(loss=0.5, delay_ms=3.0)
    m3 = m2.updated({"links": {"a->b": None}})
    assert m3.link("a", "b") is m3.default
    assert m.replace(blackouts=(Blackout(),)).blackouts == (Blackout(),)


def test_stats_dict_json_friendly():
    sh = _shaper(loss=0.5)
    _offers(sh, 100)
    sh.offer("f2", "f1", 0, 0.0)
    d = json.loads(json.dumps(sh.stats_dict()))
    assert set(d) == {"f1->f2", "f2->f1"}
    assert d["f1->f2"]["offered"] == 100
    assert d["f1->f2"]["delivered"] + d["f1->f2"]["dropped_loss"] == 100
    assert sh.totals()["offered"] == 101


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("d", "field"),
    [
        ({"loss": 1.5}, "loss"),
        ({"loss": -0.1}, "loss"),
        ({"loss": "x"}, "loss"),
        ({"loss": True}, "loss"),
        ({"ge_p": 2}, "ge_p"),
        ({"ge_r": -1}, "ge_r"),
        ({"ge_1h": 1.1}, "ge_1h"),
        ({"ge_1k": -0.5}, "ge_1k"),
        ({"reorder": 1.01}, "reorder"),
        ({"duplicate": -0.01}, "duplicate"),
        ({"delay_ms": -1}, "delay_ms"),
        ({"jitter_ms": float("inf")}, "jitter_ms"),
        ({"jitter_dist": "gauss"}, "jitter_dist"),
        ({"lsos": 0.1}, "lsos"),
    ],
)
def test_link_model_validation_names_field(d, field):
    with pytest.raises(ValueError, match=field):
        LinkModel.from_dict(d)


def test_validation_messages_give_range():
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        LinkModel.from_dict({"loss": 2})
    with pytest.raises(ValueError, match="'uniform', 'normal', 'pareto'"):
        LinkModel(jitter_dist="laplace")
    with pytest.raises(ValueError,
                       match=r"delay_ms: -5\.0 is outside the allowed range \[0, inf\]"):
        LinkModel(delay_ms=-5)


@pytest.mark.parametrize(
    ("d", "field"),
    [
        ({"links": {"f1f2": {}}}, "links"),
        ({"links": {"f1->f2": {"loss": 3}}}, "loss"),
        ({"default": {"jitter_dist": 1}}, "jitter_dist"),
        ({"blackouts": [{"from_step": 1.5}]}, "from_step"),
        ({"blackouts": [{"until_s": "soon"}]}, "until_s"),
        ({"blackouts": [{"agnet": "f1"}]}, "agnet"),
        ({"blackouts": {"agent": "f1"}}, "blackouts"),
        ({"defaults": {}}, "defaults"),
    ],
)
def test_shaper_model_validation_names_field(d, field):
    with pytest.raises(ValueError, match=field):
        ShaperModel.from_dict(d)


# --------------------------------------------------------------------------- queue


def test_delivery_queue_order_and_stability():
    q = DeliveryQueue()
    assert len(q) == 0 and q.next_due() is None and q.pop_due(1e9) == []
    for t, item in [(0.3, "c"), (0.1, "a1"), (0.2, "b"), (0.1, "a2"), (0.5, "e"), (0.1, "a3")]:
        q.push(t, item)
    assert len(q) == 6 and q.next_due() == 0.1
    assert q.pop_due(0.05) == []
    assert q.pop_due(0.1) == ["a1", "a2", "a3"]  # due exactly now counts, push order kept
    assert q.next_due() == 0.2
    assert q.pop_due(0.4) == ["b", "c"]
    assert len(q) == 1
    assert q.pop_due(10.0) == ["e"]
    assert len(q) == 0 and q.next_due() is None


def test_delivery_queue_with_shaper_delays():
    sh = _shaper(delay_ms=50, jitter_ms=40, reorder=0.2, duplicate=0.1)
    q = DeliveryQueue()
    for k in range(500):
        for d in sh.offer("f1", "f2", k, 0.01 * k):
            q.push(0.01 * k + d, k)
    times = []
    while len(q):
        t = q.next_due()
        times.append(t)
        q.pop_due(t)
    assert times == sorted(times)
