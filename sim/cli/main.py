"""The `rdv` command line: runs, daemons, benchmarks, campaigns and run inspection."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path

import numpy as np

from agents.config import ConfigError, load_config

#: how long a daemon's client session keeps trying to reach its router before it gives up
CONNECT_TIMEOUT_S = 30.0
DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "config" / "paper.toml"

log = logging.getLogger("rdv")


def _config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", nargs="?", default=None,
                   help=f"scenario TOML (default: {DEFAULT_CONFIG.name})")
    p.add_argument("--seed", type=int, default=None, help="seed of every random draw")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a config value, e.g. safety.R=1.2")


def _load(args) -> object:
    path = args.config or (DEFAULT_CONFIG if DEFAULT_CONFIG.exists() else None)
    return load_config(path, args.overrides, args.seed)


def write_results(result, out: Path, wall_s: float, plots: bool = True) -> dict:
    """Write metrics.json, config.json, record.npz and the plots of a run into `out`."""
    from sim.analysis.metrics import compute_metrics

    out.mkdir(parents=True, exist_ok=True)
    cfg = result.config
    metrics = compute_metrics(result.record, cfg.to_dict(), result.comm.totals(),
                              result.comm.link_report())
    metrics["config_digest"] = cfg.digest()
    metrics["dead_processes"] = getattr(result, "dead", {})
    metrics["rejected_messages"] = getattr(result, "rejects", {})
    metrics["runtime"] = getattr(result, "runtime", {"clock": "inproc"})
    metrics["wall_s"] = wall_s
    metrics["realtime_factor"] = metrics["steps"] * metrics["dt"] / max(wall_s, 1e-9)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    (out / "config.json").write_text(json.dumps(
        {"digest": cfg.digest(), "config": cfg.to_dict()}, indent=2))
    np.savez_compressed(out / "record.npz", **result.record)
    if plots:
        from sim.analysis.plots import plot_all

        plot_all(result.record, out)
    return metrics


def summary(m: dict) -> str:
    """A few lines a reader checks first."""
    lines = [f"scenario {m['scenario']} seed {m['seed']}: {m['followers']} followers, "
             f"{m['steps']} steps of {m['dt']} s"]
    for n, a in m["agents"].items():
        state = (f"landed at step {a['landing_step']:>3} (error {a['landing_error_m']:.3f} m)"
                 if a["landed"] else "NOT landed")
        lines.append(f"  {n:>4}: {state}, min h_C {a['min_hc']:+.3f} m, "
                     f"fallbacks {a['fallbacks']}")
    lines.append(f"  all landed: {m['all_landed']}   min pair distance "
                 f"{m['min_pair_distance_m']:.3f} m (R = {m['R']})   min h_C {m['min_hc']:+.3f} m")
    lines.append(f"  Theorem 2: lambda_max(P) = {m['lambda_max_P']:.4f} < "
                 f"{m['theorem2_bound']:.3f}: {m['theorem2_holds']}")
    s = m["solve_ms"]
    if s["count"]:
        lines.append(f"  follower solves: median {s['median']:.1f} ms, p95 {s['p95']:.1f}, "
                     f"p99 {s['p99']:.1f}, max {s['max']:.1f}; fallbacks {m['solver_failures']}")
        c = m.get("solve_cpu_ms", {})
        if c.get("count"):
            # wall time counts the waits for a core (several processes share this machine)
            lines.append(f"    CPU time of the solves: median {c['median']:.1f} ms, "
                         f"p99 {c['p99']:.1f}, max {c['max']:.1f}")
        w = m["solve_ms_steady"]
        if w["count"]:
            lines.append(f"    after the cold first step: median {w['median']:.1f} ms, "
                         f"p99 {w['p99']:.1f}, max {w['max']:.1f}")
    msg = m["messages"]
    lines.append(f"  messages: sent {msg['sent']}, delivered {msg['delivered']}, "
                 f"dropped {msg['dropped']}   wall {m['wall_s']:.1f} s")
    return "\n".join(lines)


def _config_argv(args) -> list[str]:
    """The arguments that make another process load exactly this configuration."""
    argv = [str(args.config or DEFAULT_CONFIG)]
    if args.seed is not None:
        argv += ["--seed", str(args.seed)]
    for item in args.overrides:
        argv += ["--set", item]
    return argv


def cmd_run(args) -> int:
    cfg = _load(args)
    out = Path(args.out)
    t0 = time.perf_counter()

    def progress(k: int, total: int) -> None:
        if not args.quiet:
            print(f"\r  step {k}/{total}", end="", file=sys.stderr, flush=True)

    if args.inproc:
        from sim.runtime.runner import run_inproc

        result = run_inproc(cfg, progress)
    else:
        from sim.runtime.launch import LaunchError, launch

        try:
            result = launch(cfg, _config_argv(args), out, announce=not args.quiet)
        except LaunchError as exc:
            print(f"rdv: run failed: {exc}", file=sys.stderr)
            return 1
    if not args.quiet:
        print(file=sys.stderr)
    metrics = write_results(result, out, time.perf_counter() - t0, plots=not args.no_plots)
    print(summary(metrics))
    print(f"results in {out}/ (metrics.json, record.npz, plots)")
    return 0 if metrics["all_landed"] else 3


def _bus_config(args, cfg):
    """Loopback by default: the sim's session is the router on 127.0.0.1:PORT and every
    other process its client. `--connect` makes any role (the sim too) a client of a router
    elsewhere (`rdv router`), so the processes of a run can sit on several machines."""
    from agents.bus import BusConfig

    if args.connect:  # a router elsewhere (`rdv router`), with this process's certificate
        extra = {}
        if getattr(args, "pki", None):
            from agents.security import tls_extra

            me = {"sim": "sim", "shaper": "shaper"}.get(args.cmd) or args.name
            extra = tls_extra(Path(args.pki), me, listen=False)
        return BusConfig(mode="client", connect=tuple(args.connect), extra=extra)
    if args.router_port is None:
        raise SystemExit("rdv: give --router-port (loopback) or --connect ENDPOINT")
    router = args.cmd == "sim"
    if getattr(args, "pki", None):  # the secure profile: mTLS, and the router's access control
        from agents.security import access_control, tls_extra

        ep = f"tls/127.0.0.1:{args.router_port}"
        me = {"sim": "sim", "shaper": "shaper"}.get(args.cmd) or args.name
        extra = tls_extra(Path(args.pki), me, listen=router)
        if router:
            extra["access_control"] = access_control(cfg.scenario.followers, args.run_id)
        return (BusConfig(mode="router", listen=(ep,), extra=extra) if router
                else BusConfig(mode="client", connect=(ep,), extra=extra))
    ep = f"tcp/127.0.0.1:{args.router_port}"
    if router:
        return BusConfig(mode="router", listen=(ep,))
    return BusConfig(mode="client", connect=(ep,))


def cmd_role(args) -> int:
    """A daemon: open the bus, serve the role, close the bus on every exit path."""
    import signal

    from agents.bus import ZenohBus, open_retrying

    cfg = _load(args)

    def stop(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    signal.signal(signal.SIGTERM, stop)
    work = Path(args.work)
    bus_cfg = _bus_config(args, cfg)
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
            if args.cmd == "sim":
                from sim.runtime.simd import run_sim

                return run_sim(cfg, bus, args.run_id, work, args.step_timeout)
            if args.cmd == "shaper":
                from sim.runtime.shaperd import run_shaper

                return run_shaper(cfg, bus, args.run_id, work, args.step_timeout)
            from agents.runtime.daemon import run_agent

            return run_agent(cfg, args.name, bus, args.run_id, work, args.step_timeout)
        except KeyboardInterrupt:
            log.warning("%s stopped by a signal", args.cmd)
            return 130


def cmd_router(args) -> int:
    """A Zenoh router on the given endpoints, so agents on other machines meet through it."""
    import signal
    import threading

    from agents.bus import BusConfig, ZenohBus

    extra = {}
    if args.pki:  # the secure profile: mTLS with the fleet's CA, and its access control
        from agents.security import access_control, tls_extra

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


def cmd_pki(args) -> int:
    """`rdv pki DIR`: the CA and a certificate per process of a fleet (router, sim, shaper,
    bridge, operator, leader, f1..fN), for the secure profile across machines."""
    from agents.security import PKIError, make_pki, process_names

    try:
        out = make_pki(Path(args.dir), ["router", *process_names(args.followers)],
                       days=args.days)
    except PKIError as exc:
        print(f"rdv pki: {exc}", file=sys.stderr)
        return 2
    print(f"CA and certificates in {out}/ (keys mode 0600): give each machine ca.pem and "
          "its processes' <name>.pem/.key, and pass --pki DIR to `rdv router` and the roles")
    return 0


def cmd_shaper_config(args) -> int:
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


def cmd_report(args) -> int:
    from sim.analysis.report import main as report_main

    return report_main(args)


def cmd_replay(args) -> int:
    from sim.analysis.replay import main as replay_main

    return replay_main(args)


def cmd_export_mcap(args) -> int:
    from sim.analysis.mcap_export import main as mcap_main

    return mcap_main(args)


def cmd_status(args) -> int:
    from sim.analysis.status import main as status_main

    return status_main(args)


def cmd_fuzz(args) -> int:
    from sim.campaigns.fuzz import main as fuzz_main

    return fuzz_main(args)


def cmd_campaign(args) -> int:
    from sim.campaigns.campaign import main as campaign_main

    return campaign_main(args)


def cmd_reliability(args) -> int:
    from sim.campaigns.reliability import main as reliability_main

    return reliability_main(args)


def cmd_bench_scale(args) -> int:
    from sim.bench.scale import main as bench_main

    return bench_main(args)


def cmd_bench_suite(args) -> int:
    from sim.bench.scale import suite

    return suite(args)


def cmd_bench_startup(args) -> int:
    from sim.bench.startup import main as bench_main

    return bench_main(args)


def cmd_bench_autopilot(args) -> int:
    from sim.bench.autopilot import main as bench_main

    return bench_main(args)


def cmd_bench_runtime(args) -> int:
    from sim.bench.runtime import main as bench_main

    return bench_main(args)


def cmd_bench(args) -> int:
    from sim.bench.solve import main as bench_main

    return bench_main(args)


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    """The `rdv` parser and its subcommands (also the source of docs/CLI.md)."""
    parser = argparse.ArgumentParser(prog="rdv", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", help="run a scenario and write its results")
    _config_arg(p)
    p.add_argument("--out", default="runs/latest", help="results directory")
    p.add_argument("--inproc", action="store_true",
                   help="all agents in this process (default: one process per role)")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_run)
    for role, helptext in (("sim", "the world and the lockstep clock (a daemon)"),
                           ("shaper", "the network between the agents (a daemon)"),
                           ("agent", "one agent: leader or fN (a daemon)")):
        r = sub.add_parser(role, help=helptext)
        if role == "agent":
            r.add_argument("name", help="leader, f1, f2, ...")
        _config_arg(r)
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
    fz = sub.add_parser("fuzz", help="hostile messages on every key during a run")
    _config_arg(fz)
    fz.add_argument("--messages", type=int, default=100_000)
    fz.add_argument("--out", default="runs/fuzz")
    fz.set_defaults(func=cmd_fuzz)
    cp = sub.add_parser("campaign", help="fault rows or a parameter sweep over seeds")
    _config_arg(cp)
    cp.add_argument("--seeds", default="0-9", help="e.g. 0-9 or 0,3,5 (default %(default)s)")
    cp.add_argument("--sweep", default=None, metavar="KEY=V1,V2,...",
                    help="sweep one config value instead of running the fault rows")
    cp.add_argument("--jobs", type=int, default=0, help="parallel runs (default: cores)")
    cp.add_argument("--out", default="runs/campaign")
    cp.add_argument("-q", "--quiet", action="store_true")
    cp.set_defaults(func=cmd_campaign)
    rb = sub.add_parser("reliability",
                        help="every fault and attack class; writes the reliability document")
    _config_arg(rb)
    rb.add_argument("--profile", choices=("quick", "full"), default="quick",
                    help="quick: CI's subset; full: the whole campaign (default %(default)s)")
    rb.add_argument("--out", default="runs/reliability",
                    help="directory of reliability.json and RELIABILITY.md")
    rb.add_argument("--doc", default=None, metavar="PATH",
                    help="also write the document here (default: docs/RELIABILITY.md for "
                         "--profile full, none for quick)")
    rb.add_argument("--only", default=None, metavar="KEY,KEY",
                    help="run only these classes (keys of sim/reliability.py REGISTRY)")
    rb.add_argument("--jobs", type=int, default=0, help="parallel runs (default: cores)")
    rb.set_defaults(func=cmd_reliability)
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
    br = sub.add_parser("bench-runtime", help="runtime benchmark: codec, multi vs one process")
    _config_arg(br)
    br.add_argument("--out", default="bench/runtime.json")
    br.add_argument("--no-realtime", action="store_true",
                    help="leave out the two 60 s realtime runs")
    br.set_defaults(func=cmd_bench_runtime)
    ba = sub.add_parser("bench-autopilot",
                        help="MAVLink bridge latency and rates, JSBSim + autopilot speed")
    ba.add_argument("--out", default="bench/autopilot.json")
    ba.add_argument("--seconds", type=float, default=5.0,
                    help="length of each stream measurement, s")
    ba.set_defaults(func=cmd_bench_autopilot)
    bu = sub.add_parser("bench-startup",
                        help="agent process start-up time and resident memory per fleet")
    bu.add_argument("--repeats", type=int, default=3, help="starts per fleet")
    bu.add_argument("--out", default="bench/startup.json")
    bu.set_defaults(func=cmd_bench_startup)
    bs = sub.add_parser("bench-scale",
                        help="solve times (leader; follower with 0, 5, 11, 23 neighbours), "
                        "fatrop vs ipopt, and each fleet's closed loop")
    bs.add_argument("--neighbours", type=int, nargs="+", default=[0, 5, 11, 23],
                    choices=(0, 5, 11, 23))
    bs.add_argument("--seed", type=int, default=0)
    bs.add_argument("--followers", type=int, default=6, help="followers recorded per fleet")
    bs.add_argument("--max-steps", dest="max_steps", type=int, default=60)
    bs.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE")
    bs.add_argument("--no-loops", dest="no_loops", action="store_true",
                    help="skip the closed-loop runs of each fleet (one process, processes)")
    bs.add_argument("--out", default="bench/scale.json")
    bs.set_defaults(func=cmd_bench_scale)
    su = sub.add_parser("bench-suite", help="bench-scale and bench-startup in one run: "
                        "bench/results.json and .md")
    su.add_argument("--seed", type=int, default=0)
    su.add_argument("--followers", type=int, default=6, help="followers recorded per fleet")
    su.add_argument("--max-steps", dest="max_steps", type=int, default=60)
    su.add_argument("--repeats", type=int, default=3, help="agent starts per fleet")
    su.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE")
    su.add_argument("--out", default="bench/results.json")
    su.set_defaults(func=cmd_bench_suite)
    b = sub.add_parser("bench", help="solve-time benchmark: default solver vs ipopt")
    _config_arg(b)
    b.add_argument("--out", default="bench/solve_times.json")
    b.add_argument("--seeds", type=int, default=3)
    b.set_defaults(func=cmd_bench)
    return parser, {k: v for k, v in sub.choices.items() if k != "bridge"}


def main(argv: list[str] | None = None) -> int:
    parser, _ = build_parser()
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["bridge"]:  # its own parser (bridge/daemon.py) takes every option
        from bridge.daemon import main as bridge_main

        return bridge_main(argv[1:])
    args = parser.parse_args(argv)
    daemon = args.cmd in ("sim", "shaper", "agent")
    logging.basicConfig(level=logging.DEBUG if args.verbose else
                        logging.INFO if daemon else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        prof_dir = os.environ.get("RDV_PROFILE_DIR") if daemon else None
        if prof_dir:  # a developer's aid: where a daemon's CPU goes, per process
            import cProfile

            with cProfile.Profile() as prof:
                rc = args.func(args)
            Path(prof_dir).mkdir(parents=True, exist_ok=True)
            tag = f"{args.cmd}.{getattr(args, 'name', '')}.{os.getpid()}"
            prof.dump_stats(Path(prof_dir) / f"{tag}.prof")
            return rc
        return args.func(args)
    except ConfigError as exc:
        print(f"rdv: config error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
