"""A neighbour whose controller died, and the fallback ladder's constraint check.

On the direct plant a dead controller's vehicle flies its last plan out, then brakes; the
follower predicts it so (the plan shifted, the braking beyond), and once that plan is used up,
braking from where the EKF has it; under an autopilot the failsafe takes the vehicle at once.
A fallback plan is flown only if it keeps this step's collision constraints, else the
clearest candidate is. Under an autopilot, where a follower's own plan starts.
"""

from __future__ import annotations

import numpy as np
import pytest

from agents import models
from agents.collection import ReceivedPlan
from agents.config import load_config
from agents.fallback import brake_plan
from agents.follower import (
    MODE_BRAKE,
    MODE_ITERATE,
    MODE_SHIFTED,
    FollowerAgent,
    clearance,
)
from agents.ocp import STATUS_FAILED, Solution
from agents.rendezvous import landing_spots

DT = 0.2


def _fly_f2(agent: FollowerAgent, steps: int = 10, v=(2.0, 0.0, -1.0)) -> np.ndarray:
    """Measurements of f2 flying at constant velocity v from (0, 5, 8); its position now."""
    v = np.asarray(v)
    p0 = np.array([0.0, 5.0, 8.0])
    agent.observe_leader(0.0, np.zeros(3))
    for k in range(steps + 1):
        agent.observe("f2", k * DT, p0 + v * k * DT)
    return p0 + v * steps * DT


def _plan_of(p: np.ndarray, v: np.ndarray, step: int, N: int) -> ReceivedPlan:
    st = np.zeros((N + 1, 9))
    st[:, 0:3] = p + np.outer(np.arange(N + 1) * DT, v)
    st[:, 3:6] = v
    return ReceivedPlan("f2", step, "follower", st)


def test_a_gone_neighbour_is_predicted_flying_its_plan_out_and_its_plans_are_refused(agent):
    t, N = 10, agent.N
    p = _fly_f2(agent, t)
    v = np.array([2.0, 0.0, -1.0])
    plan = _plan_of(p - v * DT, v, t - 1, N)
    assert agent.receive(plan)
    assert agent.track("f2", t)[1] == "shift"  # alive: its plan is believed
    agent.set_gone("f2", True, t)
    tr, src = agent.track("f2", t)
    assert src == "flyout" and tr.age == 1
    assert agent.collection.latest("f2") is None  # no copy of it is taken any more
    np.testing.assert_allclose(tr.pos[:N], plan.states[1:, :3])  # its plan, flown out
    assert not tr.predicted[:N].any() and np.all(tr.lam[:N] == 0.0)
    # beyond the plan's end it brakes, predicted and tightened by the EKF's covariance
    assert tr.predicted[N] and tr.lam[N] > 0.0
    assert np.linalg.norm(tr.vel[N]) < np.linalg.norm(v)
    assert not agent.receive(_plan_of(p, v, t + 1, N))  # a copy still in flight is refused
    agent.set_gone("f2", False, t + 2)  # restarted: its new plans count again
    assert agent.receive(_plan_of(p, v, t + 2, N))
    assert agent.track("f2", t + 2)[1] == "plan"
    with pytest.raises(ValueError, match="unknown neighbour"):
        agent.set_gone("f9", True, t)


def test_a_gone_neighbour_whose_plan_is_used_up_is_predicted_braking(agent):
    t, N = 30, agent.N
    p = _fly_f2(agent, t)
    v = np.array([2.0, 0.0, -1.0])
    assert agent.receive(_plan_of(p - v * N * DT, v, t - N, N))
    agent.set_gone("f2", True, t)
    tr, src = agent.track("f2", t)
    assert src == "brake"
    assert agent.collection.latest("f2") is None  # its last plan is dropped
    assert np.linalg.norm(tr.pos[0] - p) < 0.3  # starts where the EKF has it
    speed = np.linalg.norm(tr.vel, axis=1)
    assert speed[0] > 1.5 and speed[-1] < 0.2  # it comes to a hover
    # it stops well short of where its plan would have taken it
    assert np.linalg.norm(tr.pos[-1] - p) < 0.5 * np.linalg.norm(v) * N * DT
    assert tr.predicted.all() and np.all(tr.lam > 0)  # tightened by the EKF's covariance
    # ... as the EKF spreads (with its calibrated factors) while it still moves, then held
    # once its failsafe has it hover
    free = agent._quad_prediction("f2", t).lam
    k = int(np.argmax(speed < 0.2))
    assert 0 < k < N and np.all(tr.lam[:k + 1] == free[:k + 1])
    assert np.all(tr.lam[k:] == tr.lam[k]) and tr.lam[-1] < free[-1]


