"""Communication model: the paper's schedule, Bernoulli loss, determinism, statistics."""

from __future__ import annotations

import numpy as np
import pytest

from agents.config import CommCfg
from agents.links import CommModel, Transmissions

FOLLOWERS = [f"f{i}" for i in range(1, 7)]


def _model(seed=0, **kw) -> CommModel:
    return CommModel(CommCfg(**kw), np.random.default_rng(seed))


def test_paper_schedule_leader_never_delivered():
    cm = _model()
    for step in range(30):
        for f in FOLLOWERS:
            assert not cm.up("leader", f, step)
            assert not cm.deliver("leader", f, step)
    assert cm.stats[("leader", "f3")] == Transmissions(sent=30, delivered=0, dropped=30)


def test_leader_heard_when_configured():
    cm = _model(leader_heard=True, silent=[])
    assert all(cm.deliver("leader", f, 5) for f in FOLLOWERS)


def test_paper_schedule_f1_silent_from_step_10_both_ways():
    cm = _model()
    others = FOLLOWERS[1:]
    for step in range(10):
        assert not cm.silent("f1", step)
        for f in others:
            assert cm.deliver("f1", f, step) and cm.deliver(f, "f1", step)
    for step in (10, 11, 50, 10_000):
        assert cm.silent("f1", step)
        for f in others:
            assert not cm.deliver("f1", f, step)
            assert not cm.deliver(f, "f1", step)
    # the rest of the fleet keeps talking
    for step in (0, 10, 40):
        for a in others:
            for b in others:
                if a != b:
                    assert cm.deliver(a, b, step)
    assert not any(cm.silent(f, 99) for f in others)


def test_until_step_is_honoured():
    cm = _model(silent=[{"agent": "f2", "from_step": 3, "until_step": 6},
                        {"agent": "f4", "until_step": 2}])
    assert [cm.silent("f2", k) for k in range(8)] == [False, False, False, True, True, True,
                                                     False, False]
    assert [cm.silent("f4", k) for k in range(4)] == [True, True, False, False]
    assert cm.up("f2", "f3", 2) and not cm.up("f3", "f2", 5) and cm.up("f3", "f2", 6)


def test_bernoulli_loss_rate():
    cm = _model(seed=11, silent=[], loss=0.3)
    n = 20_000
    got = sum(cm.deliver("f2", "f3", k) for k in range(n))
    assert abs((n - got) / n - 0.3) < 0.01
    st = cm.stats[("f2", "f3")]
    assert (st.sent, st.delivered + st.dropped, st.delivered) == (n, n, got)


def test_no_loss_and_full_loss():
    assert all(_model(silent=[], loss=0.0).deliver("f1", "f2", k) for k in range(500))
    assert not any(_model(silent=[], loss=1.0).deliver("f1", "f2", k) for k in range(500))


def _outcomes(cm, n=300):
    return [cm.deliver(a, b, k) for k in range(n) for a, b in (("f1", "f2"), ("f2", "f3"))]


def test_deterministic_for_a_seed():
    a = _outcomes(_model(seed=5, silent=[], loss=0.4))
    b = _outcomes(_model(seed=5, silent=[], loss=0.4))
    c = _outcomes(_model(seed=6, silent=[], loss=0.4))
    assert a == b
    assert a != c


def test_a_schedule_does_not_shift_the_random_stream_of_other_links():
    base = _model(seed=8, silent=[], loss=0.5)
    sched = _model(seed=8, silent=[{"agent": "f1", "from_step": 0}], loss=0.5)
    a, b = _outcomes(base), _outcomes(sched)
    assert a[1::2] == b[1::2]  # f2 -> f3 unchanged
    assert not any(b[0::2])  # f1 -> f2 down
    assert any(a[0::2])


def test_stats_and_totals():
    cm = _model()
    for step in (9, 10):
        cm.deliver("f1", "f2", step)
        cm.deliver("f2", "f3", step)
        cm.deliver("leader", "f2", step)
    assert cm.stats[("f1", "f2")] == Transmissions(sent=2, delivered=1, dropped=1)
    assert cm.stats[("f2", "f3")] == Transmissions(sent=2, delivered=2, dropped=0)
    assert cm.stats[("leader", "f2")] == Transmissions(sent=2, delivered=0, dropped=2)
    assert cm.totals() == {"sent": 6, "delivered": 3, "dropped": 3}
    # up() is a pure query: it counts nothing
    cm.up("f4", "f5", 3)
    assert ("f4", "f5") not in cm.stats
    assert _model().totals() == {"sent": 0, "delivered": 0, "dropped": 0}


@pytest.mark.parametrize("loss", [0.1, 0.7])
def test_loss_applies_to_every_link_independently(loss):
    cm = _model(seed=3, silent=[], loss=loss)
    n = 4000
    for k in range(n):
        cm.deliver("f1", "f2", k)
        cm.deliver("f2", "f1", k)
    for key in (("f1", "f2"), ("f2", "f1")):
        assert abs(cm.stats[key].dropped / n - loss) < 0.03
