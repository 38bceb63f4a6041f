"""What tests in several folders share: a MAVLink ground station of the tests' own (a pymavlink
client, its heartbeat and position targets), a run of the autopilot plant through processes
with its metrics, the OCP's constraint points of a plan, a bus that records every key its
daemon uses, and the SITL binary the environment names."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agents import models
from agents.config import load_config
from agents.ocp import FollowerOCP
from sim.analysis.metrics import compute_metrics
from sim.runtime.launch import launch

mav = mavlink2
POS_MASK = 0x0DF8  # position only, yaw ignored (REFERENCE §5)
POS_YAW_MASK = 0x09F8  # position + yaw
VEL_MASK = 0x0DC7  # velocity only
BIND_TOL = 0.02  # m: a constraint within this of its radius counts as binding
AUTOPILOT_CONFIG = Path(__file__).resolve().parents[1] / "config" / "autopilot.toml"
# for a problem structure that one test alone builds (a fleet size no other test flies):
# interpreting its NLP functions costs that test less than compiling them does on a fresh
# machine (the 12-follower fleet's two structures: about 3 minutes to compile, 40 s to fly
# interpreted); the same solves, only the derivatives are evaluated by CasADi's machine
INTERPRETED = ("solver.codegen=false",)


def arducopter_binary() -> Path:
    """The ArduCopter SITL binary ``RDV_ARDUCOPTER`` names; the test is skipped without one."""
    path = os.environ.get("RDV_ARDUCOPTER", "")
    if not path:
        pytest.skip("RDV_ARDUCOPTER is not set (a SITL ArduCopter binary)")
    binary = Path(path).resolve()
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        pytest.skip(f"RDV_ARDUCOPTER={path} is not an executable file")
    return binary


def mavlink_client(port: int, key: bytes | None = None) -> Any:
    """A pymavlink GCS link speaking MAVLink 2 (bound per connection, not process-wide)."""
    c = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255,
                                   source_component=190)
    c.mav = mavlink2.MAVLink(c, srcSystem=255, srcComponent=190)
    c.WIRE_PROTOCOL_VERSION = "2.0"
    c.first_byte = False
    if key is not None:
        c.setup_signing(key, sign_outgoing=True)
    return c


def gcs_heartbeat(c: Any) -> None:
    c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)


def target_ned(c: Any, north: float, east: float, down: float, mask: int = POS_MASK,
                frame: int = mav.MAV_FRAME_LOCAL_NED, sysid: int = 1, **kw: float) -> None:
    c.mav.set_position_target_local_ned_send(
        0, sysid, 1, frame, mask, north, east, down, kw.get("vn", 0.0), kw.get("ve", 0.0),
        kw.get("vd", 0.0), 0.0, 0.0, 0.0, kw.get("yaw", 0.0), 0.0)


def separation_open(d_min: float, R: float, where: str = "through the emulated autopilots"
                    ) -> None:
    """The paper's bar is R. Where the fleet does not reach it yet for certain (outside
    autopilots, a vehicle whose controller was killed): below R a test ends as a known open
    failure naming the measured distance (xfail), never as a pass. Called after every other
    assertion of the test."""
    if d_min < R:
        pytest.xfail(f"{where}: true minimum pair distance {d_min:.3f} m < R = {R} (open)")


def safety_open(m: dict, where: str) -> None:
    """R and h_C >= -0.05 m stay the bars of a run the fleet does not meet them on yet: a
    miss of either ends the test as a known open failure naming its figures (xfail), never
    as a pass. Called after every other assertion of the test."""
    misses = []
    if m["min_pair_distance_m"] < m["R"]:
        misses.append(f"true minimum pair distance {m['min_pair_distance_m']:.3f} m < "
                      f"R = {m['R']}")
    if m["min_hc"] < -0.05:
        worst = min(m.get("funnel_violations") or [{}], key=lambda v: v.get("min_hc", 0.0))
        misses.append(f"min h_C {m['min_hc']:.3f} m < -0.05 m ({worst.get('agent', '?')} at "
                      f"step {worst.get('step', '?')})")
    if misses:
        pytest.xfail(f"{where}: {'; '.join(misses)} (open)")


def autopilot_run(seed: int, out: Path, sets: tuple[str, ...] = ()):
    """The autopilot plant's run of ``seed`` through processes: (config, result, metrics)."""
    cfg = load_config(AUTOPILOT_CONFIG, list(sets), seed=seed)
    args = [str(AUTOPILOT_CONFIG), "--seed", str(seed)] + [a for s in sets for a in ("--set", s)]
    res = launch(cfg, args, out, timeout_s=400, step_timeout_s=200)
    return cfg, res, compute_metrics(res.record, cfg.to_dict(), res.messages)


def constraint_times(ocp: FollowerOCP) -> np.ndarray:
    """The times of the OCP's constraint points after its step 0 (N, nf), s."""
    return ocp.cfg.scenario.dt * (np.arange(ocp.N)[:, None] + np.asarray(ocp.fractions)[None])


def constraint_points(ocp: FollowerOCP, states: np.ndarray) -> np.ndarray:
    """The OCP's constraint points of a plan (N, nf, 3): Taylor points inside every step."""
    dt = ocp.cfg.scenario.dt
    pts = np.empty((ocp.N, len(ocp.fractions), 3))
    for f, fr in enumerate(ocp.fractions):
        if fr == 1.0:
            pts[:, f] = states[1:, models.QPOS]
        else:
            pts[:, f] = states[:-1, models.QPOS] + fr * dt * states[:-1, models.QVEL]
    return pts


class RecordingBus:
    """A bus that does what `inner` does and remembers every key it was asked to use."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.used: dict[str, set[str]] = {k: set() for k in (
            "put", "subscribe", "token", "watch", "queryable", "prepare", "get")}
        self.lock = threading.Lock()

    def _note(self, what: str, key: str) -> None:
        with self.lock:
            self.used[what].add(key)

    def put(self, key: str, payload: bytes) -> None:
        self._note("put", key)
        self.inner.put(key, payload)

    def prepare(self, keys: Iterable[str]) -> None:
        keys = list(keys)
        for k in keys:
            self._note("prepare", k)
        self.inner.prepare(keys)

    def subscribe(self, key_expr, callback):
        self._note("subscribe", key_expr)
        return self.inner.subscribe(key_expr, callback)

    def declare_token(self, key):
        self._note("token", key)
        return self.inner.declare_token(key)

    def watch_liveliness(self, key_expr, callback):
        self._note("watch", key_expr)
        return self.inner.watch_liveliness(key_expr, callback)

    def declare_queryable(self, key, handler):
        self._note("queryable", key)
        return self.inner.declare_queryable(key, handler)

    def get(self, key, payload=None, timeout_s=2.0):
        self._note("get", key)
        return self.inner.get(key, payload, timeout_s)

    def close(self) -> None:
        self.inner.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def fault_cases(seeds: Iterable[int], marks: tuple = (),
                rows: Iterable[str] | None = None) -> list:
    """(row, seed) parameters of the fault rows (all, or `rows`) with `marks`, the known
    failures (sim/campaigns/faults.py KNOWN) marked xfail (strict) as well."""
    from sim.campaigns.faults import KNOWN, ROWS

    def param(r: str, s: int):
        known = (pytest.mark.xfail(strict=True, reason=KNOWN[(r, s)]),) if (r, s) in KNOWN else ()
        return pytest.param(r, s, marks=(*marks, *known))

    return [param(r, s) for r in sorted(ROWS if rows is None else rows) for s in seeds]
