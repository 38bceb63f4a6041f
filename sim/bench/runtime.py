"""Runtime benchmark, every figure from the same run: the wire codec; publish -> deliver
latency through a Zenoh router with the shaper off and through a zero-loss shaper process;
the paper scenario's wall time in one process and as separate processes in lockstep; and the
realtime clock at 5 Hz for 60 s (the paper scenario, and a stress variant whose followers
never land so that all six solve at every step). Prints and writes the figures."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from agents import wire
from sim.runtime.launch import stop_group

__all__ = ["codec_us", "latency", "main", "multi_vs_inproc", "realtime"]


def codec_us(n: int = 5000) -> dict[str, float]:
    msg = wire.Trajectory(wire.Header("f1", 0, 3, 0.6), "follower",
                          np.random.default_rng(0).normal(size=(21, 9)))
    t0 = time.perf_counter()
    for _ in range(n):
        data = wire.encode(msg)
    t1 = time.perf_counter()
    for _ in range(n):
        wire.decode_for_key(wire.key_traj("b", "f1"), data)
    t2 = time.perf_counter()
    return {"bytes": len(data), "encode_us": (t1 - t0) / n * 1e6,
            "decode_validate_us": (t2 - t1) / n * 1e6}


def _percentiles(x: list[float]) -> dict[str, float]:
    a = np.asarray(x, float) * 1e3
    return {"count": int(a.size), "median_ms": float(np.median(a)),
            "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def _start(argv: list[str], log: Path) -> subprocess.Popen:
    f = open(log, "w")  # noqa: SIM115 (the child keeps it; closed with the process)
    return subprocess.Popen([sys.executable, "-m", "sim.cli", *argv], stdout=f,
                            stderr=subprocess.STDOUT, start_new_session=True)


def latency(config: str, work: Path, n: int = 1000, rate_hz: float = 200.0) -> dict:
    """Publish -> deliver of a 21x9 trajectory (encode, Zenoh, decode + validate included)
    between two client sessions of a router process: directly, and through a zero-loss
    shaper process on the realtime clock (one copy per receiver; f2's copy is timed)."""
    from agents.bus import BusConfig, ZenohBus, free_port

    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = _start(["router", "--listen", ep], work / "router.log")
    out: dict = {}
    procs = [router]
    try:
        time.sleep(0.8)
        client = BusConfig(mode="client", connect=(ep,))
        with ZenohBus(client) as pub_bus, ZenohBus(client) as sub_bus:
            for label, src_key, dst_key in (
                    ("shaper_off", wire.key_traj("bench", "f1"), wire.key_traj("bench", "f1")),
                    ("shaper_zero_loss", wire.key_traj("bench", "f1"),
                     wire.key_link("bench", "f2", "f1"))):
                if label == "shaper_zero_loss":
                    tokens = [pub_bus.declare_token(wire.key_alive("bench", a))
                              for a in ("leader", "f1", "f2", "f3")]
                    procs.append(_start(
                        ["shaper", config, "--set", "scenario.followers=3",
                         "--set", "runtime.clock='realtime'", "--set", "comm.silent=[]",
                         "--set", "comm.leader_heard=true", "--run-id", "bench",
                         "--router-port", str(port), "--work", str(work),
                         "--step-timeout", "60"], work / "shaper.log"))
                sent: dict[int, float] = {}
                lat: list[float] = []

                def on(key: str, data: bytes, sent=sent, lat=lat) -> None:
                    msg = wire.decode_for_key(key, data)
                    t_sent = sent.get(msg.header.seq)
                    if t_sent is not None:
                        lat.append(time.perf_counter() - t_sent)

                sub = sub_bus.subscribe(dst_key, on)
                states = np.random.default_rng(0).normal(size=(21, 9))
                end = time.monotonic() + 20  # routes (and the shaper) come up first
                seq = 0
                while not lat and time.monotonic() < end:
                    sent[seq] = time.perf_counter()
                    pub_bus.put(src_key, wire.encode(wire.Trajectory(
                        wire.Header("f1", seq, seq, seq * 0.2), "follower", states)))
                    seq += 1
                    time.sleep(0.05)
                lat.clear()
                for _ in range(n):
                    sent[seq] = time.perf_counter()
                    pub_bus.put(src_key, wire.encode(wire.Trajectory(
                        wire.Header("f1", seq, seq, seq * 0.2), "follower", states)))
                    seq += 1
                    time.sleep(1.0 / rate_hz)
                time.sleep(0.3)
                sub.undeclare()
                out[label] = _percentiles(lat)
                out[label]["lost"] = n - len(lat)
                if label == "shaper_zero_loss":
                    pub_bus.put(wire.key_ack("bench", wire.WORLD), wire.encode(wire.StepAck(
                        wire.Header(wire.WORLD, 0, seq, seq * 0.2), seq)))
                    procs[-1].wait(timeout=20)
                    for tok in tokens:
                        tok.undeclare()
    finally:
        for p in reversed(procs):
            stop_group(p, 10.0)
    return out


def realtime(cfg_args: list[str], cfg, work: Path, label: str, extra: list[str]) -> dict:
    """A 60 s realtime run (300 steps at 5 Hz): deadlines missed, input latency, busy time."""
    from agents.config import load_config
    from sim.runtime.launch import launch

    over = ["runtime.clock='realtime'", "runtime.stop_when_landed=false",
            "scenario.max_steps=300", *extra]
    args = cfg_args + [a for o in over for a in ("--set", o)]
    c = load_config(Path(cfg_args[0]), [*_overrides(cfg_args), *over], cfg.scenario.seed)
    t0 = time.perf_counter()
    res = launch(c, args, work / label, timeout_s=400)
    wall = time.perf_counter() - t0
    rt = res.runtime
    modes = res.record["modes"]
    return {"wall_s": wall, "steps": int(modes.shape[0]),
            "solving_steps": int(np.sum((modes != "landed") & (modes != ""))),
            "missed_deadlines": rt["missed_deadlines"], "deadline_ms": rt["deadline_s"] * 1e3,
            "tick_late_ms_max": rt["tick_late_ms_max"],
            "input_latency_ms_max": max(a["input_latency_ms_max"] for a in rt["agents"].values()),
            "busy_ms_max": max(a["busy_ms_max"] for a in rt["agents"].values()),
            "per_agent": rt["agents"]}


def _overrides(cfg_args: list[str]) -> list[str]:
    return [cfg_args[i + 1] for i, a in enumerate(cfg_args) if a == "--set"]


def multi_vs_inproc(cfg, config_argv: list[str]) -> tuple[dict, object]:
    """The scenario in one process and then as processes in lockstep on loopback, in the same
    run: wall times, their ratio, real-time factors (total, and the lockstep pace after
    start-up), whether the trajectories are equal; and the multi-process result."""
    from sim.runtime.launch import launch
    from sim.runtime.runner import run_inproc

    t0 = time.perf_counter()
    inproc = run_inproc(cfg)
    res: dict = {"inproc_wall_s": time.perf_counter() - t0}
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        multi = launch(cfg, config_argv, Path(tmp))
        res["multiprocess_wall_s"] = time.perf_counter() - t0
    steps = int(inproc.record["solve_ms"].shape[0])
    res["steps"] = steps
    res["simulated_s"] = steps * cfg.scenario.dt
    res["multi_over_inproc"] = res["multiprocess_wall_s"] / res["inproc_wall_s"]
    res["multiprocess_realtime_factor"] = res["simulated_s"] / res["multiprocess_wall_s"]
    res["lockstep_step_ms_median"] = float(multi.runtime["step_ms_median"])
    res["lockstep_steady_realtime_factor"] = cfg.scenario.dt * 1e3 / res[
        "lockstep_step_ms_median"]
    res["equal_trajectories"] = bool(np.array_equal(multi.record["x"], inproc.record["x"]))
    return res, multi


def main(args, cfg, argv: list[str]) -> int:
    """`rdv bench runtime`: the scenario `cfg` (loaded by another process from `argv`)."""
    res: dict = {"codec_21x9": codec_us()}
    walls, _ = multi_vs_inproc(cfg, argv)
    res.update(walls)
    steps = res["steps"]
    res["targets"] = {"multi_over_inproc": 2.0, "multiprocess_realtime_factor": 5.0,
                      "realtime_missed_deadlines": 0}
    with tempfile.TemporaryDirectory() as tmp:
        res["latency_21x9"] = latency(argv[0], Path(tmp))
        if not args.no_realtime:
            res["realtime_60s"] = realtime(argv, cfg, Path(tmp), "paper", [])
            res["realtime_60s_stress"] = realtime(argv, cfg, Path(tmp), "stress",
                                                  ["follower.eps=0.001"])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    c = res["codec_21x9"]
    print(f"codec 21x9 trajectory: {c['bytes']} B, encode {c['encode_us']:.1f} us, "
          f"decode+validate {c['decode_validate_us']:.1f} us")
    print(f"paper scenario ({steps} steps, {res['simulated_s']:.1f} s simulated): "
          f"one process {res['inproc_wall_s']:.1f} s, processes {res['multiprocess_wall_s']:.1f}"
          f" s (x{res['multi_over_inproc']:.2f}; {res['multiprocess_realtime_factor']:.2f}x "
          f"real time); equal trajectories: {res['equal_trajectories']}")
    print(f"lockstep pace after start-up: median step {res['lockstep_step_ms_median']:.0f} ms "
          f"({res['lockstep_steady_realtime_factor']:.1f}x real time)")
    for k, v in res["latency_21x9"].items():
        print(f"publish -> deliver, {k}: median {v['median_ms']:.2f} ms, p99 "
              f"{v['p99_ms']:.2f} ms, max {v['max_ms']:.2f} ms over {v['count']} "
              f"(lost {v['lost']})")
    for k in ("realtime_60s", "realtime_60s_stress"):
        if k in res:
            v = res[k]
            print(f"{k}: {v['steps']} steps in {v['wall_s']:.1f} s, {v['solving_steps']} "
                  f"follower solves, missed deadlines {v['missed_deadlines']} (deadline "
                  f"{v['deadline_ms']:.0f} ms), input latency max {v['input_latency_ms_max']:.0f}"
                  f" ms, busy max {v['busy_ms_max']:.0f} ms")
    print(f"written {out}")
    return 0
