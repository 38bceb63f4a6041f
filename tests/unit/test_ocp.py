"""Follower and leader OCPs: known optimal solutions, active constraints, solver agreement,
failure reporting, and the leader's reference."""

from __future__ import annotations

import math
import multiprocessing as mp
import warnings

import numpy as np
import pytest

from agents import models
from agents.config import load_config
from agents.constraints import funnel_slope, h_c, hermite_point
from agents.ocp import (
    FAR,
    STATUS_FAILED,
    STATUS_OPTIMAL,
    FollowerOCP,
    LeaderOCP,
    Solution,
    leader_reference,
)

QP = models.QuadParams()
R_EFF = 1.1


# --- fixtures: every OCP is built once per module ----------------------------------------
@pytest.fixture(scope="module")
def ref_cfg():
    """Defaults solved to 1e-5 (the run default, 1e-3, is looser than these known answers)."""
    return load_config(overrides=["solver.tol=1e-5"])


@pytest.fixture(scope="module")
def focp(ref_cfg):
    return FollowerOCP(ref_cfg, 1)


@pytest.fixture(scope="module")
def focp0(ref_cfg):
    return FollowerOCP(ref_cfg, 0)


@pytest.fixture(scope="module")
def ipopt_cfg():
    return load_config(overrides=["solver.name=ipopt"])


@pytest.fixture(scope="module")
def focp_ipopt(ipopt_cfg):
    return FollowerOCP(ipopt_cfg, 1)


@pytest.fixture(scope="module")
def locp(default_cfg):
    return LeaderOCP(default_cfg)


@pytest.fixture(scope="module")
def locp_ipopt(ipopt_cfg):
    return LeaderOCP(ipopt_cfg)


# --- helpers ------------------------------------------------------------------------------
def _hover_state(pos) -> np.ndarray:
    x = np.zeros(models.Q_NX)
    x[models.QPOS] = pos
    return x


def _problem(ocp: FollowerOCP, x0_pos, ref_pos, nb_pos=None, radius=0.0, centre=(50.0, 0.0)):
    """Static reference, static platform centre and (at most) one static neighbour."""
    N, nf = ocp.N, len(ocp.fractions)
    x0 = _hover_state(x0_pos)
    xref = np.zeros((N + 1, models.Q_NX))
    xref[:, models.QPOS] = ref_pos
    ctr = np.broadcast_to(np.asarray(centre, float), (N, nf, 2)).copy()
    nbs = max(ocp.nb, 1)
    pos = np.full((nbs, N, nf, 3), FAR) if nb_pos is None else np.broadcast_to(
        np.asarray(nb_pos, float), (nbs, N, nf, 3)).copy()
    rad = np.full((nbs, N, nf), float(radius))
    return x0, xref, ctr, pos, rad


def _solve(ocp: FollowerOCP, *args, **kw) -> Solution:
    ocp.reset_warm_start()  # tests are independent of each other's solves
    return ocp.solve(*_problem(ocp, *args, **kw))


def _constraint_points(ocp: FollowerOCP, sol: Solution) -> np.ndarray:
    """Every point the OCP constrains: the node ends and the in-step Hermite points."""
    dt = ocp.cfg.scenario.dt
    st = sol.states
    pts = [st[1:, :3]]
    for fr in ocp.fractions[:-1]:
        pts.append(hermite_point(st[:-1, :3], st[:-1, 3:6], st[1:, :3], st[1:, 3:6], fr, dt))
    return np.vstack(pts)


def _run_in_child(fn, timeout: float):
    """Run fn() in a forked child; ('ok', value), ('raised', repr) or ('timeout', None)."""
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)

    def target():
        try:
            child.send(("ok", fn()))
        except BaseException as exc:
            child.send(("raised", repr(exc)))

    proc = ctx.Process(target=target, daemon=True)
    proc.start()
    try:
        if parent.poll(timeout):
            return parent.recv()
        return ("timeout", None)
    finally:
        if proc.is_alive():
            proc.kill()
        proc.join(5.0)


