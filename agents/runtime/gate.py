"""When an agent's step may run: the step gate.

Per step t an agent waits for the sim's measurements, its true state and the tick of t (one
FIFO stream from the sim, whose tick counts the measurement messages sent to each agent), and
for the shaper's manifest "everything due at t delivered" (one FIFO stream from the shaper,
after the delivered plans, counting the copies sent to each follower); at t = 0 a follower
also waits for the handshake of every follower before it (the sequential first iteration).
Without a shaper it waits for every live agent's plan of t-1. On the realtime clock it steps
on the newest tick with whatever has arrived. Under the autopilot plant a follower also waits
a while for its vehicle's telemetry sample of the step boundary.

A restarted agent joins a run under way (its first tick is past 0): the sim's and the
shaper's counts run from the start of the run, so their baselines are taken from the first
manifests it hears (and again from a restarted shaper's first). After the shaper's or the
sim's restart, a lockstep step that lacks only copies the shaper counted goes on without them
once nothing has been heard for COPIES_STALL_S.

Pure bookkeeping: the time (CLOCK_MONOTONIC s) is passed in; the daemon does the I/O.
"""

from __future__ import annotations

import logging

import numpy as np

from agents import wire
from agents.config import Config
from agents.follower import LEADER
from agents.rendezvous import follower_names
from agents.runtime.liveness import Liveness
from agents.runtime.recovery import ask_after

log = logging.getLogger(__name__)

__all__ = ["COPIES_STALL_S", "IDLE_TIMEOUTS", "SEQUENTIAL_WAIT_S", "TELEMETRY_WAIT_RT_FRAC",
           "TELEMETRY_WAIT_S", "WAIT_REPORT_S", "StepGate", "report_after"]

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
# between steps an agent waits this many step timeouts for the world's next tick: the sim,
# which waits one for the inputs, is the one to end a stalled run and name who stalled
IDLE_TIMEOUTS = 2
# lockstep, after the shaper's or the router's (the sim's) life changed: a step that lacks
# only plan copies the shaper counted, with nothing heard for this long since, goes on
# without them
COPIES_STALL_S = 2.0


def report_after(timeout_s: float) -> float:
    """How long a step waits before it logs what it lacks: before a third of the step
    timeout, so that the line is there when the sim's deadline ends the run."""
    return min(WAIT_REPORT_S, timeout_s / 3)


