"""One agent as its own process (`rdv agent <name>`): the leader or a follower, stepping on
the sim's clock, talking only through the bus.

A short loop over tested parts: the inbox hands over what the bus delivered, the step gate
(agents/runtime/gate.py) says when step t's data are all here, the agent steps (a follower
through its policy, agents/policy.py, as in the one-process runner), the record keeps the
decision and the publisher puts the trajectory, the input, the status and the setpoint.
"""

from __future__ import annotations

import logging
import queue
import time
from pathlib import Path
from typing import Any

import numpy as np

from agents import wire
from agents.bus import Bus
from agents.config import Config
from agents.follower import LEADER, FollowerAgent
from agents.leader import LeaderAgent
from agents.policy import Decision, FollowerPolicy
from agents.rendezvous import follower_names, landing_spots
from agents.runtime.gate import StepGate, report_after
from agents.runtime.inbox import STARTUP_S, AgentTimeoutError, Inbox, run_window
from agents.runtime.liveness import Liveness
from agents.runtime.publisher import Publisher, figure
from agents.runtime.recorder import AgentRecord
from agents.runtime.recovery import Asker, ask_after

log = logging.getLogger(__name__)

__all__ = ["REJOIN_MAX_STEPS", "REJOIN_MIN_STEPS", "AgentDaemon", "run_agent"]

# a restarted follower (its first tick is past 0) waits this many steps at least, for its
# filters to see its neighbours move, and at most this many for their fresh plans
REJOIN_MIN_STEPS = 2
REJOIN_MAX_STEPS = 5


