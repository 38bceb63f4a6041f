"""What the sim flies for a missing follower: its last plan, then the brake; never a plan
from before a brake."""

from __future__ import annotations

import numpy as np

from agents import models, wire
from agents.config import FollowerCfg
from agents.fallback import brake_input
from sim.runtime.attendance import Attendance

QP, FC = models.QuadParams(), FollowerCfg()


def _input(sender: str, step: int, u_plan: np.ndarray) -> wire.Input:
    return wire.Input(header=wire.Header(sender=sender, seq=step, step=step, stamp=0.2 * step),
                      agent_kind="follower", u=u_plan[0], u_plan=u_plan, landed=0)


def _plan(step: int) -> np.ndarray:
    """A plan whose inputs name their step: input k is [10 + step + k, 0, 0, 0]."""
    return np.array([[10.0 + step + k, 0.0, 0.0, 0.0] for k in range(20)])


def test_a_late_follower_flies_its_last_plan_on():
    att = Attendance(["f1"], realtime=True)
    att.heard(_input("f1", 4, _plan(4)), 4)
    x = np.zeros(models.Q_NX)
    np.testing.assert_array_equal(att.follower_input(0, 6, {}, x, QP, FC), _plan(4)[2])


def test_a_follower_back_from_a_brake_never_flies_its_plan_from_before_it():
    """Heard last at step 4, found gone at 6 (its input of 4 proved it ran through 5), its
    vehicle brakes from 7; back at 10 and late with its first input: the vehicle brakes on
    (the plan of step 4 is for where the vehicle no longer is); its first plan after the
    brake flies."""
    att = Attendance(["f1"], realtime=True)
    att.heard(_input("f1", 4, _plan(4)), 4)
    x = np.zeros(models.Q_NX)
    x[models.QVEL] = [1.0, -0.5, -0.8]  # still moving: a brake is not a hover input
    for t in range(5, 10):
        att.update(t, alive=set(), inputs={})
        u = att.follower_input(0, t, {}, x, QP, FC)
        want = _plan(4)[t - 4] if t <= 6 else brake_input(x, QP, FC)
        np.testing.assert_array_equal(u, want)
    assert att.events == ["f1:gone:6"]
    att.update(10, alive={"f1"}, inputs={})
    assert att.events[-1] == "f1:back:10"
    brake = brake_input(x, QP, FC)
    np.testing.assert_array_equal(att.follower_input(0, 10, {}, x, QP, FC), brake)
    att.heard(_input("f1", 10, _plan(10)), 11)  # its first input after the brake, late
    np.testing.assert_array_equal(att.follower_input(0, 11, {}, x, QP, FC), _plan(10)[1])
