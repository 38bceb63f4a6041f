"""EKF N-step predictors of other agents' trajectories (paper Sec. III-C, REFERENCE §4).

Followers cannot hear the leader (and lose links to one another), so they estimate each
neighbour from their own measurements and roll the filter forward open loop over the MPC
horizon. The predicted covariance sizes the collision-constraint tightening
``R + sqrt(s * lambda_max(P_j(k)))`` and the Theorem-2 landing check.

Two models share one interface (``update`` / ``predict`` / ``state`` / ``cov``):

* :class:`BoatPredictor` -- Fossen 3-DoF kinematics, state ``[x, y, psi, u, v, r]`` (ENU world
  pose, body surge/sway/yaw rate), ``nu_dot = w``: the unknown body-frame input is held at its
  equilibrium, so the boat keeps its body velocity. (Setting ``nu_dot = -D nu`` or the input
  to zero makes the predicted boat stop within ~1 s, a poor predictor.)
* :class:`QuadPredictor` -- 3-D constant velocity with white-acceleration noise.

Filtering runs filterpy's ``ExtendedKalmanFilter`` equations (on bare numpy by default, or
filterpy itself with ``ekf="filterpy"``) with the state propagation a model callback and ``F`` /
``Q`` set from the model before each prediction. The N-step prediction
runs the *same* model functions on local copies (``P <- F P F^T + Q`` per step, as filterpy does),
so it never touches the filter and avoids copying filter objects in the control loop.

Pure computation: no I/O, no clocks, no global random state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "BOAT_NU",
    "BOAT_POS",
    "BOAT_PSI",
    "BOAT_R",
    "BOAT_U",
    "BOAT_V",
    "BOAT_X",
    "BOAT_Y",
    "EKF_BACKENDS",
    "QUAD_POS",
    "QUAD_VEL",
    "BoatPredictor",
    "Prediction",
    "QuadPredictor",
    "boat_jacobian",
    "boat_process_noise",
    "boat_step",
    "boat_world_velocity",
    "cv_matrices",
    "lam_max_full",
    "lam_max_xy",
    "wrap_angle",
]

# --- named state slices ---------------------------------------------------------------------
# Boat state [x, y, psi, u, v, r].
BOAT_X, BOAT_Y, BOAT_PSI, BOAT_U, BOAT_V, BOAT_R = range(6)
BOAT_POS = slice(BOAT_X, BOAT_Y + 1)  # world (x, y), m
BOAT_ETA = slice(BOAT_X, BOAT_PSI + 1)  # measured pose (x, y, psi)
BOAT_NU = slice(BOAT_U, BOAT_R + 1)  # body velocity (u, v, r)
# Quadrotor CV state [p(3), v(3)].
QUAD_POS = slice(0, 3)
QUAD_VEL = slice(3, 6)

_BOAT_DIM = 6
_QUAD_DIM = 6
# Longest single propagation step when catching up over a gap; longer gaps are split evenly.
_MAX_SUBSTEP = 0.25  # s
# Times closer than this are treated as equal (float noise from t = k * dt arithmetic).
_TIME_TOL = 1e-9  # s
# Bound on the per-dt caches (irregular measurement spacing must not grow them without limit).
_CACHE_SIZE = 64


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle (rad) to (-pi, pi]; heading residuals must not jump by 2 pi at the seam."""
    return math.pi - np.mod(math.pi - a, 2.0 * math.pi)


def lam_max_xy(cov: np.ndarray) -> np.ndarray:
    """Largest eigenvalue of the horizontal (x, y) block, m^2.

    ``cov``: (..., k, k) with k >= 2 (position covariances, m^2). Closed form for 2x2
    symmetric blocks, vectorised over leading axes; the boat's height is known, so only the
    horizontal spread matters for its landing-platform bound.
    """
    a = cov[..., 0, 0]
    c = cov[..., 1, 1]
    b = 0.5 * (cov[..., 0, 1] + cov[..., 1, 0])
    return 0.5 * (a + c) + np.sqrt((0.5 * (a - c)) ** 2 + b * b)


def lam_max_full(cov: np.ndarray) -> np.ndarray:
    """Largest eigenvalue of each (..., 3, 3) covariance, m^2 (quadrotor: all axes uncertain)."""
    return np.linalg.eigvalsh(cov)[..., -1]


