"""Honest prediction sets: the EKF's covariance scaled to the errors its predictions make.

A constant-velocity filter of a manoeuvring quadrotor lags, and its N-step prediction knows
nothing of the accelerations to come: its covariance claims a fraction of the real error
(docs/CONCEPTS.md). The paper's tightening sqrt(s lambda_max(P)) promises that the true
position lies inside the ball with probability p; this module makes that promise true where
it is used.

Each follower checks, at every step, the predictions it made k steps before (k = 0 ..
`steps`) against where its filter now places each neighbour, and tracks per k the factor c_k
for which a share p of those errors falls inside the scaled ball: |e|^2 <= s c_k lambda_k.
The factor follows the p-quantile of |e|^2 / (s lambda_k) by stochastic approximation in
log space (up by p rate for an error outside the ball, down by (1 - p) rate for one inside:
at the fixed point a share 1 - p falls outside): one float per k, no stored history, and it
follows a fleet whose manoeuvres change. It never goes below 1 (the filter's own claim is
the least). Pure computation.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["Calibration"]


class Calibration:
    """Per-lookahead covariance factors c_k for the claimed sets (k = 0..steps), one set per
    class of the predicted vehicle's motion (its estimated speed, `classes` edges in m/s): a
    hovering neighbour's prediction errs by centimetres, a descending one's by decimetres,
    and one pooled factor would over-claim for the first and under-claim for the second.

    p: the confidence the sets must keep; s: the chi-square scale of the ball
    (constraints.chi2_scale(p)); rate: the step of the log-factor per sample; floor: the
    least factor (the filter may also over-claim).
    """

    def __init__(self, p: float, s: float, steps: int, classes: tuple[float, ...] = (0.5, 1.5),
                 rate: float = 0.5, floor: float = 0.1) -> None:
        if not 0.0 < p < 1.0:
            raise ValueError(f"p must be in (0, 1), got {p}")
        if steps < 0:
            raise ValueError(f"steps must be non-negative, got {steps}")
        self.p, self.s, self.rate = float(p), float(s), float(rate)
        self.edges = np.asarray(classes, float)
        self._lo = math.log(floor)
        n = self.edges.size + 1
        self._log = np.zeros((n, steps + 1))
        self.samples = np.zeros((n, steps + 1), int)
        self.outside = np.zeros((n, steps + 1), int)

    @property
    def steps(self) -> int:
        return self._log.shape[1] - 1

    def motion_class(self, speed: float) -> int:
        """The class of a vehicle moving at `speed` m/s."""
        return int(np.searchsorted(self.edges, speed, side="right"))

    def factors(self, cls: int | np.ndarray, n: int) -> np.ndarray:
        """(..., n) factors for lookaheads 0..n-1 of class `cls` (the last one held beyond
        `steps`)."""
        f = np.exp(self._log[np.asarray(cls)])
        pad = max(n - f.shape[-1], 0)
        return np.concatenate([f, np.repeat(f[..., -1:], pad, axis=-1)], axis=-1)[..., :n]

    def record(self, cls: int, k: int, err2: float, lam: float) -> None:
        """The error |e|^2 (m^2) of a class-`cls` prediction made k steps ago, whose filter
        claimed lambda_k (m^2): moves c_k towards the p-quantile of |e|^2 / (s lambda_k)."""
        if k > self.steps or not (math.isfinite(err2) and math.isfinite(lam) and lam > 0.0):
            return
        out = err2 > self.s * math.exp(self._log[cls, k]) * lam
        # the quantile's stochastic approximation, in log space: at the fixed point a share
        # 1 - p of the errors falls outside
        self._log[cls, k] = max(self._log[cls, k] + self.rate * (self.p if out
                                                                  else self.p - 1.0), self._lo)
        self.samples[cls, k] += 1
        self.outside[cls, k] += int(out)