# --- (a) unconstrained hover at the reference ------------------------------------------------
@pytest.mark.parametrize("which", ["focp", "focp0", "focp_ipopt"])
def test_hover_at_reference_is_the_optimum(request, which):
    ocp = request.getfixturevalue(which)
    x0 = _hover_state((2.0, -1.0, 5.0))
    sol = _solve(ocp, x0[:3], x0[:3], nb_pos=(30.0, 30.0, 5.0), radius=0.0)
    assert sol.status == STATUS_OPTIMAL and sol.ok
    assert sol.states.shape == (ocp.N + 1, 9) and sol.inputs.shape == (ocp.N, 4)
    np.testing.assert_allclose(sol.u0, models.hover_input(QP), atol=1e-3)
    np.testing.assert_allclose(sol.inputs, np.tile(models.hover_input(QP), (ocp.N, 1)), atol=1e-3)
    np.testing.assert_allclose(sol.states, np.tile(x0, (ocp.N + 1, 1)), atol=1e-3)
    assert sol.max_slack < 1e-4 and sol.violation <= ocp.accept_violation
    np.testing.assert_allclose(sol.states[0], x0, rtol=0, atol=1e-12)  # fixed initial state


# --- (b) an active collision constraint ends exactly at R ----------------------------------
GEOMETRIES = {
    # start hovering, reference 0.8 m from a static neighbour; the on-axis point of the
    # sphere is the constrained optimum (with the reference 0.5 m away it is a saddle:
    # the z weight 5 is cheaper than the multiplier, and the optimum leaves the axis)
    "horizontal": ((1.5, 0.0, 5.0), (0.8, 0.0, 5.0), (0.0, 0.0, 5.0), (1.1, 0.0, 5.0)),
    # descending onto a neighbour below: ends 1.1 m above it
    "vertical": ((0.0, 0.0, 7.5), (0.0, 0.0, 5.5), (0.0, 0.0, 5.0), (0.0, 0.0, 6.1)),
}


@pytest.mark.parametrize("geom", list(GEOMETRIES))
def test_active_collision_constraint_ends_at_radius(focp, geom):
    x0p, refp, nbp, end = GEOMETRIES[geom]
    sol = _solve(focp, x0p, refp, nb_pos=nbp, radius=R_EFF)
    assert sol.status == STATUS_OPTIMAL
    assert sol.max_slack < 1e-4  # the constraint is met, not paid for
    d_end = np.linalg.norm(sol.states[-1, :3] - np.asarray(nbp))
    assert abs(d_end - R_EFF) < 1e-3
    np.testing.assert_allclose(sol.states[-1, :3], end, atol=2e-2)
    d = np.linalg.norm(_constraint_points(focp, sol) - np.asarray(nbp), axis=1)
    assert d.min() > R_EFF - 1e-3
    # without the neighbour the same problem reaches the reference (the constraint is active)
    free = _solve(focp, x0p, refp, nb_pos=nbp, radius=0.0)
    assert np.linalg.norm(free.states[-1, :3] - np.asarray(refp)) < 0.05


def test_radius_per_point_is_honoured(focp):
    """Radii vary along the horizon: the tightened late points keep the plan further away."""
    x0, xref, ctr, pos, rad = _problem(focp, (1.5, 0.0, 5.0), (0.8, 0.0, 5.0),
                                       nb_pos=(0.0, 0.0, 5.0), radius=R_EFF)
    rad[0, -1, -1] = 1.3  # only the final point is tightened
    focp.reset_warm_start()
    sol = focp.solve(x0, xref, ctr, pos, rad)
    assert sol.ok and sol.max_slack < 1e-4
    nb = np.array([0.0, 0.0, 5.0])
    assert np.linalg.norm(sol.states[-1, :3] - nb) == pytest.approx(1.3, abs=1e-3)
    assert np.linalg.norm(sol.states[-2, :3] - nb) < 1.3 - 1e-2


def test_ipopt_and_fatrop_agree_on_the_active_constraint_case(focp, focp_ipopt):
    x0p, refp, nbp, _ = GEOMETRIES["horizontal"]
    a = _solve(focp, x0p, refp, nb_pos=nbp, radius=R_EFF)
    b = _solve(focp_ipopt, x0p, refp, nb_pos=nbp, radius=R_EFF)
    assert a.status == b.status == STATUS_OPTIMAL
    np.testing.assert_allclose(a.u0, b.u0, atol=1e-3)
    np.testing.assert_allclose(a.states[:, :3], b.states[:, :3], atol=1e-3)


