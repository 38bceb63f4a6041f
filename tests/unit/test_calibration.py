"""Prediction-set calibration (agents/calibration.py): the factors make a share p of the
errors fall inside the scaled ball, per lookahead and per class of motion."""

from __future__ import annotations

import numpy as np
import pytest

from agents.calibration import Calibration
from agents.constraints import chi2_scale

P = 0.95
S = chi2_scale(P)


def _feed(cal: Calibration, cls: int, k: int, true_var: float, claim: float, n: int,
          rng: np.random.Generator) -> None:
    for e in rng.standard_normal((n, 3)) * np.sqrt(true_var):
        cal.record(cls, k, float(e @ e), claim)


def test_an_overconfident_filter_is_scaled_until_p_holds():
    rng = np.random.default_rng(0)
    cal = Calibration(P, S, steps=2)
    _feed(cal, 0, 1, true_var=0.04, claim=0.01, n=6000, rng=rng)
    # online, a share p of the errors fell inside the set claimed when they came
    assert cal.outside[0, 1] / cal.samples[0, 1] == pytest.approx(1 - P, abs=0.01)
    # and the factor sits near the 3-D quantile: s c lambda = chi2_3(p) var
    c = cal.factors(0, 3)[1]
    assert c * 0.01 * S == pytest.approx(7.815 * 0.04, rel=0.5)
    # lookaheads without evidence keep the filter's claim
    assert cal.factors(0, 3)[0] == pytest.approx(1.0)


def test_an_overcautious_filter_is_trusted_less_down_to_the_floor():
    rng = np.random.default_rng(1)
    cal = Calibration(P, S, steps=0, floor=0.1)
    _feed(cal, 0, 0, true_var=1e-4, claim=1.0, n=3000, rng=rng)
    assert cal.factors(0, 1)[0] == pytest.approx(0.1)


def test_classes_are_calibrated_apart():
    rng = np.random.default_rng(2)
    cal = Calibration(P, S, steps=1, classes=(0.5,))
    assert cal.motion_class(0.2) == 0 and cal.motion_class(2.0) == 1
    _feed(cal, 0, 1, true_var=0.001, claim=0.01, n=2000, rng=rng)
    _feed(cal, 1, 1, true_var=0.1, claim=0.01, n=2000, rng=rng)
    slow, fast = cal.factors(np.array([0, 1]), 2)[:, 1]
    assert fast > 20 * slow


def test_it_follows_a_fleet_whose_motion_changes():
    rng = np.random.default_rng(3)
    cal = Calibration(P, S, steps=0)
    _feed(cal, 0, 0, true_var=0.01, claim=0.01, n=1000, rng=rng)
    calm = cal.factors(0, 1)[0]
    _feed(cal, 0, 0, true_var=0.16, claim=0.01, n=300, rng=rng)
    assert cal.factors(0, 1)[0] > 8 * calm  # a manoeuvre is caught within a few hundred


def test_unusable_samples_are_ignored():
    cal = Calibration(P, S, steps=1)
    for err2, lam in ((float("nan"), 0.1), (0.1, 0.0), (0.1, -1.0), (float("inf"), 0.1)):
        cal.record(0, 0, err2, lam)
    cal.record(0, 5, 1.0, 0.1)  # beyond the calibrated lookaheads
    assert cal.samples.sum() == 0
    with pytest.raises(ValueError, match="p must be"):
        Calibration(1.0, S, 1)
