"""Runtime benchmark: the wire codec, and the paper scenario's wall time in one process and
as separate processes in lockstep, in the same run. Prints and writes the figures."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

from agents import wire


def codec_us(n: int = 5000) -> dict[str, float]:
    msg = wire.Trajectory(wire.Header("f1", 0, 3, 0.6), "follower",
                          np.random.default_rng(0).normal(size=(21, 9)))
    t0 = time.perf_counter()
    for _ in range(n):
        data = wire.encode(msg)
    t1 = time.perf_counter()
    for _ in range(n):
        wire.decode_for_key("rdv/b/traj/f1", data)
    t2 = time.perf_counter()
    return {"bytes": len(data), "encode_us": (t1 - t0) / n * 1e6,
            "decode_validate_us": (t2 - t1) / n * 1e6}


def main(args) -> int:
    from sim.cli import _config_argv, _load
    from sim.launch import launch
    from sim.runner import run_inproc

    cfg = _load(args)
    res: dict = {"codec_21x9": codec_us()}
    t0 = time.perf_counter()
    inproc = run_inproc(cfg)
    res["inproc_wall_s"] = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        multi = launch(cfg, _config_argv(args), Path(tmp))
        res["multiprocess_wall_s"] = time.perf_counter() - t0
    steps = int(inproc.record["solve_ms"].shape[0])
    res["steps"] = steps
    res["simulated_s"] = steps * cfg.scenario.dt
    res["multi_over_inproc"] = res["multiprocess_wall_s"] / res["inproc_wall_s"]
    res["multiprocess_realtime_factor"] = res["simulated_s"] / res["multiprocess_wall_s"]
    res["equal_trajectories"] = bool(np.array_equal(multi.record["x"], inproc.record["x"]))
    res["targets"] = {"multi_over_inproc": 2.0, "multiprocess_realtime_factor": 5.0}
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
    print(f"written {out}")
    return 0
