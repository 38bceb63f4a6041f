"""The daemons of a run as commands: `rdv sim|shaper|agent` (one role each, on the run's
router), `rdv router` (a router for fleets on several machines), `rdv pki` (the fleet's
certificates), and `rdv bridge` (the MAVLink bridge, whose own parser is bridge/daemon.py)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from agents import wire
from agents.bus import BusConfig
from agents.config import Config
from sim.cli.args import add_config_args, load

__all__ = ["CONNECT_TIMEOUT_S", "add_commands", "bus_config"]

log = logging.getLogger("rdv")

#: how long a daemon's client session keeps trying to reach its router before it gives up
CONNECT_TIMEOUT_S = 30.0


def _me(args: argparse.Namespace) -> str:
    """The process name of a role (its certificate's common name)."""
    return {"sim": wire.WORLD, "shaper": wire.SHAPER}.get(args.cmd) or args.name


def bus_config(args: argparse.Namespace, cfg: Config) -> BusConfig:
    """Loopback by default: the sim's session is the router on 127.0.0.1:PORT and every
    other process its client. `--connect` makes any role (the sim too) a client of a router
    elsewhere (`rdv router`), so the processes of a run can sit on several machines."""
    from agents.runtime.security import access_control, tls_extra

    pki = Path(args.pki) if getattr(args, "pki", None) else None
    if args.connect:  # a router elsewhere (`rdv router`), with this process's certificate
        extra = tls_extra(pki, _me(args), listen=False) if pki else {}
        return BusConfig(mode="client", connect=tuple(args.connect), extra=extra)
    if args.router_port is None:
        raise SystemExit("rdv: give --router-port (loopback) or --connect ENDPOINT")
    router = args.cmd == "sim"
    if pki is None:
        ep = f"tcp/127.0.0.1:{args.router_port}"
        return (BusConfig(mode="router", listen=(ep,)) if router
                else BusConfig(mode="client", connect=(ep,)))
    # the secure profile: mTLS, and the router's access control
    ep = f"tls/127.0.0.1:{args.router_port}"
    extra = tls_extra(pki, _me(args), listen=router)
    if router:
        extra["access_control"] = access_control(cfg.scenario.followers, args.run_id)
        return BusConfig(mode="router", listen=(ep,), extra=extra)
    return BusConfig(mode="client", connect=(ep,), extra=extra)


def _serve(args: argparse.Namespace, cfg: Config, bus) -> int:
    from sim.campaigns.drops import dropping

    work, bus = Path(args.work), dropping(bus)  # a test may have a message left out once
    if args.cmd == "sim":
        from sim.runtime.simd import run_sim

        return run_sim(cfg, bus, args.run_id, work, args.step_timeout)
    if args.cmd == "shaper":
        from sim.runtime.shaperd import run_shaper

        return run_shaper(cfg, bus, args.run_id, work, args.step_timeout)
    from agents.runtime.daemon import run_agent

    return run_agent(cfg, args.name, bus, args.run_id, work, args.step_timeout)


def cmd_role(args: argparse.Namespace) -> int:
    """A daemon: open the bus, serve the role, close the bus on every exit path."""
    from agents.bus import ZenohBus, open_retrying
    from agents.runtime.inbox import EXIT_ABORTED, AgentTimeoutError

    cfg = load(args)

    def stop(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, stop)
    bus_cfg = bus_config(args, cfg)
    # a client started with the router retries until the router listens; a router opens once
    # (its port taken is an error to report, not to wait out)
    try:
        bus = (ZenohBus(bus_cfg) if bus_cfg.mode == "router"
               else open_retrying(bus_cfg, timeout_s=CONNECT_TIMEOUT_S))
    except KeyboardInterrupt:
        log.warning("%s stopped by a signal before it connected", args.cmd)
        return 130
    with bus:
        try:
            return _serve(args, cfg, bus)
        except KeyboardInterrupt:
            log.warning("%s stopped by a signal", args.cmd)
            return 130
        except AgentTimeoutError as exc:  # what it waited for, in one line; its record is out
            log.error("%s aborted: %s", _me(args), exc)
            return EXIT_ABORTED


def cmd_router(args: argparse.Namespace) -> int:
    """A Zenoh router on the given endpoints, so agents on other machines meet through it."""
    from agents.bus import ZenohBus

    extra = {}
    if args.pki:  # the secure profile: mTLS with the fleet's CA, and its access control
        from agents.runtime.security import access_control, tls_extra

        if not all(ep.startswith("tls/") for ep in args.listen):
            raise SystemExit("rdv router: with --pki every --listen endpoint must be tls/...")
        extra = {**tls_extra(Path(args.pki), "router", listen=True),
                 "access_control": access_control(args.followers, args.run_id)}
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with ZenohBus(BusConfig(mode="router", listen=tuple(args.listen), extra=extra)):
        log.warning("router listening on %s", ", ".join(args.listen))
        while not stop.wait(0.5):
            pass
    return 0


def cmd_pki(args: argparse.Namespace) -> int:
    """`rdv pki DIR`: the CA and a certificate per process of a fleet (router, sim, shaper,
    bridge, operator, leader, f1..fN), for the secure profile across machines."""
    from agents.runtime.security import PKIError, make_pki, process_names

    try:
        out = make_pki(Path(args.dir), ["router", *process_names(args.followers)],
                       days=args.days)
    except PKIError as exc:
        print(f"rdv pki: {exc}", file=sys.stderr)
        return 2
    print(f"CA and certificates in {out}/ (keys mode 0600): give each machine ca.pem and "
          "its processes' <name>.pem/.key, and pass --pki DIR to `rdv router` and the roles")
    return 0


def _add_role(sub: argparse._SubParsersAction, role: str, helptext: str) -> None:
    r = sub.add_parser(role, help=helptext, epilog=(
        "Exit codes: 0 the run ended; 2 a bad config, option or path; 4 aborted: a step's "
        "data did not come within --step-timeout (one log line says what it waited for, "
        "from whom; the record is written); 130 stopped by a signal (the record is "
        "written)."))
    if role == "agent":
        r.add_argument("name", help="leader, f1, f2, ...")
    add_config_args(r)
    r.add_argument("--run-id", required=True, help="the run's key prefix rdv/<run>/...")
    r.add_argument("--router-port", type=int, default=None,
                   help="the Zenoh router on 127.0.0.1 (the sim listens on it)")
    r.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="instead: a router elsewhere, e.g. tcp/10.0.0.1:7447 (repeatable)")
    r.add_argument("--work", required=True, help="directory for this process's record")
    r.add_argument("--pki", default=None, metavar="DIR",
                   help="the secure profile: the run's CA and certificates (runtime.secure;"
                        " the launcher makes them)")
    r.add_argument("--step-timeout", type=float, default=60.0,
                   help="seconds to wait for a step's data before failing")
    r.set_defaults(func=cmd_role)