# --- (c) the funnel --------------------------------------------------------------------------
def test_funnel_outside_the_platform_holds_at_h_s_plus_margin(focp, default_cfg):
    pc, sf = default_cfg.platform, default_cfg.safety
    sol = _solve(focp, (6.0, 0.0, 5.0), (6.0, 0.0, 0.0), centre=(0.0, 0.0))
    assert sol.status == STATUS_OPTIMAL and sol.max_slack < 1e-4
    assert sol.states[-1, 2] == pytest.approx(pc.h_s + sf.hc_margin, abs=1e-2)
    pts = _constraint_points(focp, sol)
    margin = h_c(pts, np.zeros(2), pc.h_s + sf.hc_margin, pc.beta, pc.radius)
    assert margin.min() > -1e-3


def test_funnel_at_a_landing_spot_lets_the_follower_down_to_the_deck(focp, default_cfg):
    pc, sf = default_cfg.platform, default_cfg.safety
    sol = _solve(focp, (1.5, 0.0, 2.0), (1.5, 0.0, 0.0), centre=(0.0, 0.0))
    assert sol.ok and sol.max_slack < 1e-4
    deck = (pc.h_s + sf.hc_margin) / (1 + math.exp(pc.beta * (pc.radius**2 - 1.5**2)))
    assert deck == pytest.approx(0.0378, abs=1e-4)
    assert sol.states[-1, 2] == pytest.approx(deck, abs=1e-2)


def test_the_funnel_is_kept_by_the_vehicles_tracking_bound_across_the_ground(focp,
                                                                             default_cfg):
    """Asked down at the rim, where the funnel rises 2.5 m per metre across the ground: the
    plan alone ends on the funnel; with a tracking bound of 0.15 m at every point, every
    point keeps the bound's share of the slope, so a vehicle 0.15 m off the plan across the
    ground is still above the funnel (to first order); at a landing spot, where the funnel
    is flat, the same bound costs about a centimetre of height."""
    pc, sf = default_cfg.platform, default_cfg.safety
    h_f, N, nf = pc.h_s + sf.hc_margin, focp.N, len(focp.fractions)
    slip = np.full((N, nf), 0.15)
    rim = _problem(focp, (2.4, 0.0, 3.0), (2.4, 0.0, 0.0), centre=(0.0, 0.0))
    focp.reset_warm_start()
    plain = focp.solve(*rim)
    focp.reset_warm_start()
    kept = focp.solve(*rim, funnel_slip=slip)
    assert plain.ok and kept.ok and kept.max_slack < 1e-4
    for sol, share in ((plain, 0.0), (kept, 0.15)):
        pts = _constraint_points(focp, sol)
        need = share * funnel_slope(pts, np.zeros(2), h_f, pc.beta, pc.radius)
        assert np.min(h_c(pts, np.zeros(2), h_f, pc.beta, pc.radius) - need) > -1e-3

    def worst_off_plan(sol: Solution) -> float:  # the vehicle 0.15 m off the plan's end
        ring = [sol.states[-1, :3] + 0.15 * np.array([np.cos(a), np.sin(a), 0.0])
                for a in np.linspace(0.0, 2 * np.pi, 32, endpoint=False)]
        return float(h_c(np.array(ring), np.zeros(2), h_f, pc.beta, pc.radius).min())

    # (the rest beyond the first order is the funnel's curvature: within the -0.05 m the
    # run's funnel figure allows)
    assert worst_off_plan(plain) < -0.1 and worst_off_plan(kept) > -0.05
    spot = _problem(focp, (1.5, 0.0, 2.0), (1.5, 0.0, 0.0), centre=(0.0, 0.0))
    focp.reset_warm_start()
    down = focp.solve(*spot, funnel_slip=slip)
    deck = h_f / (1 + math.exp(pc.beta * (pc.radius**2 - 1.5**2)))
    assert down.ok and deck < down.states[-1, 2] < deck + 0.02


# --- (c') the promise and the speed bounds --------------------------------------------------
def _promise(ocp: FollowerOCP, path: np.ndarray, radius: float) -> dict:
    """A promise to stay within `radius` of a static path point (3,) at every point."""
    N, nf = ocp.N, len(ocp.fractions)
    return {"own_pos": np.broadcast_to(path, (N, nf, 3)).copy(),
            "own_rad": np.full((N, nf), radius)}


