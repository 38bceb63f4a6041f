"""The external plant (`plant.kind = "external"`): the followers are vehicles the project does
not simulate (SITL instances or real autopilots), flown by the bridge on the wall clock.

The sim keeps what a SITL has not: the boat (the direct model and its seeded disturbances),
the deck, a virtual surface at world z = 0 moving as the boat moves (``external.deck_height_m``
above the vehicles' home ground: the bridge's frame map puts it there), and the sensors. The
followers' truth is their telemetry, already in the world frame (the bridge adds each
vehicle's origin): every sample is kept with the sim's clock at its arrival, and the state of
a vehicle at an instant is read from the samples around it (:class:`TelemetryTrack`). A step
is the wall-clock interval after its tick: `advance` waits for each substep's instant and
samples every vehicle there, so the record's substep positions, the distances between
vehicles and the measurements are of the same instant for all.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import numpy as np

from agents.config import Config
from agents.layout import QPOS, QVEL
from sim.world.plant import World
from sim.world.sensors import Measurements

__all__ = ["ExternalWorld", "TelemetryTrack"]

TRACK_SAMPLES = 400  # samples kept per vehicle: 20 s at 20 Hz, far more than a step needs


class TelemetryTrack:
    """One vehicle's telemetry samples, by arrival time, and its state at any instant.

    Between two samples the state is interpolated linearly; after the newest it is flown on
    by its velocity for at most ``max_age_s`` (a sample is at most a telemetry period old
    when the instant comes), then held where it was. Pure: times are passed in.
    """

    def __init__(self, max_age_s: float, maxlen: int = TRACK_SAMPLES) -> None:
        self.max_age_s = float(max_age_s)
        self.samples: deque[tuple[float, np.ndarray]] = deque(maxlen=maxlen)
        self.received = 0
        self.out_of_order = 0

    def add(self, t: float, state: np.ndarray) -> None:
        """A sample that arrived at ``t`` (one older than the newest is counted, not kept)."""
        if self.samples and t < self.samples[-1][0]:
            self.out_of_order += 1
            return
        self.samples.append((float(t), np.asarray(state, float).copy()))
        self.received += 1

    def at(self, t: float) -> tuple[np.ndarray, float] | None:
        """The state at ``t`` and the age of the newest sample used (0 when interpolated);
        None before the first sample."""
        if not self.samples:
            return None
        newest_t, newest = self.samples[-1]
        if t >= newest_t:
            age = t - newest_t
            x = newest.copy()
            x[QPOS] = newest[QPOS] + newest[QVEL] * min(age, self.max_age_s)
            return x, age
        prev = None
        for ts, x in reversed(self.samples):
            if ts <= t:
                prev = (ts, x)
                break
            nxt = (ts, x)
        if prev is None:  # before the oldest kept: the oldest
            return self.samples[0][1].copy(), 0.0
        (t0, x0), (t1, x1) = prev, nxt
        w = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
        return x0 + w * (x1 - x0), 0.0


class ExternalWorld(World):
    """`World` whose followers are outside vehicles, known by their telemetry.

    ``clock`` and ``sleep`` are the wall clock (passed in so that tests run it on a fake one).
    Telemetry comes from the sim's subscription (:meth:`on_telemetry`, any thread).
    """

    def __init__(self, cfg: Config, rng: np.random.Generator,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        super().__init__(cfg, rng)
        self.clock, self.sleep = clock, sleep
        max_age = cfg.external.telemetry_max_age_s
        self.tracks = [TelemetryTrack(max_age) for _ in self.names]
        self.modes_now: list[str] = [""] * len(self.names)
        self._lock = threading.Lock()
        self.tick_wall: float | None = None  # the wall-clock start of this step
        self.ages: list[float] = []  # newest-sample age at every substep sample, s
        self.missing: list[str] = []  # "<agent>:<step>": no telemetry at all at that step
        self.modes: list[list[str]] = []

    def on_telemetry(self, i: int, t: float, state: np.ndarray, mode: str = "") -> None:
        """Vehicle i's telemetry sample (world frame) that arrived at ``t``."""
        with self._lock:
            self.tracks[i].add(t, state)
            self.modes_now[i] = mode

    def sync(self, t: float | None = None, counted: bool = True) -> None:
        """The followers' states at ``t`` (now by default) from their telemetry; a vehicle
        not heard from yet keeps its state. ``counted``: a sample of the run's record (its
        age and any vehicle missing are kept)."""
        t = self.clock() if t is None else t
        with self._lock:
            got = [tr.at(t) for tr in self.tracks]
        for i, g in enumerate(got):
            if g is not None:
                self.x[i] = g[0]
            if counted and g is not None:
                self.ages.append(g[1])
            elif counted:
                self.missing.append(f"{self.names[i]}:{self.step_index}")

    def pump(self) -> None:
        """Before the clock starts: the states follow the telemetry (the start phase)."""
        self.sync(counted=False)

    def report(self, tick_at: float | None = None) -> None:
        """The tick of this step: the wall-clock instant its interval begins (``tick_at``,
        the sim's schedule: a tick that goes out late still begins its step on time, so the
        steps follow one another on the sim's grid of dt), and the followers' states then."""
        self.tick_wall = self.clock() if tick_at is None else float(tick_at)
        self.sync(self.tick_wall)

    def warmup_measurements(self, observers: list[str]) -> Measurements:
        self.sync()
        return super().warmup_measurements(observers)

    def advance(self, u_leader: np.ndarray, u_followers: dict[int, np.ndarray],
                observers: list[str]) -> tuple[np.ndarray, np.ndarray, Measurements]:
        """One control step: the boat by RK4 (as `World`); the vehicles as their telemetry
        has them at each substep's instant of the step's wall-clock interval (waited for).
        The followers' inputs are not applied: what moves a vehicle is its autopilot."""
        dt = self.cfg.scenario.dt
        h = dt / self.sub
        start = self.clock() if self.tick_wall is None else self.tick_wall
        fine_p = np.zeros((self.sub, len(self.names), 3))
        fine_pl = np.zeros((self.sub, 3))
        meas = Measurements()
        for s in range(self.sub):
            self._boat_substep(u_leader, h)
            self.quad_dist.advance(h)  # drawn, not applied: the sensor noise stream as ever
            at = start + (s + 1) * h
            wait = at - self.clock()
            if wait > 0:
                self.sleep(wait)
            self.sync(at)
            self.t = (self.step_index + (s + 1) / self.sub) * dt
            fine_p[s] = self.x[:, QPOS]
            fine_pl[s] = self.platform_centre()
            if (s + 1) % self.meas_every == 0:
                meas.extend(self.measure(observers))
        self.step_index += 1
        self.tick_wall = None
        with self._lock:
            self.modes.append(list(self.modes_now))
        return fine_p, fine_pl, meas

    def report_json(self) -> dict:
        """What the telemetry was like: samples per vehicle, the sample ages, modes."""
        a = np.asarray(self.ages, float)
        return {
            "vehicles": {n: {"samples": tr.received, "out_of_order": tr.out_of_order,
                             "mode": self.modes_now[i]}
                         for i, (n, tr) in enumerate(zip(self.names, self.tracks,
                                                         strict=True))},
            "sample_age_ms": {"median": float(np.median(a) * 1e3) if a.size else None,
                              "p99": float(np.percentile(a, 99) * 1e3) if a.size else None,
                              "max": float(a.max() * 1e3) if a.size else None},
            "missing": self.missing[:100],
            "modes": self.modes,
        }

    def write(self, path: Path) -> None:
        path.write_text(json.dumps(self.report_json(), indent=1))

    def close(self) -> None:
        """Nothing to close: the vehicles are the bridge's."""