@dataclass(frozen=True)
class Prediction:
    """An N-step open-loop EKF prediction of one agent, at ``t_now + k*dt``, k = 0..N.

    ``pos``: (N+1, 3) ENU position, m. ``vel``: (N+1, 3) ENU velocity, m/s.
    ``pos_cov``: (N+1, 3, 3) position covariance, m^2.
    ``lam``: (N+1,) lambda_max used for constraint tightening, m^2. The predictors fill it
    from the relevant block: the xy block for the boat (its z variance is 0, deck height known),
    the full 3x3 block for a quadrotor. Left as None it is computed from the full 3x3 block,
    which equals the xy value whenever the z row/column is zero.
    Arrays are made read-only so a prediction shared between consumers cannot be altered.
    """

    pos: np.ndarray
    vel: np.ndarray
    pos_cov: np.ndarray
    lam: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        pos = np.asarray(self.pos, dtype=float)
        n1 = pos.shape[0] if pos.ndim == 2 else -1
        if n1 < 1 or pos.shape != (n1, 3):
            raise ValueError(f"Prediction.pos must be (N+1, 3), got {pos.shape}")
        vel = np.asarray(self.vel, dtype=float)
        cov = np.asarray(self.pos_cov, dtype=float)
        if vel.shape != (n1, 3):
            raise ValueError(f"Prediction.vel must be {(n1, 3)}, got {vel.shape}")
        if cov.shape != (n1, 3, 3):
            raise ValueError(f"Prediction.pos_cov must be {(n1, 3, 3)}, got {cov.shape}")
        lam = lam_max_full(cov) if self.lam is None else np.asarray(self.lam, dtype=float)
        if lam.shape != (n1,):
            raise ValueError(f"Prediction.lam must be {(n1,)}, got {lam.shape}")
        for name, arr in (("pos", pos), ("vel", vel), ("pos_cov", cov), ("lam", lam)):
            if arr is getattr(self, name):
                arr = arr.copy()  # never freeze the caller's own buffer
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    @property
    def n_steps(self) -> int:
        """Number of prediction steps (the horizon length)."""
        return self.pos.shape[0] - 1

    @property
    def lam_max(self) -> np.ndarray:
        """(N+1,) lambda_max of the position covariance, m^2 (xy block: boat; 3x3: quad)."""
        assert self.lam is not None  # set in __post_init__
        return self.lam


# --- boat model -----------------------------------------------------------------------------


