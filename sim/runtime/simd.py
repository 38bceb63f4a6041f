"""The sim process (`rdv sim`): the world and the lockstep clock.

Per step t it publishes, in one FIFO stream, the measurements taken since the last step,
each agent's true state and the tick of t; it then waits for every agent's input of t (a
deadline reports who is missing instead of hanging), integrates the plant, and goes on. The
world is seeded and driven exactly as in the one-process runner, so a lockstep run gives the
same trajectories. A short loop over parts: the attendance (whom to wait for, what flies for
the missing: sim/runtime/attendance.py), the record and its checkpoint
(sim/runtime/sim_record.py) and the world's publisher below.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from agents import wire
from agents.bus import Bus
from agents.config import Config
from agents.follower import LEADER
from agents.layout import Group
from agents.rendezvous import follower_names
from agents.runtime.gate import report_after
from agents.runtime.inbox import (
    EXIT_ABORTED,
    STARTUP_S,
    AgentTimeoutError,
    Inbox,
    run_window,
    wait_for,
    watch_alive,
)
from agents.runtime.recovery import ASK_TIMEOUT_S, Asker, Kept, ask_after
from agents.wallclock import first_seq
from sim.runtime.attendance import Attendance
from sim.runtime.seeds import world_stream
from sim.runtime.sim_record import CHECKPOINT, SimRecord, load_checkpoint, save_checkpoint
from sim.world.plant import World
from sim.world.sensors import Measurements

log = logging.getLogger(__name__)

__all__ = ["MEAS_BATCH", "SimDaemon", "WorldPublisher", "meas_chunks", "run_sim"]

MEAS_BATCH = wire.Limits().max_samples  # samples per measurement message, at most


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


class WorldPublisher:
    """What the world puts at each tick, as the world process (sender ``sim``): every
    observer's measurements, the true states, the clock and the tick (a manifest counting
    the measurement messages sent to each agent, so no ordering across keys is assumed)."""

    def __init__(self, bus: Bus, run: str, dt: float, names: list[str],
                 horizon: int = 20) -> None:
        self.bus, self.run, self.dt, self.names = bus, run, dt, names
        self.agents = [LEADER, *names]
        self.seq = first_seq()
        self.sent = np.zeros(len(self.agents))  # measurement messages sent to each agent
        self.step_puts: list[tuple[str, bytes]] = []  # this tick's messages, to send again
        # the last ticks' messages (a horizon's worth): an agent whose session lost some in a
        # gap (its lease ran out under load) is sent those after its last input again
        self.history: deque[tuple[int, list[tuple[str, bytes]]]] = deque(maxlen=horizon + 1)
        self.resent = 0
        self.kept = Kept()  # the last ticks' messages and the end, served when asked
        bus.prepare([wire.key_meas(run, o) for o in names]
                    + [wire.key_truth(run, a) for a in self.agents]
                    + [wire.key_clock(run), wire.key_ack(run, wire.WORLD),
                       wire.key_manifest(run, wire.WORLD)])

    def put(self, key: str, make: Callable[[wire.Header], wire.Message], step: int,
            stamp: float) -> None:
        data = wire.encode(make(wire.Header(wire.WORLD, self.seq, step, float(stamp))))
        self.bus.put(key, data)
        self.step_puts.append((key, data))
        self.kept.add(step, key, data)
        self.seq += 1

    def again(self, since: int) -> int:
        """Put the messages of the ticks from ``since`` on once more (those kept), byte for
        byte, in order (a receiver that lost one takes it, the others ignore the copy); how
        many."""
        n = 0
        for step, puts in self.history:
            if step >= since:
                for key, data in puts:
                    self.bus.put(key, data)
                n += len(puts)
        return n

    def tick(self, t: int, meas: Measurements, world: World) -> None:
        run, stamp = self.run, t * self.dt
        self.step_puts = []
        self.history.append((t, self.step_puts))
        # one message per observer (more only past MEAS_BATCH samples: a long warm-up): the
        # step's samples grouped by target, the leader first, each group oldest first
        for obs, groups in meas.by_observer(LEADER).items():
            for chunk in meas_chunks(groups):
                newest = max(float(st[-1]) for _, _, st in chunk)
                self.put(wire.key_meas(run, obs),
                         lambda h, c=chunk: wire.Measurement.of_groups(h, c), t, newest)
                self.sent[self.agents.index(obs)] += 1
        self.put(wire.key_truth(run, LEADER), lambda h: wire.Truth(h, "leader", world.xl), t,
                 stamp)
        for i, n in enumerate(self.names):
            self.put(wire.key_truth(run, n),
                     lambda h, i=i: wire.Truth(h, "follower", world.x[i]), t, stamp)
        self.put(wire.key_clock(run), lambda h: wire.Clock(h, self.dt), t, stamp)
        self.put(wire.key_manifest(run, wire.WORLD),
                 lambda h: wire.Manifest(h, -1, self.sent.copy()), t, stamp)

    def end(self, steps: int) -> None:
        """The run is over (the agents and the shaper stop on it)."""
        self.put(wire.key_ack(self.run, wire.WORLD), lambda h: wire.StepAck(h, steps), steps,
                 steps * self.dt)


def _make_world(cfg: Config, out_dir: Path) -> World:
    """The world of the run's plant: the autopilot plant's fleet on the configured ports,
    signed if asked; the external plant's boat and deck; else the direct plant."""
    if cfg.plant.kind == "external":
        from sim.world.external_plant import ExternalWorld

        return ExternalWorld(cfg, world_stream(cfg.scenario.seed))
    if cfg.plant.kind != "autopilot":
        return World(cfg, world_stream(cfg.scenario.seed))
    from bridge.mavlink.signing import KEY_FILE, load_signing_key
    from sim.world.autopilot_plant import AutopilotWorld

    ap = cfg.autopilot
    if ap.base_port == 0:
        raise ValueError("plant.kind=autopilot: autopilot.base_port is 0 (the launcher picks "
                         "the ports and passes them; give one when starting rdv sim alone)")
    key = load_signing_key(out_dir / KEY_FILE) if ap.signing else None
    return AutopilotWorld(cfg, world_stream(cfg.scenario.seed), ap.base_port, key)


