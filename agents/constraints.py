"""Safety constraints: the funnel h_C around the platform and the inter-agent ellipsoid.

Written once for CasADi and numpy (the `lib` argument), so the OCP and the plant-side
metrics evaluate the same expressions.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np


def h_c(p, centre, h_s: float, beta: float, r: float, lib=np):
    """Funnel margin (paper eq. 9): p_z - h_s / (1 + exp(-beta (d_xy^2 - r^2))), m.

    p: (..., 3) follower positions; centre: (..., 2 or 3) platform centre (x, y).
    Positive above the funnel; the deck is only reachable inside the platform radius.
    """
    if lib is np:
        p, centre = np.asarray(p, float), np.asarray(centre, float)
        d2 = (p[..., 0] - centre[..., 0]) ** 2 + (p[..., 1] - centre[..., 1]) ** 2
        # exp overflows far from the platform; the funnel is flat at h_s there.
        return p[..., 2] - h_s / (1.0 + np.exp(np.minimum(-beta * (d2 - r * r), 700.0)))
    d2 = (p[0] - centre[0]) ** 2 + (p[1] - centre[1]) ** 2
    return p[2] - h_s / (1 + ca.exp(-beta * (d2 - r * r)))


def scaled_distance(pi, pj, c_z: float = 1.0, lib=np):
    """||C (p_i - p_j)|| with C = diag(1, 1, c_z), m. Shapes (..., 3)."""
    if lib is np:
        d = np.asarray(pi, float) - np.asarray(pj, float)
        return np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2 + (c_z * d[..., 2]) ** 2)
    d = pi - pj
    return ca.sqrt(d[0] ** 2 + d[1] ** 2 + (c_z * d[2]) ** 2)


def chi2_scale(p: float) -> float:
    """s = -2 ln(1 - p): the 2-DoF chi-square quantile used by the paper."""
    return -2.0 * math.log(1.0 - p)


def tightened_radius(R: float, lam_max: np.ndarray, p: float, margin: float = 0.0) -> np.ndarray:
    """Collision radius against an EKF-predicted neighbour: R + margin + sqrt(s lambda_max)."""
    lam = np.clip(np.asarray(lam_max, float), 0.0, None)
    return R + margin + np.sqrt(chi2_scale(p) * lam)


def theorem2_bound(r: float, spot_radius: float, r_safe: float, p: float) -> float:
    """Largest lambda_max(P) for which Theorem 2's landing is p-safe, m^2.

    Single follower at the centre: r_safe + sqrt(s lam) < r. With spots on a ring of radius
    spot_radius > r_safe the paper bounds against the outer rim from the spot:
    (r - spot_radius)^2 / s (= 1/5.99 = 0.167 in the paper's scenario).
    """
    inner = max(spot_radius, r_safe)
    return (r - inner) ** 2 / chi2_scale(p)


def intersample_cut(R: float, v_rel: float, dt: float) -> float:
    """Depth a straight relative path may cut into the sphere between two samples at R, m."""
    half = v_rel * dt / 2.0
    return R - math.sqrt(max(R * R - half * half, 0.0))
