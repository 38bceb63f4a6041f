"""The separation budget (agents/separation.py): its terms, the nesting that keeps a shifted
plan feasible, and the spread against an explicit chain of compatible plans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.config import load_config
from agents.separation import budget

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"


@pytest.fixture(scope="module")
def bud():
    return budget(load_config(PAPER))


def test_the_drift_terms_come_from_the_disturbance_bound():
    b1 = budget(load_config(PAPER))
    b2 = budget(load_config(PAPER, ("disturbance.quad_bound=0.3",)))
    off = budget(load_config(PAPER, ("disturbance.enabled=false",)))
    assert b2.drift_p == pytest.approx(2 * b1.drift_p)
    assert b2.drift_v == pytest.approx(2 * b1.drift_v)
    assert off.drift_p == off.drift_v == 0.0
    # half an acceleration bound's worth of position over a step, the whole of it in velocity
    a = np.sqrt(3) * 0.15
    assert b1.drift_p == pytest.approx(0.5 * a * 0.2**2)
    assert b1.drift_v == pytest.approx(a * 0.2)


def test_compat_is_the_drift_flown_out_until_the_attitude_has_nulled_it(bud):
    # two attitude time constants and a step: 3 steps at tau = 0.2 s, dt = 0.2 s
    assert bud.settle == pytest.approx(3.0)
    taus = np.array([0.5, 1.0, 2.0, 3.0, 7.5, 19.0])
    want = bud.drift_p + bud.drift_v * np.minimum(taus, 3.0) * bud.dt
    assert np.allclose(bud.compat(taus), want)  # Hermite inner points: nothing on top


def test_taylor_inner_points_pay_their_error_in_compat_and_spread():
    herm = budget(load_config(PAPER))
    taylor = budget(load_config(PAPER, ("safety.intersample_order=1",)))
    assert taylor.point > 5 * herm.point  # half an acceleration bound over h^2
    assert taylor.compat(np.array([0.5]))[0] > herm.compat(np.array([0.5]))[0]
    assert taylor.compat(np.array([1.0]))[0] == pytest.approx(herm.compat(np.array([1.0]))[0])
    assert taylor.spread(1, np.array([0.5]))[0] > herm.spread(1, np.array([0.5]))[0]


def test_a_plan_of_this_very_step_is_flown_as_it_is(bud):
    # age 0 (the sequential first iteration): only the drift and the Hermite error
    assert bud.spread(0, np.array([1.0]))[0] == pytest.approx(bud.drift_p)
    half = bud.spread(0, np.array([0.5]))[0]
    assert half == pytest.approx(bud.drift_p / 4 + bud.hermite)


@pytest.mark.parametrize("age", [0, 1, 2, 5])
def test_the_sets_only_shrink_as_a_point_comes_closer(bud, age):
    """Nesting: a point at tau against a plan of age a is avoided by as much as the same
    point one step later (tau - 1, age a + 1) within `nested` steps: the plan flown one
    step later keeps what this one kept."""
    taus = np.array([1.5, 2.0, 3.5, 4.0, 4.5, 5.0])
    now = bud.spread(age, taus)
    later = bud.spread(age + 1, taus - 1.0)
    inside = np.ceil(taus) - 1 <= bud.nested
    assert np.allclose(now[inside], later[inside])
    assert np.all(bud.spread(age + 1, taus) >= now)  # an older plan is never trusted more


@settings(max_examples=60, deadline=None)
@given(age=st.integers(0, 12), step=st.integers(0, 6), frac=st.sampled_from([0.5, 1.0]),
       seed=st.integers(0, 2**31 - 1))
def test_the_spread_bounds_any_chain_of_compatible_plans(age, step, frac, seed):
    """A neighbour's true position at tau, reached through `age + min(step, nested)` plans
    each within its compatibility radius of the one before (at the point's lookahead then),
    then its drift: never farther from the old plan than the spread."""
    bud = budget(load_config(PAPER))
    rng = np.random.default_rng(seed)
    tau = step + frac
    n = age + min(step, bud.nested)
    pos = np.zeros(3)
    for m in range(n):
        d = rng.standard_normal(3)
        pos = pos + d / np.linalg.norm(d) * bud.compat(np.array([frac + m]))[0] * rng.random()
    d = rng.standard_normal(3)
    last = bud.drift_p * frac**2 + (bud.hermite if frac < 1 else 0.0)
    pos = pos + d / np.linalg.norm(d) * last * rng.random()
    assert np.linalg.norm(pos) <= bud.spread(age, np.array([tau]))[0] + 1e-12


def test_the_radius_adds_the_dip_between_points(bud):
    tau = np.array([0.5, 1.0])
    slow = bud.radius(1, tau, np.zeros(2))
    fast = bud.radius(1, tau, np.full(2, 0.6))
    assert np.all(slow > bud.R)
    assert np.all(fast > slow)
    # a chord of c between points at rho sags rho - sqrt(rho^2 - c^2/4)
    rho = bud.R + bud.margin + bud.own(tau) + bud.spread(1, tau)
    assert np.allclose(fast - slow, rho - np.sqrt(rho**2 - 0.09))


def test_without_compatibility_the_papers_radius():
    b = budget(load_config(PAPER, ("safety.compat=false", "safety.margin=0.1")))
    assert np.allclose(b.radius(3, np.array([0.5, 4.0]), np.ones(2)), 1.1)
    assert b.cell_buffer() == pytest.approx(0.55)


def test_an_autopilots_tracking_error_is_counted_once_not_per_replanning():
    """Under an autopilot each plan starts on the one before (FollowerAgent._start), so the
    promise and the plans in between are the direct plant's; the vehicle's tracking error
    (0.13 + 0.02 |a| by default) comes once, for the plan it flies, on each side of a pair."""
    AP = Path(__file__).resolve().parents[2] / "config" / "autopilot.toml"
    cfg = load_config(AP)
    ap, direct = budget(cfg), budget(load_config(AP, ("plant.kind=direct",)))
    taus = np.array([0.5, 1.0, 2.5, 4.0, 9.0])
    acc = np.array([0.0, 1.0, 3.0, 6.0, 2.0])
    assert np.allclose(ap.compat(taus), direct.compat(taus))
    slip = cfg.autopilot.tracking_m + cfg.autopilot.tracking_per_acc_s2 * acc
    assert np.allclose(ap.flown(taus, acc), slip)
    for age in (0, 1, 3, 8):  # an older plan adds replannings, not tracking errors
        extra = ap.spread(age, taus, acc) - direct.spread(age, taus, acc)
        assert np.allclose(extra, slip - direct.flown(taus, acc))