def test_a_promise_holds_the_plan_near_the_last_one(focp):
    """Asked to fly 2 m away but promised to stay within 5 cm of where it hovers, the plan
    stays (the promise is met, not paid for); without the promise it goes."""
    prob = _problem(focp, (0.0, 0.0, 5.0), (2.0, 0.0, 5.0))
    focp.reset_warm_start()
    held = focp.solve(*prob, **_promise(focp, np.array([0.0, 0.0, 5.0]), 0.05))
    assert held.ok and held.compat_slack < 1e-4
    d = np.linalg.norm(_constraint_points(focp, held) - [0.0, 0.0, 5.0], axis=1)
    assert d.max() < 0.05 + 1e-3
    assert d.max() > 0.04  # it leans into the promise towards the reference
    focp.reset_warm_start()
    free = focp.solve(*prob)
    assert np.linalg.norm(free.states[-1, :3] - [2.0, 0.0, 5.0]) < 0.05


def test_a_promise_the_start_breaks_is_paid_for_and_reported(focp):
    """Started 30 cm from a 5 cm promise the NLP stays feasible and says by how much."""
    prob = _problem(focp, (0.3, 0.0, 5.0), (0.3, 0.0, 5.0))
    focp.reset_warm_start()
    sol = focp.solve(*prob, **_promise(focp, np.array([0.0, 0.0, 5.0]), 0.05))
    assert sol.ok
    assert sol.compat_slack == pytest.approx(0.25, abs=0.03)
    assert sol.max_slack < 1e-4  # the collision and funnel slacks are not touched


def test_a_start_beyond_the_speed_bound_stays_feasible(focp, default_cfg):
    """A drifted start slightly over the speed bound: the plan brings the speed back within
    it instead of failing (soft speed bounds); the later nodes keep the bound."""
    x0, xref, ctr, pos, rad = _problem(focp, (0.0, 0.0, 5.0), (0.0, 0.0, 5.0))
    x0[3] = default_cfg.follower.vxy_max + 0.2
    x0[7] = default_cfg.follower.tilt_max * 0.98  # tilted to accelerate further at first
    focp.reset_warm_start()
    sol = focp.solve(x0, xref, ctr, pos, rad)
    assert sol.ok
    assert np.all(np.abs(sol.states[4:, 3]) <= default_cfg.follower.vxy_max + 1e-3)


# --- (d) failure is a status, never an exception ----------------------------------------------
def _nan_then_hover(ocp, field):
    x0, xref, ctr, pos, rad = _problem(ocp, (0.0, 0.0, 5.0), (0.0, 0.0, 5.0))
    ocp.reset_warm_start()
    bad_x0, bad_ref = x0.copy(), xref.copy()
    if field == "x0_nan":
        bad_x0[0] = np.nan
    elif field == "x0_inf":
        bad_x0[2] = np.inf
    else:
        bad_ref[3, 1] = np.nan
    bad = ocp.solve(bad_x0, bad_ref, ctr, pos, rad)
    good = ocp.solve(x0, xref, ctr, pos, rad)  # the failure left no poisoned warm start
    return bad.status, bool(bad.ok), good.status, good.u0.tolist()


def _quiet(fn):
    def run():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return fn()
    return run


@pytest.mark.parametrize("field", ["x0_nan", "x0_inf"])
def test_ipopt_non_finite_x0_returns_failed(focp_ipopt, field):
    kind, value = _run_in_child(_quiet(lambda: _nan_then_hover(focp_ipopt, field)), timeout=20.0)
    assert kind == "ok", value
    bad_status, bad_ok, good_status, good_u0 = value
    assert (bad_status, bad_ok) == (STATUS_FAILED, False)
    assert good_status == STATUS_OPTIMAL
    np.testing.assert_allclose(good_u0, models.hover_input(QP), atol=1e-3)


def test_ipopt_nan_reference_returns_failed(focp_ipopt):
    kind, value = _run_in_child(_quiet(lambda: _nan_then_hover(focp_ipopt, "xref_nan")),
                                timeout=20.0)
    assert kind == "ok", value
    assert value[:2] == (STATUS_FAILED, False)


