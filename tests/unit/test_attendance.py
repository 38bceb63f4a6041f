"""What the sim flies for a missing follower: its last plan flown out, then the brake; never
a plan from before a brake."""

from __future__ import annotations

import numpy as np

from agents import models, wire
from agents.config import FollowerCfg
from agents.fallback import brake_input, flyout_input, rollout
from sim.runtime.attendance import Attendance

QP, FC, DT = models.QuadParams(), FollowerCfg(), 0.2
X0 = np.array([0.0, 0.0, 5.0, 1.0, -0.5, -0.3, 0.0, 0.0, 0.0])  # at the plan's first step


def _input(sender: str, step: int, u_plan: np.ndarray) -> wire.Input:
    return wire.Input(header=wire.Header(sender=sender, seq=step, step=step, stamp=DT * step),
                      agent_kind="follower", u=u_plan[0], u_plan=u_plan, landed=0)


def _plan(n: int = 5) -> np.ndarray:
    """A gentle plan's inputs: hover thrust, a small pitch and roll."""
    return np.tile([QP.g, 0.03, 0.05, 0.0], (n, 1))


def test_a_missing_follower_flies_its_last_plan_out_then_brakes():
    """Late, then gone: the vehicle tracks the plan's states (on them, the plan's own input;
    off them, pulled back), and brakes once the plan is used up."""
    att = Attendance(["f1"], realtime=True, dt=DT)
    u_plan = _plan()
    att.heard(_input("f1", 4, u_plan), 4)
    states = rollout(X0, u_plan, DT, QP)
    x_at = {4: X0}.__getitem__
    for t in range(5, 9):
        att.update(t, alive=set(), inputs={})
        on = att.follower_input(0, t, {}, states[t - 4], QP, FC, x_at)
        np.testing.assert_allclose(on, u_plan[t - 4], atol=1e-12)  # on the plan: its input
    assert att.events == ["f1:gone:6"]  # gone, its vehicle flies the plan on all the same
    off = states[3].copy()
    off[0] -= 0.5  # half a metre behind the plan in x: pitched forward to catch up
    u = att.follower_input(0, 7, {}, off, QP, FC, x_at)
    assert u[2] > u_plan[3, 2]
    np.testing.assert_allclose(u, flyout_input(off, states, u_plan, 3, QP, FC))
    x = states[-1]
    np.testing.assert_array_equal(att.follower_input(0, 9, {}, x, QP, FC, x_at),
                                  brake_input(x, QP, FC))  # the plan is used up


def test_a_follower_back_from_a_brake_never_flies_its_plan_from_before_it():
    """Its plan used up and its vehicle braked, it is back and late with its first input:
    the vehicle brakes on; its first plan after the brake flies."""
    att = Attendance(["f1"], realtime=True, dt=DT)
    att.heard(_input("f1", 4, _plan()), 4)
    x_at = {4: X0, 12: X0}.__getitem__
    for t in range(5, 12):
        att.update(t, alive=set(), inputs={})
        att.follower_input(0, t, {}, X0, QP, FC, x_at)
    att.update(12, alive={"f1"}, inputs={})
    assert att.events == ["f1:gone:6", "f1:back:12"]
    late = att.follower_input(0, 12, {}, X0, QP, FC, x_at)
    np.testing.assert_array_equal(late, brake_input(X0, QP, FC))
    att.heard(_input("f1", 12, _plan()), 13)  # its first input after the brake, late
    np.testing.assert_allclose(att.follower_input(0, 13, {}, X0, QP, FC, x_at),
                               flyout_input(X0, rollout(X0, _plan(), DT, QP), _plan(), 1,
                                            QP, FC))


def test_the_leaders_stand_in_is_its_plan_then_thrusters_off():
    att = Attendance(["f1"], realtime=False, dt=DT)
    u = np.array([[10.0, 1.0], [20.0, 2.0]])
    att.heard(wire.Input(header=wire.Header("leader", 3, 3, 0.6), agent_kind="leader",
                         u=u[0], u_plan=u, landed=0), 3)
    np.testing.assert_array_equal(att.stand_in("leader", 4, None, QP, FC), u[1])
    np.testing.assert_array_equal(att.stand_in("leader", 5, None, QP, FC), np.zeros(2))