def boat_world_velocity(psi: float | np.ndarray, u: float | np.ndarray,
                        v: float | np.ndarray) -> np.ndarray:
    """World-frame horizontal velocity R(psi) [u, v], m/s; shape (..., 2)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.stack([c * u - s * v, s * u + c * v], axis=-1)


def _stage_angles(psi: float, r: float, dt: float) -> tuple[float, float, float]:
    """Heading at the RK4 stages; psi_dot = r is constant over the step, so k2 and k3 coincide."""
    return psi, psi + 0.5 * dt * r, psi + dt * r


def boat_step(x: np.ndarray, dt: float) -> np.ndarray:
    """One RK4 step of eta_dot = R(psi) nu, nu_dot = 0 (the noise-free mean); (6,) -> (6,).

    Because nu is constant over the step, the four RK4 stages depend only on the stage heading
    psi + c*dt*r (c = 0, 1/2, 1/2, 1), so RK4 reduces exactly to Simpson's rule on R(psi) nu.
    The returned heading is wrapped to (-pi, pi].
    """
    psi, u, v, r = float(x[BOAT_PSI]), float(x[BOAT_U]), float(x[BOAT_V]), float(x[BOAT_R])
    a1, a2, a3 = _stage_angles(psi, r, dt)
    c1, s1, c2, s2, c3, s3 = (math.cos(a1), math.sin(a1), math.cos(a2), math.sin(a2),
                              math.cos(a3), math.sin(a3))
    w = dt / 6.0
    out = np.array(x, dtype=float)
    out[BOAT_X] += w * ((c1 + 4.0 * c2 + c3) * u - (s1 + 4.0 * s2 + s3) * v)
    out[BOAT_Y] += w * ((s1 + 4.0 * s2 + s3) * u + (c1 + 4.0 * c2 + c3) * v)
    out[BOAT_PSI] = float(wrap_angle(psi + dt * r))
    return out


def boat_jacobian(x: np.ndarray, dt: float) -> np.ndarray:
    """Exact Jacobian d boat_step / dx, (6, 6), evaluated at the start-of-step state x."""
    psi, u, v, r = float(x[BOAT_PSI]), float(x[BOAT_U]), float(x[BOAT_V]), float(x[BOAT_R])
    a1, a2, a3 = _stage_angles(psi, r, dt)
    c1, s1, c2, s2, c3, s3 = (math.cos(a1), math.sin(a1), math.cos(a2), math.sin(a2),
                              math.cos(a3), math.sin(a3))
    w = dt / 6.0
    # d/d(angle) of R(a)[u, v] is [-(s u + c v), c u - s v].
    dx1, dy1 = -(s1 * u + c1 * v), c1 * u - s1 * v
    dx2, dy2 = -(s2 * u + c2 * v), c2 * u - s2 * v
    dx3, dy3 = -(s3 * u + c3 * v), c3 * u - s3 * v
    csum, ssum = c1 + 4.0 * c2 + c3, s1 + 4.0 * s2 + s3
    F = np.eye(_BOAT_DIM)
    F[BOAT_X, BOAT_PSI] = w * (dx1 + 4.0 * dx2 + dx3)
    F[BOAT_Y, BOAT_PSI] = w * (dy1 + 4.0 * dy2 + dy3)
    F[BOAT_X, BOAT_U] = w * csum
    F[BOAT_Y, BOAT_U] = w * ssum
    F[BOAT_X, BOAT_V] = -w * ssum
    F[BOAT_Y, BOAT_V] = w * csum
    F[BOAT_X, BOAT_R] = w * dt * (2.0 * dx2 + dx3)  # stage angles depend on r via 0.5*dt, dt
    F[BOAT_Y, BOAT_R] = w * dt * (2.0 * dy2 + dy3)
    F[BOAT_PSI, BOAT_R] = dt
    return F


_noise_weight_cache: dict[tuple[float, float, float, float], np.ndarray] = {}


def _noise_weights(dt: float, qc: tuple[float, float, float]) -> np.ndarray:
    """(9, 9) weights W with Q = B W B^T, B = [G, A G, A^2 G / 2] (6, 9); cached per (dt, qc).

    W[m, n] block = diag(qc) * dt^(m+n+1) / (m+n+1): the integral of s^(m+n) over the step.
    """
    key = (dt, *qc)
    W = _noise_weight_cache.get(key)
    if W is None:
        m = np.arange(3)
        expo = m[:, None] + m[None, :] + 1
        W = np.kron(dt**expo / expo, np.diag(qc))
        if len(_noise_weight_cache) >= _CACHE_SIZE:
            _noise_weight_cache.clear()
        _noise_weight_cache[key] = W
    return W


def boat_process_noise(x: np.ndarray, dt: float, qc: tuple[float, float, float]) -> np.ndarray:
    """Discrete process noise Q, (6, 6), from the continuous densities qc = (q_u, q_v, q_r).

    Q = int_0^dt Phi(s) G Qc G^T Phi(s)^T ds with the dynamics linearised at x (A = df/dx) and
    G = [0; I3] (noise enters nu_dot). A is nilpotent (A^3 = 0: position <- heading <- yaw
    rate), so Phi(s) = I + A s + A^2 s^2 / 2 exactly and the integral has a closed form: this is
    the Van Loan result for the frozen linearisation, including the position/heading coupling
    terms (dt^3/3, dt^4/8, dt^5/20) that a first-order G Qc G^T dt drops.
    """
    psi, u, v = float(x[BOAT_PSI]), float(x[BOAT_U]), float(x[BOAT_V])
    c, s = math.cos(psi), math.sin(psi)
    B = np.zeros((_BOAT_DIM, 9))
    # B0 = G: identity on the nu rows.
    B[BOAT_U, 0] = B[BOAT_V, 1] = B[BOAT_R, 2] = 1.0
    # B1 = A G: nu feeds position through R(psi), r feeds heading.
    B[BOAT_X, 3], B[BOAT_X, 4] = c, -s
    B[BOAT_Y, 3], B[BOAT_Y, 4] = s, c
    B[BOAT_PSI, 5] = 1.0
    # B2 = A^2 G / 2: r -> heading -> position.
    B[BOAT_X, 8] = -0.5 * (s * u + c * v)
    B[BOAT_Y, 8] = 0.5 * (c * u - s * v)
    Q = B @ _noise_weights(dt, qc) @ B.T
    return 0.5 * (Q + Q.T)


def cv_matrices(dt: float, q_acc: float) -> tuple[np.ndarray, np.ndarray]:
    """Constant-velocity F and Q, (6, 6) each, for state [p(3), v(3)] and step dt (s).

    Exact discretisation of white acceleration with spectral density q_acc (m^2/s^3) per axis:
    Q = q_acc [[dt^3/3, dt^2/2], [dt^2/2, dt]] (x) I3.
    """
    I3 = np.eye(3)
    F = np.block([[I3, dt * I3], [np.zeros((3, 3)), I3]])
    Q = q_acc * np.kron(np.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]]), I3)
    return F, Q


# --- filters --------------------------------------------------------------------------------


EKF_BACKENDS = ("native", "filterpy")


class _NativeEKF:
    """The extended Kalman filter of filterpy's ``ExtendedKalmanFilter``, on bare numpy.

    Same attributes (``x`` (n, 1), ``P``, ``H``, ``R``) and the same equations: ``P <- F P F^T
    + Q`` on prediction and the Joseph-form update ``(I - K H) P (I - K H)^T + K R K^T``. It
    exists for speed: filterpy's update pays for bookkeeping we never read (likelihoods,
    priors, deep copies) and its import pulls in scipy.stats, over half a second per agent
    process. ``predictor.ekf = "filterpy"`` runs filterpy itself (equal to 1e-9 in the tests).
    """

    def __init__(self, dim_x: int, dim_z: int, fx) -> None:
        self._fx = fx  # (x (n,), dt) -> x_next (n,)
        self.x = np.zeros((dim_x, 1))
        self.P = np.eye(dim_x)
        self.H = np.zeros((dim_z, dim_x))
        self.R = np.eye(dim_z)
        self._I = np.eye(dim_x)

    def propagate(self, dt: float, F: np.ndarray, Q: np.ndarray) -> None:
        """One prediction step: F is the Jacobian at the current (pre-step) state."""
        self.x = self._fx(self.x[:, 0], dt).reshape(-1, 1)
        self.P = F @ self.P @ F.T + Q

    def update(self, z: np.ndarray, HJacobian, Hx, residual=np.subtract) -> None:
        """Fuse z (m, 1); the callables follow filterpy's signature."""
        H, P, R = HJacobian(self.x), self.P, self.R
        PHT = P @ H.T
        K = np.linalg.solve(H @ PHT + R, PHT.T).T  # P H^T S^-1 (S symmetric)
        self.x = self.x + K @ residual(z, Hx(self.x))
        I_KH = self._I - K @ H
        self.P = I_KH @ P @ I_KH.T + K @ R @ K.T