def add_commands(sub: argparse._SubParsersAction) -> None:
    for role, helptext in (("sim", "the world and the lockstep clock (a daemon)"),
                           ("shaper", "the network between the agents (a daemon)"),
                           ("agent", "one agent: leader or fN (a daemon)")):
        _add_role(sub, role, helptext)
    rt = sub.add_parser("router", help="a Zenoh router (agents on several machines)")
    rt.add_argument("--listen", action="append", default=[], required=True,
                    metavar="ENDPOINT", help="e.g. tcp/0.0.0.0:7447 (repeatable)")
    rt.add_argument("--pki", default=None, metavar="DIR",
                    help="the secure profile: the fleet's CA and certificates (`rdv pki`)")
    rt.add_argument("--followers", type=int, default=6,
                    help="with --pki: the fleet's size, for its access control")
    rt.add_argument("--run-id", default="*",
                    help="with --pki: the run whose keys the access control covers")
    rt.set_defaults(func=cmd_router)
    pk = sub.add_parser("pki", help="a fleet's CA and one certificate per process (openssl)")
    pk.add_argument("dir", help="where the CA and the certificates go")
    pk.add_argument("--followers", type=int, default=6)
    pk.add_argument("--days", type=int, default=30, help="validity of the certificates")
    pk.set_defaults(func=cmd_pki)
    sub.add_parser("bridge", add_help=False,
                   help="the MAVLink bridge (a daemon; `rdv bridge --help`)")
