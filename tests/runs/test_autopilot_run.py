"""The autopilot plant end to end through real processes: sim (the emulated autopilots on
JSBSim), shaper, bridge and seven agents over Zenoh and MAVLink/UDP on loopback, in lockstep
(its run on the realtime clock is in tests/realtime/test_wallclock_runs.py).

CI runs seed 0 and the fault cases; `pytest -m slow` adds seeds 1 and 2 and the run whose every
solve fails (about 5 minutes: each step waits out the targets that never come).
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from support import AUTOPILOT_CONFIG, autopilot_run, separation_open

from agents import wire
from agents.bus import free_port, open_client
from agents.config import load_config
from sim.analysis.metrics import compute_metrics
from sim.cli.main import main
from sim.runtime.launch import launch


def _check_landing(cfg, res, m) -> None:
    assert m["all_landed"], {n: a["landed"] for n, a in m["agents"].items()}
    for n, a in m["agents"].items():
        assert a["landing_error_m"] <= 0.25, (n, a["landing_error_m"])
    ap = res.runtime["autopilot"]
    assert not ap["target_misses"]
    for n, v in ap["vehicles"].items():
        assert v["setpoints_accepted"] > 0 and v["bridge_forwarded"] > 0, n
        assert v["bridge_mavlink_sent"] > 0 and v["bridge_telemetry"] > 0, n
        assert v["state_from_truth_steps"] == 0, n  # every step on the telemetry sample
        assert v["on_deck"] and not v["armed"], n  # resting on the deck, motors cut
        assert v["setpoints_refused"] == v["setpoints_invalid"] == 0, n


def test_autopilot_plant_lands_the_paper_scenario(tmp_path) -> None:
    cfg, res, m = autopilot_run(0, tmp_path / "run")
    _check_landing(cfg, res, m)
    # landed vehicles are carried by the deck: their last state is on it, near their spot
    x, xl = res.record["x"][-1], res.record["xl"][-1]
    off = x[:, :2] - xl[None, :2] - res.record["spots"][:, :2]
    assert np.all(np.linalg.norm(off, axis=1) <= 0.3)
    assert np.all(np.abs(x[:, 2]) <= 0.02)
    separation_open(m["min_pair_distance_m"], cfg.safety.R)


@pytest.mark.slow
@pytest.mark.parametrize("seed", (1, 2))
def test_autopilot_plant_lands_other_seeds(seed: int, tmp_path) -> None:
    cfg, res, m = autopilot_run(seed, tmp_path / "run")
    _check_landing(cfg, res, m)
    separation_open(m["min_pair_distance_m"], cfg.safety.R)


# the separation budget through the autopilots (docs/AUTOPILOT.md, "The paper's bars through
# the autopilots"): plans chained, the tracking bound counted once a side and kept across
# the funnel, plans inside the autopilots' envelope. In lockstep it meets both bars on seeds
# 0-9; on the realtime clock a follower late by a step breaks the chain (open), so it is
# not yet config/autopilot.toml's default.
BUDGET = ("safety.compat=true", "safety.margin=0", "follower.tilt_max=0.35",
          "follower.thrust_max_g=1.3")


def _check_safety(cfg, m) -> None:
    """The paper's bars through the autopilots: every pair >= R at every fine sample, the
    funnel within its tolerance (lockstep seeds 0-9: 1.296-1.418 m, h_C >= -0.043 m)."""
    assert m["separation_ok"] and m["min_pair_distance_m"] >= cfg.safety.R, \
        m["separation_violations"][:3]
    assert m["funnel_ok"] and m["min_hc"] >= -0.05, m["funnel_violations"][:3]


@pytest.mark.parametrize("seed", (0, pytest.param(1, marks=pytest.mark.slow),
                                  pytest.param(7, marks=pytest.mark.slow)))
def test_with_the_budget_the_autopilot_plant_keeps_r_and_the_funnel(seed: int,
                                                                     tmp_path) -> None:
    cfg, res, m = autopilot_run(seed, tmp_path / "run", BUDGET)
    _check_landing(cfg, res, m)
    _check_safety(cfg, m)


def test_inproc_refuses_the_autopilot_plant(tmp_path, capsys) -> None:
    assert main(["run", str(AUTOPILOT_CONFIG), "--inproc", "--out", str(tmp_path), "-q"]) == 2
    assert "plant.kind=autopilot needs the multi-process run" in capsys.readouterr().err


def _kill_during(cfg, args, out: Path, run: str, label: str, at_step: int):
    """Launch in a thread, SIGKILL process `label` when the clock reaches `at_step`."""
    port = free_port()
    box: dict = {}

    def target() -> None:
        try:
            box["res"] = launch(cfg, args, out, run=run, port=port, timeout_s=400,
                                step_timeout_s=200)
        except Exception as exc:  # reported by the caller's assertion
            box["err"] = exc

    th = threading.Thread(target=target)
    th.start()
    steps: list[int] = []
    with open_client(f"tcp/127.0.0.1:{port}") as bus:
        bus.subscribe(wire.key_clock(run), lambda k, p: steps.append(wire.decode(p).header.step))
        end = time.monotonic() + 300
        # the highest tick heard: a stalled step's sim sends older ticks again
        while (not steps or max(steps) < at_step) and time.monotonic() < end and th.is_alive():
            time.sleep(0.01)
        pids = json.loads((out / "procs" / "pids.json").read_text())
        os.kill(pids[label], signal.SIGKILL)
        killed_at = max(steps)
        th.join(timeout=400)
    assert "res" in box, box.get("err")
    return box["res"], killed_at


def _mode_times(log: list, mode: str) -> list[float]:
    return [t for t, m in log if m == mode]


def test_killing_the_bridge_mid_descent_every_vehicle_fails_safe(tmp_path) -> None:
    """SIGKILL the bridge at step 10 (t = 2 s, followers near 6 m): each flying vehicle enters
    BRAKE within setpoint_timeout + 0.5 s of simulated time, then LAND; none flies away."""
    sets = ("scenario.max_steps=32",)
    cfg = load_config(AUTOPILOT_CONFIG, list(sets), seed=0)
    args = [str(AUTOPILOT_CONFIG), "--seed", "0", "--set", sets[0]]
    res, killed_at = _kill_during(cfg, args, tmp_path / "run", "kbridge", "bridge", 10)
    assert wire.BRIDGE in res.dead and killed_at <= res.dead[wire.BRIDGE] <= killed_at + 2
    dt, timeout = cfg.scenario.dt, cfg.autopilot.setpoint_timeout_s
    x = res.record["x"]
    k0 = res.dead[wire.BRIDGE]
    ap = res.runtime["autopilot"]["vehicles"]
    flying = [n for n, v in ap.items() if v["motors_cut_s"] is None]
    assert flying, "every follower landed before the bridge died"
    for i, n in enumerate(res.record["names"]):
        v = ap[str(n)]
        if v["motors_cut_s"] is not None:
            continue
        brake = _mode_times(v["mode_log"], "BRAKE")
        land = _mode_times(v["mode_log"], "LAND")
        assert brake and land, (n, v["mode_log"])
        assert brake[0] <= killed_at * dt + timeout + 0.5, (n, brake[0], killed_at)
        assert brake[0] < land[0]
        # it stays where it was: no fly-away (a few metres at most, and not climbing)
        p = x[k0:, i, :3]
        assert np.max(np.linalg.norm(p[:, :2] - p[0, :2], axis=1)) <= 3.0, n
        assert np.max(p[:, 2]) <= p[0, 2] + 0.5, n
    assert res.record["x"][:, :, 2].max() <= cfg.follower.start_height + 0.5


def test_killing_one_follower_its_stream_stops_and_its_vehicle_fails_safe(tmp_path) -> None:
    """SIGKILL f3 at step 8: the bridge stops forwarding its setpoints within two stream
    periods, its vehicle brakes then lands, and the other five land."""
    sets = ("scenario.max_steps=45",)
    cfg = load_config(AUTOPILOT_CONFIG, list(sets), seed=0)
    args = [str(AUTOPILOT_CONFIG), "--seed", "0", "--set", sets[0]]
    res, killed_at = _kill_during(cfg, args, tmp_path / "run", "kf3", "f3", 8)
    assert set(res.dead) == {"f3"} and killed_at <= res.dead["f3"] <= killed_at + 2
    v = res.runtime["autopilot"]["vehicles"]["f3"]
    assert v["bridge_controller_lost"] == 1
    period_ms = 1e3 / cfg.bridge.rate_hz
    assert v["bridge_lost_to_last_send_ms"] is not None
    assert v["bridge_lost_to_last_send_ms"] <= 2 * period_ms
    assert _mode_times(v["mode_log"], "BRAKE") and _mode_times(v["mode_log"], "LAND")
    m = compute_metrics(res.record, cfg.to_dict(), res.messages)
    others = {n: a for n, a in m["agents"].items() if n != "f3"}
    assert all(a["landed"] for a in others.values()), others
    assert not m["agents"]["f3"]["landed"]
    separation_open(m["min_pair_distance_m"], cfg.safety.R)


@pytest.mark.slow
def test_when_every_solve_fails_setpoints_stop_and_the_autopilots_fail_safe(tmp_path) -> None:
    """The fallback ladder to its last rung: every solve fails (injected), each follower
    brakes, and after solver.max_fallback_steps fallbacks in a row it withholds its
    setpoints, so the bridge goes stale and each autopilot's setpoint-loss failsafe (BRAKE,
    then LAND) takes the vehicle; nobody comes near anybody."""
    limit, steps = 5, 30
    sets = (f"scenario.max_steps={steps}", "solver.inject_failures=1.0",
            f"solver.max_fallback_steps={limit}")
    cfg, res, m = autopilot_run(0, tmp_path / "run", sets)
    modes = res.record["modes"]
    assert np.all(np.isin(modes, ["fallback_shifted", "fallback_brake", "fallback_iterate"]))
    ap = res.runtime["autopilot"]["vehicles"]
    for n, a in res.runtime["agents"].items():
        if n == "leader":
            continue
        assert a["setpoints_withheld"] == steps - limit, (n, a)
        brake = _mode_times(ap[n]["mode_log"], "BRAKE")
        assert brake, (n, ap[n]["mode_log"])
        # its setpoints stopped after step `limit`; the failsafe followed within its timeout
        assert brake[0] <= (limit + 1) * cfg.scenario.dt + cfg.autopilot.setpoint_timeout_s \
            + 0.5, (n, brake)
    separation_open(m["min_pair_distance_m"], cfg.safety.R)
