"""Commands that look at runs: `rdv report|replay|export-mcap` read a run directory, `rdv
status` watches a running fleet, `rdv shaper-config` reads or changes a running shaper's link
model."""

from __future__ import annotations

import argparse
import json
import sys

__all__ = ["add_commands"]


def cmd_shaper_config(args: argparse.Namespace) -> int:
    """Ask a running shaper for its model, or change it (`--network JSON [--at-step k]`)."""
    from agents import wire
    from agents.bus import BusConfig, ZenohBus

    payload = None
    if args.network is not None:
        try:
            network = json.loads(args.network)
        except json.JSONDecodeError as exc:
            print(f"rdv: --network is not JSON: {exc}", file=sys.stderr)
            return 2
        req = {"network": network}
        if args.at_step is not None:
            req["at_step"] = args.at_step
        payload = json.dumps(req).encode()
    with ZenohBus(BusConfig(mode="client", connect=(args.connect,))) as bus:
        replies = bus.get(wire.key_shaper_config(args.run_id), payload, args.timeout)
    if not replies:
        print(f"rdv: no shaper answered on {wire.key_shaper_config(args.run_id)}",
              file=sys.stderr)
        return 1
    reply = json.loads(replies[0])
    print(json.dumps(reply, indent=2))
    return 0 if reply.get("ok") else 1


def cmd_report(args: argparse.Namespace) -> int:
    from sim.analysis.report import main

    return main(args)


def cmd_replay(args: argparse.Namespace) -> int:
    from sim.analysis.replay import main

    return main(args)


def cmd_export_mcap(args: argparse.Namespace) -> int:
    from sim.analysis.mcap_export import main

    return main(args)


def cmd_status(args: argparse.Namespace) -> int:
    from sim.analysis.status import main

    return main(args)


def add_commands(sub: argparse._SubParsersAction) -> None:
    rp = sub.add_parser("report", help="a run's summary table (landing, distances, links...)")
    rp.add_argument("dir", help="a run directory (rdv run --out)")
    rp.set_defaults(func=cmd_report)
    rl = sub.add_parser("replay", help="redraw a run's plots and animate the landing")
    rl.add_argument("dir")
    rl.add_argument("--out", default=None, help="where to write (default: the run directory)")
    rl.add_argument("--no-animation", action="store_true")
    rl.add_argument("--format", choices=("gif", "mp4"), default="gif")
    rl.set_defaults(func=cmd_replay)
    mc = sub.add_parser("export-mcap", help="a run as an MCAP file for Foxglove")
    mc.add_argument("dir")
    mc.add_argument("--out", default=None, help="the MCAP file (default: DIR/run.mcap)")
    mc.set_defaults(func=cmd_export_mcap)
    st = sub.add_parser("status", help="a live view of a running fleet (over Zenoh)")
    st.add_argument("--run-id", required=True)
    st.add_argument("--connect", default="tcp/127.0.0.1:7447",
                    help="Zenoh endpoint of the run's router (default %(default)s)")
    st.add_argument("--interval", type=float, default=0.5, help="refresh period, s")
    st.add_argument("--duration", type=float, default=0.0, help="stop after this long, s")
    st.add_argument("--once", action="store_true",
                    help="listen for --duration seconds, print one table and exit")
    st.set_defaults(func=cmd_status)
    sc = sub.add_parser("shaper-config", help="read or change a running shaper's link model")
    sc.add_argument("--run-id", required=True)
    sc.add_argument("--connect", default="tcp/127.0.0.1:7447",
                    help="Zenoh endpoint of the run's router (default %(default)s)")
    sc.add_argument("--network", default=None,
                    help='a model update as JSON, e.g. \'{"default": {"loss": 0.3}}\'')
    sc.add_argument("--at-step", type=int, default=None,
                    help="the step the change applies at (default: the next one)")
    sc.add_argument("--timeout", type=float, default=3.0)
    sc.set_defaults(func=cmd_shaper_config)
