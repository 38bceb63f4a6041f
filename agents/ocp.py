"""The per-agent optimal control problems (paper Problem 2): built once, fed numbers per solve.

Variables are ordered stage-wise (x0, u0, x1, u1, ..., xN) and constraints stage by stage, so
fatrop's structure detection sees the optimal-control structure; ipopt solves the very same
NLP as the reference solver. Every solve returns an explicit status and never raises.

Follower safety, beyond the paper's stage-point constraints (see docs/CONCEPTS.md):
- constraints are imposed at `intersample` points inside every step (mid-step and step end by
  default), each computed by an RK4 step of the right fraction from the stage start, so fast
  head-on pairs cannot cut the sphere between samples;
- all safety constraints are soft with an exact L1 penalty, one slack per stage and kind, so a
  disturbed start never makes the problem infeasible; a used slack is reported.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from agents import models
from agents.codegen import compiled_library, fingerprint
from agents.config import Config
from agents.constraints import CELL_RADIUS_M, funnel_slope, h_c, hermite_point

STATUS_OPTIMAL = "optimal"
STATUS_ACCEPTABLE = "acceptable"
STATUS_FAILED = "failed"

FAR = 1e3  # position of an unused neighbour slot, m
UNBOUND = 1e3  # a compatibility radius that binds nothing, m
# per stage, one slack of each kind (exact L1 penalty): collision, funnel, compatibility, and
# the speed bounds (soft: a drifted start at a bound with the attitude still turning must not
# make the problem infeasible)
SLACK_COL, SLACK_HC, SLACK_CMP, SLACK_V, SLACK_CELL = range(5)
N_SLACKS = 5
# The nodes whose speed bounds are soft: a start at a bound with the attitude still pushing
# past it (tilt at its limit) overshoots until the attitude has turned, t = tau ln 2 (0.14 s
# at tau = 0.2 s), by g tilt (2 tau (1 - e^(-t/tau)) - t), about 0.3 m/s, and is back inside
# within 0.25 s: by the second node. Later nodes keep the hard box (cheaper for the solver).
SOFT_SPEED_NODES = 2
HERMITE = 3  # safety.intersample_order of the cubic Hermite inner points



@dataclass(frozen=True)
class Solution:
    """Result of one OCP solve. states: (N+1, nx); inputs: (N, nu) (physical inputs only)."""

    status: str
    u0: np.ndarray
    states: np.ndarray
    inputs: np.ndarray
    solve_s: float
    iterations: int
    violation: float
    max_slack: float  # the largest slack of the collision and funnel constraints, m
    solver_status: str
    # CPU time of the solving thread: solve_s is wall time, which on a shared machine also
    # counts the time other processes held the core
    cpu_s: float = float("nan")
    # the largest slack of the compatibility constraints (how far the plan left the promise
    # of the plan broadcast before it), m
    compat_slack: float = 0.0
    # every stage's slacks (N+1, 3): collision, funnel, compatibility, m (None: no slacks)
    slacks: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.status != STATUS_FAILED


def _solver_options(cfg: Config, equality: list[bool]) -> tuple[str, dict]:
    s = cfg.solver
    if s.name == "fatrop":
        return "fatrop", {
            "expand": True,
            "structure_detection": "auto",
            "equality": equality,
            "print_time": False,
            "fatrop": {"print_level": 0, "max_iter": s.max_iter, "tol": s.tol,
                       "mu_init": s.mu_init, "bound_push": 1e-7},
        }
    return "ipopt", {
        "expand": True,
        "print_time": False,
        "ipopt": {"print_level": 0, "sb": "yes", "max_iter": s.max_iter, "tol": s.tol,
                  "acceptable_tol": 10 * s.tol, "mu_strategy": "adaptive"},
    }


# what never enters an NLP (it reaches the solver as parameter values, or not at all)
_NOT_IN_NLP = {
    "scenario": ("seed", "max_steps", "name", "followers"),
    # the box bounds on states and inputs reach the solver at each call (lbx, ubx)
    "follower": ("eps", "eps_sigmas", "start_radius", "start_height", "reference_velocity",
                 "start_height_step", "tilt_max", "thrust_min_g", "thrust_max_g",
                 "yaw_rate_max"),
    "leader": ("speed", "heading", "turn_rate"),
    "platform": ("spot_radius", "assignment", "r_safe", "rings", "landing_order"),
    "safety": ("p", "predicted_steps", "cell_steps", "tighten", "unheard", "keep_right",
               "neighbour_slots", "selection_margin", "compat", "compat_steps", "margin", "R"),
    "solver": ("resumes", "first_resumes", "inject_failures", "inject_timeouts", "max_shift_steps",
               "max_fallback_steps", "accept_violation"),
}


def _structure(cfg: Config, sections: tuple[str, ...]) -> dict:
    """The configuration an NLP is built from: the sections it reads, less what only the run
    uses. What flies the plan (the plant, the bridge, outside vehicles) is never among them
    (their bounds reach the problem as radii, which are parameters): the autopilot and the
    external plant share the direct plant's compiled solvers, and the leader's problem is
    one for every follower and safety setting."""
    d = cfg.to_dict()
    out = {}
    for section in sections:
        out[section] = {k: v for k, v in d[section].items()
                        if k not in _NOT_IN_NLP.get(section, ())}
    return out


class _StageNLP:
    """Shared mechanics: assemble a stage-ordered NLP, solve it, check and unpack the result."""

    nx: int  # stage state size
    nx_last: int  # the terminal stage's (its own slacks too, having no input to hold them)
    nx_phys: int
    nu_phys: int
    nu: int  # physical inputs plus the stage's slacks
    # the configuration sections the problem is built from (its compiled key; a test checks
    # that building it reads no other)
    READS: tuple[str, ...]

    def _finish(self, cfg: Config, w: list, g: list, lbg: list, ubg: list, eq: list,
                cost, p) -> None:
        self._w = ca.vertcat(*w)
        self._g = ca.vertcat(*g)
        self.lbg = np.concatenate(lbg)
        self.ubg = np.concatenate(ubg)
        plugin, opts = _solver_options(cfg, eq)
        nlp = {"x": self._w, "p": p, "f": cost, "g": self._g}
        name = f"{type(self).__name__}_{plugin}"
        self.compiled: Path | None = None
        if cfg.solver.codegen:
            # the sizes too: the neighbour slots are not in the configuration, and ipopt's
            # options (unlike fatrop's per-constraint list) do not tell 0 slots from 5
            sizes = [int(self._w.numel()), int(self._g.numel()), int(p.numel())]
            key = fingerprint(name, opts, _structure(cfg, self.READS), sizes)
            self.compiled = compiled_library(lambda: ca.nlpsol(name, plugin, nlp, opts), key)
        if self.compiled is not None:
            opts = {k: v for k, v in opts.items() if k != "expand"}
            self.solver = ca.nlpsol(name, plugin, str(self.compiled), opts)
        else:
            self.solver = ca.nlpsol(name, plugin, nlp, opts)
        self.accept_violation = cfg.solver.accept_violation
        self._guess: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None
        self._bind_buffers()

    def _bind_buffers(self) -> None:
        """Evaluate the solver on numpy buffers it reads and writes in place.

        Converting numpy arguments to CasADi matrices at every call costs about 60 us per
        thousand numbers: over a millisecond a solve here (parameters, guess, bounds,
        multipliers in; primal, constraints, multipliers out), a quarter of a warm solve.
        """
        sv = self.solver
        self._in = {n: np.zeros(sv.nnz_in(n)) for n in sv.name_in()}
        self._out = {n: np.zeros(sv.nnz_out(n)) for n in sv.name_out()}
        self._in["lbx"][:], self._in["ubx"][:] = self.lbx, self.ubx
        self._in["lbg"][:], self._in["ubg"][:] = self.lbg, self.ubg
        buf, self._eval = sv.buffer()
        for i, n in enumerate(sv.name_in()):
            buf.set_arg(i, memoryview(self._in[n]))
        for i, n in enumerate(sv.name_out()):
            buf.set_res(i, memoryview(self._out[n]))
        self._buf = buf  # the evaluator reads through it: keep it alive

    def _call(self, guess: np.ndarray, pv: np.ndarray) -> dict[str, np.ndarray]:
        """One solver evaluation from the primal guess (and the held multipliers); copies of
        the outputs a solve reads (the buffers are reused by the next call)."""
        ins = self._in
        ins["x0"][:], ins["p"][:] = guess, pv
        ins["lam_g0"][:] = 0.0 if self._lam_g is None else self._lam_g
        self._eval()
        return {n: self._out[n].copy() for n in ("x", "g", "lam_g")}

    def _unpack(self, wv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States (N+1, nx) and inputs (N, nu) of a primal vector (the terminal stage's
        slacks are `_slacks`)."""
        N, nx, nu = self.N, self.nx, self.nu
        stages = wv[: N * (nx + nu)].reshape(N, nx + nu)
        states = np.vstack([stages[:, :nx], wv[N * (nx + nu):][None, :nx]])
        return states, stages[:, nx:]

    def _slacks(self, wv: np.ndarray) -> np.ndarray:
        """Every stage's slacks, m: (N+1, kinds); none for a problem without them."""
        N, nx, nu = self.N, self.nx, self.nu
        if self.nx_last == nx:
            return np.zeros((N + 1, 0))
        stages = wv[: N * (nx + nu)].reshape(N, nx + nu)
        return np.vstack([stages[:, nx + self.nu_phys:], wv[N * (nx + nu) + nx:][None, :]])

    def _pack(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """The primal vector; the terminal slacks are those of the last input."""
        stages = np.hstack([states[:-1, : self.nx], inputs])
        last = states[-1, : self.nx]
        if self.nx_last > self.nx:
            last = np.concatenate([last, inputs[-1, self.nu_phys:]])
        return np.concatenate([stages.ravel(), last])

    def shifted_guess(self, states: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        """Previous solution moved one step ahead, last stage repeated (the warm start)."""
        st = np.vstack([states[1:], states[-1:]])
        ui = np.vstack([inputs[1:], inputs[-1:]])
        return self._pack(st, ui)

    def _solve(self, pv: np.ndarray, guess: np.ndarray) -> Solution:
        t0, c0 = time.perf_counter(), time.thread_time()
        if not (np.all(np.isfinite(pv)) and np.all(np.isfinite(guess))):
            # Never hand non-finite numbers to a solver (fatrop spins on NaN): fail at once.
            self._guess, self._lam_g = None, None
            states, inputs = self._unpack(np.zeros_like(guess))
            return Solution(STATUS_FAILED, np.zeros(self.nu_phys),
                            states[:, : self.nx_phys], inputs[:, : self.nu_phys],
                            time.perf_counter() - t0, 0, float("inf"), 0.0, "non-finite input",
                            time.thread_time() - c0)
        try:
            res = self._call(guess, pv)
        except RuntimeError as exc:  # casadi raises on evaluation errors; never into the loop
            res, solver_status, success, iters = None, f"error: {exc}", False, -1
        else:
            solver_status, success, iters = self._stats()
        solve_s, cpu_s = time.perf_counter() - t0, time.thread_time() - c0
        wv = guess if res is None else np.asarray(res["x"]).ravel()
        states, inputs = self._unpack(wv)
        viol = float("inf")
        if res is not None and np.all(np.isfinite(wv)):
            gv = np.asarray(res["g"]).ravel()
            viol = float(max(np.max(self.lbg - gv, initial=0.0),
                             np.max(gv - self.ubg, initial=0.0),
                             np.max(self.lbx - wv, initial=0.0),
                             np.max(wv - self.ubx, initial=0.0)))
        feasible = viol <= self.accept_violation
        status = (STATUS_FAILED if not feasible else
                  STATUS_OPTIMAL if success else STATUS_ACCEPTABLE)
        self._last = wv.copy() if np.all(np.isfinite(wv)) else None
        if feasible or viol < float("inf"):
            # A failed but finite solve still ends near a good plan: warm-start the next one
            # from its last iterate rather than from a cold hover guess.
            self._guess = self.shifted_guess(states, inputs)
            lam_g = np.asarray(res["lam_g"]).ravel()
            self._lam_g = lam_g if feasible and np.all(np.isfinite(lam_g)) else None
        else:
            self._guess, self._lam_g = None, None
        slack = self._slacks(wv)
        if slack.shape[1]:
            safety = slack[:, [SLACK_COL, SLACK_HC, SLACK_CELL]]
            compat = slack[:, SLACK_CMP]
        else:  # a problem without slacks (the leader's)
            safety = compat = slack
        return Solution(
            status=status, u0=inputs[0, : self.nu_phys].copy(),
            states=states[:, : self.nx_phys].copy(),
            inputs=inputs[:, : self.nu_phys].copy(), solve_s=solve_s, iterations=iters,
            violation=viol, max_slack=float(safety.max(initial=0.0)),
            solver_status=solver_status, cpu_s=cpu_s,
            compat_slack=float(compat.max(initial=0.0)), slacks=slack)

    def _stats(self) -> tuple[str, bool, int]:
        """(return status, success, iterations) of the last solve."""
        try:
            stats = self._buf.stats()  # the buffered evaluation keeps its own statistics
        except RuntimeError:  # some plugins fail to report a null status string
            return "unknown", False, -1
        return (str(stats.get("return_status", stats.get("success"))),
                bool(stats.get("success", False)), int(stats.get("iter_count", -1)))

    def reset_warm_start(self) -> None:
        self._guess, self._lam_g = None, None

    def resume(self) -> bool:
        """Start the next solve where the last one stopped (the same step's problem solved
        on, e.g. a cold solve that ran out of iterations); False without a finite iterate."""
        last = getattr(self, "_last", None)
        if last is None:
            return False
        self._guess, self._lam_g = last.copy(), None
        return True


class FollowerOCP(_StageNLP):
    """Problem 2 for a follower: track p_l + c_i under the funnel and the inter-agent ellipsoids.

    Parameters fed per solve (shapes in `solve`): the measured state, the reference, the
    platform centre at every constraint point, per neighbour slot its positions and
    collision radius at every constraint point (radius 0 disables a slot), and the plan this
    follower broadcast last with the radius it promised to stay within at every constraint
    point (the compatibility constraint, docs/CONCEPTS.md "Why two followers keep R").

    Stage layout (fatrop-friendly, every constraint local to its stage):
    x_k = quadrotor state (9), u_k = [T, phi_ref, theta_ref, psi_rate_ref, slack_col,
    slack_hc, slack_compat, slack_speed]; the terminal x_N carries its own four slacks (it
    has no input). Node k's
    constraints and those of the points inside step k use the slacks of stage k. (Held as
    states, 11 instead of 9, the slacks cost a fifth more per fatrop iteration: its Riccati
    recursion runs on the state size.) The points inside step k (fractions < 1) are Taylor
    expansions from x_k of order `safety.intersample_order` (1: p + h v, error ~ a h^2 / 2,
    a few cm at h = 0.1 s; 2: adds the acceleration, error ~ jerk h^3 / 6), covered by the
    margin.
    """

    READS = ("scenario", "follower", "platform", "safety", "solver")

    def __init__(self, cfg: Config, n_neighbours: int):
        self.cfg = cfg
        sc, fc, pc, sf = cfg.scenario, cfg.follower, cfg.platform, cfg.safety
        self.N = N = sc.horizon
        self.nb = nb = n_neighbours
        nq = models.Q_NX
        self.nx_phys, self.nu_phys = nq, models.Q_NU
        # the slacks of stage k (every safety constraint of node k and of step k's inner
        # points) are inputs of stage k: the Riccati recursion runs on 9 states, not 11
        self.nx, self.nu, self.nx_last = nq, self.nu_phys + N_SLACKS, nq + N_SLACKS
        self.fractions = tuple((i + 1) / sf.intersample for i in range(sf.intersample))
        nf = len(self.fractions)
        qp = models.QuadParams()
        self.quad = qp
        F = models.quad_casadi(qp, sc.dt)[0]
        rhs = models.quad_rhs_casadi(qp)

        P_x0 = ca.SX.sym("x0", nq)
        P_ref = ca.SX.sym("xref", nq, N + 1)
        P_ctr = ca.SX.sym("centre", 2, N * nf)
        P_nb = ca.SX.sym("nbpos", 3, N * nf * max(nb, 1))
        P_rad = ca.SX.sym("nbrad", N * nf * max(nb, 1))
        # 1 where a slot's point is a cell of a neighbour known from measurements only: its
        # own, cheaper slack may relax it (a follower keeps its promise before a cell)
        P_soft = ca.SX.sym("nbcell", N * nf * max(nb, 1))
        P_up = ca.SX.sym("u_prev", self.nu_phys)
        P_own = ca.SX.sym("ownpos", 3, N * nf)  # the plan broadcast last, at these points
        P_cmp = ca.SX.sym("ownrad", N * nf)  # how far from it this plan may be, m
        # how far the vehicle may be from the plan at each point (an autopilot's tracking
        # bound; 0 on the direct plant): the funnel is kept by that much across the ground
        P_slip = ca.SX.sym("funnelslip", N * nf)
        p = ca.vertcat(P_x0, ca.vec(P_ref), ca.vec(P_ctr), ca.vec(P_nb), P_rad, P_soft, P_up,
                       ca.vec(P_own), P_cmp, P_slip)

        Q = ca.diag(ca.DM(fc.q))
        X = [ca.SX.sym(f"X{k}", self.nx if k < N else self.nx_last) for k in range(N + 1)]
        U = [ca.SX.sym(f"U{k}", self.nu) for k in range(N)]
        w, g, lbg, ubg, eq = [], [], [], [], []
        cost = 0
        rho, rate_w, cz, dt = sf.soft_penalty, fc.input_rate_weight, sf.c_z, sc.dt

        def add(expr, lo, hi, is_eq):
            n = expr.shape[0]
            g.append(expr)
            lbg.append(np.full(n, lo))
            ubg.append(np.full(n, hi))
            eq.extend([is_eq] * n)

        def safety(pos, col, s_col, s_hc, s_cmp, s_cell):
            # The margin inflates the funnel height (h_s + margin): it guards the rim and the
            # obstacles around the platform but vanishes on the deck, where the spot is.
            h_f = pc.h_s + sf.hc_margin
            add(h_c(pos, P_ctr[:, col], h_f, pc.beta, pc.radius, lib=ca)
                - P_slip[col] * funnel_slope(pos, P_ctr[:, col], h_f, pc.beta, pc.radius,
                                             lib=ca)
                + s_hc, 0.0, np.inf, False)
            if nb:
                # every neighbour at once (one row each, in slot order): a 24-follower
                # fleet's full problem built in a fraction of the time, the same expressions
                idx = [j * N * nf + col for j in range(nb)]
                d = ca.repmat(pos, 1, nb) - P_nb[:, idx]
                # Distance form (not squared): slacks and multipliers stay in metres, which
                # keeps the interior-point iterations well scaled.
                dist = ca.sqrt(d[0, :] ** 2 + d[1, :] ** 2 + (cz * d[2, :]) ** 2 + 1e-6)
                add(dist.T - P_rad[idx] + s_col + P_soft[idx] * s_cell, 0.0, np.inf, False)
            # compatibility: within the promised radius of the plan broadcast last (a convex
            # ball; an unset point has a radius far beyond any reach)
            e = pos - P_own[:, col]
            add(P_cmp[col] + s_cmp - ca.sqrt(ca.dot(e, e) + 1e-6), 0.0, np.inf, False)

        # the exact penalties: a follower keeps its own collision, funnel and speed bounds
        # before its promise to the others (the promise then breaks by what it costs them)
        weights = rho * np.ones(N_SLACKS)
        weights[SLACK_CMP] = rho * sf.compat_weight
        weights[SLACK_CELL] = rho * sf.cell_weight
        v_mid = np.array([0.0, 0.0, 0.5 * (fc.vz_max + fc.vz_min)])
        v_half = np.array([fc.vxy_max, fc.vxy_max, 0.5 * (fc.vz_max - fc.vz_min)])

        def speed(v, s_v):
            # |v - v_mid| <= v_half + s_v per axis (convex, smooth)
            d = v - v_mid
            add(v_half + s_v - ca.sqrt(d * d + 1e-6), 0.0, np.inf, False)

        for k in range(N + 1):
            xk = X[k][:nq]
            holder = X[k] if k == N else U[k]  # whose last entries are stage k's slacks
            slacks = holder[holder.shape[0] - N_SLACKS:]
            s_col, s_hc, s_cmp = slacks[SLACK_COL], slacks[SLACK_HC], slacks[SLACK_CMP]
            s_cell = slacks[SLACK_CELL]
            e = xk - P_ref[:, k]
            cost += ca.dot(e, Q @ e) + ca.dot(weights, slacks)
            w.append(X[k])
            if k == N:
                safety(xk[0:3], (N - 1) * nf + nf - 1, s_col, s_hc, s_cmp, s_cell)
                if k <= SOFT_SPEED_NODES:
                    speed(xk[models.QVEL], slacks[SLACK_V])
                break
            w.append(U[k])
            uk = U[k][: self.nu_phys]
            if k == 0:
                add(xk - P_x0, 0.0, 0.0, True)
            x_next = F(xk, uk)
            nxt = x_next if k < N - 1 else ca.vertcat(x_next, U[k][self.nu_phys:])
            add(X[k + 1] - nxt, 0.0, 0.0, True)
            if k > 0:  # node k is the end point of step k-1
                safety(xk[0:3], (k - 1) * nf + nf - 1, s_col, s_hc, s_cmp, s_cell)
                if k <= SOFT_SPEED_NODES:
                    speed(xk[models.QVEL], slacks[SLACK_V])
            a = rhs(xk, uk)[models.QVEL] if sf.intersample_order == 2 else 0
            for fi, fr in enumerate(self.fractions[:-1]):
                if sf.intersample_order == HERMITE:
                    # the cubic Hermite point of the step's end points, the step's end from
                    # the model (so the point is a function of stage k alone): the very
                    # point the neighbours interpolate from the broadcast plan
                    pos = hermite_point(xk[models.QPOS], xk[models.QVEL],
                                        x_next[models.QPOS], x_next[models.QVEL], fr, dt)
                else:
                    h = fr * dt
                    pos = xk[0:3] + h * xk[3:6] + 0.5 * h * h * a
                safety(pos, k * nf + fi, s_col, s_hc, s_cmp, s_cell)
            if rate_w > 0:
                du = uk - (P_up if k == 0 else U[k - 1][: self.nu_phys])
                cost += rate_w * ca.dot(du, du)

        g_ = qp.g
        xlo = np.array([-np.inf, -np.inf, 0.0, -fc.vxy_max, -fc.vxy_max, fc.vz_min,
                        -fc.tilt_max, -fc.tilt_max, -np.inf] + [0.0] * N_SLACKS)
        xhi = np.array([np.inf, np.inf, np.inf, fc.vxy_max, fc.vxy_max, fc.vz_max,
                        fc.tilt_max, fc.tilt_max, np.inf] + [np.inf] * N_SLACKS)
        soft_lo, soft_hi = xlo.copy(), xhi.copy()  # the first nodes' speed bounds are rows
        soft_lo[models.QVEL], soft_hi[models.QVEL] = -np.inf, np.inf
        ulo = np.array([fc.thrust_min_g * g_, -fc.tilt_max, -fc.tilt_max, -fc.yaw_rate_max]
                       + [0.0] * N_SLACKS)
        uhi = np.array([fc.thrust_max_g * g_, fc.tilt_max, fc.tilt_max, fc.yaw_rate_max]
                       + [np.inf] * N_SLACKS)
        self.ulo, self.uhi = ulo[: self.nu_phys], uhi[: self.nu_phys]
        # The measured state is fixed by the initial equality; free its bounds so a disturbed
        # start slightly outside the box stays feasible.
        x0lo, x0hi = np.full(nq, -np.inf), np.full(nq, np.inf)
        lbx, ubx = [np.concatenate([x0lo, ulo])], [np.concatenate([x0hi, uhi])]
        for k in range(1, N + 1):
            lo, hi = (soft_lo, soft_hi) if k <= SOFT_SPEED_NODES else (xlo, xhi)
            lbx.append(lo[:nq] if k < N else lo)
            ubx.append(hi[:nq] if k < N else hi)
            if k < N:
                lbx.append(ulo)
                ubx.append(uhi)
        self.lbx, self.ubx = np.concatenate(lbx), np.concatenate(ubx)
        self._finish(cfg, w, g, lbg, ubg, eq, cost, p)

    def hover_guess(self, x0: np.ndarray) -> np.ndarray:
        """Cold start: hold the measured state with hover trim."""
        states = np.zeros((self.N + 1, self.nx))
        states[:, : self.nx_phys] = x0
        states[:, 3:8] = 0.0
        states[0, : self.nx_phys] = x0
        inputs = np.zeros((self.N, self.nu))
        inputs[:, : self.nu_phys] = models.hover_input(self.quad)
        return self._pack(states, inputs)

    def solve(self, x0: np.ndarray, xref: np.ndarray, centre: np.ndarray,
              nb_pos: np.ndarray, nb_rad: np.ndarray, u_prev: np.ndarray | None = None,
              guess: np.ndarray | None = None, own_pos: np.ndarray | None = None,
              own_rad: np.ndarray | None = None,
              funnel_slip: np.ndarray | None = None) -> Solution:
        """One solve.

        x0: (9,) measured state; xref: (N+1, 9) reference; centre: (N, nf, 2) platform
        centre at the constraint points (fractions of every step); nb_pos: (nb, N, nf, 3)
        neighbour positions; nb_rad: (nb, N, nf) collision radii, m (0 = slot unused);
        own_pos: (N, nf, 3) the plan broadcast last at the same points and own_rad (N, nf)
        how far from it this plan may be, m (None: no promise to keep, e.g. the first plan;
        a radius of UNBOUND or more frees a point); funnel_slip (N, nf): how far the vehicle
        may be from the plan at each point, m (None: 0, the direct plant).
        """
        N, nf = self.N, len(self.fractions)
        if own_pos is None or own_rad is None:
            own_pos, own_rad = np.zeros((N, nf, 3)), np.full((N, nf), UNBOUND)
        nbs = max(self.nb, 1)
        if self.nb == 0:
            nb_pos = np.full((1, N, nf, 3), FAR)
            nb_rad = np.zeros((1, N, nf))
        if u_prev is None:
            u_prev = models.hover_input(self.quad)
        pv = np.concatenate([
            x0, xref.ravel(),
            centre.reshape(N * nf, 2).ravel(),
            nb_pos.reshape(nbs * N * nf, 3).ravel(),
            nb_rad.reshape(nbs * N * nf),
            # a cell is the outside of a kilometre-wide sphere: its points are the soft ones
            (nb_rad >= 0.5 * CELL_RADIUS_M).astype(float).reshape(nbs * N * nf), u_prev,
            own_pos.reshape(N * nf, 3).ravel(), np.minimum(own_rad, UNBOUND).reshape(N * nf),
            np.zeros(N * nf) if funnel_slip is None else np.asarray(funnel_slip,
                                                                    float).reshape(N * nf),
        ])
        if guess is None:
            guess = self._guess if self._guess is not None else self.hover_guess(x0)
            guess = guess.copy()
            guess[: self.nx_phys] = x0
        return self._solve(pv, guess)


class LeaderOCP(_StageNLP):
    """Problem 2 for the leader (boat): track its own reference; no inter-agent constraints."""

    READS = ("scenario", "leader", "solver")

    def __init__(self, cfg: Config):
        self.cfg = cfg
        sc, lc = cfg.scenario, cfg.leader
        self.N = N = sc.horizon
        self.nx, self.nu_phys = models.B_NX, models.B_NU
        self.nx_phys, self.nu, self.nx_last = self.nx, self.nu_phys, self.nx
        F = models.boat_casadi(models.BoatParams(), sc.dt)
        P_x0 = ca.SX.sym("x0", self.nx)
        P_ref = ca.SX.sym("xref", self.nx, N + 1)
        P_u = ca.SX.sym("u_prev", self.nu)  # the input applied over the last step
        p = ca.vertcat(P_x0, ca.vec(P_ref), P_u)
        Q = ca.diag(ca.DM(lc.q))
        bound = np.array([lc.tau_x_max, lc.tau_n_max])
        # each input's change per step in units of its bound ([choice]: the paper's cost has
        # none; without it the optimum of an underactuated hull's tracking at low speed
        # switches the thrust between its bounds from one step to the next)
        W = ca.diag(ca.DM(np.divide(lc.r_rate, bound**2, out=np.zeros(2), where=bound > 0)))
        X = [ca.SX.sym(f"X{k}", self.nx) for k in range(N + 1)]
        U = [ca.SX.sym(f"U{k}", self.nu) for k in range(N)]
        w, g, lbg, ubg, eq = [], [], [], [], []
        cost = 0
        for k in range(N):
            du = U[k] - (P_u if k == 0 else U[k - 1])
            cost += ca.dot(du, W @ du)
            w += [X[k], U[k]]
            if k == 0:
                g.append(X[0] - P_x0)
                lbg.append(np.zeros(self.nx))
                ubg.append(np.zeros(self.nx))
                eq += [True] * self.nx
            g.append(X[k + 1] - F(X[k], U[k]))
            lbg.append(np.zeros(self.nx))
            ubg.append(np.zeros(self.nx))
            eq += [True] * self.nx
            e = X[k] - P_ref[:, k]
            e[2] = ca.atan2(ca.sin(e[2]), ca.cos(e[2]))
            cost += ca.dot(e, Q @ e)
        w.append(X[N])
        e = X[N] - P_ref[:, N]
        e[2] = ca.atan2(ca.sin(e[2]), ca.cos(e[2]))
        cost += ca.dot(e, Q @ e)
        xlo = np.array([-np.inf, -np.inf, -np.inf, -3.0, -1.0, -0.35])
        xhi = -xlo
        xhi[:3] = np.inf
        ulo = np.array([-lc.tau_x_max, -lc.tau_n_max])
        lbx = [np.concatenate([xlo, ulo])] * N + [xlo]
        ubx = [np.concatenate([xhi, -ulo])] * N + [xhi]
        lbx[0] = lbx[0].copy()
        ubx[0] = ubx[0].copy()
        lbx[0][: self.nx] = -np.inf
        ubx[0][: self.nx] = np.inf
        self.lbx = np.concatenate(lbx)
        self.ubx = np.concatenate(ubx)
        self.ulo, self.uhi = ulo, -ulo
        self._finish(cfg, w, g, lbg, ubg, eq, cost, p)

    def solve(self, x0: np.ndarray, xref: np.ndarray,
              u_prev: np.ndarray | None = None) -> Solution:
        """x0: (6,) boat state; xref: (N+1, 6) reference; u_prev: (2,) the input applied
        over the last step (None: the input that holds x0's surge and yaw rate)."""
        if u_prev is None:
            u_prev = np.clip(models.boat_trim_input(np.asarray(x0, float), models.BoatParams()),
                             self.ulo, self.uhi)
        pv = np.concatenate([x0, xref.ravel(), u_prev])
        if self._guess is None:
            states = np.repeat(x0[None, :], self.N + 1, 0)
            guess = self._pack(states, np.zeros((self.N, self.nu)))
        else:
            guess = self._guess.copy()
        guess[: self.nx] = x0
        return self._solve(pv, guess)


def leader_reference(cfg: Config, t: float) -> np.ndarray:
    """The boat's reference over the horizon from time t: (N+1, 6) [x, y, psi, u, v, r].

    A straight line at `leader.speed` along `leader.heading` from the origin, or a gentle arc
    when `leader.turn_rate` != 0 ([choice]; the paper leaves the leader's reference open).
    """
    lc, sc = cfg.leader, cfg.scenario
    ts = t + sc.dt * np.arange(sc.horizon + 1)
    ref = np.zeros((sc.horizon + 1, models.B_NX))
    if lc.turn_rate == 0.0:
        ref[:, 0] = lc.speed * ts * np.cos(lc.heading)
        ref[:, 1] = lc.speed * ts * np.sin(lc.heading)
        ref[:, 2] = lc.heading
    else:
        rad = lc.speed / lc.turn_rate
        psi = lc.heading + lc.turn_rate * ts
        ref[:, 0] = rad * (np.sin(psi) - np.sin(lc.heading))
        ref[:, 1] = -rad * (np.cos(psi) - np.cos(lc.heading))
        ref[:, 2] = psi
        ref[:, 5] = lc.turn_rate
    ref[:, 3] = lc.speed
    return ref
