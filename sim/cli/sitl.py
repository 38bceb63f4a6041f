"""`rdv sitl`: N ArduCopter SITL instances for a scenario's followers, from a binary the user
built, each in its own directory with its home at the follower's start on the scenario's start
circle, kept alive by this process (a SITL exits when its parent dies) and stopped by PID on
SIGINT/SIGTERM. The bridge is then pointed at them (the command it prints)."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

from agents.rendezvous import start_positions
from bridge.sitl import (
    DEFAULT_HOME,
    SitlInstance,
    free_instances,
    homes_at,
    instances_free,
    start_sitl,
    stop_sitl,
    wait_listening,
)
from sim.cli.args import add_config_args, load

__all__ = ["FAILSAFE_PARAMS", "TRACKING_PARAMS", "add_commands", "cmd_sitl"]

#: docs/BRIDGE.md: a dead bridge ends in RTL, also from BRAKE (FS_OPTIONS bit 4 cleared)
FAILSAFE_PARAMS = {"FS_GCS_ENABLE": 1.0, "FS_OPTIONS": 0.0}
#: GUIDED's target shaping with limits just outside the followers' model (tilts of 0.5 rad,
#: descents at 3 m/s): ArduCopter's defaults (2.5 m/s^2, 1.5 m/s down, jerk 5 m/s^3) turn
#: every planned manoeuvre into a lag the plan does not know of (docs/BRIDGE.md)
TRACKING_PARAMS = {"WPNAV_ACCEL": 800.0, "WPNAV_SPEED": 600.0, "WPNAV_SPEED_DN": 350.0,
                   "WPNAV_SPEED_UP": 300.0, "WPNAV_ACCEL_Z": 500.0, "ANGLE_MAX": 4500.0,
                   "PSC_JERK_XY": 20.0, "PSC_JERK_Z": 20.0}


def _home(text: str | None) -> tuple[float, float, float, float]:
    if text is None:
        return DEFAULT_HOME
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != 4:
        raise ValueError(f"--home {text!r}: give LAT,LON,ALT_M,HEADING_DEG")
    return vals  # type: ignore[return-value]


def _params(items: list[str], failsafe: bool, tracking: bool = True) -> dict[str, float]:
    out = {**(FAILSAFE_PARAMS if failsafe else {}), **(TRACKING_PARAMS if tracking else {})}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            out[name.strip().upper()] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name.strip():
            raise ValueError(f"--param {item!r}: give NAME=NUMBER")
    return out


def _start_all(args: argparse.Namespace) -> tuple[list[SitlInstance], list[dict]]:
    """Start one instance per follower (sysid i+1 for follower i); stops those started if
    any fails."""
    cfg = load(args)
    m = cfg.scenario.followers if args.followers is None else args.followers
    if not 1 <= m <= cfg.scenario.followers:
        raise ValueError(f"--followers {m} outside 1..{cfg.scenario.followers} (the scenario's)")
    starts = start_positions(cfg)[:m]
    homes = homes_at([(float(p[0]), float(p[1])) for p in starts], _home(args.home))
    first = args.first_instance
    if first is None:
        first = free_instances(m)[0]
    elif not instances_free(first, m):
        raise ValueError(f"--first-instance {first}: instances {first}..{first + m - 1} "
                         "must be within 0..99 and their ports free")
    params = _params(args.param, not args.no_failsafe, not args.no_tracking)
    sitls: list[SitlInstance] = []
    info: list[dict] = []
    try:
        for i in range(m):
            s = start_sitl(Path(args.binary), first + i, Path(args.dir) / f"f{i + 1}",
                           home=homes[i], params=params, sysid=i + 1)
            sitls.append(s)
            wait_listening(s)
            info.append({"agent": f"f{i + 1}", "instance": s.instance, "sysid": i + 1,
                         "url": s.url, "pid": s.pid, "dir": str(s.directory),
                         "home": list(homes[i]), "start_enu_m": [float(v) for v in starts[i]],
                         # its home (local origin) in the scenario's world frame: the
                         # external plant's frame map (external.sitl_json)
                         "origin_enu_m": [float(starts[i][0]), float(starts[i][1]), 0.0]})
    except BaseException:
        for s in sitls:
            stop_sitl(s)
        raise
    return sitls, info


def _serve(sitls: list[SitlInstance], stop: threading.Event, max_s: float) -> str:
    """Until ``stop``, ``max_s`` (0: no limit) or an instance exits: the reason."""
    waited = 0.0
    while not stop.wait(0.5):
        waited += 0.5
        dead = [s for s in sitls if s.proc.poll() is not None]
        if dead:
            return f"instance {dead[0].instance} exited ({dead[0].proc.returncode})"
        if max_s and waited >= max_s:
            return f"--max-s {max_s} reached"
    return "stopped"


def cmd_sitl(args: argparse.Namespace) -> int:
    try:
        sitls, info = _start_all(args)
    except (ValueError, RuntimeError, TimeoutError, OSError) as err:
        print(f"rdv sitl: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        out = Path(args.dir) / "sitl.json"
        out.write_text(json.dumps({"instances": info}, indent=1), encoding="utf-8")
        base = 5760 + 10 * sitls[0].instance
        print(f"{len(sitls)} SITL instances (pids {', '.join(str(s.pid) for s in sitls)}), "
              f"listed in {out}; each boots when the bridge connects (EKF ready ≈ 41 s).\n"
              f"bridge: rdv bridge {args.config or ''} --profile ardupilot --scheme tcp "
              f"--base-port {base} --followers {len(sitls)} --run-id R --router-port P\n"
              f"or the whole run: rdv run CONFIG --set plant.kind=\"external\" "
              f"--set external.sitl_json=\"{out}\" (config/external.toml)", flush=True)
        why = _serve(sitls, stop, args.max_s)
        print(f"rdv sitl: {why}; stopping", flush=True)
    finally:
        for s in sitls:
            stop_sitl(s)
        for sig, handler in old.items():
            signal.signal(sig, handler)
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sitl", help="start ArduCopter SITL instances for a scenario's "
                       "followers (homes on its start circle), keep them until SIGINT/SIGTERM")
    add_config_args(p)
    p.add_argument("--binary", required=True, help="the SITL arducopter binary (copter.parm "
                   "beside it is the defaults file)")
    p.add_argument("--dir", default="runs/sitl", help="one fresh directory per instance in here")
    p.add_argument("--followers", type=int, default=None,
                   help="how many (default: the scenario's followers)")
    p.add_argument("--home", default=None, metavar="LAT,LON,ALT_M,HEADING_DEG",
                   help="the start circle's centre (default: ArduPilot's CMAC "
                   f"{','.join(map(str, DEFAULT_HOME))})")
    p.add_argument("--first-instance", type=int, default=None,
                   help="instance N of follower 1 (tcp 5760 + 10 N; default: the first free)")
    p.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                   help="an extra parameter default for every instance")
    p.add_argument("--no-failsafe", action="store_true",
                   help="without FS_GCS_ENABLE=1, FS_OPTIONS=0 (docs/BRIDGE.md)")
    p.add_argument("--no-tracking", action="store_true",
                   help="without the GUIDED limits that let ArduCopter fly the followers' "
                   "model (WPNAV_ACCEL=800 ...; docs/BRIDGE.md)")
    p.add_argument("--max-s", type=float, default=0.0,
                   help="stop after this many seconds (0: until SIGINT/SIGTERM)")
    p.set_defaults(func=cmd_sitl)