def test_clearance_by_hand():
    N, fr = 3, (0.5, 1.0)
    st = np.zeros((N + 1, 9))  # hovering at the origin
    nb = np.zeros((1, N, 2, 3))
    nb[..., 0] = 2.0  # a neighbour point 2 m away in x everywhere
    rad = np.full((1, N, 2), 1.2)
    assert clearance(st, nb, rad, fr, DT, c_z=1.0) == pytest.approx(0.8)
    nb2 = np.zeros((1, N, 2, 3))
    nb2[..., 2] = 1.0  # 1 m above: with c_z = 2 it counts as 2 m
    assert clearance(st, nb2, rad, fr, DT, c_z=2.0) == pytest.approx(0.8)
    assert clearance(st, nb, np.zeros_like(rad), fr, DT, 1.0) == float("inf")
    assert clearance(st, np.zeros((0, N, 2, 3)), np.zeros((0, N, 2)), fr, DT, 1.0) == float("inf")


def _failed(agent: FollowerAgent, inputs: np.ndarray) -> Solution:
    N = agent.N
    return Solution(STATUS_FAILED, inputs[0], np.zeros((N + 1, 9)), inputs, 0.01, 60, 1.0,
                    0.5, "test failure")


def _hover_inputs(agent: FollowerAgent) -> np.ndarray:
    g = agent.ocp.quad.g
    return np.tile([g, 0.0, 0.0, 0.0], (agent.N, 1))


def _decide(agent, t, x, sol, nb_pos, nb_rad):
    far_away = np.full((agent.N, nb_pos.shape[2], 2), 1e3)  # the platform: no funnel here
    agent._nb = (nb_pos, nb_rad, far_away)
    nf = len(agent.ocp.fractions)
    assert nb_pos.shape[2] == nf
    return agent._decide(t, x, sol, 1.0, {}, {})


def test_the_shifted_plan_is_not_flown_into_a_neighbour(agent):
    N, nf = agent.N, len(agent.ocp.fractions)
    x = np.zeros(9)
    x[2] = 5.0
    x[3] = 2.0  # flying +x at 2 m/s
    # the previous plan flies on at 2 m/s
    prev = np.tile(x, (N + 1, 1))
    prev[:, 0] = 2.0 * DT * np.arange(-1, N)
    agent.prev = (4, prev, _hover_inputs(agent))
    # a neighbour hovers 1.5 m ahead on that line (the braking plan stops within ~1 m)
    nb_pos = np.zeros((1, N, nf, 3))
    nb_pos[..., 0], nb_pos[..., 2] = 1.5 + 1.2, 5.0
    nb_rad = np.full((1, N, nf), 1.2)
    out = _decide(agent, 5, x, _failed(agent, _hover_inputs(agent)), nb_pos, nb_rad)
    assert out.mode == MODE_BRAKE
    assert np.all(np.isfinite(out.u)) and np.all(out.u >= agent.ocp.ulo - 1e-12)
    # with nothing near, the ladder's first rung (the shifted plan) is taken as before
    agent.prev = (4, prev, _hover_inputs(agent))
    out = _decide(agent, 5, x, _failed(agent, _hover_inputs(agent)), nb_pos, nb_rad * 0)
    assert out.mode == MODE_SHIFTED


def test_the_failed_solves_inputs_are_flown_when_only_they_keep_clear(agent):
    N, nf = agent.N, len(agent.ocp.fractions)
    x = np.zeros(9)
    x[2] = 5.0
    x[3] = 2.0
    agent.prev = None  # no plan to shift: braking is the only rung
    # a neighbour sits where the vehicle comes to rest if it brakes; the failed solve's
    # inputs climb away (full thrust)
    rest = x[:3] + np.array([1.0, 0.0, 0.0])
    nb_pos = np.broadcast_to(rest, (1, N, nf, 3)).copy()
    nb_rad = np.full((1, N, nf), 1.0)
    climb = _hover_inputs(agent)
    climb[:, 0] = agent.ocp.uhi[0]
    out = _decide(agent, 5, x, _failed(agent, climb), nb_pos, nb_rad)
    assert out.mode == MODE_ITERATE
    assert out.plan[-1, 2] > x[2] + 2.0  # it climbed
    assert np.allclose(out.inputs, np.clip(climb, agent.ocp.ulo, agent.ocp.uhi))
    # the rolled-out plan is the model's own flight of those inputs
    st = out.plan
    nxt = models.rk4_np(models.quad_rhs_np, st[0], out.inputs[0], DT, agent.ocp.quad)
    assert np.allclose(st[1], nxt)


