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
import queue
import time
from pathlib import Path

import numpy as np

from agents import wire
from agents.bus import Bus
from agents.config import Config
from agents.follower import LEADER, MODE_LANDED, FollowerAgent
from agents.leader import LeaderAgent
from agents.rendezvous import follower_names, landing_spots

log = logging.getLogger(__name__)

SHAPER = "shaper"


class AgentTimeoutError(RuntimeError):
    """A step's data did not arrive in time (a missing process, or a broken network)."""


class Inbox:
    """Decodes and validates every sample from the bus thread; the main loop drains it."""

    def __init__(self) -> None:
        self.q: queue.Queue = queue.Queue()
        self.rejects = wire.RejectCounter()
        self.seq = wire.SeqGuard()

    def __call__(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode_for_key(key, payload)
            if not isinstance(msg, wire.Trajectory):  # relayed plans keep their own seq
                self.seq.check(msg)
        except wire.WireError as exc:
            self.rejects.record(exc)
            log.debug("dropped %s: %s", key, exc)
            return
        self.q.put((key, msg))


class _Publisher:
    def __init__(self, bus: Bus, name: str):
        self.bus, self.name, self.seq = bus, name, 0

    def put(self, key: str, make) -> None:
        msg = make(wire.Header(self.name, self.seq, self._step, float(self._stamp)))
        self.seq += 1
        self.bus.put(key, wire.encode(msg))

    def at(self, step: int, stamp: float) -> _Publisher:
        self._step, self._stamp = step, stamp
        return self


def run_agent(cfg: Config, name: str, bus: Bus, run: str, out_dir: Path,
              timeout_s: float = 60.0) -> int:
    """Serve one agent until the sim says stop; write its record to out_dir/agent_<name>.npz."""
    sc = cfg.scenario
    names = follower_names(sc.followers)
    is_leader = name == LEADER
    if not is_leader and name not in names:
        raise ValueError(f"unknown agent {name!r}; expected {LEADER} or one of {names}")
    inbox = Inbox()
    subs = [bus.subscribe(wire.key_manifest(run, wire.WORLD), inbox),
            bus.subscribe(wire.key_truth(run, name), inbox),
            bus.subscribe(wire.key_ack(run, wire.WORLD), inbox)]
    if not is_leader:
        subs += [bus.subscribe(f"rdv/{run}/meas/{name}/*", inbox),
                 bus.subscribe(f"rdv/{run}/link/{name}/*/traj", inbox),
                 bus.subscribe(wire.key_manifest(run, SHAPER), inbox)]
    bus.prepare([wire.key_traj(run, name), wire.key_input(run, name)])
    token = bus.declare_token(wire.key_alive(run, name))
    pub = _Publisher(bus, name)
    if is_leader:
        agent: LeaderAgent | FollowerAgent = LeaderAgent(cfg)
    else:
        i = names.index(name)
        agent = FollowerAgent(cfg, name, landing_spots(cfg)[i], [m for m in names if m != name])
    rec: dict[str, list] = {k: [] for k in ("step", "plan", "u", "mode", "solve_ms",
                                            "iterations", "max_slack", "lam_P", "lam_P0",
                                            "landing_error_est", "sources")}
    truth: dict[int, np.ndarray] = {}
    meas: list[wire.Measurement] = []
    plans: list[wire.Trajectory] = []
    # the shaper's manifests: step -> copies sent to me by then; handshake j -> the same
    ready: dict[int, int] = {}
    hs_done: dict[int, int] = {}
    received = 0
    n_meas, tick_meas = 0, 0
    tick: int | None = None
    order = names.index(name) if not is_leader else -1
    try:
        while True:
            try:
                _key, msg = inbox.q.get(timeout=timeout_s)
            except queue.Empty as exc:
                raise AgentTimeoutError(f"{name}: nothing heard for {timeout_s} s "
                                   f"(waiting for step {tick})") from exc
            if isinstance(msg, wire.Truth):
                truth[msg.header.step] = msg.state
            elif isinstance(msg, wire.Measurement):
                meas.append(msg)
                n_meas += 1
            elif isinstance(msg, wire.Trajectory):
                plans.append(msg)
                received += 1
            elif isinstance(msg, wire.Manifest) and msg.header.sender == wire.WORLD:
                tick, tick_meas = msg.header.step, int(msg.totals[order + 1])
            elif isinstance(msg, wire.Manifest):
                mine = int(msg.totals[order])
                if msg.handshake < 0:
                    ready[msg.header.step] = mine
                else:
                    hs_done[msg.handshake] = mine
            elif isinstance(msg, wire.StepAck):
                break  # the world ended the run
            if tick is None or tick not in truth or n_meas < tick_meas:
                continue
            if not is_leader:
                # everything the shaper says it sent for this step has arrived
                if tick not in ready or received < ready[tick]:
                    continue
                if tick == 0 and cfg.comm.sequential_first and not (
                        all(j in hs_done for j in range(order))
                        and received >= max((hs_done[j] for j in range(order)), default=0)):
                    continue
            t = tick
            tick = None
            x = truth.pop(t)
            if is_leader:
                out = agent.step(t, x)
                rec["step"].append(t)
                rec["plan"].append(out.plan)
                rec["u"].append(out.u)
                rec["solve_ms"].append(out.solve_ms)
                pub.at(t, t * sc.dt).put(wire.key_traj(run, name), lambda h, p=out.plan:
                                         wire.Trajectory(h, "leader", p))
                pub.at(t, t * sc.dt).put(wire.key_input(run, name), lambda h, u=out.u:
                                         wire.Input(h, "leader", u, 0))
                continue
            for m in meas:
                if m.target == LEADER:
                    agent.observe_leader(m.header.stamp, m.z)
                else:
                    agent.observe(m.target, m.header.stamp, m.z)
            meas.clear()
            for p in plans:
                agent.receive(wire.trajectory_to_plan(p))
            log.debug("%s step %d: plans from %s, hs %s", name, t,
                     [(p.header.sender, p.header.step) for p in plans], sorted(hs_done))
            plans.clear()
            out = agent.step(t, x)
            landed = out.mode == MODE_LANDED
            u = np.zeros(4) if out.u is None else out.u
            for k, v in (("step", t), ("plan", out.plan), ("u", u), ("mode", out.mode),
                         ("solve_ms", out.solve_ms), ("iterations", out.iterations),
                         ("max_slack", out.max_slack), ("lam_P", out.lam_leader),
                         ("lam_P0", out.lam_leader0),
                         ("landing_error_est", out.landing_error),
                         ("sources", [out.sources.get(s, "") for s in [LEADER, *names]])):
                rec[k].append(v)
            pub.at(t, t * sc.dt).put(wire.key_traj(run, name), lambda h, p=out.plan:
                                     wire.Trajectory(h, "follower", p))
            pub.at(t, t * sc.dt).put(wire.key_input(run, name), lambda h, u=u, lnd=landed:
                                     wire.Input(h, "follower", u, int(lnd)))
    finally:
        for s in subs:
            s.undeclare()
        token.undeclare()
    out_dir.mkdir(parents=True, exist_ok=True)
    arrays = {k: np.asarray(v) for k, v in rec.items() if v}
    np.savez(out_dir / f"agent_{name}.npz", rejects=np.array(
        [inbox.rejects.count(r) for r in wire.REASONS]), **arrays)
    log.info("%s done: %d steps, rejected %s", name, len(rec["step"]),
             {k: v for k, v in inbox.rejects.as_dict().items() if v})
    return 0


def wait_for(cond, timeout_s: float, what: str, poll_s: float = 0.005) -> None:
    """Poll `cond()` until true, or raise AgentTimeoutError naming `what`."""
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AgentTimeoutError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)
