"""The autopilot plant (`plant.kind = "autopilot"`): the followers' true plant is a fleet of
emulated autopilots flying JSBSim quadrotors, driven only over MAVLink (by the bridge).

The boat stays on the direct model (and the same seeded disturbances); the sensors, the truth
and the metrics read the JSBSim states. The sim process owns one `AutopilotWorld` and, per step,
(1) has every vehicle send the telemetry sample of the step boundary (`report_now`), (2) after
the agents' inputs waits until every live, unlanded vehicle has accepted the target whose
`time_boot_ms` is the setpoint's stamp (the bridge's lockstep mode writes it there), then
(3) advances the fleet by dt of simulated time in `plant.substeps` slices, sampling positions.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from agents import models
from agents.config import Config
from sim.world.autopilot import AutopilotFleet
from sim.world.flightcontrol import ControlGains
from sim.world.plant import World
from sim.world.sensors import Measurements

log = logging.getLogger(__name__)

__all__ = ["MPC_GAINS", "SEA_Z_M", "AutopilotWorld"]

SEA_Z_M = -0.5  # the sea surface under the deck: a vehicle that misses the deck falls there
# The emulator's defaults are ArduCopter-like (2 m/s descent, 5 m/s^2, 0.6 rad); the MPC's
# model flies v_z down to -3 m/s, |phi|, |theta| <= 0.5 rad per axis and T in [0.5 g, 1.5 g].
# A clamp inside that envelope turns every planned descent into a tracking error, so the
# autopilot plant's limits sit just outside the model's.
MPC_GAINS = ControlGains(kp_vel=(5.0, 5.0, 5.0), max_vel_down=3.5, max_vel_up=3.0,
                         max_vel_xy=5.0, max_acc_xy=8.0, max_acc_z=5.5, max_tilt_rad=0.75)


class AutopilotWorld(World):
    """`World` whose followers are JSBSim vehicles behind emulated autopilots.

    They start where the scenario says, armed, in GUIDED, hovering. `advance` ignores the
    followers' inputs: what moves a vehicle is what its autopilot received over MAVLink.
    """

    def __init__(self, cfg: Config, rng: np.random.Generator, base_port: int,
                 signing_key: bytes | None = None) -> None:
        super().__init__(cfg, rng)
        # timed targets: the bridge's lockstep mode stamps each with the step it is due at
        self.fleet = AutopilotFleet(len(self.names), base_port, cfg.autopilot,
                                    start_enu=self.x.copy(), airborne=True, gains=MPC_GAINS,
                                    signing_key=signing_key, timed_targets=True)
        for v in self.fleet.vehicles:
            v.quad.ground_z_m = SEA_Z_M
        self.x = self.fleet.states_enu()
        self.cut: dict[int, float] = {}  # follower -> simulated time its motors were cut
        self.target_wait_ms: list[float] = []
        self.target_misses: list[str] = []  # "<agent>:<step>" targets that did not arrive
        self.modes: list[list[str]] = []
        self._set_deck()
        self._beat_at = 0.0

    def _set_deck(self) -> None:
        c = self.platform_centre()
        self.fleet.set_deck(0.0, models.boat_world_velocity(self.xl), c[:2],
                            self.cfg.platform.radius)

    def land(self, i: int) -> None:
        """Follower i declared landed: the deck's touchdown switch cuts its motors. It falls
        the last few centimetres onto what is below (the deck carries it; the sea does not)."""
        if i not in self.cut:
            self.cut[i] = self.fleet.vehicles[i].time_s
            self.landed_offset[i] = self.x[i, models.QPOS] - self.platform_centre()
            self.fleet.vehicles[i].cut_motors("Touchdown on deck: motors cut")

    def pump(self) -> None:
        """Before the clock starts: answer MAVLink and send heartbeats (wall-clock paced, no
        simulated time passes) so the bridge's start-up machines can reach STREAMING."""
        self.fleet.poll()
        now = time.monotonic()
        if now >= self._beat_at:
            self._beat_at = now + 0.2
            for v in self.fleet.vehicles:
                v.beat()

    def report(self, _tick_at: float | None = None) -> None:
        """The telemetry sample of this step boundary, from every vehicle (its simulated
        clock is the boundary's: the tick's wall time is not needed)."""
        self.fleet.poll()
        self.fleet.report_now()

    def wait_targets(self, step: int, pending: set[int], live: Callable[[int], bool],
                     timeout_s: float) -> set[int]:
        """Wait until each vehicle in `pending` accepted the target stamped (step+1)·dt.

        `live(i)` is re-checked while waiting (a follower or the bridge that dies is not
        waited for). Returns the vehicles still missing at the deadline (reported and
        counted, not fatal: their autopilots' failsafes handle them).
        """
        due = round((step + 1) * self.cfg.scenario.dt * 1000)
        t0 = time.monotonic()
        end = t0 + timeout_s
        while True:
            self.fleet.poll()
            pending = {i for i in pending if live(i)
                       and (self.fleet.vehicles[i].last_target_ms or -1) < due}
            if not pending or time.monotonic() > end:
                break
            time.sleep(0.0005)
        self.target_wait_ms.append((time.monotonic() - t0) * 1e3)
        for i in sorted(pending):
            self.target_misses.append(f"{self.names[i]}:{step}")
            log.warning("sim: step %d: %s's vehicle has no target stamped %d ms after %.1f s",
                        step, self.names[i], due, timeout_s)
        return pending

    def advance(self, u_leader: np.ndarray, u_followers: dict[int, np.ndarray],
                observers: list[str]) -> tuple[np.ndarray, np.ndarray, Measurements]:
        """One control step: the boat by RK4 (as `World`), the fleet by JSBSim, in
        `plant.substeps` slices; returns the fine positions, platform centres, measurements."""
        dt = self.cfg.scenario.dt
        h = dt / self.sub
        fine_p = np.zeros((self.sub, len(self.names), 3))
        fine_pl = np.zeros((self.sub, 3))
        meas = Measurements()
        for s in range(self.sub):
            self._boat_substep(u_leader, h)
            self.quad_dist.advance(h)  # drawn (not applied) so the sensor noise matches
            self._set_deck()
            self.fleet.advance(h)
            self.x = self.fleet.states_enu()
            self.t = (self.step_index + (s + 1) / self.sub) * dt
            fine_p[s] = self.x[:, models.QPOS]
            fine_pl[s] = self.platform_centre()
            if (s + 1) % self.meas_every == 0:
                meas.extend(self.measure(observers))
        self.step_index += 1
        self.modes.append([v.mode_name for v in self.fleet.vehicles])
        return fine_p, fine_pl, meas

    def report_json(self) -> dict:
        """What the fleet did: counters, mode changes (simulated time), target waits."""
        w = np.asarray(self.target_wait_ms, float)
        return {
            "vehicles": {n: {"counters": dict(vars(v.counters)), "armed": v.armed,
                             "mode": v.mode_name, "on_deck": v.quad.on_deck,
                             "landed": v.quad.landed,
                             "mode_log": [[round(t, 4), m] for t, m in v.mode_log],
                             "motors_cut_s": self.cut.get(i)}
                         for i, (n, v) in enumerate(zip(self.names, self.fleet.vehicles,
                                                        strict=True))},
            "target_wait_ms": {"median": float(np.median(w)) if w.size else None,
                               "p99": float(np.percentile(w, 99)) if w.size else None,
                               "max": float(w.max()) if w.size else None},
            "target_misses": self.target_misses,
            "modes": self.modes,
        }

    def write(self, path: Path) -> None:
        path.write_text(json.dumps(self.report_json(), indent=1))

    def close(self) -> None:
        self.fleet.close()