def test_infinite_x0_solve_emits_no_warning(focp_ipopt):
    def run():
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            return _nan_then_hover(focp_ipopt, "x0_inf")[0]

    assert _run_in_child(run, timeout=20.0) == ("ok", STATUS_FAILED)


def test_fatrop_nan_x0_returns_failed(focp):
    kind, value = _run_in_child(lambda: _nan_then_hover(focp, "x0_nan"), timeout=3.0)
    assert kind == "ok", (kind, value)
    assert value[0] == STATUS_FAILED and value[2] == STATUS_OPTIMAL


@pytest.mark.parametrize("fixture,timeout", [("locp_ipopt", 20.0), ("locp", 3.0)])
def test_leader_nan_returns_failed(fixture, timeout, request):
    ocp = request.getfixturevalue(fixture)

    def run():
        ocp.reset_warm_start()
        x0 = np.zeros(6)
        x0[0] = np.nan
        return ocp.solve(x0, np.zeros((ocp.N + 1, 6))).status

    assert _run_in_child(run, timeout=timeout) == ("ok", STATUS_FAILED)


# --- (f) the leader ----------------------------------------------------------------------------
def test_leader_at_rest_stays_at_rest(locp):
    locp.reset_warm_start()
    sol = locp.solve(np.zeros(6), np.zeros((locp.N + 1, 6)))
    assert sol.status == STATUS_OPTIMAL
    np.testing.assert_allclose(sol.u0, 0.0, atol=1e-3)
    np.testing.assert_allclose(sol.states, 0.0, atol=1e-4)
    assert sol.states.shape == (locp.N + 1, 6) and sol.inputs.shape == (locp.N, 2)


def test_leader_accelerates_towards_a_surge_reference(locp):
    cfg = load_config(overrides=["leader.speed=1.0"])
    ref = leader_reference(cfg, 0.0)
    locp.reset_warm_start()
    sol = locp.solve(np.zeros(6), ref)
    assert sol.ok
    assert sol.u0[0] > 50.0  # full ahead (bound 130 N)
    assert sol.u0[0] <= 130.0 + 1e-6
    assert abs(sol.u0[1]) < 1e-3
    # on the reference, holding 1 m/s takes tau_X = d11 * 1 m/s
    locp.reset_warm_start()
    on = locp.solve(ref[0], ref)
    assert on.status == STATUS_OPTIMAL
    assert on.u0[0] == pytest.approx(models.BoatParams().d11, abs=0.1)
    # the plan's first half (what is flown before it is made again) stays on it; the last
    # inputs move the cost by less than the solver's tolerance
    half = locp.N // 2
    np.testing.assert_allclose(on.states[:half, :2], ref[:half, :2], atol=5e-3)


def test_leader_heading_error_is_wrapped(locp):
    """A reference heading of pi - 0.05 and a boat at -pi + 0.05 are 0.1 rad apart, not 6.2."""
    locp.reset_warm_start()
    x0 = np.zeros(6)
    x0[2] = -math.pi + 0.05
    ref = np.zeros((locp.N + 1, 6))
    ref[:, 2] = math.pi - 0.05
    sol = locp.solve(x0, ref)
    assert sol.ok
    assert sol.u0[1] < 0.0  # turn the short way (towards -pi), not +6.18 rad around


# --- (g) the leader's reference ----------------------------------------------------------------
def test_leader_reference_straight_line():
    cfg = load_config(overrides=["leader.speed=1.5", "leader.heading=0.5"])
    ref = leader_reference(cfg, 2.0)
    ts = 2.0 + 0.2 * np.arange(21)
    assert ref.shape == (21, 6)
    np.testing.assert_allclose(ref[:, 0], 1.5 * ts * math.cos(0.5), atol=1e-12)
    np.testing.assert_allclose(ref[:, 1], 1.5 * ts * math.sin(0.5), atol=1e-12)
    np.testing.assert_allclose(ref[:, 2:], np.tile([0.5, 1.5, 0.0, 0.0], (21, 1)), atol=1e-15)


def test_leader_reference_at_rest_is_zero(default_cfg):
    np.testing.assert_array_equal(leader_reference(default_cfg, 3.0), np.zeros((21, 6)))


