"""One-process run of a scenario: world, communication model and every agent in one loop.

Algorithm 1 as the paper states it: at every step all followers solve in parallel on the
data that reached them (plans broadcast at the previous step, delivered per directed link);
the first iteration is solved sequentially, each follower seeing the plans of those before it.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from agents import models
from agents.collection import ReceivedPlan
from agents.config import Config, ConfigError
from agents.follower import LEADER, MODE_LANDED, FollowerAgent, StepOutput
from agents.leader import LeaderAgent
from agents.links import CommModel, arrival_step
from agents.policy import FollowerPolicy
from agents.rendezvous import follower_names, landing_spots, sequential_order, theorem2
from sim.world.plant import World
from sim.world.sensors import Measurements

log = logging.getLogger(__name__)


@dataclass
class RunResult:
    record: dict[str, np.ndarray]
    comm: CommModel
    config: Config


def _streams(seed: int) -> tuple[np.random.Generator, np.random.Generator]:
    """Independent generators for the world and the network, both from the run's seed."""
    world, comm = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(world), np.random.default_rng(comm)


def _feed(policies: dict[str, FollowerPolicy], meas: Measurements) -> None:
    """Every observer's samples, fused as the agent daemons fuse a measurement message."""
    for obs, groups in meas.by_observer(LEADER).items():
        policies[obs].fuse(groups)


