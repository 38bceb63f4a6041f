"""Run a fleet of emulated autopilots at wall-clock pace for external MAVLink clients.

    python -m sim.runtime.autopilotd --vehicles 3 --base-port 14560 --out 127.0.0.1:14550

Vehicle i listens on udpin:127.0.0.1:<base_port + 10 i> with system id i + 1, facing north
(``--heading``) as an ArduCopter SITL starts; with ``--out`` every vehicle also sends its
stream to a ground station listening there from the start. Stops cleanly (sockets closed) on
SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from agents.config import AutopilotCfg
from sim.world.autopilot import AutopilotFleet
from sim.world.quadrotor import Home

log = logging.getLogger(__name__)

__all__ = ["MainConfig", "main", "parse_args", "run"]


@dataclass(frozen=True)
class MainConfig:
    """What the daemon runs: the fleet, its settings and an optional moving deck."""

    vehicles: int
    base_port: int
    settings: AutopilotCfg
    origin: Home
    signing_key: bytes | None = None
    start_enu: tuple[tuple[float, float, float], ...] | None = None
    heading_deg: float = 0.0  # compass heading at start (0: north, as SITL's --home)
    speedup: float = 1.0  # simulated seconds per wall-clock second (as SITL's --speedup)
    deck: tuple[float, float, float, float, float, float] | None = None  # h, vx, vy, cx, cy, r
    max_step_s: float = 0.05


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n or not all(np.isfinite(vals)):
        raise ValueError(f"{what} needs {n} finite comma-separated numbers, got {text!r}")
    return vals


def parse_args(argv: Sequence[str] | None = None) -> MainConfig:
    """Command line -> MainConfig (argparse errors exit with status 2)."""
    ap = argparse.ArgumentParser(prog="python -m sim.runtime.autopilotd", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vehicles", type=int, default=1)
    ap.add_argument("--base-port", type=int, default=14550)
    # the autopilot section's knobs (agents/config.py: defaults and allowed ranges)
    ap.add_argument("--rate-hz", type=float, default=None, help="autopilot.rate_hz")
    ap.add_argument("--telemetry-hz", type=float, default=None, help="autopilot.telemetry_hz")
    ap.add_argument("--origin", default="43.0,10.0,0.0", help="EKF origin lat,lon,alt_m")
    ap.add_argument("--home-enu", action="append", default=None, metavar="X,Y,Z",
                    help="start position of a vehicle in ENU m (repeat once per vehicle)")
    ap.add_argument("--deck", default=None, metavar="H,VX,VY,CX,CY,R",
                    help="a moving deck: height, velocity, initial centre, radius (m, m/s)")
    ap.add_argument("--setpoint-timeout", type=float, default=None,
                    help="autopilot.setpoint_timeout_s")
    ap.add_argument("--gcs-timeout", type=float, default=None, help="autopilot.gcs_timeout_s")
    ap.add_argument("--fence-radius", type=float, default=None, help="autopilot.fence_radius_m")
    ap.add_argument("--fence-alt", type=float, default=None, help="autopilot.fence_alt_max_m")
    ap.add_argument("--heading", type=float, default=0.0, metavar="DEG",
                    help="every vehicle's compass heading at start (0: north, as SITL)")
    ap.add_argument("--out", default=None, metavar="HOST:PORT",
                    help="autopilot.gcs_out: also send every vehicle's stream there from the "
                         "start, for a listening ground station (as SITL's --out)")
    ap.add_argument("--speedup", type=float, default=1.0,
                    help="simulated seconds per wall-clock second, 0.1-10 (as SITL's)")
    ap.add_argument("--signing-key", default=None, help="64 hex digits (32-byte key)")
    ap.add_argument("--log-level", default="INFO")
    a = ap.parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(name)s %(message)s")
    try:
        if not 1 <= a.vehicles <= 32:
            raise ValueError(f"--vehicles {a.vehicles} must be in [1, 32]")
        if not (a.base_port >= 1024 and a.base_port + 10 * (a.vehicles - 1) <= 65535):
            raise ValueError(f"--base-port {a.base_port} leaves no room for the vehicles")
        key = bytes.fromhex(a.signing_key) if a.signing_key else None
        if key is not None and len(key) != 32:
            raise ValueError("--signing-key must be 64 hex digits (32 bytes)")
        given = {"rate_hz": a.rate_hz, "telemetry_hz": a.telemetry_hz,
                 "setpoint_timeout_s": a.setpoint_timeout, "gcs_timeout_s": a.gcs_timeout,
                 "fence_radius_m": a.fence_radius, "fence_alt_max_m": a.fence_alt,
                 "gcs_out": a.out}
        settings = AutopilotCfg(**{k: v for k, v in given.items() if v is not None})
        lat, lon, alt = _floats(a.origin, 3, "--origin")
        origin = Home(lat, lon, alt)
        start = None
        if a.home_enu:
            if len(a.home_enu) != a.vehicles:
                raise ValueError(f"--home-enu given {len(a.home_enu)} times for {a.vehicles}"
                                 " vehicles")
            start = tuple(_floats(s, 3, "--home-enu") for s in a.home_enu)
        deck = _floats(a.deck, 6, "--deck") if a.deck else None
        if not math.isfinite(a.heading):
            raise ValueError(f"--heading {a.heading} must be finite")
        if not 0.1 <= a.speedup <= 10.0:
            raise ValueError(f"--speedup {a.speedup} must be in [0.1, 10]")
    except ValueError as e:
        ap.error(str(e))
    return MainConfig(a.vehicles, a.base_port, settings, origin, key, start,  # type: ignore[arg-type]
                      a.heading, a.speedup, deck)


def run(cfg: MainConfig, should_stop: Callable[[], bool]) -> int:
    """Drive the fleet at real time until `should_stop()`; returns an exit status."""
    psi = math.pi / 2.0 - math.radians(cfg.heading_deg)  # ENU yaw of that compass heading
    points = cfg.start_enu or tuple((3.0 * i, 0.0, 0.0) for i in range(cfg.vehicles))
    start = [np.array([*p, 0.0, 0.0, 0.0, 0.0, 0.0, psi]) for p in points]
    with AutopilotFleet(cfg.vehicles, cfg.base_port, cfg.settings, cfg.origin, start,
                        signing_key=cfg.signing_key) as fleet:
        log.info("serving %d vehicle(s) on udp ports %s", cfg.vehicles, fleet.ports)
        t0 = time.monotonic()
        sim_t = 0.0
        late_warned = False
        while not should_stop():
            fleet.poll()
            now = (time.monotonic() - t0) * cfg.speedup
            if now - sim_t > 1.0 and not late_warned:
                log.warning("falling behind real time by %.2f s", now - sim_t)
                late_warned = True
            step = min(now - sim_t, cfg.max_step_s)
            if step >= 1.0 / cfg.settings.rate_hz:
                if cfg.deck is not None:
                    h, vx, vy, cx, cy, r = cfg.deck
                    fleet.set_deck(h, (vx, vy, 0.0), (cx + vx * sim_t, cy + vy * sim_t), r)
                fleet.advance(step)
                sim_t += step
            else:
                time.sleep(0.001)
        log.info("stopping after %.1f s simulated", sim_t)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: parse, install SIGINT/SIGTERM handlers, run."""
    cfg = parse_args(argv)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        return run(cfg, stop.is_set)
    except OSError as e:  # e.g. a port already taken
        log.error("cannot serve: %s", e)
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