def test_a_fallback_does_not_dive_through_the_funnel(agent):
    """Low over the water beside the platform and sinking fast: braking would still sink
    below the funnel, so the failed solve's climbing inputs are flown instead."""
    N, nf = agent.N, len(agent.ocp.fractions)
    x = np.zeros(9)
    x[0], x[2], x[5] = 4.0, 2.6, -3.0  # 4 m from the platform centre, sinking at 3 m/s
    agent.prev = None
    centre = np.zeros((N, nf, 2))  # the platform at the origin, funnel h_s high outside it
    agent._nb = (np.zeros((0, N, nf, 3)), np.zeros((0, N, nf)), centre)
    climb = _hover_inputs(agent)
    climb[:, 0] = agent.ocp.uhi[0]
    out = agent._decide(5, x, _failed(agent, climb), 1.0, {}, {})
    assert out.mode == MODE_ITERATE
    braking, _ = brake_plan(x, N, DT, agent.ocp.quad, agent.cfg.follower)
    assert agent._margin(braking) < agent._margin(out.plan)  # the clearest is flown
    assert agent._margin(braking) < -0.5  # braking alone would sink well below the funnel


def test_under_an_autopilot_a_dead_controllers_vehicle_holds_its_last_setpoint_then_lands():
    cfg = load_config(overrides=["solver.codegen=false", "plant.kind=autopilot"])
    names = [f"f{i + 1}" for i in range(cfg.scenario.followers)]
    agent = FollowerAgent(cfg, "f1", landing_spots(cfg)[0], names[1:])
    t, N = 10, agent.N
    p = _fly_f2(agent, t)
    v = np.array([2.0, 0.0, -1.0])
    plan = _plan_of(p, v, t - 1, N)
    assert agent.receive(plan)
    agent.set_gone("f2", True, t)
    tr, src = agent.track("f2", t)
    assert src == "brake"
    target = plan.states[1, :3]  # the last setpoint it was sent
    assert np.linalg.norm(tr.pos[0] - p) < 0.3  # from where the EKF has it now
    assert np.linalg.norm(tr.pos[5] - target) < 0.2  # at its last setpoint within a second
    # still hovering there at the setpoint-loss timeout + the BRAKE hold: 3 s after
    ap = cfg.autopilot
    k_land = int(np.ceil((ap.setpoint_timeout_s + 2.0) / DT))
    assert abs(tr.pos[k_land, 2] - target[2]) < 0.05
    # then it descends at the land speed
    assert tr.pos[N, 2] == pytest.approx(target[2] - 0.5 * (N * DT - 3.0), abs=0.05)
    assert np.all(np.isfinite(tr.vel))


def test_a_braking_neighbour_is_avoided_over_the_whole_horizon(agent, cfg):
    """Its failsafe's law, not a free flight, predicts it: every step of the horizon keeps
    clear of it, not only the first `safety.predicted_steps` (an EKF flight's)."""
    t = 10
    p = _fly_f2(agent, t)
    for name in agent.neighbours[1:]:  # the others hover far away, heard from by plans only
        far = np.array([40.0, 10.0 * int(name[1:]), 8.0])
        for k in range(t * 5 + 1):
            agent.observe(name, k * DT / 5, far)
    agent.set_gone("f2", True, t)
    x = np.zeros(9)
    x[:3] = p + np.array([3.0, 0.0, 0.0])
    lead, _ = agent.track("leader", t)
    _, rad, _, sources, _ = agent._constraints(t, x, x, lead, None)
    j = agent.neighbours.index("f2")
    assert sources["f2"] == "brake"
    assert cfg.safety.predicted_steps < agent.N
    assert np.all(rad[j] >= cfg.safety.R)


def test_under_an_autopilot_a_plan_starts_on_the_one_before_unless_the_vehicle_left_it():
    """safety.compat under an autopilot: the plan of step t starts on the state the last
    plan holds for t (position too: the tracking error is not moved into the plans), unless
    the vehicle is farther from it than the tracking bound (then from where it is, counted);
    with the budget off, or on the direct plant, from the measured state."""
    cfg = load_config(overrides=["solver.codegen=false", "plant.kind=autopilot",
                                 "safety.compat=true"])
    names = [f"f{i + 1}" for i in range(cfg.scenario.followers)]
    agent = FollowerAgent(cfg, "f1", landing_spots(cfg)[0], names[1:])
    plan = np.zeros((agent.N + 1, models.Q_NX))
    plan[:, 0] = 1.0 + 0.4 * np.arange(agent.N + 1)  # 2 m/s along x at 5 m
    plan[:, 2], plan[:, 3] = 5.0, 2.0
    agent.sent = (7, plan)
    near = plan[1].copy()
    near[0] += 0.05  # within the bound (0.13 m at rest)
    start = agent._start(8, near)
    np.testing.assert_array_equal(start, plan[1])
    assert agent.reanchored == 0
    far = plan[1].copy()
    far[1] += 0.5
    np.testing.assert_array_equal(agent._start(8, far), far)
    assert agent.reanchored == 1
    for over in (["safety.compat=false"], ["plant.kind=direct"]):
        other = FollowerAgent(load_config(overrides=["solver.codegen=false",
                                                     "plant.kind=autopilot",
                                                     "safety.compat=true", *over]),
                              "f1", landing_spots(cfg)[0], names[1:])
        other.sent = (7, plan)
        np.testing.assert_array_equal(other._start(8, near), near)
