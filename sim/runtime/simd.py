"""The sim process (`rdv sim`): the world and the lockstep clock.

Per step t it publishes, in one FIFO stream, the measurements taken since the last step,
each agent's true state and the tick of t; it then waits for every agent's input of t (a
deadline reports who is missing instead of hanging), integrates the plant, and goes on. The
world is seeded and driven exactly as in the one-process runner, so a lockstep run gives the
same trajectories.
"""

from __future__ import annotations

import logging
import pickle
import queue
import time
from pathlib import Path

import numpy as np

from agents import wire
from agents.bus import Bus
from agents.config import Config
from agents.fallback import brake_input
from agents.follower import LEADER
from agents.rendezvous import follower_names
from agents.runtime.inbox import STARTUP_S, AgentTimeoutError, Inbox, wait_for, watch_alive
from agents.wallclock import first_seq
from sim.world.plant import World
from sim.world.sensors import Measurements

log = logging.getLogger(__name__)


MEAS_BATCH = wire.Limits().max_samples  # samples per measurement message, at most
CHECKPOINT = "sim.ckpt"  # the world and the record so far, after every step (direct plant)


# the record's per-step lists of equal-shaped arrays: pickled stacked, one array each (a
# list of some thousand small arrays took milliseconds of every step, growing with the run)
_STACKED = ("xs", "xls", "fps", "fpls", "landed_rec", "latency")


def _save_checkpoint(path: Path, state: dict) -> None:
    """Replace the checkpoint whole (a kill never leaves half of one)."""
    state = {k: np.asarray(v) if k in _STACKED and v else v for k, v in state.items()}
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL))
    tmp.replace(path)


def _load_checkpoint(path: Path, run: str) -> dict | None:
    """The checkpoint a killed sim of this run left (the run's own file: pickle is trusted
    here as the process's own memory is), or None."""
    if not path.exists():
        return None
    state = pickle.loads(path.read_bytes())
    if not (isinstance(state, dict) and state.get("run") == run):
        return None
    return {k: list(v) if k in _STACKED else v for k, v in state.items()}


Group = tuple[str, np.ndarray, np.ndarray]  # (target, z (k, 3), stamps_s (k,))


def meas_chunks(groups: list[Group], limit: int = MEAS_BATCH) -> list[list[Group]]:
    """An observer's groups of one step in messages of at most ``limit`` samples: filled in
    order, a group split where a message is full (its later samples open the next), so a
    target's samples stay in time order across the messages sent in order."""
    chunks: list[list[Group]] = [[]]
    room = limit
    for target, z, stamps in groups:
        a = 0
        while a < len(stamps):
            if room == 0:
                chunks.append([])
                room = limit
            b = min(len(stamps), a + room)
            chunks[-1].append((target, z[a:b], stamps[a:b]))
            room -= b - a
            a = b
    return [c for c in chunks if c]


def _world_rng(seed: int) -> np.random.Generator:
    world, _ = np.random.SeedSequence(seed).spawn(2)
    return np.random.default_rng(world)


def _make_world(cfg: Config, out_dir: Path) -> World:
    """The autopilot plant: the fleet on the configured ports, signed if asked."""
    from bridge.mavlink.signing import KEY_FILE, load_signing_key
    from sim.world.autopilot_plant import AutopilotWorld

    ap = cfg.autopilot
    if ap.base_port == 0:
        raise ValueError("plant.kind=autopilot: autopilot.base_port is 0 (the launcher picks "
                         "the ports and passes them; give one when starting rdv sim alone)")
    key = load_signing_key(out_dir / KEY_FILE) if ap.signing else None
    return AutopilotWorld(cfg, _world_rng(cfg.scenario.seed), ap.base_port, key)