def _model_ekf(dim_x: int, dim_z: int, fx, backend: str = "native"):
    """An EKF whose state propagation is a model callback with an explicit step dt.

    filterpy (with scipy behind it) is imported on first use, not with this module: the wire
    codec imports the plan layout from here, and the sim, the shaper, the bridge and the
    tools would otherwise pay over half a second of imports they never use."""
    if backend == "native":
        return _NativeEKF(dim_x, dim_z, fx)
    if backend != "filterpy":
        raise ValueError(f"EKF backend must be one of {EKF_BACKENDS}, got {backend!r}")
    global _MODEL_EKF
    if _MODEL_EKF is None:
        from filterpy.kalman import ExtendedKalmanFilter

        class _ModelEKF(ExtendedKalmanFilter):
            def __init__(self, dim_x: int, dim_z: int, fx) -> None:
                super().__init__(dim_x, dim_z)
                self._fx = fx  # (x (n,), dt) -> x_next (n,)
                self._dt = 0.0

            def predict_x(self, u=0) -> None:  # filterpy signature; no control input
                self.x = self._fx(self.x[:, 0], self._dt).reshape(-1, 1)

            def propagate(self, dt: float, F: np.ndarray, Q: np.ndarray) -> None:
                """One prediction step: F is the Jacobian at the current (pre-step) state."""
                self.F, self.Q, self._dt = F, Q, dt
                self.predict()

        _MODEL_EKF = _ModelEKF
    return _MODEL_EKF(dim_x, dim_z, fx)


_MODEL_EKF = None


def _check_time(t: float, what: str) -> float:
    t = float(t)
    if not math.isfinite(t):
        raise ValueError(f"{what} must be finite, got {t}")
    return t


def _substeps(total: float) -> tuple[int, float]:
    """Split a catch-up interval (s) into equal steps of at most _MAX_SUBSTEP."""
    n = max(1, math.ceil(total / _MAX_SUBSTEP - 1e-12))
    return n, total / n


