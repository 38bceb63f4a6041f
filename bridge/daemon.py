"""The MAVLink bridge process (`rdv bridge`): followers' setpoints from Zenoh -> each vehicle's
autopilot as SET_POSITION_TARGET_LOCAL_NED; the vehicles' telemetry -> Zenoh.

Per follower i (agent ``agents[i]``, vehicle sysid i+1) one worker thread owns the MAVLink link
(:class:`bridge.vehicle.Vehicle`). Its settings are the config tree's ``bridge`` section, loaded
like every daemon's (a scenario file, ``--set bridge.KEY=VALUE``); the flags below are
shorthands for its keys.

Keys: subscribes ``rdv/<run>/setpoint/<agent>``; publishes ``rdv/<run>/telemetry/<agent>``
(``wire.Telemetry``, sender ``wire.BRIDGE``, one seq counter across vehicles so a receiver's
SeqGuard on (sender, kind) accepts all of them; header step = the last setpoint step forwarded
for that vehicle) and ``rdv/<run>/mavlink/<agent>/<MSGNAME>`` (msgpack dicts, informational)
for SYS_STATUS, COMMAND_ACK, STATUSTEXT, EXTENDED_SYS_STATE.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import signal
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from agents import wire
from agents.bus import Bus
from agents.config import BridgeCfg, ConfigError, load_config
from agents.fields import rule_text
from bridge.link import VehicleLink
from bridge.mavlink.signing import load_signing_key
from bridge.setpoints import ProfileError, SetpointProfile
from bridge.vehicle import TelemetrySeq, Vehicle

log = logging.getLogger(__name__)

__all__ = ["main", "run_bridge"]

#: the shorthand flags that set one key of the bridge section each: flag, key, type
SHORTHANDS: tuple[tuple[str, str, type], ...] = (
    ("--scheme", "base_scheme", str), ("--host", "base_host", str),
    ("--port-spacing", "port_spacing", int), ("--profile", "profile", str),
    ("--rate-hz", "rate_hz", float), ("--stale-s", "stale_s", float),
    ("--telemetry-hz", "telemetry_hz", float), ("--component", "component", int),
    ("--content", "content", str), ("--stale-action", "stale_action", str),
    ("--stale-land-s", "stale_land_s", float),
    # every start-up timing (docs/BRIDGE.md "Profiles and start-up")
    ("--heartbeat-hz", "heartbeat_hz", float), ("--ack-timeout-s", "ack_timeout_s", float),
    ("--retries", "retries", int), ("--heartbeat-timeout-s", "heartbeat_timeout_s", float),
    ("--backoff-s", "backoff_s", float), ("--backoff-max-s", "backoff_max_s", float),
    ("--give-up-s", "give_up_s", float),
    ("--position-max-age-s", "position_max_age_s", float),
    ("--takeoff-min-m", "takeoff_min_m", float),
    ("--takeoff-timeout-s", "takeoff_timeout_s", float),
    ("--prestream-s", "prestream_s", float),
    # the external plant's (docs/BRIDGE.md "The external plant")
    ("--lead-s", "lead_s", float), ("--start-tol-m", "start_tol_m", float),
    ("--end-action", "end_action", str))


def _open_vehicles(settings: BridgeCfg, bus: Bus, run: str,
                   agents: list[str]) -> list[Vehicle]:
    """One link and worker slot per follower, sysid i+1 at the i-th URL; closed again if
    any of them cannot be made."""
    urls = settings.urls(len(agents))
    key = load_signing_key(settings.signing_key_file) if settings.signing_key_file else None
    tseq = TelemetrySeq()
    vehicles: list[Vehicle] = []
    try:
        for i, (agent, url) in enumerate(zip(agents, urls, strict=True)):
            link = VehicleLink(url, i + 1, component=settings.component, signing_key=key,
                               link_id=i, name=f"{agent}@{url}")
            try:
                vehicles.append(Vehicle(i, agent, url, link, settings, bus, run, tseq))
            except Exception:
                link.close()
                raise
            log.info("%s: vehicle sysid %d on %s (profile %s)", agent, i + 1, url,
                     settings.profile)
    except Exception:
        for v in vehicles:
            v.close()
        raise
    return vehicles


def _serve(settings: BridgeCfg, bus: Bus, run: str, vehicles: list[Vehicle],
           stop: threading.Event, subs: list[Any]) -> None:
    """Subscribe, start the workers and watch them until ``stop``; the liveliness token is
    declared at once, or (lockstep) once every link streams, so a simulator's clock starts
    with the setpoint path complete."""
    bus.prepare([wire.key_telemetry(run, v.agent) for v in vehicles])
    for v in vehicles:
        subs.append(bus.subscribe(v.key, v.on_sample))
    by_agent = {v.agent: v for v in vehicles}

    def on_alive(k: str, up: bool) -> None:
        v = by_agent.get(wire.process_of(k))
        if v is not None:
            v.on_alive(up)

    subs.append(bus.watch_liveliness(wire.any_alive(run), on_alive))
    if settings.end_action != "none":
        subs.append(bus.subscribe(wire.key_ack(run, wire.WORLD), _on_world_end(vehicles)))
    # alive at once, or (lockstep, a start phase) once every link streams and every vehicle
    # is at its start: a simulator's clock starts with the setpoint path complete
    gated = settings.lockstep or bool(settings.start_enu_m)
    if not gated:
        subs.append(bus.declare_token(wire.key_alive(run, wire.BRIDGE)))
    worker_stop = threading.Event()
    threads = [threading.Thread(target=v.serve, args=(worker_stop,), name=f"bridge-{v.agent}",
                                daemon=True) for v in vehicles]
    for t in threads:
        t.start()
    alive = not gated
    try:
        while not stop.wait(0.2 if alive else 0.02):
            if not all(t.is_alive() for t in threads):
                log.error("a vehicle worker died; stopping the bridge")
                break
            if not alive and all(v.machine.streaming and v.at_start for v in vehicles):
                subs.append(bus.declare_token(wire.key_alive(run, wire.BRIDGE)))
                alive = True
                log.info("bridge: every vehicle streams%s; alive",
                         " at its start" if settings.start_enu_m else "")
    finally:
        worker_stop.set()
        for s in subs:
            s.undeclare()
        subs.clear()
        for t in threads:
            t.join(timeout=2.0)
        for v in vehicles:  # stopped before the world's end came: the end action now
            v.finish(time.monotonic())


def _on_world_end(vehicles: list[Vehicle]):
    """The callback of the world's StepAck (the run is over): every vehicle's end action."""
    def on_ack(key: str, payload: bytes) -> None:
        try:
            msg = wire.decode_for_key(key, payload)
        except wire.WireError as err:
            log.debug("bridge: dropped a message on %s: %s", key, err)
            return
        if isinstance(msg, wire.StepAck):
            log.info("bridge: the run is over (step %d): end action", msg.header.step)
            for v in vehicles:
                v.end_run()

    return on_ack


def run_bridge(settings: BridgeCfg, bus: Bus, run: str, agents: Sequence[str],
               stop: threading.Event) -> dict[str, Any]:
    """Serve until ``stop`` is set; return the stats (see docs/BRIDGE.md).

    ``agents[i]`` is follower i, vehicle sysid i+1 at ``settings.urls(len(agents))[i]``.
    Links, subscriptions and the liveliness token are released on every exit path; ``bus`` is
    the caller's to close.
    """
    agents = list(agents)
    if not agents:
        raise ValueError("run_bridge: no agents")
    if len(set(agents)) != len(agents):
        raise ValueError(f"run_bridge: duplicate agents in {agents}")
    for a in agents:
        wire.key_setpoint(run, a)  # raises WireError for bad names
    t_start = time.monotonic()
    vehicles = _open_vehicles(settings, bus, run, agents)
    subs: list[Any] = []
    try:
        _serve(settings, bus, run, vehicles, stop, subs)
    finally:
        for s in subs:
            s.undeclare()
        stats = {"profile": settings.profile, "rate_hz": settings.rate_hz,
                 "stale_s": settings.stale_s, "signing": bool(settings.signing_key_file),
                 "run_s": time.monotonic() - t_start,
                 "vehicles": {v.agent: v.stats() for v in vehicles}}
        for v in vehicles:
            v.close()
    log.info("bridge stopped: %s", {a: (s["setpoints_forwarded"], s["state"])
                                    for a, s in stats["vehicles"].items()})
    return stats


# ----------------------------------------------------------------------------- CLI


def _key_help(key: str) -> str:
    """A shorthand's help: its key, meaning, default and range, from the config field."""
    f = {f.name: f for f in dataclasses.fields(BridgeCfg)}[key]
    rule = rule_text(f)
    return (f"bridge.{key}: {f.metadata.get('doc', '')} (default {f.default}"
            f"{'; ' + rule if rule else ''})").replace("%", "%%")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rdv bridge", description="Stream the followers' setpoints to their autopilots "
        "as MAVLink SET_POSITION_TARGET_LOCAL_NED and republish the vehicles' telemetry. "
        "Settings: the config's bridge section (defaults and ranges in docs/CONFIG.md); the "
        "flags are shorthands for its keys.")
    p.add_argument("config", nargs="?", default=None,
                   help="scenario TOML whose [bridge] section to use (default: none)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a config value, e.g. bridge.rate_hz=50")
    p.add_argument("--seed", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--run-id", required=True, help="the run's key prefix rdv/<run>/...")
    p.add_argument("--router-port", type=int, required=True,
                   help="the Zenoh router on 127.0.0.1 (client mode, like the other daemons)")
    who = p.add_mutually_exclusive_group()
    who.add_argument("--agents", nargs="+", metavar="NAME", help="follower names, in order")
    who.add_argument("--followers", type=int, help="M followers named f1..fM (default 1)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--vehicles", nargs="+", metavar="URL",
                       help="bridge.vehicles: one MAVLink URL per follower: udpout:H:P, "
                       "udpin:H:P, tcp:H:P")
    where.add_argument("--base-port", type=int, help="bridge.base_port: vehicle i at "
                       "base-port + spacing*i")
    for flag, key, kind in SHORTHANDS:
        p.add_argument(flag, dest=key, type=kind, default=None, help=_key_help(key))
    p.add_argument("--signing-key", dest="signing_key_file", metavar="FILE",
                   help="bridge.signing_key_file: MAVLink 2 signing key (32 bytes)")
    p.add_argument("--no-yaw", action="store_true", help="bridge.use_yaw=false")
    p.add_argument("--no-takeoff", action="store_true", help="bridge.takeoff=false")
    p.add_argument("--lockstep", action="store_true",
                   help="bridge.lockstep=true: a lockstep simulator: every telemetry sample is "
                   "published, the setpoint's stamp goes in time_boot_ms, alive once every "
                   "link streams")
    p.add_argument("--stats", metavar="FILE", help="write the stats as JSON at exit")
    p.add_argument("--pki", metavar="DIR",
                   help="the secure profile: connect over mutual TLS (tls/127.0.0.1:PORT) "
                   "with DIR's bridge.pem/bridge.key and ca.pem (see rdv pki)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _overrides(args: argparse.Namespace) -> list[str]:
    """The shorthand flags as config overrides of the bridge section (TOML values)."""
    out = list(args.overrides)
    keys = ["vehicles", "base_port", "signing_key_file", *(k for _, k, _ in SHORTHANDS)]
    for key in keys:
        value = getattr(args, key)
        if value is not None:
            out.append(f"bridge.{key}={json.dumps(value)}")
    out += [f"bridge.{key}=false" for flag, key in (("no_yaw", "use_yaw"),
                                                    ("no_takeoff", "takeoff"))
            if getattr(args, flag)]
    if args.lockstep:
        out.append("bridge.lockstep=true")
    return out


def _settings(args: argparse.Namespace) -> tuple[BridgeCfg, list[str]]:
    """The bridge section and the follower names the arguments give (ValueError if bad)."""
    settings = load_config(args.config, _overrides(args), args.seed).bridge
    try:
        SetpointProfile.of(settings)
    except ProfileError as err:
        raise ValueError(f"bridge: {err}") from None
    agents = args.agents or [f"f{i}" for i in range(1, (args.followers or 1) + 1)]
    if args.vehicles and len(args.vehicles) != len(agents) and not args.agents \
            and args.followers is None:
        agents = [f"f{i}" for i in range(1, len(args.vehicles) + 1)]
    settings.urls(len(agents))
    if not 1 <= args.router_port <= 65535:
        raise ValueError(f"--router-port {args.router_port} outside 1..65535")
    return settings, agents


def _bus_config(args: argparse.Namespace):
    from agents.bus import BusConfig

    if args.pki:  # its own certificate: the router lets it put telemetry only
        from agents.runtime.security import tls_extra

        return BusConfig(mode="client", connect=(f"tls/127.0.0.1:{args.router_port}",),
                         extra=tls_extra(Path(args.pki), wire.BRIDGE, listen=False))
    return BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{args.router_port}",))


def main(argv: Sequence[str] | None = None) -> int:
    """``rdv bridge``: parse, open a Zenoh client to the router, serve until SIGINT/SIGTERM."""
    args = _parser().parse_args(None if argv is None else list(argv))
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        settings, agents = _settings(args)
    except (ValueError, ConfigError) as err:
        log.error("bad arguments: %s", err)
        return 2
    from agents.bus import open_retrying

    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.warning("signal %d: stopping", signum)
        stop.set()

    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    stats: dict[str, Any] = {}
    try:
        # started with the run, it may come up before the sim's router listens
        with open_retrying(_bus_config(args), timeout_s=30.0) as bus:
            stats = run_bridge(settings, bus, args.run_id, agents, stop)
    except (ValueError, OSError, wire.WireError) as err:
        log.error("bridge failed: %s", err)
        return 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if args.stats and stats:
            with open(args.stats, "w", encoding="utf-8") as f:
                json.dump(stats, f, indent=1, default=str)
    return 0