class StepGate:
    """The readiness of one agent's next step, from the messages it was handed."""

    def __init__(self, cfg: Config, name: str, live: Liveness, use_telemetry: bool) -> None:
        sc = cfg.scenario
        self.name, self.live, self.use_telemetry = name, live, use_telemetry
        self.dt = sc.dt
        self.names = follower_names(sc.followers)
        self.is_leader = name == LEADER
        self.order = -1 if self.is_leader else self.names.index(name)
        self.others = [a for a in [LEADER, *self.names] if a != name]
        self.realtime = cfg.runtime.clock == "realtime"
        self.shaper = cfg.runtime.shaper
        self.sequential = cfg.comm.sequential_first
        # what arrived for the steps to come
        self.truth: dict[int, np.ndarray] = {}
        self.telemetry: dict[int, np.ndarray] = {}  # the first sample of each step boundary
        self.latest_tel: np.ndarray | None = None  # realtime: the newest sample is the state
        self.meas: list[wire.Measurement] = []
        self.plans: list[wire.Trajectory] = []
        self.heard: dict[str, int] = {}  # the newest plan step heard from each agent
        # the counts: measurement messages (the world's tick), plan copies (the shaper's
        # manifests: step -> copies sent to me by then; handshake j -> the same)
        self.n_meas, self.tick_meas, self.received = 0, 0, 0
        self.ready: dict[int, int] = {}
        self.hs_done: dict[int, int] = {}
        self.tick: int | None = None
        self.tick_seen = 0.0
        self.last_step, self.skipped = -1, 0
        # a restart: the step it joined at, and the counts sent before it was here
        self.first_heard = False
        self.rejoin_t0: int | None = None
        self.meas_before: int | None = None
        self.copies_before: int | None = None

    # ------------------------------------------------------------------ what arrives

    def on_first_manifest(self, msg: wire.Manifest) -> None:
        if self.first_heard:
            return
        self.first_heard = True
        if msg.header.step > 0:
            self.rejoin_t0 = msg.header.step
            log.warning("%s: joining a run under way at step %d (restarted)", self.name,
                        msg.header.step)

    def on_telemetry(self, msg: wire.Telemetry) -> None:
        k = round(msg.vehicle_time_s / self.dt)
        self.latest_tel = msg.state
        if abs(msg.vehicle_time_s - k * self.dt) < 5e-4 and k not in self.telemetry \
                and k > self.last_step:
            self.telemetry[k] = msg.state  # the first sample of the step boundary

    def on_plan(self, msg: wire.Trajectory) -> None:
        self.plans.append(msg)
        self.received += 1
        who = msg.header.sender
        self.live.heard_from(who)
        self.heard[who] = max(self.heard.get(who, -1), msg.header.step)

    def on_tick(self, msg: wire.Manifest, now: float) -> None:
        """The world's tick: step ``msg.header.step`` begins."""
        if self.tick is None or msg.header.step > self.tick:
            self.tick_seen = now
            self._overtaken(msg.header.step)
        self.tick, self.tick_meas = msg.header.step, int(msg.totals[self.order + 1])
        if self.rejoin_t0 is not None and self.meas_before is None:
            self.meas_before = self.tick_meas - self.n_meas  # those sent before I was here

    def _overtaken(self, step: int) -> None:
        # In lockstep the world ticks again only once it has my input, unless it saw me gone
        # (my session's lease ran out, frozen or starved): then it went on without my step,
        # and the measurements it counted for that step, put while I was cut off, are
        # written off rather than waited for, or I would never step again.
        if self.realtime or self.tick is None or self._meas() >= self.tick_meas:
            return
        short = self.tick_meas - self._meas()
        self.meas_before = (self.meas_before or 0) + short
        log.warning("%s: the world went on to step %d without my step %d; %d measurement "
                    "message(s) it counted never came and are not waited for", self.name, step,
                    self.tick, short)

    def on_deliveries(self, msg: wire.Manifest, shaper_restarted: bool) -> None:
        """The shaper's manifest; ``shaper_restarted``: its first after its token came back
        (its counts start again from 0)."""
        mine = 0 if self.is_leader else int(msg.totals[self.order])
        if (self.rejoin_t0 is not None and self.copies_before is None) or shaper_restarted:
            self.copies_before = mine - self.received
        if self.is_leader:
            return  # it waits for no copies
        if msg.handshake < 0:
            self.ready[msg.header.step] = mine
        else:
            self.hs_done[msg.handshake] = mine

    # ------------------------------------------------------------------ readiness

    def _copies(self) -> int:
        return self.received + (self.copies_before or 0)

    def _meas(self) -> int:
        return self.n_meas + (self.meas_before or 0)

    def _before_me_heard(self) -> bool:
        return all(self.heard.get(n, -1) >= 0 for n in self.names[:self.order])

    def _lockstep_ready(self, t: int) -> bool:
        if self.shaper:  # everything the shaper says it sent for this step has arrived
            if t not in self.ready or self._copies() < self.ready[t]:
                return False
            before = range(self.order)
            return not (t == 0 and self.sequential) or (
                all(j in self.hs_done for j in before)
                and self.received >= max((self.hs_done[j] for j in before), default=0))
        if t == 0:  # the sequential first iteration: the followers before me
            return not self.sequential or self._before_me_heard()
        live = self.live
        return all(self.heard.get(a, -1) >= t - 1 for a in self.others
                   if a in live.alive and a not in live.back_pending)

    def ready_now(self, now: float) -> bool:
        """Whether the pending tick's step may run now."""
        t = self.tick
        if t is None or t not in self.truth:
            return False
        waited = now - self.tick_seen
        if (self.use_telemetry and t not in self.telemetry and not self.live.bridge_gone
                and waited < (TELEMETRY_WAIT_RT_FRAC * self.dt if self.realtime
                              else TELEMETRY_WAIT_S)):
            return False
        if self.realtime:
            if (t == 0 and self.sequential and not self.is_leader
                    and waited < SEQUENTIAL_WAIT_S and not self._before_me_heard()):
                return False  # the untimed first step: the followers before me plan first
            # the measurements counted by the tick, or a quarter period for them
            return self._meas() >= self.tick_meas or waited > 0.25 * self.dt
        if self._meas() < self.tick_meas:
            return False
        return self.is_leader or self._lockstep_ready(t)

    def settle(self, now: float, last_msg: float) -> None:
        """After a batch: drop a tick that is past, and after a restart give up copies that
        cannot come any more."""
        if self.tick is not None and self.tick <= self.last_step:
            self.tick = None  # an old tick heard again after a reconnect
        if self.realtime and self.tick is not None \
                and max(self.heard.values(), default=-1) > self.tick:
            # waking from a freeze, the backlog can hand over an old tick together with
            # plans of later steps: that tick is past (the world stood in for it), so
            # wait for a current one rather than plan from stale data
            self.tick = None
        if (not self.ready_now(now) and self.shaper and not self.realtime
                and self.live.lives_changed and self.tick is not None
                and self.tick in self.ready
                and now - max(last_msg, self.live.changed_at) > COPIES_STALL_S):
            self._skip_lost_copies(now)

    def _skip_lost_copies(self, now: float) -> None:
        # The baseline of the shaper's counts is taken from its first manifest after its
        # token came back; copies put while the router was gone are lost, and a callback
        # thread can hand over a copy ahead of that manifest. Either leaves the count short
        # for good while the whole fleet waits: go on without them.
        short = self.ready[self.tick] - self._copies()
        if short <= 0:
            return
        self.copies_before = (self.copies_before or 0) + short
        if self.ready_now(now):
            log.warning("%s: step %d: %d plan copies the shaper counted never came (its or "
                        "the router's restart); going on without them", self.name, self.tick,
                        short)
        else:
            self.copies_before -= short  # something else is missing: wait for it

    def lacking(self) -> str:
        """What a stalled step is waiting for, from whom, in words (then the counts)."""
        t = self.tick
        missing = []
        if t not in self.truth:
            missing.append(f"its truth of step {t} from {wire.WORLD}")
        if self._meas() < self.tick_meas:
            missing.append(f"{self.tick_meas - self._meas()} measurement message(s) from "
                           f"{wire.WORLD}")
        if self.shaper and not self.is_leader and not self.realtime:
            if t not in self.ready:
                missing.append(f"the manifest of step {t} from {wire.SHAPER}")
            elif self._copies() < self.ready[t]:
                missing.append(f"{self.ready[t] - self._copies()} plan copies "
                               f"from {wire.SHAPER}")
        return (f"{'; '.join(missing) or 'nothing counted'} (truth {t in self.truth}, "
                f"measurements {self._meas()}/{self.tick_meas}, copies "
                f"{self._copies()}/{self.ready.get(t)}, rejoin t0 {self.rejoin_t0}, meas before "
                f"{self.meas_before}, copies before {self.copies_before})")

    def asks(self, run: str) -> list[tuple[str, int, list[str]]]:
        """Whom to ask for what while a lockstep step waits, as (process, from step, keys):
        between two steps the world's next tick or its end, within one what the step lacks
        (the world's truth and measurements, the shaper's manifest and copies, or without a
        shaper the plans it waits for)."""
        me, world = self.name, wire.WORLD
        mine = [wire.key_truth(run, me)] + ([] if self.is_leader else [wire.key_meas(run, me)])
        t = self.tick
        if t is None:
            return [(world, self.last_step + 1, [wire.key_manifest(run, world), *mine,
                                                  wire.key_ack(run, world)])]
        out = []
        if t not in self.truth or self._meas() < self.tick_meas:
            out.append((world, t, mine))
        if self.is_leader or self._lockstep_ready(t):
            return out
        if self.shaper:
            return [*out, (wire.SHAPER, t, [wire.key_manifest(run, wire.SHAPER),
                                            wire.links_to(run, me)])]
        want = self.names[:self.order] if t == 0 else self.others
        live = self.live
        return out + [(a, max(t - 1, 0), [wire.key_traj(run, a)]) for a in want
                      if a in live.alive and self.heard.get(a, -1) < max(t - 1, 0)]

    # ------------------------------------------------------------------ the step

    def take(self) -> tuple[int, np.ndarray, np.ndarray | None]:
        """Step t's (ready) data: t, the sim's true state and, under the autopilot plant, the
        vehicle's telemetry sample of the step boundary (None: none came)."""
        t = self.tick
        self.tick = None
        if self.last_step >= 0 and t > self.last_step + 1:
            self.skipped += t - self.last_step - 1
            log.warning("%s: skipped steps %d..%d (frozen or late)", self.name,
                        self.last_step + 1, t - 1)
        self.last_step = t
        x = self.truth.pop(t)
        for old in [k for k in self.truth if k < t]:
            del self.truth[old]
        x_tel = None
        if self.use_telemetry:
            x_tel = self.telemetry.pop(t, self.latest_tel if self.realtime else None)
            for old in [k for k in self.telemetry if k < t]:
                del self.telemetry[old]
        return t, x, x_tel

    def take_measurements(self) -> list[wire.Measurement]:
        meas, self.meas = self.meas, []
        return meas

    def usable_plans(self, t: int) -> list[wire.Trajectory]:
        """The plans step t may use, taken out: a plan of a later step than mine waits for
        that step (a plan is never taken from the future of the step it is used in); in
        lockstep without a shaper, what the ideal network delivers by t, no more."""
        early = (set(self.names[:self.order]) if t == 0 and self.sequential
                 and not (self.shaper or self.realtime) else set())
        usable: list[wire.Trajectory] = []
        later: list[wire.Trajectory] = []
        for p in self.plans:
            if self.shaper or self.realtime:
                now = p.header.step <= t
            else:
                now = p.header.step < t or p.header.sender in early
            (usable if now else later).append(p)
        self.plans = later
        return usable

    # ------------------------------------------------------------------ waiting

    def wait_s(self, timeout_s: float, startup_s: float) -> float:
        """How long to wait for the next message: a pending tick wakes the loop now and then,
        so that a late message is asked for, and a stalled step reported with what it lacks,
        before the timeout ends it."""
        if self.tick is None:  # the world's next tick: the sim ends a stalled run first;
            if self.last_step < 0:  # in lockstep, woken now and then to ask for it
                return max(timeout_s, startup_s)
            return IDLE_TIMEOUTS * timeout_s if self.realtime else ask_after(timeout_s)
        if self.realtime:
            return 0.01
        if self.use_telemetry:
            return 0.05
        return min(ask_after(timeout_s),
                   COPIES_STALL_S if self.live.lives_changed else WAIT_REPORT_S)

    def keeps_waiting(self, now: float, last_msg: float, timeout_s: float) -> bool:
        """Whether nothing heard for a while is still worth waiting out (a tick is pending,
        and the timeout has not passed since it, or since the last message)."""
        if self.tick is None:
            return (not self.realtime and self.last_step >= 0
                    and now - last_msg < IDLE_TIMEOUTS * timeout_s)
        if self.realtime:
            return True
        return now - (self.tick_seen if self.use_telemetry else last_msg) < timeout_s

    def idle(self) -> bool:
        """Between two lockstep steps, the last one done: waiting for the world's tick."""
        return self.tick is None and self.last_step >= 0 and not self.realtime
