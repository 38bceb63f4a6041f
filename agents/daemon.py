"""One agent as its own process (`rdv agent <name>`): the leader or a follower, stepping on
the sim's lockstep clock, talking only through the bus.

Per step t the agent waits for: the sim's measurements, its true state and the tick of t
(one FIFO stream from the sim), and the shaper's marker "everything due at t delivered" (one
FIFO stream from the shaper, after the delivered plans); at t = 0 a follower also waits for
the handshake of every follower before it (the sequential first iteration). It then runs the
same core step as the one-process runner and publishes its trajectory and its input.
"""

from __future__ import annotations

import logging
import os
import queue
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from agents import wire
from agents.bus import Bus
from agents.config import Config
from agents.follower import FALLBACK_MODES, LEADER, MODE_LANDED, FollowerAgent
from agents.leader import LeaderAgent
from agents.models import QPOS, QVEL, QuadParams, quad_rhs_np
from agents.rendezvous import follower_names, landing_spots
from agents.steplog import StepLog
from agents.wallclock import first_seq

log = logging.getLogger(__name__)

SHAPER = wire.SHAPER
# start-up (imports, and the first build of a compiled solver, ~20 s per problem on a loaded
# machine) is allowed longer than a step: a run's first wait uses this, not the step timeout
STARTUP_S = 600.0
# realtime: at the untimed step 0 a follower waits at most this long for the plans of the
# followers before it (the sequential first iteration; a lost one is not waited for)
SEQUENTIAL_WAIT_S = 5.0
# autopilot plant: how long a follower waits for its vehicle's telemetry sample of a step
# before it steps on the sim's truth (counted in its record's state_src)
TELEMETRY_WAIT_S = 5.0
# realtime: the same wait, bounded by this fraction of a step (the sample is reported at the
# tick and comes through the bridge within milliseconds; a lost one is not waited out)
TELEMETRY_WAIT_RT_FRAC = 0.25
WAIT_REPORT_S = 10.0  # a step waited for this long is logged with what it lacks
# lockstep, after the shaper's or the router's (the sim's) life changed: a step that lacks
# only plan copies the shaper counted, with nothing heard for this long, goes on without them
COPIES_STALL_S = 2.0
# a restarted follower (its first tick is past 0) waits this many steps at least, for its
# filters to see its neighbours move, and at most this many for their fresh plans
REJOIN_MIN_STEPS = 2
REJOIN_MAX_STEPS = 5


class AgentTimeoutError(RuntimeError):
    """A step's data did not arrive in time (a missing process, or a broken network)."""


