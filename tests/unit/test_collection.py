"""Data collection D_i(t) and shift-and-predict (paper eq. 14)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.collection import (
    DataCollection,
    ReceivedPlan,
    positions_velocities,
    shift_indices,
)
from agents.predictor import Prediction

N = 20


# --- shift_indices --------------------------------------------------------------------------


def test_shift_indices_known_answers() -> None:
    assert shift_indices(0, N).tolist() == list(range(21))
    assert shift_indices(1, N).tolist() == [*range(1, 20), -1, -1]
    assert shift_indices(N - 2, N).tolist() == [18, 19] + [-1] * 19
    assert shift_indices(N - 1, N).tolist() == [-1] * 21
    for k in (N, N + 1, 100):
        assert shift_indices(k, N).tolist() == [-1] * 21
    assert shift_indices(None, N).tolist() == [-1] * 21
    k = 5
    idx = shift_indices(k, N)
    assert idx.shape == (N + 1,) and idx.dtype.kind == "i"
    assert idx[: N - k].tolist() == list(range(k, N)) and np.all(idx[N - k :] == -1)


def test_shift_indices_max_age_and_errors() -> None:
    assert shift_indices(3, N, max_age=3)[0] == 3
    assert shift_indices(4, N, max_age=3).tolist() == [-1] * 21
    assert shift_indices(0, N, max_age=0).tolist() == list(range(21))
    with pytest.raises(ValueError, match="non-negative"):
        shift_indices(-1, N)
    with pytest.raises(ValueError):
        shift_indices(0, 0)


# --- fixtures -------------------------------------------------------------------------------


def _follower_plan(sender: str, step: int, offset: float = 0.0) -> ReceivedPlan:
    """Distinctive states: states[row, col] = 100 row + col + offset."""
    row = np.arange(N + 1)[:, None]
    col = np.arange(9)[None, :]
    return ReceivedPlan(sender=sender, step=step, kind="follower",
                        states=(100.0 * row + col + offset).astype(float))


def _prediction() -> Prediction:
    """Distinctive prediction: negative values, lam = 0.01 (k + 1)."""
    k = np.arange(N + 1, dtype=float)
    pos = -np.stack([1000 + k, 2000 + k, 3000 + k], axis=1)
    vel = -np.stack([10 + k, 20 + k, 30 + k], axis=1)
    lam = 0.01 * (k + 1)
    cov = np.zeros((N + 1, 3, 3))
    cov[:, 0, 0] = lam
    return Prediction(pos=pos, vel=vel, pos_cov=cov, lam=lam)


# --- DataCollection -------------------------------------------------------------------------


@pytest.mark.parametrize("age", [0, 1, 5, 19, 25])
def test_track_merges_plan_and_prediction(age: int) -> None:
    dc = DataCollection("f0", N)
    plan = _follower_plan("f1", step=100)
    assert dc.receive(plan)
    pred = _prediction()
    t = 100 + age
    tr = dc.track("f1", t, pred)
    n_plan = {0: 21, 1: 19, 5: 15, 19: 0, 25: 0}[age]
    expected_pos = np.empty((N + 1, 3))
    expected_vel = np.empty((N + 1, 3))
    expected_lam = np.zeros(N + 1)
    for k in range(N + 1):
        if k < n_plan:
            expected_pos[k] = plan.states[k + age, 0:3]
            expected_vel[k] = plan.states[k + age, 3:6]
        else:
            expected_pos[k] = pred.pos[k]
            expected_vel[k] = pred.vel[k]
            expected_lam[k] = pred.lam_max[k]
    assert np.array_equal(tr.pos, expected_pos)
    assert np.array_equal(tr.vel, expected_vel)
    assert np.array_equal(tr.lam, expected_lam)
    assert tr.predicted.tolist() == [False] * n_plan + [True] * (N + 1 - n_plan)
    assert tr.age == (age if n_plan else None)
    assert dc.needs_prediction("f1", t) == (n_plan < N + 1)


def test_track_prediction_requirements() -> None:
    dc = DataCollection("f0", N)
    dc.receive(_follower_plan("f1", step=10))
    tr = dc.track("f1", 10, None)  # age 0: whole plan, no EKF needed
    assert not tr.predicted.any() and tr.age == 0
    assert not dc.needs_prediction("f1", 10)
    with pytest.raises(ValueError, match="needs an EKF prediction"):
        dc.track("f1", 11, None)
    # Never heard of: EKF alone.
    assert dc.needs_prediction("leader", 11)
    tr = dc.track("leader", 11, _prediction())
    assert tr.predicted.all() and tr.age is None
    assert np.array_equal(tr.pos, _prediction().pos)
    # A prediction with the wrong horizon is refused.
    short = Prediction(pos=np.zeros((5, 3)), vel=np.zeros((5, 3)), pos_cov=np.zeros((5, 3, 3)))
    with pytest.raises(ValueError, match="points"):
        dc.track("f1", 12, short)
    # A plan claiming a step after t is a bookkeeping bug.
    with pytest.raises(ValueError, match="after the current step"):
        dc.track("f1", 9, _prediction())


def test_max_age_drops_stale_plan() -> None:
    dc = DataCollection("f0", N, max_age=3)
    dc.receive(_follower_plan("f1", step=0))
    assert dc.track("f1", 3, _prediction()).predicted.tolist() == [False] * 17 + [True] * 4
    assert dc.track("f1", 4, _prediction()).predicted.all()


def test_newer_plan_wins_older_rejected_and_counted() -> None:
    dc = DataCollection("f0", N)
    assert dc.receive(_follower_plan("f1", step=5, offset=0.0))
    assert dc.receive(_follower_plan("f1", step=7, offset=0.5))
    assert not dc.receive(_follower_plan("f1", step=6, offset=0.25))
    assert not dc.receive(_follower_plan("f1", step=7, offset=0.75))
    assert dc.stale_rejected == 2
    assert dc.age("f1", 9) == 2
    assert dc.track("f1", 7, None).pos[0, 0] == 0.5
    assert dc.receive(_follower_plan("f2", step=1))
    assert dc.names == ("f1", "f2")
    # Own plans looped back by pub/sub are ignored.
    assert not dc.receive(_follower_plan("f0", step=8))
    assert dc.own_ignored == 1 and "f0" not in dc.names
    dc.forget("f1")
    dc.forget("f1")
    assert dc.names == ("f2",) and dc.age("f1", 9) is None


def test_stored_plan_is_a_copy() -> None:
    dc = DataCollection("f0", N)
    plan = _follower_plan("f1", step=3)
    dc.receive(plan)
    plan.states[:] = -1.0  # sender reuses its buffer
    assert dc.track("f1", 3, None).pos[1, 0] == 100.0


def test_receive_validation() -> None:
    dc = DataCollection("f0", N)
    bad_rows = ReceivedPlan("f1", 1, "follower", np.zeros((N, 9)))
    with pytest.raises(ValueError, match=r"\(21, 9\)"):
        dc.receive(bad_rows)
    with pytest.raises(ValueError, match=r"\(21, 6\)"):
        dc.receive(ReceivedPlan("leader", 1, "leader", np.zeros((N + 1, 9))))
    with pytest.raises(ValueError, match="kind"):
        dc.receive(ReceivedPlan("f1", 1, "blimp", np.zeros((N + 1, 9))))
    states = np.zeros((N + 1, 9))
    states[4, 2] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        dc.receive(ReceivedPlan("f1", 1, "follower", states))
    with pytest.raises(ValueError):
        dc.receive(ReceivedPlan("f1", 1, "follower", np.zeros(N + 1)))
    assert dc.names == () and dc.stale_rejected == 0


def test_leader_plan_conversion() -> None:
    states = np.zeros((N + 1, 6))
    states[:, 0] = np.arange(N + 1)  # x
    states[:, 1] = 2.0  # y
    states[:, 2] = math.pi / 2  # heading north (ENU)
    states[:, 3] = 1.0  # surge 1 m/s
    plan = ReceivedPlan("leader", 4, "leader", states)
    pos, vel = positions_velocities(plan, deck_height=0.3)
    assert np.allclose(vel, [0.0, 1.0, 0.0], atol=1e-12)
    assert np.allclose(pos[:, 2], 0.3) and np.array_equal(pos[:, 0], states[:, 0])
    # Sway is to port (+y body): at heading pi/2 it points to -x.
    states2 = states.copy()
    states2[:, 3], states2[:, 4] = 0.0, 0.5
    _, vel2 = positions_velocities(ReceivedPlan("leader", 4, "leader", states2))
    assert np.allclose(vel2[0], [-0.5, 0.0, 0.0], atol=1e-12)
    dc = DataCollection("f0", N)
    dc.receive(plan)
    tr = dc.track("leader", 5, _prediction(), deck_height=0.3)
    assert np.allclose(tr.vel[:19], [0.0, 1.0, 0.0])
    assert np.allclose(tr.pos[:19, 0], np.arange(1, 20)) and np.allclose(tr.pos[:19, 2], 0.3)


def test_follower_plan_conversion() -> None:
    plan = _follower_plan("f3", 0)
    pos, vel = positions_velocities(plan)
    assert np.array_equal(pos, plan.states[:, 0:3]) and np.array_equal(vel, plan.states[:, 3:6])