class AgentDaemon:
    """The agent ``name`` of a run: its subscriptions, its parts, and its loop."""

    def __init__(self, cfg: Config, name: str, bus: Bus, run: str, out_dir: Path,
                 timeout_s: float = 60.0) -> None:
        sc, rt = cfg.scenario, cfg.runtime
        names = follower_names(sc.followers)
        self.is_leader = name == LEADER
        if not self.is_leader and name not in names:
            raise ValueError(f"unknown agent {name!r}; expected {LEADER} or one of {names}")
        self.cfg, self.name, self.bus, self.run_id, self.timeout_s = cfg, name, bus, run, timeout_s
        self.dt = sc.dt
        autopilot = not self.is_leader and cfg.plant.kind == "autopilot"
        # autopilot plant: a follower's own state is its vehicle's telemetry (through the
        # bridge), the sample of the step boundary (vehicle time t·dt); the sim's truth only
        # if the bridge is gone
        self.use_telemetry = autopilot and cfg.autopilot.state_from == "telemetry"
        self.inbox = Inbox(sc.dt, cfg.predictor.warmup,
                           {wire.WORLD: len(names) + 1, wire.SHAPER: len(names)},
                           targets={a for a in [LEADER, *names] if a != name},
                           window=run_window(cfg))
        self.live = Liveness(name, self.inbox.ledger)
        self.gate = StepGate(cfg, name, self.live, self.use_telemetry)
        self.record = AgentRecord(name, out_dir, log_steps=not self.is_leader)
        self.pub = Publisher(bus, name)
        self.asker = Asker(bus, run, self.inbox.recover)
        self.subs: list[Any] = []
        self.token: Any = None
        self.rejoined = False
        self.resent = 0  # messages sent again while a step stalled
        self.agent: LeaderAgent | FollowerAgent
        self.policy: FollowerPolicy | None = None
        self._autopilot = autopilot
        self._shaper = rt.shaper

    # ------------------------------------------------------------------ set-up

    def _subscribe(self) -> None:
        bus, run, name, inbox = self.bus, self.run_id, self.name, self.inbox
        subs = self.subs
        subs += [bus.subscribe(wire.key_manifest(run, wire.WORLD), inbox),
                 bus.subscribe(wire.key_truth(run, name), inbox),
                 bus.subscribe(wire.key_ack(run, wire.WORLD), inbox)]
        if self._shaper:  # the leader only to learn of a restarted shaper, which needs its plan
            subs.append(bus.subscribe(wire.key_manifest(run, wire.SHAPER), inbox))
        if not self.is_leader:
            subs.append(bus.subscribe(wire.key_meas(run, name), inbox))
            # the shaper's copies, or the published plans themselves (no shaper in between)
            subs.append(bus.subscribe(wire.links_to(run, name) if self._shaper
                                      else wire.any_traj(run), inbox))
        subs.append(self.pub.kept.serve(bus, run, name))  # my last steps, to whoever asks
        # every agent: who is gone (its token lost after it was seen), and who came back
        subs.append(bus.watch_liveliness(wire.any_alive(run), self.live.on_alive))
        if self.use_telemetry:
            subs.append(bus.subscribe(wire.key_telemetry(run, name), inbox))

            def on_bridge(_key: str, up: bool) -> None:
                if self.live.on_bridge(up):
                    inbox.wake()  # the loop may be waiting for telemetry

            subs.append(bus.watch_liveliness(wire.key_alive(run, wire.BRIDGE), on_bridge))
        bus.prepare([wire.key_traj(run, name), wire.key_input(run, name),
                     wire.key_status(run, name)]
                    + ([] if self.is_leader else [wire.key_setpoint(run, name)]))

    def _start(self) -> None:
        """Subscribe, build the agent (what arrives meanwhile waits in the inbox), and
        declare the liveliness token."""
        self._subscribe()
        cfg, name = self.cfg, self.name
        if self.is_leader:
            self.agent = LeaderAgent(cfg)
        else:
            names = self.gate.names
            self.agent = FollowerAgent(cfg, name, landing_spots(cfg)[names.index(name)],
                                       [m for m in names if m != name])
            # external: the vehicles' attitude is their autopilots' too, and the deck virtual
            external = cfg.plant.kind == "external"
            self.policy = FollowerPolicy(self.agent, cfg,
                                         attitude_from_plan=self._autopilot or external,
                                         ride_deck=external)
            if cfg.solver.codegen:
                # compiled on first use: that takes a minute for a large fleet's full
                # problem, which must happen before the run starts, not inside a step's
                # deadline
                self.agent.prepare_full()
        # alive once it can plan: the sim starts the clock when every agent is
        self.token = self.bus.declare_token(wire.key_alive(self.run_id, self.name))

    # ------------------------------------------------------------------ the loop

    def run(self) -> int:
        """Serve until the sim says stop; write the record to out_dir/agent_<name>.npz on
        every exit path (a signal, a step that never completes), so the steps it flew are
        the run's."""
        try:
            self._start()
            self._loop()
        finally:
            for s in self.subs:
                s.undeclare()
            if self.token is not None:
                self.token.undeclare()
            self._finish()
        return 0

    def _loop(self) -> None:
        last_msg = waiting_since = time.monotonic()  # when the inbox last handed over anything
        resent_at = asked_at = stepped = last_msg
        gate = self.gate
        while True:
            try:
                batch = self.inbox.batch(gate.wait_s(self.timeout_s, STARTUP_S))
                last_msg = time.monotonic()
            except queue.Empty as exc:
                if not gate.keeps_waiting(time.monotonic(), last_msg, self.timeout_s):
                    what = (f"the world's tick after step {gate.last_step}" if gate.tick is None
                            else f"step {gate.tick}: {gate.lacking()}")
                    raise AgentTimeoutError(f"{self.name}: nothing heard for "
                                            f"{time.monotonic() - last_msg:.1f} s, waiting for "
                                            f"{what}") from exc
                batch = []
                now = time.monotonic()
                if gate.idle() and now - max(last_msg, resent_at) >= report_after(self.timeout_s):
                    resent_at = now  # my step's input or plan may have been lost: both again
                    self._again()
            if self._take(batch):
                return  # the world ended the run
            now = time.monotonic()
            gate.settle(now, last_msg)
            if not gate.ready_now(now):
                late_since = gate.tick_seen if gate.tick is not None else stepped
                if self._may_ask() and now - max(late_since, asked_at) >= ask_after(
                        self.timeout_s):
                    asked_at = now  # what the step (or the next tick) lacks: asked for
                    self._ask()
                if gate.tick is not None and now - waiting_since > report_after(self.timeout_s):
                    waiting_since = now  # what a stalled step is waiting for
                    log.warning("%s: step %d still waiting: %s", self.name, gate.tick,
                                gate.lacking())
                    if not gate.realtime:  # what it waits for may wait for my last plan
                        self._again()
                continue
            waiting_since = time.monotonic()
            self._step(*gate.take())
            stepped = time.monotonic()

    def _may_ask(self) -> bool:
        """Lockstep, once the run has begun: a late message of a step is asked for."""
        gate = self.gate
        return not gate.realtime and (gate.tick is not None or gate.last_step >= 0)

    def _ask(self) -> None:
        for process, since, keys in self.gate.asks(self.run_id):
            self.asker.ask(process, since, keys)

    def _again(self) -> None:
        run, name = self.run_id, self.name
        n = self.pub.again(wire.key_input(run, name)) + self.pub.again(wire.key_traj(run, name))
        self.resent += n
        log.warning("%s: after step %d, my last inputs and plans sent again (%d)", name,
                    self.gate.last_step, n)

    def _take(self, batch: list[tuple[str, Any]]) -> bool:
        """Hand a batch to the gate; True when the world's StepAck ended the run."""
        gate, live, stop = self.gate, self.live, False
        for _key, msg in batch:
            if isinstance(msg, wire.Manifest):
                gate.on_first_manifest(msg)
            if isinstance(msg, wire.Truth):
                gate.truth[msg.header.step] = msg.state
            elif isinstance(msg, wire.Measurement):
                gate.meas.append(msg)
                gate.n_meas += 1
            elif isinstance(msg, wire.Telemetry):
                gate.on_telemetry(msg)
            elif isinstance(msg, wire.Trajectory):
                if msg.header.sender != self.name:
                    gate.on_plan(msg)
            elif isinstance(msg, wire.Manifest) and msg.header.sender == wire.WORLD:
                gate.on_tick(msg, time.monotonic())
                if live.take_sim_restart():
                    again = self.pub.again(wire.key_input(self.run_id, self.name))
                    log.warning("%s: the sim was restarted (resuming at step %d); my last %d "
                                "inputs sent again", self.name, gate.tick, again)
            elif isinstance(msg, wire.Manifest):
                restarted = live.shaper_restarted
                gate.on_deliveries(msg, restarted)
                if restarted:
                    live.shaper_restarted = False
                    # it lost the plans of the step under way: mine, once more
                    again = self.pub.again(wire.key_traj(self.run_id, self.name))
                    log.warning("%s: the shaper was restarted; counting its copies anew, my "
                                "last %d plans sent again", self.name, again)
            elif isinstance(msg, wire.StepAck):
                stop = True
        return stop

    # ------------------------------------------------------------------ a step

    def _step(self, t: int, x: np.ndarray, x_tel: np.ndarray | None) -> None:
        self.inbox.ledger.advance(t)
        if self.use_telemetry:
            self.record.state_src.append("truth" if x_tel is None else "telemetry")
            if x_tel is not None:
                x = np.asarray(x_tel, float)
        if self.is_leader:
            self._step_leader(t, x)
            return
        policy = self.policy
        x = policy.state(x)
        busy0 = time.perf_counter()
        # only what was measured up to this step's time: a late step on a wall clock may
        # find the next steps' samples in already, and they are fused with those steps
        policy.fuse((g for m in self.gate.take_measurements() for g in m.groups()),
                    until=t * self.dt)
        self.live.mark_gone(self.agent, t, self.gate.heard)
        for p in self.gate.usable_plans(t):
            self.agent.receive(wire.trajectory_to_plan(p))
        if not self._rejoined(t):
            return
        d = policy.step(t, x)
        self._record(t, d, busy0)
        self._publish(t, d)

    def _step_leader(self, t: int, x: np.ndarray) -> None:
        busy0 = time.perf_counter()
        out = self.agent.step(t, x)
        self.record.add(step=t, plan=out.plan, u=out.u, solve_ms=out.solve_ms)
        pub, run, name = self.pub.at(t, t * self.dt), self.run_id, self.name
        pub.put(wire.key_traj(run, name), lambda h: wire.Trajectory(h, "leader", out.plan))
        u_plan = out.inputs if out.inputs is not None else out.u[None, :]
        pub.put(wire.key_input(run, name), lambda h: wire.Input(h, "leader", out.u, 0, u_plan))
        pub.put(wire.key_status(run, name), lambda h: wire.Status(
            h, out.mode, figure(out.solve_ms), max(out.iterations, -1), -1.0))
        self.record.add(busy_ms=(time.perf_counter() - busy0) * 1e3)

    def _rejoined(self, t: int) -> bool:
        """Whether a restarted follower plans at t: its vehicle is in its failsafe meanwhile;
        it plans once its filters have seen the neighbours move and their fresh plans are
        here (a follower that was not restarted always plans)."""
        t0 = self.gate.rejoin_t0
        if t0 is None or self.rejoined:
            return True
        waited = t - t0
        live, agent = self.live, self.agent
        stale = [n for n in agent.neighbours if n in live.alive and n not in agent.gone
                 and (agent.collection.latest(n) is None
                      or agent.collection.latest(n).step < t - 1)]
        if waited < REJOIN_MIN_STEPS or (stale and waited < REJOIN_MAX_STEPS):
            return False
        self.rejoined = True
        log.warning("%s: rejoined at step %d after %d steps (no fresh plan from: %s)",
                    self.name, t, waited, ", ".join(stale) or "none")
        return True

    def _claim(self, arr: np.ndarray | None, *tail: int) -> np.ndarray:
        """A step's predictions of the others (NaN where it made none: landed)."""
        if arr is not None:
            return arr
        K, M = self.cfg.safety.predicted_steps, self.cfg.scenario.followers
        return np.full((M, K + 1, *tail), np.nan)

    def _record(self, t: int, d: Decision, busy0: float) -> None:
        out = d.out
        self.record.add(step=t, plan=out.plan, u=d.u, mode=out.mode, solve_ms=out.solve_ms,
                        solve_cpu_ms=out.solve_cpu_ms, iterations=out.iterations,
                        max_slack=out.max_slack, compat_slack=out.compat_slack,
                        pred_pos=self._claim(out.pred_pos, 3), pred_lam=self._claim(out.pred_lam),
                        lam_P=out.lam_leader, lam_P0=out.lam_leader0,
                        landing_error_est=out.landing_error,
                        sources=[out.sources.get(s, "") for s in [LEADER, *self.gate.names]],
                        busy_ms=(time.perf_counter() - busy0) * 1e3)
        # the step is logged before anything of it goes out: killed once the sim has its
        # input, this life's record still holds the decision
        self.record.commit()

    def _publish(self, t: int, d: Decision) -> None:
        pub, run, name, out = self.pub.at(t, t * self.dt), self.run_id, self.name, d.out
        pub.put(wire.key_traj(run, name), lambda h: wire.Trajectory(h, "follower", out.plan))
        pub.put(wire.key_input(run, name), lambda h: wire.Input(h, "follower", d.u,
                                                                int(d.landed), d.u_plan))
        pub.put(wire.key_status(run, name), lambda h: wire.Status(
            h, out.mode, figure(out.solve_ms), max(out.iterations, -1),
            figure(out.landing_error)))
        if d.sends_setpoint:  # the bridge's reference: x̂*(1|t), due at t+1
            sp = self.policy.setpoint(d)
            self.pub.at(t, (t + 1) * self.dt).put(wire.key_setpoint(run, name),
                                                   lambda h: wire.Setpoint(h, *sp))

    # ------------------------------------------------------------------ the end

    def _finish(self) -> None:
        policy = self.policy
        self.record.write(self.inbox.rejects, self.gate.skipped,
                          policy.withheld if policy else 0, self.live.gone_seen,
                          self.inbox.refused(), self.resent,
                          {**self.asker.counts(), "answered": self.pub.kept.answered})
        if policy is not None and policy.measurements.duplicates:
            log.info("%s: %d measurements seen twice were not fused again", self.name,
                     policy.measurements.duplicates)
        log.info("%s done: %d steps (%d skipped), rejected %s", self.name, self.record.steps,
                 self.gate.skipped, {k: v for k, v in self.inbox.rejects.as_dict().items() if v})


def run_agent(cfg: Config, name: str, bus: Bus, run: str, out_dir: Path,
              timeout_s: float = 60.0) -> int:
    """Serve one agent until the sim says stop; write its record to out_dir/agent_<name>.npz.

    Lockstep: step t waits for everything the sim and the shaper say they sent for t (or,
    without a shaper, for every live agent's plan of t-1). Realtime: step on the newest tick
    with whatever has arrived; a process that was frozen skips the ticks it slept through.
    """
    return AgentDaemon(cfg, name, bus, run, out_dir, timeout_s).run()