@pytest.mark.parametrize("turn", [0.2, -0.25])
def test_leader_reference_arc(turn):
    speed, h0 = 1.0, 0.3
    cfg = load_config(overrides=[f"leader.speed={speed}", f"leader.heading={h0}",
                                 f"leader.turn_rate={turn}"])
    ref = leader_reference(cfg, 0.0)
    rad = speed / turn
    centre = np.array([-rad * math.sin(h0), rad * math.cos(h0)])
    np.testing.assert_allclose(ref[0, :3], [0.0, 0.0, h0], atol=1e-14)  # from the origin
    np.testing.assert_allclose(np.linalg.norm(ref[:, :2] - centre, axis=1), abs(rad),
                               atol=1e-12)
    np.testing.assert_allclose(ref[:, 2], h0 + turn * 0.2 * np.arange(21), atol=1e-14)
    np.testing.assert_allclose(ref[:, 3:], np.tile([speed, 0.0, turn], (21, 1)), atol=1e-15)
    # the path is travelled at the surge speed along the heading (central differences)
    vel = (ref[2:, :2] - ref[:-2, :2]) / 0.4
    np.testing.assert_allclose(vel, speed * np.stack([np.cos(ref[1:-1, 2]),
                                                      np.sin(ref[1:-1, 2])], -1), atol=1e-2)


@pytest.mark.parametrize("solver", ["fatrop", "ipopt"])
def test_compiled_nlps_of_different_slot_counts_never_share_a_library(monkeypatch, solver):
    """The neighbour slots are not in the configuration: the cache key must still tell a
    problem with 0 slots from one with 5 (ipopt's options alone did not)."""
    from agents import ocp as ocp_mod

    keys = {}

    def capture(make_solver, key):
        keys.setdefault(key, []).append(make_solver)
        return None  # interpreted: nothing is compiled in the test

    monkeypatch.setattr(ocp_mod, "compiled_library", capture)
    cfg = load_config(overrides=["solver.codegen=true", f"solver.name={solver}"])
    sizes = {nb: FollowerOCP(cfg, nb).lbg.size for nb in (0, 5)}
    FollowerOCP(cfg, 5)  # the same problem again: the same key
    assert sizes[0] != sizes[5]
    assert len(keys) == 2 and sorted(len(v) for v in keys.values()) == [1, 2]


def test_a_solve_reports_its_cpu_time_beside_its_wall_time(focp):
    """The solving thread's CPU time: wall time also counts the waits for a core."""
    sol = _solve(focp, (0.0, 0.0, 5.0), (1.0, 0.0, 5.0))
    assert sol.status == STATUS_OPTIMAL and sol.iterations > 0
    assert 0.0 < sol.cpu_s <= sol.solve_s + 1e-3
    bad = focp.solve(*_problem(focp, (np.nan, 0.0, 5.0), (1.0, 0.0, 5.0)))
    assert bad.status == STATUS_FAILED and 0.0 <= bad.cpu_s <= bad.solve_s + 1e-3


class _ReadsRecorder:
    """A configuration that records which of its sections a builder reads."""

    def __init__(self, cfg):
        self._cfg, self.sections = cfg, set()

    def __getattr__(self, name):
        self.sections.add(name)
        return getattr(self._cfg, name)


@pytest.mark.parametrize("build", [lambda c: FollowerOCP(c, 2), LeaderOCP],
                         ids=["follower", "leader"])
def test_a_problem_reads_only_the_sections_its_compiled_key_names(build):
    """The compiled library's key holds the sections `READS` names: a problem built from any
    other would share a library with a different problem."""
    rec = _ReadsRecorder(load_config(overrides=["solver.codegen=false"]))
    problem = build(rec)
    assert rec.sections and rec.sections <= set(type(problem).READS), rec.sections


def test_the_leaders_compiled_key_ignores_the_followers_settings(monkeypatch):
    """One leader library for every follower and safety setting; a leader setting is a new one."""
    from agents import ocp as ocp_mod

    keys = []
    monkeypatch.setattr(ocp_mod, "compiled_library", lambda make, key: keys.append(key))
    for extra in ([], ["follower.q=[5, 5, 5, 1, 1, 1, 0, 0, 0]", "safety.c_z=2.0",
                       "platform.h_s=0.5", "plant.kind=\"autopilot\""], ["leader.r_rate=[2, 1]"]):
        LeaderOCP(load_config(overrides=["solver.codegen=true", *extra]))
    assert keys[0] == keys[1] != keys[2]