def run_sim(cfg: Config, bus: Bus, run: str, out_dir: Path, timeout_s: float = 60.0,
            progress=None) -> int:
    sc = cfg.scenario
    names = follower_names(sc.followers)
    agents = [LEADER, *names]
    autopilot = cfg.plant.kind == "autopilot"
    world = _make_world(cfg, out_dir) if autopilot else World(cfg, _world_rng(sc.seed))
    inbox = Inbox()
    subs = [bus.subscribe(wire.any_input(run), inbox)]
    alive, watch = watch_alive(bus, run, inbox)
    subs.append(watch)
    bus.prepare([wire.key_meas(run, o) for o in names]
                + [wire.key_truth(run, a) for a in agents]
                + [wire.key_clock(run), wire.key_ack(run, wire.WORLD),
                   wire.key_manifest(run, wire.WORLD)])
    token = bus.declare_token(wire.key_alive(run, wire.WORLD))
    seq = {"n": first_seq()}

    def put(key: str, msg_of_header, step: int, stamp: float) -> None:
        bus.put(key, wire.encode(msg_of_header(wire.Header(wire.WORLD, seq["n"], step,
                                                           float(stamp)))))
        seq["n"] += 1

    sent = np.zeros(len(agents))  # measurement messages sent to each agent so far

    def publish(t: int, meas: Measurements) -> None:
        # one message per observer (more only past MEAS_BATCH samples: a long warm-up): the
        # step's samples grouped by target, the leader first, each group oldest first
        for obs, groups in meas.by_observer(LEADER).items():
            for chunk in meas_chunks(groups):
                newest = max(float(st[-1]) for _, _, st in chunk)
                put(wire.key_meas(run, obs), lambda h, c=chunk: wire.Measurement.of_groups(h, c),
                    t, newest)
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
    rt = cfg.runtime
    realtime = rt.clock == "realtime"
    xs, xls, fps, fpls, landed_rec = [world.x.copy()], [world.xl.copy()], \
        [world.x[:, :3].copy()], [world.platform_centre()], []
    # realtime accounting: per step and agent, the input's latency after its tick (NaN when
    # it missed the deadline), and how late each tick went out
    latency: list[np.ndarray] = []
    tick_late: list[float] = []
    step_s: list[float] = []  # wall time from a tick to the world advanced
    last_plan: dict[str, tuple[int, np.ndarray]] = {}  # agent -> (step, u_plan) last heard
    late = dict.fromkeys(agents, 0)  # inputs that came after their deadline
    events: list[str] = []  # "<agent>:gone:<step>" / "<agent>:back:<step>"
    steps = 0
    need = set(agents) | ({wire.SHAPER} if rt.shaper else set()) | ({wire.BRIDGE} if autopilot
                                                               else set())

    def stand_in(name: str, t: int) -> np.ndarray:
        """A missing agent's input: its last plan shifted to t, else brake / thrusters off."""
        s_u = last_plan.get(name)
        if s_u is not None and 0 <= t - s_u[0] < len(s_u[1]):
            return s_u[1][t - s_u[0]]
        if name == LEADER:
            return np.zeros(2)
        return brake_input(world.x[names.index(name)], world.qp, cfg.follower)

    try:
        if autopilot:  # the bridge is ready once its links stream: answer it meanwhile
            up_s = max(timeout_s, STARTUP_S)
            end_up = time.monotonic() + up_s
            while not need <= alive:
                if time.monotonic() > end_up:
                    raise AgentTimeoutError(f"timed out after {up_s} s waiting for "
                                            f"{', '.join(sorted(need - alive))} to come up")
                world.pump()
                time.sleep(0.005)
        else:
            wait_for(lambda: need <= alive, max(timeout_s, STARTUP_S),
                     "every process to come up")
        ckpt = out_dir / CHECKPOINT
        resume = None if autopilot else _load_checkpoint(ckpt, run)
        if resume is None:
            first = world.warmup_measurements(names)
            first.extend(world.measure(names))
            meas = first
            landed = np.zeros(len(names), bool)
            dead: dict[str, int] = {}  # follower -> step its process was first seen gone
            gone_step: dict[str, int] = {}  # follower -> step it was last seen gone
            gone_now: set[str] = set()
            t_start = 0
        else:  # a restarted sim: on from the last step its killed life completed
            world, meas, landed = resume["world"], resume["meas"], resume["landed"]
            dead, gone_step, gone_now = resume["dead"], resume["gone_step"], resume["gone_now"]
            for mine, theirs in ((xs, "xs"), (xls, "xls"), (fps, "fps"), (fpls, "fpls"),
                                 (landed_rec, "landed_rec"), (latency, "latency"),
                                 (tick_late, "tick_late"), (step_s, "step_s"),
                                 (events, "events")):
                mine[:] = resume[theirs]
            last_plan.update(resume["last_plan"])
            late.update(resume["late"])
            sent[:] = resume["sent"]
            t_start = steps = resume["t_next"]
            events.append(f"sim:resumed:{t_start}")
            log.warning("sim: resuming the run at step %d from its checkpoint", t_start)
        t0 = time.monotonic() + 0.1 - t_start * sc.dt
        for t in range(t_start, S):
            if realtime:
                tick_at = t0 + t * sc.dt
                time.sleep(max(0.0, tick_at - time.monotonic()))
                tick_late.append(time.monotonic() - tick_at)
            else:
                tick_at = time.monotonic()
            if autopilot:
                world.report()  # the vehicles' telemetry of this step boundary
                if wire.BRIDGE not in alive and wire.BRIDGE not in dead:
                    dead[wire.BRIDGE] = t
                    events.append(f"{wire.BRIDGE}:gone:{t}")
                    log.warning("sim: the bridge is gone at step %d; the vehicles' "
                                "failsafes act", t)
            publish(t, meas)
            inputs: dict[str, wire.Input] = {}
            arrived: dict[str, float] = {}
            # step 0 is the initialisation (every follower's first, cold solve): the
            # realtime clock starts once it is done, as a mission starts once planned
            end = tick_at + (rt.deadline_frac * sc.dt if realtime and t > 0 else timeout_s)
            while True:
                for n in names:  # a follower whose liveliness is gone is held
                    # on a wall clock an input of the last step proves the process runs,
                    # whatever its token says (a token can flap as a session reconnects)
                    running = realtime and last_plan.get(n, (-1, None))[0] >= t - 1
                    if n not in alive and n not in gone_now and n not in inputs \
                            and not running:
                        gone_now.add(n)
                        dead.setdefault(n, t)
                        gone_step[n] = t
                        events.append(f"{n}:gone:{t}")
                        log.warning("sim: %s is gone at step %d; its vehicle holds", n, t)
                    elif n in gone_now and (
                            (realtime and (n in alive or running))
                            or (n in alive and last_plan.get(n, (-1, None))[0] >= max(t - 1, 0)
                                and gone_step[n] < t)):
                        # back: a realtime clock does not wait for it; in lockstep a
                        # restarted agent is waited for again once it keeps up (it sent
                        # an input of the last step: it has rejoined and planned)
                        gone_now.discard(n)
                        events.append(f"{n}:back:{t}")
                        log.warning("sim: %s is back at step %d", n, t)
                if set(agents) - gone_now <= set(inputs):
                    break
                if LEADER not in alive:
                    raise AgentTimeoutError(f"sim: step {t}: the leader is gone")
                wait = min(0.05, end - time.monotonic())
                try:
                    if wait <= 0:
                        raise queue.Empty
                    _, msg = inbox.q.get(timeout=wait)
                except queue.Empty as exc:
                    if time.monotonic() < end:
                        continue
                    if realtime:
                        break  # the deadline: whoever is missing is stood in for
                    missing = sorted(set(agents) - set(inputs) - gone_now)
                    raise AgentTimeoutError(f"sim: step {t}: no input from {', '.join(missing)} "
                                            f"within {timeout_s} s") from exc
                who, s_msg = msg.header.sender, msg.header.step
                if s_msg >= last_plan.get(who, (-1, None))[0]:
                    last_plan[who] = (s_msg, msg.u_plan)
                if s_msg == t:
                    inputs[who] = msg
                    arrived[who] = time.monotonic() - tick_at
                elif s_msg < t:
                    late[who] += 1
            latency.append(np.array([arrived.get(a, np.nan) for a in agents]))
            for i, n in enumerate(names):
                if n in inputs and inputs[n].landed:
                    world.land(i)
                    landed[i] = True
            landed_rec.append(landed.copy())
            if autopilot:  # this step's setpoints reach the autopilots first
                # the vehicles fly the step in one slice from here: a setpoint still on its
                # way would otherwise wait a whole step, a delay no continuous autopilot has.
                # On the wall clock only until the deadline: those late fly the last one
                pending = {i for i, n in enumerate(names) if not landed[i] and n in inputs}
                world.wait_targets(t, pending, lambda i: names[i] in alive
                                   and wire.BRIDGE in alive,
                                   max(0.0, end - time.monotonic()) if realtime
                                   else min(timeout_s, 10.0))
            # a gone follower's vehicle brakes to a hover where it is (its autopilot's
            # failsafe) from the step after the one it was found gone in: through that step
            # it flies out the last plan it sent, as the others, who have not yet heard of
            # its death, believe. One that is only late flies its last plan on (realtime).
            u_f = {i: inputs[n].u if n in inputs else
                   brake_input(world.x[i], world.qp, cfg.follower)
                   if n in gone_now and gone_step[n] < t else stand_in(n, t)
                   for i, n in enumerate(names) if not landed[i]}
            u_l = inputs[LEADER].u if LEADER in inputs else stand_in(LEADER, t)
            fine_p, fine_pl, meas = world.advance(u_l, u_f, names)
            if not realtime and rt.min_step_s > 0:  # slow motion: nothing else changes
                time.sleep(max(0.0, tick_at + rt.min_step_s - time.monotonic()))
            step_s.append(time.monotonic() - tick_at)
            if realtime and t == 0:
                t0 = time.monotonic() - sc.dt  # tick 1 now, then every dt
            xs.append(world.x.copy())
            xls.append(world.xl.copy())
            fps.extend(fine_p)
            fpls.extend(fine_pl)
            steps = t + 1
            if not autopilot:  # what a restarted sim goes on from
                _save_checkpoint(ckpt, {
                    "run": run, "t_next": steps, "world": world, "meas": meas,
                    "landed": landed, "dead": dead, "gone_step": gone_step,
                    "gone_now": gone_now, "xs": xs, "xls": xls, "fps": fps, "fpls": fpls,
                    "landed_rec": landed_rec, "latency": latency, "tick_late": tick_late,
                    "step_s": step_s, "events": events, "last_plan": last_plan, "late": late,
                    "sent": sent})
            if progress is not None:
                progress(steps, S)
            if (landed.all() and rt.stop_when_landed) or steps == S:
                break
        if not autopilot:
            ckpt.unlink(missing_ok=True)  # the run is over: nothing to resume
    finally:
        try:
            put(wire.key_ack(run, wire.WORLD), lambda h: wire.StepAck(h, steps), steps,
                steps * sc.dt)
        finally:
            for s in subs:
                s.undeclare()
            token.undeclare()
            if autopilot:
                out_dir.mkdir(parents=True, exist_ok=True)
                world.write(out_dir / "autopilot.json")
                world.close()
    out_dir.mkdir(parents=True, exist_ok=True)
    landed_rec.append(landed_rec[-1] if landed_rec else np.zeros(len(names), bool))
    np.savez(out_dir / "sim.npz", x=np.array(xs), xl=np.array(xls), fine_p=np.array(fps),
             fine_pl=np.array(fpls), landed=np.array(landed_rec), steps=np.array(steps),
             substeps=np.array(sub),
             dead=np.array([f"{k}:{v}" for k, v in sorted(dead.items())], dtype=str),
             events=np.array(events, dtype=str), clock=np.array(rt.clock),
             latency_s=np.array(latency).reshape(-1, len(agents)),
             tick_late_s=np.array(tick_late), step_s=np.array(step_s),
             late=np.array([late[a] for a in agents]),
             rejects=np.array(
                 [inbox.rejects.count(r) for r in wire.REASONS]))
    return 0
