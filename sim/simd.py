"""The sim process (`rdv sim`): the world and the lockstep clock.

Per step t it publishes, in one FIFO stream, the measurements taken since the last step,
each agent's true state and the tick of t; it then waits for every agent's input of t (a
deadline reports who is missing instead of hanging), integrates the plant, and goes on. The
world is seeded and driven exactly as in the one-process runner, so a lockstep run gives the
same trajectories.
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
from agents.daemon import SHAPER, AgentTimeoutError, Inbox, wait_for
from agents.fallback import brake_input
from agents.follower import LEADER
from agents.rendezvous import follower_names
from sim.world import Measurements, World

log = logging.getLogger(__name__)


def _world_rng(seed: int) -> np.random.Generator:
    world, _ = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(world)


def run_sim(cfg: Config, bus: Bus, run: str, out_dir: Path, timeout_s: float = 60.0,
            progress=None) -> int:
    sc = cfg.scenario
    names = follower_names(sc.followers)
    agents = [LEADER, *names]
    world = World(cfg, _world_rng(sc.seed))
    inbox = Inbox()
    subs = [bus.subscribe(f"rdv/{run}/input/*", inbox)]
    alive: set[str] = set()

    def on_alive(key: str, up: bool) -> None:
        (alive.add if up else alive.discard)(key.rsplit("/", 1)[-1])

    subs.append(bus.watch_liveliness(f"rdv/{run}/alive/*", on_alive))
    bus.prepare([wire.key_meas(run, o, g) for o in names for g in agents if g != o]
                + [wire.key_truth(run, a) for a in agents]
                + [wire.key_clock(run), wire.key_ack(run, wire.WORLD),
                   wire.key_manifest(run, wire.WORLD)])
    token = bus.declare_token(wire.key_alive(run, wire.WORLD))
    seq = {"n": 0}

    def put(key: str, msg_of_header, step: int, stamp: float) -> None:
        bus.put(key, wire.encode(msg_of_header(wire.Header(wire.WORLD, seq["n"], step,
                                                           float(stamp)))))
        seq["n"] += 1

    sent = np.zeros(len(agents))  # measurements sent to each agent so far

    def publish(t: int, meas: Measurements) -> None:
        for obs, items in meas.leader.items():
            for ts, z in items:
                put(wire.key_meas(run, obs, LEADER), lambda h, z=z: wire.Measurement(
                    h, LEADER, z), t, ts)
                sent[agents.index(obs)] += 1
        for obs, items in meas.followers.items():
            for ts, target, z in items:
                put(wire.key_meas(run, obs, target), lambda h, z=z, g=target:
                    wire.Measurement(h, g, z), t, ts)
                sent[agents.index(obs)] += 1
        put(wire.key_truth(run, LEADER), lambda h: wire.Truth(h, "leader", world.xl), t, t * sc.dt)
        for i, n in enumerate(names):
            put(wire.key_truth(run, n), lambda h, i=i: wire.Truth(h, "follower", world.x[i]),
                t, t * sc.dt)
        put(wire.key_clock(run), lambda h: wire.Clock(h, sc.dt), t, t * sc.dt)
        # the tick the agents step on: with the counts, no ordering across keys is assumed
        put(wire.key_manifest(run, wire.WORLD), lambda h: wire.Manifest(h, -1, sent.copy()),
            t, t * sc.dt)

    S, sub = sc.max_steps, cfg.plant.substeps
    xs, xls, fps, fpls, landed_rec = [world.x.copy()], [world.xl.copy()], \
        [world.x[:, :3].copy()], [world.platform_centre()], []
    steps = 0
    try:
        wait_for(lambda: set(agents) | {SHAPER} <= alive, timeout_s, "every process to come up")
        first = world.warmup_measurements(names)
        first.extend(world.measure(names))
        publish(0, first)
        landed = np.zeros(len(names), bool)
        dead: dict[str, int] = {}  # follower -> step its process was seen gone
        for t in range(S):
            inputs: dict[str, wire.Input] = {}
            end = time.monotonic() + timeout_s
            while True:
                for n in names:  # a follower whose liveliness is gone is dead for good
                    if n not in alive and n not in dead and n not in inputs:
                        dead[n] = t
                        log.warning("sim: %s is gone at step %d; its vehicle holds", n, t)
                if set(agents) - set(dead) <= set(inputs):
                    break
                if LEADER not in alive:
                    raise AgentTimeoutError(f"sim: step {t}: the leader is gone")
                try:
                    _, msg = inbox.q.get(timeout=0.05)
                except queue.Empty as exc:
                    if time.monotonic() < end:
                        continue
                    missing = sorted(set(agents) - set(inputs) - set(dead))
                    raise AgentTimeoutError(f"sim: step {t}: no input from {', '.join(missing)} "
                                            f"within {timeout_s} s") from exc
                if msg.header.step == t:
                    inputs[msg.header.sender] = msg
            for i, n in enumerate(names):
                if n in inputs and inputs[n].landed:
                    world.land(i)
                    landed[i] = True
            landed_rec.append(landed.copy())
            # a dead follower's vehicle brakes to a hover where it is (its autopilot's failsafe)
            u_f = {i: inputs[n].u if n in inputs else
                   brake_input(world.x[i], world.qp, cfg.follower)
                   for i, n in enumerate(names) if not landed[i]}
            fine_p, fine_pl, meas = world.advance(inputs[LEADER].u, u_f, names)
            xs.append(world.x.copy())
            xls.append(world.xl.copy())
            fps.extend(fine_p)
            fpls.extend(fine_pl)
            steps = t + 1
            if progress is not None:
                progress(steps, S)
            if landed.all() or steps == S:
                break
            publish(t + 1, meas)
    finally:
        try:
            put(wire.key_ack(run, wire.WORLD), lambda h: wire.StepAck(h, steps), steps,
                steps * sc.dt)
        finally:
            for s in subs:
                s.undeclare()
            token.undeclare()
    out_dir.mkdir(parents=True, exist_ok=True)
    landed_rec.append(landed_rec[-1] if landed_rec else np.zeros(len(names), bool))
    np.savez(out_dir / "sim.npz", x=np.array(xs), xl=np.array(xls), fine_p=np.array(fps),
             fine_pl=np.array(fpls), landed=np.array(landed_rec), steps=np.array(steps),
             substeps=np.array(sub),
             dead=np.array([f"{k}:{v}" for k, v in sorted(dead.items())], dtype=str),
             rejects=np.array(
                 [inbox.rejects.count(r) for r in wire.REASONS]))
    return 0