class SimDaemon:
    """The world process of a run: its world, its parts and its loop."""

    def __init__(self, cfg: Config, bus: Bus, run: str, out_dir: Path, timeout_s: float = 60.0,
                 progress: Callable[[int, int], None] | None = None) -> None:
        sc, rt = cfg.scenario, cfg.runtime
        self.cfg, self.run_id, self.out_dir = cfg, run, out_dir
        self.timeout_s, self.progress = timeout_s, progress
        self.names = follower_names(sc.followers)
        self.agents = [LEADER, *self.names]
        self.autopilot = cfg.plant.kind == "autopilot"
        # autopilot or external: vehicles flown through the bridge, not stepped by a model
        self.flown = cfg.plant.kind != "direct"
        self.external = cfg.plant.kind == "external"
        self.realtime = rt.clock == "realtime"
        self.world = _make_world(cfg, out_dir)
        # the sim is the clock: no genuine input is of a step past the one it collects
        self.inbox = Inbox(window=run_window(cfg), ahead=0)
        self.subs: list[Any] = [bus.subscribe(wire.any_input(run), self.inbox)]
        self.alive, watch = watch_alive(bus, run, self.inbox)
        self.subs.append(watch)
        if self.external:  # the followers' truth: their vehicles' telemetry
            from sim.runtime.external import TelemetryFeed

            self.subs.append(TelemetryFeed(bus, run, self.world))
        self.pub = WorldPublisher(bus, run, sc.dt, self.names, sc.horizon)
        self.subs.append(self.pub.kept.serve(bus, run, wire.WORLD))
        self.asker = Asker(bus, run, self.inbox.recover)
        self.token = bus.declare_token(wire.key_alive(run, wire.WORLD))
        self.att = Attendance(self.names, self.realtime, self.cfg.scenario.dt)
        self.rec = SimRecord(self.world.x, self.world.xl, self.world.platform_centre())
        self.need = set(self.agents) | ({wire.SHAPER} if rt.shaper else set()) \
            | ({wire.BRIDGE} if self.flown else set())
        self.ckpt = out_dir / CHECKPOINT

    def run(self) -> int:
        """Serve the run to its end; write the record to out_dir/sim.npz on every exit path
        (a step that cannot complete ends the run as aborted, naming what it lacked: 0, or
        EXIT_ABORTED)."""
        ended, rc, signalled = "", 0, False
        try:
            self._wait_up()
            meas, landed, t_start = self._begin()
            self._loop(meas, landed, t_start)
            if not self.flown:
                self.ckpt.unlink(missing_ok=True)  # the run is over: nothing to resume
        except AgentTimeoutError as exc:
            ended, rc = str(exc), EXIT_ABORTED
            log.error("sim: the run is aborted after %d steps: %s", self.rec.steps, exc)
        except KeyboardInterrupt:  # whoever stopped it (the launcher) knows why: not said here
            signalled = True
            log.warning("sim: stopped by a signal after %d steps", self.rec.steps)
            raise
        finally:
            try:
                self.pub.end(self.rec.steps)
                if not signalled:
                    self._linger()
            finally:
                for s in self.subs:
                    s.undeclare()
                self.token.undeclare()
                if self.flown:
                    self.out_dir.mkdir(parents=True, exist_ok=True)
                    self.world.write(self.out_dir / f"{self.cfg.plant.kind}.json")
                    self.world.close()
                self._write(ended)
        return rc

    def _linger(self) -> None:
        """The world's end is kept and served a while after it is put, since a process that
        lost it asks for it: until the agents and the shaper are gone (at once in a clean
        run), at most three asks' time."""
        others = self.need - {wire.BRIDGE, wire.WORLD}
        end = time.monotonic() + 3 * ask_after(self.timeout_s) + ASK_TIMEOUT_S
        while others & self.alive and time.monotonic() < end:
            time.sleep(0.01)

    def _write(self, ended: str) -> None:
        att = self.att
        self.rec.write(self.out_dir / "sim.npz", len(self.agents), self.cfg.plant.substeps,
                       self.cfg.runtime.clock, att.dead, att.events,
                       [att.late[a] for a in self.agents], self.inbox.rejects, ended,
                       self.inbox.refused(), self.pub.resent,
                       {**self.asker.counts(), "answered": self.pub.kept.answered})

    def _wait_up(self) -> None:
        """Until every process of the run is up; the bridge is once its links stream, so
        the autopilots are answered meanwhile."""
        up_s = max(self.timeout_s, STARTUP_S)
        if not self.flown:
            wait_for(lambda: self.need <= self.alive, up_s, "every process to come up")
            return
        end_up = time.monotonic() + up_s
        while not self.need <= self.alive:
            if time.monotonic() > end_up:
                raise AgentTimeoutError(f"timed out after {up_s} s waiting for "
                                        f"{', '.join(sorted(self.need - self.alive))} to come up")
            self.world.pump()
            time.sleep(0.005)

    def _begin(self) -> tuple[Measurements, np.ndarray, int]:
        """The first step's measurements, who has landed and the first step: the run's start,
        or (a restarted sim) on from the last step its killed life completed."""
        resume = None if self.flown else load_checkpoint(self.ckpt, self.run_id)
        if resume is None:
            if self.external:  # the vehicles are at their starts: the record begins there
                self.world.sync()
                self.rec = SimRecord(self.world.x, self.world.xl, self.world.platform_centre())
            meas = self.world.warmup_measurements(self.names)
            meas.extend(self.world.measure(self.names))
            return meas, np.zeros(len(self.names), bool), 0
        self.world = resume["world"]
        t_start = resume["t_next"]
        self.inbox.ledger.advance(t_start)
        self.rec.restore(resume, t_start)
        self.att.restore(resume)
        self.pub.sent[:] = resume["sent"]
        self.att.events.append(f"sim:resumed:{t_start}")
        log.warning("sim: resuming the run at step %d from its checkpoint", t_start)
        return resume["meas"], resume["landed"], t_start

    def _loop(self, meas: Measurements, landed: np.ndarray, t_start: int) -> None:
        sc, rt = self.cfg.scenario, self.cfg.runtime
        t0 = time.monotonic() + 0.1 - t_start * sc.dt
        for t in range(t_start, sc.max_steps):
            if self.realtime:
                tick_at = t0 + t * sc.dt
                time.sleep(max(0.0, tick_at - time.monotonic()))
                self.rec.tick_late.append(time.monotonic() - tick_at)
            else:
                tick_at = time.monotonic()
            meas = self._step(t, tick_at, meas, landed)
            if self.realtime and t == 0:
                t0 = time.monotonic() - sc.dt  # tick 1 now, then every dt
            if not self.flown:  # what a restarted sim goes on from
                save_checkpoint(self.ckpt, {
                    "run": self.run_id, "t_next": self.rec.steps, "world": self.world,
                    "meas": meas, "landed": landed, "sent": self.pub.sent,
                    **self.rec.state(), **self.att.state()})
            if self.progress is not None:
                self.progress(self.rec.steps, sc.max_steps)
            if (landed.all() and rt.stop_when_landed) or self.rec.steps == sc.max_steps:
                return

    def _step(self, t: int, tick_at: float, meas: Measurements,
              landed: np.ndarray) -> Measurements:
        """Step t: tick, the agents' inputs, the world advanced; the step's measurements."""
        world, att, names = self.world, self.att, self.names
        self.inbox.ledger.advance(t)  # before its tick: the inputs of t may come from now on
        if self.flown:
            world.report(tick_at)  # the vehicles' telemetry of this step boundary
            att.bridge_check(t, self.alive)
        self.pub.tick(t, meas, world)
        inputs, arrived, end = self._collect(t, tick_at)
        self.rec.latency.append(np.array([arrived.get(a, np.nan) for a in self.agents]))
        for i, n in enumerate(names):
            if n in inputs and inputs[n].landed:
                world.land(i)
                landed[i] = True
        self.rec.landed_rec.append(landed.copy())
        if self.autopilot:
            self._wait_targets(t, inputs, landed, end)
        fc = self.cfg.follower
        xs = self.rec.xs
        u_f = {i: att.follower_input(i, t, inputs, world.x[i], world.qp, fc,
                                     lambda s, i=i: xs[s][i])
               for i in range(len(names)) if not landed[i]}
        u_l = inputs[LEADER].u if LEADER in inputs else att.stand_in(LEADER, t, None,
                                                                     world.qp, fc)
        fine_p, fine_pl, meas = world.advance(u_l, u_f, names)
        min_step = self.cfg.runtime.min_step_s
        if not self.realtime and min_step > 0:  # slow motion: nothing else changes
            time.sleep(max(0.0, tick_at + min_step - time.monotonic()))
        self.rec.step_s.append(time.monotonic() - tick_at)
        self.rec.add_step(world.x, world.xl, fine_p, fine_pl)
        return meas

    def _collect(self, t: int, tick_at: float) -> tuple[dict[str, wire.Input],
                                                          dict[str, float], float]:
        """Step t's inputs (and when each came, s after the tick) until every agent waited
        for has sent one, or (realtime) the deadline; the deadline too."""
        sc, rt = self.cfg.scenario, self.cfg.runtime
        inputs: dict[str, wire.Input] = {}
        arrived: dict[str, float] = {}
        # step 0 is the initialisation (every follower's first, cold solve): the realtime
        # clock starts once it is done, as a mission starts once planned
        end = tick_at + (rt.deadline_frac * sc.dt if self.realtime and t > 0
                         else self.timeout_s)
        report_at = tick_at + report_after(self.timeout_s)
        ask_at = tick_at + ask_after(self.timeout_s)
        while True:
            self.att.update(t, self.alive, inputs)
            if self.att.complete(inputs):
                return inputs, arrived, end
            if not self.realtime and time.monotonic() > ask_at:  # late inputs: asked for
                ask_at = time.monotonic() + ask_after(self.timeout_s)
                for a in self.att.missing(inputs):
                    if a in self.alive:
                        self.asker.ask(a, t, [wire.key_input(self.run_id, a)])
            if not self.realtime and time.monotonic() > report_at:  # who it waits for
                report_at = time.monotonic() + report_after(self.timeout_s)
                # in case some were lost on their way: from the oldest step one of those it
                # waits for, or of those back after their lease ran out, has not answered
                missing = self.att.missing(inputs)
                behind = set(missing) | (self.att.gone_now & self.alive)
                since = min((self.att.heard_up_to(a) + 1 for a in behind), default=t)
                n = self.pub.again(since)  # the ticks after their last inputs, again
                self.pub.resent += n
                log.warning("sim: step %d still waiting for the input of %s; ticks %d..%d "
                            "sent again (%d messages)", t, ", ".join(missing), since, t, n)
            if LEADER not in self.alive:
                raise AgentTimeoutError(f"sim: step {t}: the leader is gone")
            wait = min(0.05, end - time.monotonic())
            try:
                if wait <= 0:
                    raise queue.Empty
                _, msg = self.inbox.q.get(timeout=wait)
            except queue.Empty as exc:
                if time.monotonic() < end:
                    continue
                if self.realtime:
                    return inputs, arrived, end  # the deadline: the missing are stood in for
                raise AgentTimeoutError(f"sim: step {t}: no input from "
                                        f"{', '.join(self.att.missing(inputs))} within "
                                        f"{self.timeout_s} s") from exc
            if self.att.heard(msg, t):
                inputs[msg.header.sender] = msg
                arrived[msg.header.sender] = time.monotonic() - tick_at

    def _wait_targets(self, t: int, inputs: dict, landed: np.ndarray, end: float) -> None:
        """This step's setpoints reach the autopilots first: the vehicles fly the step in one
        slice from here, and a setpoint still on its way would otherwise wait a whole step, a
        delay no continuous autopilot has. On the wall clock only until the deadline: those
        late fly the last one."""
        names = self.names
        pending = {i for i, n in enumerate(names) if not landed[i] and n in inputs}
        self.world.wait_targets(t, pending, lambda i: names[i] in self.alive
                                and wire.BRIDGE in self.alive,
                                max(0.0, end - time.monotonic()) if self.realtime
                                else min(self.timeout_s, 10.0))


def run_sim(cfg: Config, bus: Bus, run: str, out_dir: Path, timeout_s: float = 60.0,
            progress: Callable[[int, int], None] | None = None) -> int:
    """Serve the world of a run until its end; write out_dir/sim.npz."""
    return SimDaemon(cfg, bus, run, out_dir, timeout_s, progress).run()
