"""`rdv run` with `plant.kind = "external"` on real ArduCopter SITL instances (the binary in
``RDV_ARDUCOPTER``; skipped without it): the instances are started here with homes on the
scenario's start circle (bridge/sitl.py, as `rdv sitl` does, listed in a sitl.json), the run
flies them through the bridge on the wall clock, and they are stopped by PID at the end.

Every follower must reach its start (the bridge's start phase), land on the virtual deck
within 0.25 m, and the run's metrics.json, record.npz and `rdv report` be as for the other
plants. The true pairwise distance from telemetry must be >= R: below it a test ends as a
known open failure naming the measured distance (xfail), never as a pass. Each run boots its
instances (≈ 48 s to the EKF) and climbs to the start first: about a minute and a half for
two (the boat holding station in the default run, at 1 m/s ``slow``), more for the paper's
six (``slow``).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from support import arducopter_binary, separation_open

from agents.config import load_config
from agents.rendezvous import start_positions
from bridge.sitl import free_instances, homes_at, start_sitl, stop_sitl, wait_listening
from sim.cli.sitl import FAILSAFE_PARAMS, TRACKING_PARAMS

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "external.toml"
LANDING_ERROR_MAX_M = 0.25

pytestmark = [pytest.mark.sitl]

#: the failsafes docs/BRIDGE.md gives, and the limits of GUIDED's target shaping set just
#: outside the followers' model (docs/BRIDGE.md, "The external plant")
FLEET_PARAMS = {**FAILSAFE_PARAMS, **TRACKING_PARAMS}


def _start_fleet(binary: Path, sets: list[str], where: Path,
                 params: dict[str, float] | None = None) -> tuple[list, Path]:
    """One instance per follower, homes on the start circle, listed like `rdv sitl` does."""
    cfg = load_config(CONFIG, sets)
    starts = start_positions(cfg)
    homes = homes_at([(float(p[0]), float(p[1])) for p in starts])
    first = free_instances(len(starts))[0]
    sitls, rows = [], []
    try:
        for i, p in enumerate(starts):
            s = start_sitl(binary, first + i, where / f"f{i + 1}", home=homes[i],
                           params={**FLEET_PARAMS, **(params or {})}, sysid=i + 1)
            sitls.append(s)
            wait_listening(s)
            rows.append({"agent": f"f{i + 1}", "url": s.url, "pid": s.pid, "sysid": i + 1,
                         "start_enu_m": [float(v) for v in p],
                         "origin_enu_m": [float(p[0]), float(p[1]), 0.0]})
    except BaseException:
        for s in sitls:
            stop_sitl(s)
        raise
    listing = where / "sitl.json"
    listing.write_text(json.dumps({"instances": rows}, indent=1))
    return sitls, listing


def _children_cpu_s() -> float:
    """CPU seconds of this process's reaped children and theirs (the run, the instances)."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _fly(tmp_path: Path, sets: list[str], timeout_s: float,
         params: dict[str, float] | None = None) -> tuple[dict, float]:
    """The external run on a fresh fleet: its metrics and wall time."""
    binary = arducopter_binary()
    sitls, listing = _start_fleet(binary, sets, tmp_path / "sitl", params)
    out = tmp_path / "run"
    t0 = time.monotonic()
    cpu0 = _children_cpu_s()
    try:
        proc = subprocess.run(
            ["nice", "-n", "10", sys.executable, "-m", "sim.cli", "run", str(CONFIG),
             *(a for s in [*sets, f'external.sitl_json="{listing}"'] for a in ("--set", s)),
             "--out", str(out), "--no-plots"],
            cwd=ROOT, stdin=subprocess.DEVNULL, capture_output=True, text=True,
            timeout=timeout_s, check=False)
    finally:
        for s in sitls:
            stop_sitl(s)
    wall = time.monotonic() - t0
    cpu = _children_cpu_s() - cpu0  # the run's processes and the instances, all reaped
    print(proc.stdout[-3000:], proc.stderr[-3000:])
    print(f"CPU {cpu:.0f} s in {wall:.0f} s of wall time ({cpu / wall:.2f} cores)")
    metrics_file = out / "metrics.json"
    assert metrics_file.exists(), proc.stderr[-3000:]
    assert (out / "record.npz").exists()
    report = subprocess.run([sys.executable, "-m", "sim.cli", "report", str(out)], cwd=ROOT,
                            capture_output=True, text=True, timeout=60, check=False)
    assert report.returncode == 0, report.stderr
    assert all(s.proc.poll() is not None for s in sitls)
    return json.loads(metrics_file.read_text()), wall