class _PredictorBase:
    """Time bookkeeping, validation and the N-step loop shared by both models."""

    _dim_x: int
    _dim_z: int

    def __init__(self, ekf: str = "native") -> None:
        self._ekf = _model_ekf(self._dim_x, self._dim_z, self._fx, ekf)
        self._ekf.H = np.eye(self._dim_z, self._dim_x)
        self._t: float | None = None

    # model hooks -------------------------------------------------------------------------
    def _fx(self, x: np.ndarray, dt: float) -> np.ndarray:
        raise NotImplementedError

    def _jac_noise(self, x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _initial(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _residual(self, z: np.ndarray, hx: np.ndarray) -> np.ndarray:
        return z - hx

    def _post_update(self) -> None:
        """Hook to renormalise the state after a measurement update."""

    def _build(self, xs: np.ndarray, Ps: np.ndarray) -> Prediction:
        raise NotImplementedError

    # public interface --------------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        """True once the first measurement has initialised the filter."""
        return self._t is not None

    @property
    def time(self) -> float | None:
        """Time of the filtered estimate, s (None before the first update)."""
        return self._t

    @property
    def state(self) -> np.ndarray:
        """Copy of the filtered state, (n,)."""
        return self._ekf.x[:, 0].copy()

    @property
    def cov(self) -> np.ndarray:
        """Copy of the filtered covariance, (n, n)."""
        return self._ekf.P.copy()

    def update(self, t: float, z: np.ndarray) -> None:
        """Fuse a measurement z taken at time t (s); the first one initialises the filter.

        Times must be non-decreasing (a measurement older than the estimate cannot be fused by
        a forward filter); non-finite measurements are rejected rather than poisoning the state.
        """
        t, z = self._update_args(t, z)
        if self._t is None:
            x0, P0 = self._initial(z)
            self._ekf.x = x0.reshape(-1, 1)
            self._ekf.P = P0
            self._t = t
            return
        self._propagate_filter(t)
        H = self._ekf.H
        self._ekf.update(z.reshape(-1, 1), HJacobian=lambda _x: H, Hx=lambda x: H @ x,
                         residual=self._residual)
        self._post_update()

    def predict(self, t_now: float, dt: float, N: int) -> Prediction:
        """Open-loop prediction at t_now + k*dt, k = 0..N, from a copy of the filtered state.

        The filter itself is left untouched (prediction is queried once per control step,
        between measurements).
        """
        t_now, dt, N = self._predict_args(t_now, dt, N)
        assert self._t is not None
        x = self._ekf.x[:, 0].copy()
        P = self._ekf.P.copy()
        gap = t_now - self._t
        if gap > _TIME_TOL:
            n, h = _substeps(gap)
            for _ in range(n):
                x, P = self._step(x, P, h)
        xs = np.empty((N + 1, self._dim_x))
        Ps = np.empty((N + 1, self._dim_x, self._dim_x))
        xs[0], Ps[0] = x, P
        for k in range(1, N + 1):
            x, P = self._step(x, P, dt)
            xs[k], Ps[k] = x, P
        return self._build(xs, Ps)

    # internals ---------------------------------------------------------------------------
    def _update_args(self, t: float, z: np.ndarray) -> tuple[float, np.ndarray]:
        """Checked (t, z) of a measurement: z of the filter's size and finite, t not before
        the filter time."""
        t = _check_time(t, "measurement time")
        z = np.asarray(z, dtype=float).reshape(-1)
        if z.shape != (self._dim_z,):
            raise ValueError(f"measurement must have {self._dim_z} entries, got {z.shape}")
        if not all(math.isfinite(v) for v in z.tolist()):  # a few floats: no numpy call
            raise ValueError(f"non-finite measurement at t={t}: {z}")
        if self._t is not None and t < self._t - _TIME_TOL:
            raise ValueError(f"measurement time t={t} is before the filter time {self._t}")
        return t, z

    def _predict_args(self, t_now: float, dt: float, N: int) -> tuple[float, float, int]:
        """Checked (t_now, dt, N) of a prediction from the filtered estimate."""
        if self._t is None:
            raise RuntimeError("predict() called before any update(): filter not initialised")
        t_now = _check_time(t_now, "t_now")
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be positive and finite, got {dt}")
        if int(N) != N or N < 0:
            raise ValueError(f"N must be a non-negative integer, got {N}")
        if t_now < self._t - _TIME_TOL:
            raise ValueError(f"t_now={t_now} is before the filter time {self._t}")
        return t_now, dt, int(N)

    def _step(self, x: np.ndarray, P: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The filterpy prediction step (x <- f(x), P <- F P F^T + Q) on local arrays."""
        F, Q = self._jac_noise(x, dt)
        return self._fx(x, dt), F @ P @ F.T + Q

    def _propagate_filter(self, t: float) -> None:
        assert self._t is not None
        gap = t - self._t
        if gap > _TIME_TOL:
            n, h = _substeps(gap)
            for _ in range(n):
                F, Q = self._jac_noise(self._ekf.x[:, 0], h)
                self._ekf.propagate(h, F, Q)
        self._t = max(t, self._t)


class BoatPredictor(_PredictorBase):
    """EKF predictor of the boat (leader) from pose measurements z = [x, y, psi].

    State [x, y, psi, u, v, r] (m, m, rad, m/s, m/s, rad/s); constant body velocity with white
    noise densities q_u, q_v (m^2/s^3) and q_r (rad^2/s^3); RK4 mean (exact Jacobian) and the
    closed-form Van Loan Q of :func:`boat_process_noise`. Predicted positions sit at
    ``deck_height`` with zero z variance: the platform height is known.
    """

    _dim_x = _BOAT_DIM
    _dim_z = 3

    def __init__(self, sigma_p: float = 0.1, sigma_psi: float = 0.05, q_u: float = 5e-4,
                 q_v: float = 5e-4, q_r: float = 5e-5, deck_height: float = 0.0,
                 p0_var: float = 1.0, ekf: str = "native") -> None:
        for name, val in (("sigma_p", sigma_p), ("sigma_psi", sigma_psi), ("p0_var", p0_var)):
            if not (math.isfinite(val) and val > 0.0):
                raise ValueError(f"{name} must be positive, got {val}")
        for name, val in (("q_u", q_u), ("q_v", q_v), ("q_r", q_r)):
            if not (math.isfinite(val) and val >= 0.0):
                raise ValueError(f"{name} must be non-negative, got {val}")
        self.sigma_p = float(sigma_p)
        self.sigma_psi = float(sigma_psi)
        self.qc = (float(q_u), float(q_v), float(q_r))
        self.deck_height = float(deck_height)
        self.p0_var = float(p0_var)
        super().__init__(ekf)
        self._ekf.R = np.diag([sigma_p**2, sigma_p**2, sigma_psi**2])

    def _fx(self, x: np.ndarray, dt: float) -> np.ndarray:
        return boat_step(x, dt)

    def _jac_noise(self, x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return boat_jacobian(x, dt), boat_process_noise(x, dt, self.qc)

    def _initial(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x0 = np.zeros(_BOAT_DIM)
        x0[BOAT_ETA] = z
        x0[BOAT_PSI] = wrap_angle(z[2])
        sp2, sh2, pv = self.sigma_p**2, self.sigma_psi**2, self.p0_var
        return x0, np.diag([sp2, sp2, sh2, pv, pv, pv / 10.0])

    def _residual(self, z: np.ndarray, hx: np.ndarray) -> np.ndarray:
        y = z - hx
        y[2] = wrap_angle(y[2])  # a measurement at -pi + e vs estimate pi - e differs by 2e
        return y

    def _post_update(self) -> None:
        self._ekf.x[BOAT_PSI, 0] = wrap_angle(self._ekf.x[BOAT_PSI, 0])
        if hasattr(self._ekf, "x_post"):  # filterpy keeps a posterior copy
            self._ekf.x_post = self._ekf.x.copy()

    def _build(self, xs: np.ndarray, Ps: np.ndarray) -> Prediction:
        n1 = xs.shape[0]
        pos = np.empty((n1, 3))
        pos[:, :2] = xs[:, BOAT_POS]
        pos[:, 2] = self.deck_height
        vel = np.zeros((n1, 3))
        vel[:, :2] = boat_world_velocity(xs[:, BOAT_PSI], xs[:, BOAT_U], xs[:, BOAT_V])
        cov = np.zeros((n1, 3, 3))
        cov[:, :2, :2] = Ps[:, BOAT_POS, BOAT_POS]
        return Prediction(pos=pos, vel=vel, pos_cov=cov, lam=lam_max_xy(cov))


class _AxisCV:
    """The constant-velocity Kalman filter of :class:`QuadPredictor`, one covariance for all
    three axes.

    The model, its noise (``Q = q [[h^3/3, h^2/2], [h^2/2, h]] (x) I3``), the measurement
    (``H = [I3 0]``, ``R = r I3``) and the prior are the same on every axis and the axes never
    couple, so the (6, 6) covariance stays ``[[a, b], [b, c]] (x) I3`` through every prediction
    and Joseph update: the filter keeps (a, b, c) and the state in Python floats. Its
    equations are filterpy's (equal to 1e-9 in the tests), at a tenth of the numpy cost,
    which a follower with 23 neighbours pays for every measurement sample.
    """

    __slots__ = ("a", "adapt", "b", "c", "p", "q", "q_range", "r", "v")

    def __init__(self, p: list[float], r: float, q: float, pv: float,
                 q_range: tuple[float, float] | None = None, adapt: float = 0.0) -> None:
        self.p, self.v = p, [0.0, 0.0, 0.0]
        self.a, self.b, self.c = r, 0.0, pv
        self.r, self.q = r, q
        self.q_range = q_range or (q, q)
        self.adapt = adapt

    def state(self) -> np.ndarray:
        """[p, v], (6,)."""
        return np.array(self.p + self.v)

    def covariance(self) -> np.ndarray:
        """The (6, 6) covariance [[a, b], [b, c]] (x) I3."""
        return np.kron(np.array([[self.a, self.b], [self.b, self.c]]), np.eye(3))

    def propagate(self, h: float) -> None:
        """x <- F x, P <- F P F^T + Q over h s (exact for any h: F and Q compose)."""
        p, v, a, b, c, q = self.p, self.v, self.a, self.b, self.c, self.q
        self.p = [p[0] + h * v[0], p[1] + h * v[1], p[2] + h * v[2]]
        h2 = h * h
        self.a = a + 2.0 * h * b + h2 * c + q * h2 * h / 3.0
        self.b = b + h * c + 0.5 * q * h2
        self.c = c + q * h

    def update(self, z0: float, z1: float, z2: float) -> None:
        """Fuse a position measurement: gain K = [k0, k1] (x) I3, Joseph-form covariance."""
        a, b, c, r = self.a, self.b, self.c, self.r
        s = a + r
        k0, k1 = a / s, b / s
        p, v = self.p, self.v
        y0, y1, y2 = z0 - p[0], z1 - p[1], z2 - p[2]
        if self.adapt:
            # the white-acceleration density follows the innovations: larger while they
            # exceed what the filter expects (a manoeuvre), smaller while they fall short
            nis = (y0 * y0 + y1 * y1 + y2 * y2) / (3.0 * s)
            lo, hi = self.q_range
            self.q = min(max(self.q * math.exp(self.adapt * (nis - 1.0)), lo), hi)
        self.p = [p[0] + k0 * y0, p[1] + k0 * y1, p[2] + k0 * y2]
        self.v = [v[0] + k1 * y0, v[1] + k1 * y1, v[2] + k1 * y2]
        m = 1.0 - k0  # (I - K H) = [[m, 0], [-k1, 1]]
        self.a = m * m * a + k0 * k0 * r
        self.b = m * (b - k1 * a) + k0 * k1 * r
        self.c = k1 * k1 * a - 2.0 * k1 * b + c + k1 * k1 * r


class QuadPredictor(_PredictorBase):
    """Constant-velocity EKF predictor of a quadrotor from position measurements (m).

    Linear model, so the filter's F and Q are constant per dt; they are cached per dt.
    lambda_max uses the full 3x3 position block (a quadrotor's height is uncertain too).
    """

    _dim_x = _QUAD_DIM
    _dim_z = 3

    def __init__(self, sigma_p: float = 0.1, q_acc: float = 0.5, p0_var: float = 1.0,
                 ekf: str = "native", q_range: tuple[float, float] | None = None,
                 q_adapt: float = 0.0) -> None:
        for name, val in (("sigma_p", sigma_p), ("p0_var", p0_var)):
            if not (math.isfinite(val) and val > 0.0):
                raise ValueError(f"{name} must be positive, got {val}")
        if not (math.isfinite(q_acc) and q_acc >= 0.0):
            raise ValueError(f"q_acc must be non-negative, got {q_acc}")
        self.sigma_p = float(sigma_p)
        self.q_acc = float(q_acc)
        self.p0_var = float(p0_var)
        # the native filter's density adapts within q_range at this rate per sample (0: fixed)
        self.q_range = q_range
        self.q_adapt = float(q_adapt)
        self._cv_cache: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        super().__init__(ekf)
        self._ekf.R = sigma_p**2 * np.eye(3)
        # native: the per-axis filter (filterpy's equations on (a, b, c)); None: the generic EKF
        self._axis: _AxisCV | None = None
        self._native = ekf == "native"

    @property
    def state(self) -> np.ndarray:
        """Copy of the filtered state, (6,)."""
        return self._axis.state() if self._axis is not None else super().state

    @property
    def cov(self) -> np.ndarray:
        """Copy of the filtered covariance, (6, 6)."""
        return self._axis.covariance() if self._axis is not None else super().cov

    def update(self, t: float, z: np.ndarray) -> None:
        """Fuse a position measurement z (3,) taken at time t (s); see the base class."""
        if not self._native:
            return super().update(t, z)
        t, z = self._update_args(t, z)
        self._fuse(t, *z.tolist())

    def _fuse(self, t: float, z0: float, z1: float, z2: float) -> None:
        """The per-axis filter's update with a checked sample (it starts the filter)."""
        f = self._axis
        if f is None:
            self._axis = _AxisCV([z0, z1, z2], self.sigma_p**2, self.q_acc, self.p0_var,
                                 self.q_range, self.q_adapt)
            self._t = t
            return
        assert self._t is not None
        if t - self._t > _TIME_TOL:
            f.propagate(t - self._t)
        self._t = max(t, self._t)
        f.update(z0, z1, z2)

    def update_many(self, ts: np.ndarray, zs: np.ndarray) -> None:
        """Fuse k position measurements zs (k, 3) taken at times ts (k,), oldest first: the
        same as k calls of `update` (the same floats), checked in one go."""
        ts = np.asarray(ts, dtype=float).reshape(-1)
        zs = np.asarray(zs, dtype=float)
        if zs.shape != (ts.size, self._dim_z):
            raise ValueError(f"measurements must be ({ts.size}, {self._dim_z}), got {zs.shape}")
        if not (np.isfinite(ts).all() and np.isfinite(zs).all()):
            raise ValueError("non-finite measurement time or value")
        # refused whole: no sample before the filter time or before an earlier one
        t_f = -np.inf if self._t is None else self._t
        latest = np.maximum.accumulate(np.concatenate(([t_f], ts)))[:-1]
        if np.any(ts < latest - _TIME_TOL):
            i = int(np.argmax(ts < latest - _TIME_TOL))
            raise ValueError(f"measurement time t={ts[i]} is before the filter time "
                             f"{latest[i]}")
        if not self._native:
            for t, z in zip(ts, zs, strict=True):
                super().update(t, z)
            return
        for t, (z0, z1, z2) in zip(ts.tolist(), zs.tolist(), strict=True):
            self._fuse(t, z0, z1, z2)

    def predict(self, t_now: float, dt: float, N: int) -> Prediction:
        """Open-loop prediction at t_now + k*dt, k = 0..N; see the base class. The native
        filter evaluates the exact constant-velocity solution at every k at once."""
        f = self._axis
        if f is None:
            return super().predict(t_now, dt, N)
        t_now, dt, N = self._predict_args(t_now, dt, N)
        assert self._t is not None
        gap = t_now - self._t
        tau = (gap if gap > _TIME_TOL else 0.0) + dt * np.arange(N + 1)
        p, v = np.array(f.p), np.array(f.v)
        pos = p + tau[:, None] * v
        vel = np.repeat(v[None, :], tau.size, 0)
        a = f.a + 2.0 * tau * f.b + tau * tau * f.c + f.q * tau**3 / 3.0
        cov = a[:, None, None] * np.eye(3)
        return Prediction(pos=pos, vel=vel, pos_cov=cov, lam=a)

    def predict_at(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The open-loop prediction at the given times (s, none before the filter's):
        (times (n,), positions (n, 3), lambda_max (n,)). Native per-axis filter only; the
        generic filter's prediction for the others."""
        times = np.asarray(times, float)
        f = self._axis
        if f is None or self._t is None:
            raise ValueError("predict_at needs a started native filter")
        tau = np.maximum(times - self._t, 0.0)
        pos = np.array(f.p) + tau[:, None] * np.array(f.v)
        lam = f.a + 2.0 * tau * f.b + tau * tau * f.c + f.q * tau**3 / 3.0
        return times, pos, lam

    @staticmethod
    def predict_many(preds: list[QuadPredictor], t_now: float, dt: float,
                     N: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`predict` of every filter in `preds` in one go: positions (n, N+1, 3), velocities
        (n, N+1, 3) and lambda_max (n, N+1), the very floats of n calls (a follower predicts
        each of its 23 neighbours every step). Filters not on the per-axis form (generic EKF,
        not yet started) go through `predict` one by one."""
        n1 = int(N) + 1
        pos, vel, lam = np.empty((len(preds), n1, 3)), np.empty((len(preds), n1, 3)), \
            np.empty((len(preds), n1))
        rows = [i for i, q in enumerate(preds) if q._axis is not None]
        for i, q in enumerate(preds):
            if q._axis is None:
                p = q.predict(t_now, dt, N)
                pos[i], vel[i], lam[i] = p.pos, p.vel, p.lam_max
        if not rows:
            return pos, vel, lam
        for i in rows:  # the argument checks of predict (they raise alike)
            t_now, dt, N = preds[i]._predict_args(t_now, dt, N)
        fs = [preds[i]._axis for i in rows]
        gap = t_now - np.array([preds[i]._t for i in rows])
        tau = np.where(gap > _TIME_TOL, gap, 0.0)[:, None] + dt * np.arange(n1)
        p0, v0 = np.array([f.p for f in fs]), np.array([f.v for f in fs])
        col = {k: np.array([getattr(f, k) for f in fs])[:, None] for k in "abcq"}
        pos[rows] = p0[:, None, :] + tau[:, :, None] * v0[:, None, :]
        vel[rows] = v0[:, None, :]
        lam[rows] = (col["a"] + 2.0 * tau * col["b"] + tau * tau * col["c"]
                     + col["q"] * tau**3 / 3.0)
        return pos, vel, lam

    def _matrices(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        FQ = self._cv_cache.get(dt)
        if FQ is None:
            FQ = cv_matrices(dt, self.q_acc)
            if len(self._cv_cache) >= _CACHE_SIZE:
                self._cv_cache.clear()
            self._cv_cache[dt] = FQ
        return FQ

    def _fx(self, x: np.ndarray, dt: float) -> np.ndarray:
        return self._matrices(dt)[0] @ x

    def _jac_noise(self, x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        return self._matrices(dt)

    def _step(self, x: np.ndarray, P: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        F, Q = self._matrices(dt)
        return F @ x, F @ P @ F.T + Q

    def _initial(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x0 = np.zeros(_QUAD_DIM)
        x0[QUAD_POS] = z
        sp2, pv = self.sigma_p**2, self.p0_var
        return x0, np.diag([sp2, sp2, sp2, pv, pv, pv])

    def _build(self, xs: np.ndarray, Ps: np.ndarray) -> Prediction:
        cov = Ps[:, QUAD_POS, QUAD_POS]
        return Prediction(pos=xs[:, QUAD_POS], vel=xs[:, QUAD_VEL], pos_cov=cov,
                          lam=lam_max_full(cov))