class Inbox:
    """Decodes and validates every sample from the bus thread; the main loop drains it.

    With the run's `dt` (and the sensors' warm-up) it also checks what only a receiver of
    this run can: a measurement is of agents of the run and its stamps lie in the step it came
    with (a stamp is the time the measurement was taken, and the EKF trusts it), and a
    manifest counts every agent.
    """

    def __init__(self, dt: float | None = None, warmup_s: float = 0.0,
                 manifest_sizes: dict[str, int] | None = None,
                 targets: set[str] | None = None) -> None:
        self.q: queue.Queue = queue.Queue()
        self.rejects = wire.RejectCounter()
        self.seq = wire.SeqGuard()
        self.dt, self.warmup_s = dt, warmup_s
        self.manifest_sizes = manifest_sizes or {}
        self.targets = targets  # the agents a measurement may be of, a plan from (None: any)

    def _check_run(self, msg: wire.Message) -> None:
        if isinstance(msg, wire.Measurement) and self.targets is not None:
            unknown = [g for g in msg.targets if g not in self.targets]
            if unknown:
                raise wire.WireError("range", f"measurement of unknown agent {unknown[0]!r}")
        if (isinstance(msg, wire.Trajectory) and self.targets is not None
                and msg.header.sender not in self.targets):
            raise wire.WireError("sender", f"a plan from unknown agent {msg.header.sender!r}")
        if isinstance(msg, wire.Measurement) and self.dt is not None:
            t, eps = msg.header.step, 1e-6
            lo = -self.warmup_s - self.dt if t == 0 else (t - 1) * self.dt
            # every target's group: only the groups are in time order, not the message
            first, last = float(msg.stamps_s.min()), float(msg.stamps_s.max())
            if not (lo - eps <= first and last <= t * self.dt + eps):
                raise wire.WireError("range", f"measurement stamps {first}..{last} s "
                                     f"outside step {t}")
        elif isinstance(msg, wire.Manifest):
            n = self.manifest_sizes.get(msg.header.sender)
            if n is not None and msg.totals.shape != (n,):
                raise wire.WireError("shape", f"manifest of {msg.header.sender} counts "
                                     f"{msg.totals.shape[0]} agents, not {n}")

    def __call__(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode_for_key(key, payload)
            self._check_run(msg)
            if not isinstance(msg, wire.Trajectory):  # relayed plans keep their own seq
                self.seq.check(msg)
        except wire.WireError as exc:
            self.rejects.record(exc)
            log.debug("dropped %s: %s", key, exc)
            return
        self.q.put((key, msg))


class _Publisher:
    def __init__(self, bus: Bus, name: str):
        self.bus, self.name, self.seq = bus, name, first_seq()
        self.last: dict[str, deque[bytes]] = {}  # key -> the last payloads put on it

    def put(self, key: str, make) -> None:
        msg = make(wire.Header(self.name, self.seq, self._step, float(self._stamp)))
        self.seq += 1
        data = wire.encode(msg)
        self.last.setdefault(key, deque(maxlen=2)).append(data)
        self.bus.put(key, data)

    def again(self, key: str) -> int:
        """Put the last two payloads of `key` once more, in order (a restarted shaper missed
        them; two, because the leader, which waits for no copies, may be a step ahead)."""
        sent = list(self.last.get(key, ()))
        for data in sent:
            self.bus.put(key, data)
        return len(sent)

    def at(self, step: int, stamp: float) -> _Publisher:
        self._step, self._stamp = step, stamp
        return self


def watch_alive(bus: Bus, run: str, inbox: Inbox) -> tuple[set[str], Any]:
    """The run's live processes, by their liveliness tokens (a set kept current), and the
    watch's handle. A process whose token comes back was restarted: `inbox` forgets its seq,
    since its new life numbers anew."""
    alive: set[str] = set()
    seen: set[str] = set()

    def on_alive(key: str, up: bool) -> None:
        who = wire.process_of(key)
        if up and who in seen:
            inbox.seq.forget(who)
        (alive.add if up else alive.discard)(who)
        seen.add(who)

    return alive, bus.watch_liveliness(wire.any_alive(run), on_alive)


def setpoint_of(plan: np.ndarray, u_plan: np.ndarray, qp: QuadParams) -> tuple:
    """x̂*(1|t) for the bridge: position, velocity, the model's acceleration there, yaw.

    (Tried on the autopilot plant: the step's mean acceleration, or the one joining x̂*(0|t)
    to x̂*(1|t), tracked the plan worse than the model's own acceleration at x̂*(1|t).)
    """
    x1 = plan[1]
    u1 = u_plan[min(1, len(u_plan) - 1)]
    acc = quad_rhs_np(x1, u1, qp)[QVEL]
    return x1[QPOS].copy(), x1[QVEL].copy(), acc, float(x1[8])


def run_agent(cfg: Config, name: str, bus: Bus, run: str, out_dir: Path,
              timeout_s: float = 60.0) -> int:
    """Serve one agent until the sim says stop; write its record to out_dir/agent_<name>.npz.

    Lockstep: step t waits for everything the sim and the shaper say they sent for t (or,
    without a shaper, for every live agent's plan of t-1). Realtime: step on the newest tick
    with whatever has arrived; a process that was frozen skips the ticks it slept through.
    """
    sc, rt = cfg.scenario, cfg.runtime
    realtime = rt.clock == "realtime"
    names = follower_names(sc.followers)
    is_leader = name == LEADER
    if not is_leader and name not in names:
        raise ValueError(f"unknown agent {name!r}; expected {LEADER} or one of {names}")
    inbox = Inbox(sc.dt, cfg.predictor.warmup,
                  {wire.WORLD: len(names) + 1, SHAPER: len(names)},
                  targets={a for a in [LEADER, *names] if a != name})
    subs = [bus.subscribe(wire.key_manifest(run, wire.WORLD), inbox),
            bus.subscribe(wire.key_truth(run, name), inbox),
            bus.subscribe(wire.key_ack(run, wire.WORLD), inbox)]
    # a restart: the first tick heard is past 0. The sim's and the shaper's counts run from
    # the start of the run, so they are taken from the first manifests heard on (and again
    # from a restarted shaper's first).
    rejoin: dict[str, int | None] = {"t0": None, "meas": None, "copies": None,
                                     "shaper_life": None, "sim_life": None}
    # the shaper's or the sim's token came back: counts taken across its gap can be off
    lives_changed = {"n": 0}
    alive: set[str] = set()
    ever_alive: set[str] = set()
    gone_seen: list[tuple[str, float]] = []  # (agent, CLOCK_MONOTONIC s) tokens seen lost
    back_pending: set[str] = set()  # restarted neighbours not heard from since
    if rt.shaper:  # the leader only to learn of a restarted shaper, which needs its plan
        subs.append(bus.subscribe(wire.key_manifest(run, SHAPER), inbox))
    if not is_leader:
        subs.append(bus.subscribe(wire.key_meas(run, name), inbox))
        if rt.shaper:
            subs.append(bus.subscribe(wire.links_to(run, name), inbox))
        else:  # the published plans themselves (no shaper in between)
            subs.append(bus.subscribe(wire.any_traj(run), inbox))

    # every agent: who is gone (its token lost after it was seen), and who came back
    def on_alive(key: str, up: bool) -> None:
        who = wire.process_of(key)
        (alive.add if up else alive.discard)(who)
        if up and who in ever_alive:  # restarted: a new life numbers anew, and it is
            inbox.seq.forget(who)     # not waited for before it is heard again
            back_pending.add(who)
            if who in (SHAPER, wire.WORLD):
                lives_changed["n"] += 1
            if who == SHAPER:  # its counts start again from 0
                rejoin["shaper_life"] = 1
            if who == wire.WORLD:  # it resumes from its checkpoint: my last inputs again
                rejoin["sim_life"] = 1
        if up:
            ever_alive.add(who)
        elif who in ever_alive:
            gone_seen.append((who, time.monotonic()))
            log.warning("%s: %s is gone (its liveliness token was lost)", name, who)

    # whose controller is gone (its token lost after it was seen): its vehicle is in
    # failsafe, so its last plan is no longer what it flies
    subs.append(bus.watch_liveliness(wire.any_alive(run), on_alive))
    # autopilot plant: a follower's own state is its vehicle's telemetry (through the bridge),
    # the sample of the step boundary (vehicle time t·dt); the sim's truth only if the bridge
    # is gone
    use_telemetry = (not is_leader and cfg.plant.kind == "autopilot"
                     and cfg.autopilot.state_from == "telemetry")
    telemetry: dict[int, np.ndarray] = {}
    bridge = {"seen": False, "gone": False}
    state_src: list[str] = []
    autopilot = not is_leader and cfg.plant.kind == "autopilot"
    att_plan: np.ndarray | None = None  # autopilot plant: [phi, theta, psi] of x̂*(1|t-1)
    latest_tel: dict[str, np.ndarray] = {}  # realtime: the newest sample is the state
    if use_telemetry:
        subs.append(bus.subscribe(wire.key_telemetry(run, name), inbox))

        def on_bridge(key: str, up: bool) -> None:
            if up:
                bridge["seen"], bridge["gone"] = True, False
            elif bridge["seen"]:
                bridge["gone"] = True
                inbox.q.put(("", None))  # wake the loop: it may be waiting for telemetry

        subs.append(bus.watch_liveliness(wire.key_alive(run, wire.BRIDGE), on_bridge))
    bus.prepare([wire.key_traj(run, name), wire.key_input(run, name),
                 wire.key_status(run, name)]
                + ([] if is_leader else [wire.key_setpoint(run, name)]))
    pub = _Publisher(bus, name)
    if is_leader:
        agent: LeaderAgent | FollowerAgent = LeaderAgent(cfg)
    else:
        i = names.index(name)
        agent = FollowerAgent(cfg, name, landing_spots(cfg)[i], [m for m in names if m != name])
        if cfg.solver.codegen:
            # compiled on first use: that takes a minute for a large fleet's full problem,
            # which must happen before the run starts, not inside a step's deadline
            agent.prepare_full()
    # alive once it can plan: the sim starts the clock when every agent is
    token = bus.declare_token(wire.key_alive(run, name))
    rec: dict[str, list] = {k: [] for k in ("step", "plan", "u", "mode", "solve_ms",
                                            "solve_cpu_ms", "iterations", "max_slack",
                                            "lam_P", "lam_P0", "landing_error_est", "sources",
                                            "busy_ms")}
    # a follower's decisions also go to disk as they are made: a killed process's record
    # survives it (its .npz is written on a clean exit only)
    steplog = None if is_leader else StepLog(out_dir / f"agent_{name}.{os.getpid()}.steps")
    truth: dict[int, np.ndarray] = {}
    meas: list[wire.Measurement] = []
    plans: list[wire.Trajectory] = []
    heard: dict[str, int] = {}  # the newest plan step heard from each agent
    down_since: dict[str, int] = {}  # neighbour -> my step at which its token was seen down
    # the shaper's manifests: step -> copies sent to me by then; handshake j -> the same
    ready: dict[int, int] = {}
    hs_done: dict[int, int] = {}
    received = 0
    n_meas, tick_meas = 0, 0
    tick: int | None = None
    tick_seen = 0.0
    last_step, skipped = -1, 0
    in_fallback, withheld = 0, 0  # fallbacks in a row; steps whose setpoint was withheld
    fused: dict[str, float] = {}  # target -> stamp of the newest measurement fused
    dup_meas = 0
    waiting_since = time.monotonic()
    first_heard = False
    rejoined = False
    order = names.index(name) if not is_leader else -1
    others = [a for a in [LEADER, *names] if a != name]

    def lockstep_ready(t: int) -> bool:
        if rt.shaper:  # everything the shaper says it sent for this step has arrived
            if t not in ready or received + (rejoin["copies"] or 0) < ready[t]:
                return False
            return not (t == 0 and cfg.comm.sequential_first) or (
                all(j in hs_done for j in range(order))
                and received >= max((hs_done[j] for j in range(order)), default=0))
        if t == 0:  # the sequential first iteration: the followers before me
            return not cfg.comm.sequential_first or all(
                heard.get(n, -1) >= 0 for n in names[:order])
        return all(heard.get(a, -1) >= t - 1 for a in others
                   if a in alive and a not in back_pending)

    def ready_now() -> bool:
        if tick is None or tick not in truth:
            return False
        if (use_telemetry and tick not in telemetry and not bridge["gone"]
                and time.monotonic() - tick_seen < (TELEMETRY_WAIT_RT_FRAC * sc.dt if realtime
                                                    else TELEMETRY_WAIT_S)):
            return False
        if realtime:
            if (tick == 0 and cfg.comm.sequential_first and not is_leader
                    and time.monotonic() - tick_seen < SEQUENTIAL_WAIT_S
                    and not all(heard.get(n, -1) >= 0 for n in names[:order])):
                return False  # the untimed first step: the followers before me plan first
            # the measurements counted by the tick, or a quarter period for them
            return (n_meas + (rejoin["meas"] or 0) >= tick_meas
                    or time.monotonic() - tick_seen > 0.25 * sc.dt)
        if n_meas + (rejoin["meas"] or 0) < tick_meas:
            return False
        return is_leader or lockstep_ready(tick)

    last_msg = time.monotonic()  # when the inbox last handed over anything
    try:
        while True:
            try:
                # a pending tick wakes the loop now and then, so that a stalled step is
                # reported with what it lacks before the timeout ends the process
                batch = [inbox.q.get(timeout=0.01 if realtime and tick is not None
                                     else 0.05 if use_telemetry and tick is not None
                                     else min(timeout_s, COPIES_STALL_S if lives_changed["n"]
                                              else WAIT_REPORT_S) if tick is not None
                                     else timeout_s if last_step >= 0
                                     else max(timeout_s, STARTUP_S))]
                last_msg = time.monotonic()
            except queue.Empty as exc:
                now = time.monotonic()
                if tick is not None and (realtime or (
                        now - tick_seen < timeout_s if use_telemetry
                        else now - last_msg < timeout_s)):
                    batch = []
                else:
                    raise AgentTimeoutError(f"{name}: nothing heard for {timeout_s} s "
                                            f"(waiting for step {tick})") from exc
            while True:  # everything already here, so a backlog is seen whole
                try:
                    batch.append(inbox.q.get_nowait())
                except queue.Empty:
                    break
            stop = False
            for _key, msg in batch:
                if isinstance(msg, wire.Manifest) and not first_heard:
                    first_heard = True
                    if msg.header.step > 0:
                        rejoin["t0"] = msg.header.step
                        log.warning("%s: joining a run under way at step %d (restarted)",
                                    name, msg.header.step)
                if isinstance(msg, wire.Truth):
                    truth[msg.header.step] = msg.state
                elif isinstance(msg, wire.Measurement):
                    meas.append(msg)
                    n_meas += 1
                elif isinstance(msg, wire.Telemetry):
                    k = round(msg.vehicle_time_s / sc.dt)
                    latest_tel["x"] = msg.state
                    if abs(msg.vehicle_time_s - k * sc.dt) < 5e-4 and k not in telemetry \
                            and k > last_step:
                        telemetry[k] = msg.state  # the first sample of the step boundary
                elif isinstance(msg, wire.Trajectory):
                    if msg.header.sender == name:
                        continue
                    plans.append(msg)
                    received += 1
                    back_pending.discard(msg.header.sender)
                    heard[msg.header.sender] = max(heard.get(msg.header.sender, -1),
                                                   msg.header.step)
                elif isinstance(msg, wire.Manifest) and msg.header.sender == wire.WORLD:
                    if tick is None or msg.header.step > tick:
                        tick_seen = time.monotonic()
                    tick, tick_meas = msg.header.step, int(msg.totals[order + 1])
                    if rejoin["sim_life"]:
                        rejoin["sim_life"] = None
                        again = pub.again(wire.key_input(run, name))
                        log.warning("%s: the sim was restarted (resuming at step %d); my "
                                    "last %d inputs sent again", name, tick, again)
                    if rejoin["t0"] is not None and rejoin["meas"] is None:
                        rejoin["meas"] = tick_meas - n_meas  # those sent before I was here
                elif isinstance(msg, wire.Manifest):
                    mine = 0 if is_leader else int(msg.totals[order])
                    if (rejoin["t0"] is not None and rejoin["copies"] is None) \
                            or rejoin["shaper_life"]:
                        rejoin["copies"] = mine - received
                        if rejoin["shaper_life"]:
                            rejoin["shaper_life"] = None
                            # it lost the plans of the step under way: mine, once more
                            again = pub.again(wire.key_traj(run, name))
                            log.warning("%s: the shaper was restarted; counting its copies "
                                        "anew, my last %d plans sent again", name, again)
                    if is_leader:
                        pass  # it waits for no copies
                    elif msg.handshake < 0:
                        ready[msg.header.step] = mine
                    else:
                        hs_done[msg.handshake] = mine
                elif isinstance(msg, wire.StepAck):
                    stop = True  # the world ended the run
            if stop:
                break
            if tick is not None and tick <= last_step:
                tick = None  # an old tick heard again after a reconnect
            if realtime and tick is not None and max(heard.values(), default=-1) > tick:
                # waking from a freeze, the backlog can hand over an old tick together with
                # plans of later steps: that tick is past (the world stood in for it), so
                # wait for a current one rather than plan from stale data
                tick = None
            if (not ready_now() and rt.shaper and not realtime and lives_changed["n"]
                    and tick is not None and tick in ready
                    and time.monotonic() - last_msg > COPIES_STALL_S):
                # The baseline of the shaper's counts is taken from its first manifest after
                # its token came back; copies put while the router was gone are lost, and a
                # callback thread can hand over a copy ahead of that manifest. Either leaves
                # the count short for good while the whole fleet waits: go on without them.
                short = ready[tick] - received - (rejoin["copies"] or 0)
                if short > 0:
                    rejoin["copies"] = (rejoin["copies"] or 0) + short
                    if ready_now():
                        log.warning("%s: step %d: %d plan copies the shaper counted never "
                                    "came (its or the router's restart); going on without "
                                    "them", name, tick, short)
                    else:
                        rejoin["copies"] -= short  # something else is missing: wait for it
            if not ready_now():
                if tick is not None and time.monotonic() - waiting_since > WAIT_REPORT_S:
                    waiting_since = time.monotonic()  # what a stalled step is waiting for
                    log.warning("%s: step %d still waiting: truth %s, measurements %d/%d, "
                                "copies %d/%s, rejoin %s", name, tick, tick in truth,
                                n_meas + (rejoin["meas"] or 0), tick_meas,
                                received + (rejoin["copies"] or 0), ready.get(tick), rejoin)
                continue
            waiting_since = time.monotonic()
            t = tick
            tick = None
            if last_step >= 0 and t > last_step + 1:
                skipped += t - last_step - 1
                log.warning("%s: skipped steps %d..%d (frozen or late)", name, last_step + 1,
                            t - 1)
            last_step = t
            x = truth.pop(t)
            for old in [k for k in truth if k < t]:
                del truth[old]
            if use_telemetry:
                x_tel = telemetry.pop(t, latest_tel.get("x") if realtime else None)
                for old in [k for k in telemetry if k < t]:
                    del telemetry[old]
                state_src.append("truth" if x_tel is None else "telemetry")
                if x_tel is not None:
                    x = np.asarray(x_tel, float)
            if autopilot and att_plan is not None:
                # the model's attitude is the MPC's own acceleration state: the autopilot's
                # inner loops fly the feed-forward their own way, so the measured angles
                # would feed back an attitude the model never commanded
                x = x.copy()
                x[6:9] = att_plan
            busy0 = time.perf_counter()
            if is_leader:
                out = agent.step(t, x)
                rec["step"].append(t)
                rec["plan"].append(out.plan)
                rec["u"].append(out.u)
                rec["solve_ms"].append(out.solve_ms)
                pub.at(t, t * sc.dt).put(wire.key_traj(run, name), lambda h, p=out.plan:
                                         wire.Trajectory(h, "leader", p))
                u_plan = out.inputs if out.inputs is not None else out.u[None, :]
                pub.at(t, t * sc.dt).put(wire.key_input(run, name), lambda h, u=out.u,
                                         up=u_plan: wire.Input(h, "leader", u, 0, up))
                pub.at(t, t * sc.dt).put(wire.key_status(run, name), lambda h, o=out:
                                         wire.Status(h, o.mode, _ms(o.solve_ms),
                                                     max(o.iterations, -1), -1.0))
                rec["busy_ms"].append((time.perf_counter() - busy0) * 1e3)
                continue
            # each target's samples in time order: its groups sorted by their first stamp
            # (stable: a group split across an observer's chunks arrives in order)
            groups = [g for m in meas for g in m.groups()]
            for target, zs, stamps in sorted(groups, key=lambda g: g[2][0]):
                # a sample no later than one already fused is not fused again (a restarted
                # sim publishes the step it resumes again; a group's stamps do not decrease)
                before = np.maximum.accumulate(np.concatenate(
                    ([fused.get(target, -np.inf)], stamps[:-1])))
                new = stamps > before
                dup_meas += int(new.size - new.sum())
                if not new.any():
                    continue
                fused[target] = float(stamps[new][-1])
                agent.observe_many(target, stamps[new], zs[new])
            meas.clear()
            if rt.shaper or realtime:
                # a plan of a later step than mine waits for that step (a plan is never
                # taken from the future of the step it is used in)
                usable = [p for p in plans if p.header.step <= t]
                plans = [p for p in plans if p.header.step > t]
            else:  # lockstep without a shaper: what the ideal network delivers by t, no more
                early = set(names[:order]) if t == 0 and cfg.comm.sequential_first else set()
                usable = [p for p in plans if p.header.step < t or p.header.sender in early]
                plans = [p for p in plans if not (p.header.step < t
                                                  or p.header.sender in early)]
            for n in agent.neighbours:
                down = n in ever_alive and n not in alive
                if not down:
                    down_since.pop(n, None)
                elif n not in down_since:
                    down_since[n] = t
                # a plan computed after its token went down proves its process runs (a token
                # can flap while a session reconnects); a copy in flight from before does not
                agent.set_gone(n, down and heard.get(n, -1) < down_since.get(n, t), t)
            for p in usable:
                agent.receive(wire.trajectory_to_plan(p))
            if rejoin["t0"] is not None and not rejoined:
                # restarted: the vehicle is in its failsafe meanwhile; plan only once the
                # filters have seen the neighbours move and their fresh plans are here
                waited = t - rejoin["t0"]
                stale = [n for n in agent.neighbours if n in alive and n not in agent.gone
                         and (agent.collection.latest(n) is None
                              or agent.collection.latest(n).step < t - 1)]
                if waited < REJOIN_MIN_STEPS or (stale and waited < REJOIN_MAX_STEPS):
                    continue
                rejoined = True
                log.warning("%s: rejoined at step %d after %d steps (no fresh plan from: %s)",
                            name, t, waited, ", ".join(stale) or "none")
            out = agent.step(t, x)
            landed = out.mode == MODE_LANDED
            u = np.zeros(4) if out.u is None else out.u
            u_plan = out.inputs if out.inputs is not None else u[None, :]
            for k, v in (("step", t), ("plan", out.plan), ("u", u), ("mode", out.mode),
                         ("solve_ms", out.solve_ms), ("solve_cpu_ms", out.solve_cpu_ms),
                         ("iterations", out.iterations),
                         ("max_slack", out.max_slack), ("lam_P", out.lam_leader),
                         ("lam_P0", out.lam_leader0),
                         ("landing_error_est", out.landing_error),
                         ("sources", [out.sources.get(s, "") for s in [LEADER, *names]])):
                rec[k].append(v)
            if autopilot and out.plan is not None and not landed:
                att_plan = np.asarray(out.plan[1, 6:9], float).copy()
            # the ladder's last rung: after max_fallback_steps fallbacks in a row no more
            # setpoints, so that the autopilot's own failsafe acts (the bridge goes stale)
            in_fallback = in_fallback + 1 if out.mode in FALLBACK_MODES else 0
            limit = cfg.solver.max_fallback_steps
            withhold = 0 < limit < in_fallback
            if withhold and in_fallback == limit + 1:
                log.warning("%s: step %d: %d fallbacks in a row; setpoints withheld so that "
                            "the autopilot's failsafe acts", name, t, limit)
            withheld += int(withhold and not landed)
            rec["busy_ms"].append((time.perf_counter() - busy0) * 1e3)
            # the step is logged before anything of it goes out: killed once the sim has its
            # input, this life's record still holds the decision
            if steplog is not None:
                steplog.append({k: v[-1] for k, v in rec.items()})
            pub.at(t, t * sc.dt).put(wire.key_traj(run, name), lambda h, p=out.plan:
                                     wire.Trajectory(h, "follower", p))
            pub.at(t, t * sc.dt).put(wire.key_input(run, name), lambda h, u=u, lnd=landed,
                                     up=u_plan: wire.Input(h, "follower", u, int(lnd), up))
            pub.at(t, t * sc.dt).put(wire.key_status(run, name), lambda h, o=out:
                                     wire.Status(h, o.mode, _ms(o.solve_ms),
                                                 max(o.iterations, -1),
                                                 _ms(o.landing_error)))
            if not landed and not withhold:  # the bridge's reference: x̂*(1|t), due at t+1
                sp = setpoint_of(out.plan, u_plan, agent.ocp.quad)
                pub.at(t, (t + 1) * sc.dt).put(wire.key_setpoint(run, name),
                                               lambda h, sp=sp: wire.Setpoint(h, *sp))
    finally:
        for s in subs:
            s.undeclare()
        token.undeclare()
    out_dir.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(v) for k, v in rec.items() if v}
    if state_src:
        arrays["state_src"] = np.array(state_src)
    if gone_seen:
        arrays["gone_names"] = np.array([n for n, _ in gone_seen])
        arrays["gone_mono_s"] = np.array([s for _, s in gone_seen])
    np.savez(out_dir / f"agent_{name}.npz", rejects=np.array(
        [inbox.rejects.count(r) for r in wire.REASONS]), skipped=np.array(skipped),
        setpoints_withheld=np.array(withheld), **arrays)
    if steplog is not None:
        steplog.close(remove=True)
    if dup_meas:
        log.info("%s: %d measurements seen twice were not fused again", name, dup_meas)
    log.info("%s done: %d steps (%d skipped), rejected %s", name, len(rec["step"]), skipped,
             {k: v for k, v in inbox.rejects.as_dict().items() if v})
    return 0


def _ms(v: float) -> float:
    """A Status figure: finite and within its range, -1 for "none" (NaN)."""
    return float(min(v, 1e6)) if np.isfinite(v) and v >= 0 else -1.0


def wait_for(cond, timeout_s: float, what: str, poll_s: float = 0.005) -> None:
    """Poll `cond()` until true, or raise AgentTimeoutError naming `what`."""
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AgentTimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)
