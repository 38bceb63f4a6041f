"""One-process run of a scenario: world, communication model and every agent in one loop.

Algorithm 1 as the paper states it: at every step all followers solve in parallel on the
data that reached them (plans broadcast at the previous step, delivered per directed link);
the first iteration is solved sequentially, each follower seeing the plans of those before it.
Each follower steps through its policy (agents/policy.py), as in the agent daemon.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np

from agents.bus import BusConfig
from agents.collection import ReceivedPlan
from agents.config import Config, ConfigError
from agents.fallback import brake_input, flyout_input
from agents.follower import LEADER, MODE_LANDED, FollowerAgent, StepOutput
from agents.layout import QPOS
from agents.leader import LeaderAgent
from agents.links import CommModel, arrival_step
from agents.models import Q_NX as QNX
from agents.policy import FollowerPolicy
from agents.rendezvous import follower_names, landing_spots, sequential_order
from sim.analysis.records import RunResult, empty_record, finish_record
from sim.runtime.seeds import comm_stream, world_stream
from sim.world.plant import World
from sim.world.sensors import Measurements

log = logging.getLogger(__name__)

MODE_DEAD = "dead"  # no decision: the controller is stopped (as in a merged process record)

__all__ = ["InprocRun", "run_inproc"]


class InprocRun:
    """The world, the network model and every agent of a run, in this process.

    `make_follower(cfg, name, spot, neighbours)` builds each follower and `make_leader(cfg)`
    the leader (the benchmarks wrap their OCPs to record every solve).
    """

    def __init__(self, cfg: Config, make_follower: Callable[..., FollowerAgent] = FollowerAgent,
                 make_leader: Callable[[Config], LeaderAgent] = LeaderAgent) -> None:
        if cfg.plant.kind != "direct":
            raise ConfigError(f"plant.kind={cfg.plant.kind} needs the multi-process run (`rdv "
                              "run` without --inproc): the autopilots are driven over MAVLink "
                              "by the bridge process")
        sc = self.sc = cfg.scenario
        self.cfg = cfg
        self.names = follower_names(sc.followers)
        spots = landing_spots(cfg)
        self.world = World(cfg, world_stream(sc.seed))
        self.comm = CommModel(cfg.comm, comm_stream(sc.seed), sc.dt)
        self.leader = make_leader(cfg)
        self.followers = {n: make_follower(cfg, n, spots[i], [m for m in self.names if m != n])
                          for i, n in enumerate(self.names)}
        self.policies = {n: FollowerPolicy(a, cfg, attitude_from_plan=False)
                         for n, a in self.followers.items()}
        self.inflight: dict[int, list[tuple[str, ReceivedPlan]]] = {}  # arrival -> deliveries
        self.rec = empty_record(cfg, sc.max_steps)
        self.sub = cfg.plant.substeps
        # frozen controllers (runtime.frozen): name -> (from_step, until_step); the others
        # find one gone when its liveliness lease runs out, as the daemons do
        self.frozen = {f["agent"]: (f["from_step"], f["until_step"]) for f in cfg.runtime.frozen}
        self.lease_steps = math.ceil(BusConfig.lease_ms / 1e3 / sc.dt - 1e-9)
        self.last_out: dict[str, tuple[int, StepOutput]] = {}  # the plan each flies

    def _feed(self, meas: Measurements) -> None:
        """Every observer's samples, fused as the agent daemons fuse a measurement message."""
        for obs, groups in meas.by_observer(LEADER).items():
            self.policies[obs].fuse(groups)

    def _send(self, plan: ReceivedPlan, handshake: bool) -> None:
        """One broadcast through the network model, copy by copy and link by link.

        The sequential first iteration is a handshake before the fleet moves: each follower
        waits for the plans of those before it, so delay and random loss do not apply (a lost
        copy is sent again); only links that are down (blackouts) stay silent.
        """
        comm = self.comm
        for dst in self.names:
            if dst == plan.sender:
                continue
            if handshake:
                if comm.handshake(plan.sender, dst, plan.step):
                    self.inflight.setdefault(plan.step, []).append((dst, plan))
                continue
            for delay in comm.delays(plan.sender, dst, plan.step):
                at = arrival_step(plan.step, delay, self.sc.dt, same_step=False)
                self.inflight.setdefault(at, []).append((dst, plan))

    def _deliver_due(self, t: int) -> None:
        for at in sorted(k for k in self.inflight if k <= t):
            for dst, plan in self.inflight.pop(at):
                self.followers[dst].receive(plan)  # older or duplicates: counted, not used

    def run(self, progress: Callable[[int, int], None] | None = None) -> RunResult:
        """Run the scenario to the end (all landed or max_steps); returns the full record."""
        world, rec, names = self.world, self.rec, self.names
        self._feed(world.warmup_measurements(names))
        self._feed(world.measure(names))
        rec["x"][0], rec["xl"][0] = world.x, world.xl
        rec["fine_p"][0], rec["fine_pl"][0] = world.x[:, QPOS], world.platform_centre()
        S, steps = self.sc.max_steps, 0
        ending: dict[str, str] = {}
        try:
            for t in range(S):
                landed = self._step(t)
                steps = t + 1
                if progress is not None:
                    progress(t + 1, S)
                if landed.all() and self.cfg.runtime.stop_when_landed:
                    break
        except KeyboardInterrupt:  # Ctrl-C: the steps flown are the run's record
            ending = {"outcome": "interrupted", "reason": f"stopped by Ctrl-C after {steps} steps"}
            log.warning("run interrupted: its %d steps are recorded", steps)
        return RunResult(finish_record(rec, self.cfg, steps), self.cfg, self.comm.totals(),
                         self.comm.link_report(), ending=ending)

    def _step(self, t: int) -> np.ndarray:
        """Step t of every agent and of the world; who has landed."""
        world, rec, names = self.world, self.rec, self.names
        self.comm.at_step(t)
        self._deliver_due(t)
        lout = self.leader.step(t, world.xl.copy())
        self._send(ReceivedPlan(LEADER, t, "leader", lout.plan), handshake=False)
        rec["leader_plans"][t], rec["ul"][t], rec["leader_solve_ms"][t] = (
            lout.plan, lout.u, lout.solve_ms)
        outs: dict[str, StepOutput] = {}
        sequential = t == 0 and self.cfg.comm.sequential_first
        self._liveliness(t)
        for name in (sequential_order(names) if sequential else names):
            if self._is_frozen(name, t):
                outs[name] = self._stand_in(name, t)
                continue
            policy = self.policies[name]
            out = policy.step(t, policy.state(world.x[names.index(name)].copy())).out
            outs[name] = out
            self.last_out[name] = (t, out)
            self._send(ReceivedPlan(name, t, "follower", out.plan), handshake=sequential)
            if sequential:  # the later ones solve on this plan at once
                self._deliver_due(t)
        for i, name in enumerate(names):
            self._record(t, i, outs[name])
        rec["landed"][t] = [outs[n].mode == MODE_LANDED for n in names]
        u_f = {i: rec["u"][t, i] for i in range(len(names)) if not rec["landed"][t, i]}
        fine_p, fine_pl, meas = world.advance(lout.u, u_f, names)
        sub = self.sub
        rec["fine_p"][t * sub + 1:(t + 1) * sub + 1] = fine_p
        rec["fine_pl"][t * sub + 1:(t + 1) * sub + 1] = fine_pl
        rec["x"][t + 1], rec["xl"][t + 1] = world.x, world.xl
        rec["landed"][t + 1] = rec["landed"][t]
        self._feed(meas)
        return rec["landed"][t]

    def _is_frozen(self, name: str, t: int) -> bool:
        span = self.frozen.get(name)
        return span is not None and span[0] <= t < span[1]

    def _liveliness(self, t: int) -> None:
        """A frozen follower's token lost once its lease runs out, back when it wakes."""
        for name, (since, until) in self.frozen.items():
            gone = since + self.lease_steps
            if t == gone < until or (t == until and until > gone):
                for other, agent in self.followers.items():
                    if other != name:
                        agent.set_gone(name, t == gone, t)

    def _stand_in(self, name: str, t: int) -> StepOutput:
        """What a frozen follower's vehicle flies: its last plan, flown out to its end, then
        the brake (agents/fallback.py `flyout_input`, as the sim's stand-in for a late or
        gone controller through processes)."""
        last = self.last_out.get(name)
        if last is not None and last[1].mode == MODE_LANDED:
            return last[1]  # on the deck, which carries it
        x = self.world.x[self.names.index(name)]
        if last is None or last[1].inputs is None:
            u = brake_input(x, self.world.qp, self.cfg.follower)
        else:
            u = flyout_input(x, last[1].plan, last[1].inputs, t - last[0], self.world.qp,
                             self.cfg.follower)
        return StepOutput(MODE_DEAD, u, np.full((self.sc.horizon + 1, QNX), np.nan))

    def _record(self, t: int, i: int, out: StepOutput) -> None:
        rec = self.rec
        rec["modes"][t, i] = out.mode
        rec["plans"][t, i] = out.plan if out.mode != MODE_LANDED else np.nan
        rec["solve_ms"][t, i] = out.solve_ms
        rec["solve_cpu_ms"][t, i] = out.solve_cpu_ms
        rec["iterations"][t, i] = out.iterations
        rec["max_slack"][t, i] = out.max_slack
        rec["compat_slack"][t, i] = out.compat_slack
        if out.pred_pos is not None:
            rec["pred_pos"][t, i], rec["pred_lam"][t, i] = out.pred_pos, out.pred_lam
        rec["lam_P"][t, i], rec["lam_P0"][t, i] = out.lam_leader, out.lam_leader0
        rec["landing_error_est"][t, i] = out.landing_error
        for j, src in enumerate([LEADER, *self.names]):
            rec["sources"][t, i, j] = out.sources.get(src, "")
        if out.mode == MODE_LANDED:
            self.world.land(i)
        else:
            rec["u"][t, i] = out.u


def run_inproc(cfg: Config, progress: Callable[[int, int], None] | None = None,
               make_follower: Callable[..., FollowerAgent] = FollowerAgent,
               make_leader: Callable[[Config], LeaderAgent] = LeaderAgent) -> RunResult:
    """Run the scenario in this process to the end (all landed or max_steps); returns the
    full record. `make_follower(cfg, name, spot, neighbours)` builds each follower and
    `make_leader(cfg)` the leader (the benchmarks wrap their OCPs to record every solve)."""
    return InprocRun(cfg, make_follower, make_leader).run(progress)