def run_inproc(cfg: Config, progress: Callable[[int, int], None] | None = None,
               make_follower: Callable[..., FollowerAgent] = FollowerAgent,
               make_leader: Callable[[Config], LeaderAgent] = LeaderAgent) -> RunResult:
    """Run the scenario to the end (all landed or max_steps); returns the full record.

    `make_follower(cfg, name, spot, neighbours)` builds each follower and `make_leader(cfg)`
    the leader (the benchmarks wrap their OCPs to record every solve).
    """
    if cfg.plant.kind != "direct":
        raise ConfigError(f"plant.kind={cfg.plant.kind} needs the multi-process run (`rdv run` "
                          "without --inproc): the autopilots are driven over MAVLink by the "
                          "bridge process")
    sc = cfg.scenario
    N, M, S = sc.horizon, sc.followers, sc.max_steps
    names = follower_names(M)
    spots = landing_spots(cfg)
    rng_world, rng_comm = _streams(sc.seed)
    world = World(cfg, rng_world)
    comm = CommModel(cfg.comm, rng_comm, sc.dt)
    leader = make_leader(cfg)
    followers = {n: make_follower(cfg, n, spots[i], [m for m in names if m != n])
                 for i, n in enumerate(names)}
    policies = {n: FollowerPolicy(a, cfg, attitude_from_plan=False)
                for n, a in followers.items()}
    _feed(policies, world.warmup_measurements(names))
    _feed(policies, world.measure(names))

    sub = cfg.plant.substeps
    rec = {
        "x": np.full((S + 1, M, models.Q_NX), np.nan),
        "xl": np.full((S + 1, models.B_NX), np.nan),
        "fine_p": np.full((S * sub + 1, M, 3), np.nan),
        "fine_pl": np.full((S * sub + 1, 3), np.nan),
        "plans": np.full((S, M, N + 1, models.Q_NX), np.nan),
        "leader_plans": np.full((S, N + 1, models.B_NX), np.nan),
        "u": np.full((S, M, models.Q_NU), np.nan), "ul": np.full((S, models.B_NU), np.nan),
        "landed": np.zeros((S + 1, M), bool), "solve_ms": np.full((S, M), np.nan),
        "solve_cpu_ms": np.full((S, M), np.nan),
        "iterations": np.zeros((S, M), int), "max_slack": np.zeros((S, M)),
        "lam_P": np.full((S, M), np.nan), "lam_P0": np.full((S, M), np.nan),
        "landing_error_est": np.full((S, M), np.nan),
        "leader_solve_ms": np.full(S, np.nan),
        "modes": np.full((S, M), "", dtype="<U20"),
        "sources": np.full((S, M, M + 1), "", dtype="<U6"),  # column 0: leader, then f1..fM
    }
    rec["x"][0], rec["xl"][0] = world.x, world.xl
    rec["fine_p"][0], rec["fine_pl"][0] = world.x[:, :3], world.platform_centre()
    inflight: dict[int, list[tuple[str, ReceivedPlan]]] = {}  # arrival step -> deliveries

    def send(plan: ReceivedPlan, handshake: bool) -> None:
        """One broadcast through the network model, copy by copy and link by link.

        The sequential first iteration is a handshake before the fleet moves: each follower
        waits for the plans of those before it, so delay and random loss do not apply (a lost
        copy is sent again); only links that are down (blackouts) stay silent.
        """
        for dst in names:
            if dst == plan.sender:
                continue
            if handshake:
                if comm.handshake(plan.sender, dst, plan.step):
                    inflight.setdefault(plan.step, []).append((dst, plan))
                continue
            for delay in comm.delays(plan.sender, dst, plan.step):
                at = arrival_step(plan.step, delay, sc.dt, same_step=False)
                inflight.setdefault(at, []).append((dst, plan))

    def deliver_due(t: int) -> None:
        for at in sorted(k for k in inflight if k <= t):
            for dst, plan in inflight.pop(at):
                followers[dst].receive(plan)  # older or duplicate plans are counted, not used

    steps = 0
    for t in range(S):
        comm.at_step(t)
        deliver_due(t)
        lout = leader.step(t, world.xl.copy())
        send(ReceivedPlan(LEADER, t, "leader", lout.plan), handshake=False)
        rec["leader_plans"][t], rec["ul"][t], rec["leader_solve_ms"][t] = (
            lout.plan, lout.u, lout.solve_ms)
        outs: dict[str, StepOutput] = {}
        sequential = t == 0 and cfg.comm.sequential_first
        for name in (sequential_order(names) if sequential else names):
            i = names.index(name)
            policy = policies[name]
            out = policy.step(t, policy.state(world.x[i].copy())).out
            outs[name] = out
            send(ReceivedPlan(name, t, "follower", out.plan), handshake=sequential)
            if sequential:  # the later ones solve on this plan at once
                deliver_due(t)
        for i, name in enumerate(names):
            out = outs[name]
            rec["modes"][t, i] = out.mode
            rec["plans"][t, i] = out.plan if out.mode != MODE_LANDED else np.nan
            rec["solve_ms"][t, i] = out.solve_ms
            rec["solve_cpu_ms"][t, i] = out.solve_cpu_ms
            rec["iterations"][t, i] = out.iterations
            rec["max_slack"][t, i] = out.max_slack
            rec["lam_P"][t, i], rec["lam_P0"][t, i] = out.lam_leader, out.lam_leader0
            rec["landing_error_est"][t, i] = out.landing_error
            for j, src in enumerate([LEADER, *names]):
                rec["sources"][t, i, j] = out.sources.get(src, "")
            if out.mode == MODE_LANDED:
                world.land(i)
            else:
                rec["u"][t, i] = out.u
        rec["landed"][t] = [outs[n].mode == MODE_LANDED for n in names]
        steps = t + 1
        u_f = {i: rec["u"][t, i] for i in range(M) if not rec["landed"][t, i]}
        fine_p, fine_pl, meas = world.advance(lout.u, u_f, names)
        rec["fine_p"][t * sub + 1:(t + 1) * sub + 1] = fine_p
        rec["fine_pl"][t * sub + 1:(t + 1) * sub + 1] = fine_pl
        rec["x"][t + 1], rec["xl"][t + 1] = world.x, world.xl
        rec["landed"][t + 1] = rec["landed"][t]
        _feed(policies, meas)
        if progress is not None:
            progress(t + 1, S)
        if rec["landed"][t].all() and cfg.runtime.stop_when_landed:
            break
    record = _trim(rec, steps, sub)
    pc, sf = cfg.platform, cfg.safety
    _, bound, _ = theorem2(cfg, 0.0)
    record.update({
        "dt": np.array(sc.dt), "substeps": np.array(sub), "horizon": np.array(N),
        "R": np.array(sf.R), "c_z": np.array(sf.c_z), "r_platform": np.array(pc.radius),
        "r_safe": np.array(pc.r_safe), "h_s": np.array(pc.h_s), "beta": np.array(pc.beta),
        "theorem2_bound": np.array(bound), "eps": np.array(cfg.follower.eps),
        "names": np.array(names), "spots": spots,
        "t": sc.dt * np.arange(steps + 1), "fine_t": sc.dt / sub * np.arange(steps * sub + 1),
    })
    return RunResult(record, comm, cfg)


def _trim(rec: dict[str, np.ndarray], steps: int, sub: int) -> dict[str, np.ndarray]:
    """Cut the preallocated arrays to the steps actually run."""
    out = {}
    for k, v in rec.items():
        if k in ("x", "xl", "landed"):
            out[k] = v[: steps + 1]
        elif k.startswith("fine_"):
            out[k] = v[: steps * sub + 1]
        else:
            out[k] = v[:steps]
    return out