def _check(m: dict, followers: int, r_m: float) -> None:
    ext = m["runtime"]["external"]
    for n, v in ext["vehicles"].items():
        print(f"{n}: STREAMING {v['streaming_s']:.1f} s, start reached {v['start_reached_s']} s"
              f" (error {v['start_error_m']}), ended {v['ended_s']}")
    print({n: (a["landing_step"], a["landing_error_m"]) for n, a in m["agents"].items()},
          "min pair", m["min_pair_distance_m"], "wall", m["wall_s"])
    assert len(ext["vehicles"]) == followers
    assert all(v["start_reached_s"] is not None for v in ext["vehicles"].values())
    assert m["outcome"] == "landed", m["reason"]
    assert m["all_landed"]
    errs = [a["landing_error_m"] for a in m["agents"].values()]
    assert max(errs) <= LANDING_ERROR_MAX_M, errs
    assert all(v["ended_s"] is not None for v in ext["vehicles"].values())
    # the bar is R; below it the test ends as a known open failure naming the distance
    separation_open(m["min_pair_distance_m"], r_m, "on ArduCopter SITL")


def _two(tmp_path: Path, speed: float, extra: tuple[str, ...] = ()) -> None:
    sets = ["scenario.followers=2", f"leader.speed={speed}", *extra]
    m, wall = _fly(tmp_path, sets, 420.0)
    print(f"two SITL vehicles, boat at {speed} m/s: run {wall:.0f} s")
    _check(m, 2, load_config(CONFIG, sets).safety.R)
    rec = np.load(tmp_path / "run" / "record.npz")
    assert rec["fine_p"].shape[1] == 2


@pytest.mark.slow  # about 70 s: .ci/run runs it as a step of its own
def test_two_sitl_vehicles_land_on_the_virtual_deck_boat_holding(tmp_path: Path) -> None:
    _two(tmp_path, 0.0)


@pytest.mark.slow
def test_two_sitl_vehicles_land_on_the_virtual_deck_boat_at_1_mps(tmp_path: Path) -> None:
    _two(tmp_path, 1.0)


@pytest.mark.slow
def test_two_sitl_vehicles_under_the_secure_profile(tmp_path: Path) -> None:
    """The same flight with every process on mutual TLS and the access-control list (the
    bridge's own certificate; the vehicles' MAVLink links are as without it)."""
    _two(tmp_path, 0.0, ("runtime.secure=true",))


@pytest.mark.slow
def test_the_paper_fleet_of_six_on_sitl(tmp_path: Path) -> None:
    """Open on two cores shared with other work: the six reach their starts, but a fifth of
    their inputs missed the 180 ms deadline there and 2-4 of 6 landed (docs/BRIDGE.md). A
    fleet that does not land ends as a known open failure naming what it did."""
    m, wall = _fly(tmp_path, [], 600.0)
    print(f"six SITL vehicles: run {wall:.0f} s")
    ext = m["runtime"]["external"]
    assert len(ext["vehicles"]) == 6
    assert all(v["start_reached_s"] is not None for v in ext["vehicles"].values())
    landed = [n for n, a in m["agents"].items() if a["landed"]]
    if len(landed) < 6:
        pytest.xfail(f"six on SITL: {len(landed)} of 6 landed, "
                     f"{m['runtime']['missed_deadlines']} inputs missed their deadline, "
                     f"closest pair {m['min_pair_distance_m']:.3f} m (open)")
    _check(m, 6, load_config(CONFIG).safety.R)
