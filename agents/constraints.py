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


def funnel_slope(p, centre, h_s: float, beta: float, r: float, lib=np):
    """How steeply the funnel's height rises across the ground at p: |grad_xy| of
    h_s / (1 + exp(-beta (d_xy^2 - r^2))), m per m. A vehicle within e of p horizontally is
    above the funnel by at least h_c(p) - e * slope (to first order): what an autopilot's
    tracking error costs at the rim, where the funnel is steep."""
    if lib is np:
        p, centre = np.asarray(p, float), np.asarray(centre, float)
        dx, dy = p[..., 0] - centre[..., 0], p[..., 1] - centre[..., 1]
        sig = 1.0 / (1.0 + np.exp(np.minimum(-beta * (dx * dx + dy * dy - r * r), 700.0)))
        return 2.0 * beta * h_s * np.sqrt(dx * dx + dy * dy) * sig * (1.0 - sig)
    dx, dy = p[0] - centre[0], p[1] - centre[1]
    sig = 1 / (1 + ca.exp(-beta * (dx * dx + dy * dy - r * r)))
    return 2 * beta * h_s * ca.sqrt(dx * dx + dy * dy + 1e-6) * sig * (1 - sig)


def scaled_distance(pi, pj, c_z: float = 1.0, lib=np):
    """||C (p_i - p_j)|| with C = diag(1, 1, c_z), m. Shapes (..., 3)."""
    if lib is np:
        d = np.asarray(pi, float) - np.asarray(pj, float)
        return np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2 + (c_z * d[..., 2]) ** 2)
    d = pi - pj
    return ca.sqrt(d[0] ** 2 + d[1] ** 2 + (c_z * d[2]) ** 2)


def hermite_point(p0, v0, p1, v1, s, dt: float):
    """The cubic Hermite interpolant of one step at fraction s of it: the path a receiver
    draws between a plan's stage points (positions m, velocities m/s; numpy arrays that
    broadcast, or CasADi expressions with a float s)."""
    h00, h10 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s
    h01, h11 = -2 * s**3 + 3 * s**2, s**3 - s**2
    return h00 * p0 + h10 * dt * v0 + h01 * p1 + h11 * dt * v1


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


CELL_RADIUS_M = 1e3  # the sphere standing in for a half-space (flat to 5 cm over 10 m)


def cell_sphere(p_i: np.ndarray, p_j: np.ndarray, buffer_m, c_z: float,
                keep_right: float, keep: np.ndarray | None = None
                ) -> tuple[np.ndarray, float]:
    """A buffered Voronoi half-space between i and j, as the outside of one huge sphere.

    In the scaled space q = C p the half-space is n.q >= n.(q_i + q_j)/2 + buffer_m, with n
    the unit vector from j to i turned by `keep_right` so that i's side opens to i's right. j, using
    the same rule, gets the opposite half-space, so the two are `2 buffer_m` apart whatever
    either does: no messages needed. The turn breaks the symmetry of a head-on meeting (both
    slide to their right) that a plain bisector would freeze. Returns the sphere's centre
    (unscaled, (3,)) and radius, for the OCP's distance constraint.

    When i is already inside the buffer the boundary is put where i stands (less 1 cm): it
    may not come closer, and the constraint stays satisfiable, so its slack (shared by every
    distance constraint of a stage) does not excuse the others. With `keep` ((..., 3) points,
    e.g. the plan i promised at every constraint point) the boundary is drawn per point so
    that each of them stays inside: the cell never asks i to break its promise. The centres
    then have keep's shape.
    """
    C = np.array([1.0, 1.0, c_z])
    qi, qj = C * np.asarray(p_i, float), C * np.asarray(p_j, float)
    d = qi - qj
    norm = float(np.linalg.norm(d))
    n = d / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])
    c, s = math.cos(keep_right), math.sin(keep_right)
    # turning n anticlockwise turns i's side of the plane clockwise: ahead of i, its side
    # opens to its right (COLREG-style: meeting head-on, both pass the other on the left)
    n = np.array([c * n[0] - s * n[1], s * n[0] + c * n[1], n[2]])
    n /= np.linalg.norm(n)
    mid = 0.5 * (qi + qj)
    held = qi if keep is None else C * np.asarray(keep, float)
    offset = np.minimum(buffer_m, (held - mid) @ n - 0.01)
    return plane_sphere(n, (mid + np.asarray(offset)[..., None] * n) / C, c_z)


def plane_sphere(normal: np.ndarray, point: np.ndarray, c_z: float
                 ) -> tuple[np.ndarray, float]:
    """The half-space n.q >= n.point (scaled space q = C p, n a unit vector) as the outside
    of one huge sphere: its centre (unscaled, (..., 3)) and radius, for the OCP's distance
    constraint (the same construction as `cell_sphere`)."""
    C = np.array([1.0, 1.0, c_z])
    q = C * np.asarray(point, float)
    return (q - CELL_RADIUS_M * np.asarray(normal, float)) / C, CELL_RADIUS_M
