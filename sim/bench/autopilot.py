"""The autopilot-plant benchmark (`rdv bench autopilot`): writes bench/autopilot.json.

1. Setpoint -> MAVLink bytes latency through the bridge: followers `put` a `wire.Setpoint` on
   Zenoh; `run_bridge` (lockstep mode, so the setpoint's stamp travels in time_boot_ms and
   identifies it) sends SET_POSITION_TARGET_LOCAL_NED; a minimal vehicle (raw UDP, pymavlink
   parser) stamps the arrival of each message's bytes.
2. Sustained stream rate for 6 and 24 vehicles: the messages per second each vehicle receives
   with followers publishing at the control rate (5 Hz) and the bridge at `rate_hz` (20 and
   100 Hz).
3. JSBSim + emulated autopilot steps per second per vehicle, 6 vehicles at 400 Hz, hovering.

Everything runs in this process on loopback (a Zenoh router session, two client sessions).
"""

from __future__ import annotations

import json
import logging
import math
import os
import select
import socket
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agents import wire
from agents.bus import BusConfig, ZenohBus, free_port
from agents.config import AutopilotCfg, BridgeCfg
from agents.layout import Q_Z
from bridge.daemon import run_bridge
from bridge.mavlink.targets import SET_POSITION_TARGET_LOCAL_NED
from sim.runtime.launch import free_udp_base
from sim.world.autopilot import AutopilotFleet

log = logging.getLogger(__name__)

__all__ = ["main"]



class _Vehicles:
    """N minimal autopilots on raw UDP sockets: heartbeat (GUIDED, armed) and arrival times of
    every SET_POSITION_TARGET_LOCAL_NED, keyed by (vehicle, time_boot_ms)."""

    def __init__(self, base: int, n: int) -> None:
        self.socks = []
        self.mavs = []
        for i in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", base + 10 * i))
            s.setblocking(False)
            self.socks.append(s)
            self.mavs.append(mavlink2.MAVLink(None, srcSystem=i + 1, srcComponent=1))
        self.peer: list[Any] = [None] * n
        self.arrivals: dict[tuple[int, int], float] = {}
        self.counts = np.zeros(n, int)
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._serve, daemon=True)

    def _beat(self, i: int) -> None:
        m = self.mavs[i]
        msg = m.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                 mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                                 | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED, 4,
                                 mavlink2.MAV_STATE_ACTIVE)
        self.socks[i].sendto(msg.pack(m), self.peer[i])

    def _serve(self) -> None:
        next_beat = 0.0
        fds = {s.fileno(): i for i, s in enumerate(self.socks)}
        while not self.stop.is_set():
            ready, _, _ = select.select(self.socks, [], [], 0.05)
            now = time.monotonic()
            for s in ready:
                i = fds[s.fileno()]
                try:
                    data, addr = s.recvfrom(65535)
                except OSError:
                    continue
                self.peer[i] = addr
                for msg in self.mavs[i].parse_buffer(data) or []:
                    if msg.get_msgId() == SET_POSITION_TARGET_LOCAL_NED:
                        self.counts[i] += 1
                        self.arrivals.setdefault((i, int(msg.time_boot_ms)), now)
            if now >= next_beat:
                next_beat = now + 0.5
                for i in range(len(self.socks)):
                    if self.peer[i] is not None:
                        self._beat(i)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2)
        for s in self.socks:
            s.close()


def _stream(n: int, seconds: float, rate_hz: float, pub_hz: float = 5.0) -> dict:
    """Followers publish at pub_hz for `seconds`; returns latency and per-vehicle rates."""
    port, run = free_port(), f"bench{n}"
    base = free_udp_base(n)
    agents = [f"f{i + 1}" for i in range(n)]
    veh = _Vehicles(base, n)
    veh.thread.start()
    stop = threading.Event()
    ep = f"tcp/127.0.0.1:{port}"
    put_at: dict[tuple[int, int], float] = {}
    out: dict = {}
    with ZenohBus(BusConfig(mode="router", listen=(ep,))), \
            ZenohBus(BusConfig(mode="client", connect=(ep,))) as bbus, \
            ZenohBus(BusConfig(mode="client", connect=(ep,))) as pbus:
        settings = BridgeCfg(base_port=base, rate_hz=rate_hz, stale_s=0.5, takeoff=False,
                             lockstep=True)
        box: dict = {}
        th = threading.Thread(target=lambda: box.update(
            stats=run_bridge(settings, bbus, run, agents, stop)), daemon=True)
        th.start()
        keys = [wire.key_setpoint(run, a) for a in agents]
        pbus.prepare(keys)
        seqs = [0] * n
        # warm-up: setpoints until every link streams
        t_end = time.monotonic() + 10
        step = 0
        while time.monotonic() < t_end and min(veh.counts) == 0:
            for i in range(n):
                _put(pbus, keys[i], agents[i], seqs[i], step)
                seqs[i] += 1
            step += 1
            time.sleep(1 / pub_hz)
        c0, t0 = veh.counts.copy(), time.monotonic()
        period = 1.0 / pub_hz
        k = 0
        while time.monotonic() < t0 + seconds:
            target = t0 + k * period
            time.sleep(max(0.0, target - time.monotonic()))
            for i in range(n):
                step += 1
                put_at[(i, round(_stamp(step) * 1000))] = time.monotonic()
                _put(pbus, keys[i], agents[i], seqs[i], step)
                seqs[i] += 1
            k += 1
        span = time.monotonic() - t0
        counts = veh.counts - c0
        time.sleep(0.3)
        stop.set()
        th.join(timeout=5)
    veh.close()
    lat = np.array([veh.arrivals[k] - t for k, t in put_at.items() if k in veh.arrivals]) * 1e3
    rates = counts / span
    out.update({
        "vehicles": n, "rate_hz": rate_hz, "publish_hz": pub_hz, "seconds": span,
        "latency_ms": {"n": int(lat.size), "median": float(np.median(lat)),
                       "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}
        if lat.size else {"n": 0},
        "delivered_fraction": float(lat.size / max(len(put_at), 1)),
        "per_vehicle_hz": {"median": float(np.median(rates)), "min": float(rates.min())},
        "total_msgs_per_s": float(rates.sum()),
    })
    return out


def _stamp(step: int) -> float:
    return (step + 1) * 0.001  # 1 ms apart: time_boot_ms names the setpoint


def _put(bus: ZenohBus, key: str, agent: str, seq: int, step: int) -> None:
    h = wire.Header(agent, seq, step, _stamp(step))
    a = 0.01 * (step % 100)
    sp = wire.Setpoint(h, np.array([math.cos(a), math.sin(a), 5.0]), np.zeros(3), np.zeros(3),
                       0.0)
    bus.put(key, wire.encode(sp))


def _physics(n: int = 6, seconds: float = 5.0, decimation: int = 2) -> dict:
    base = free_udp_base(n)
    starts = [np.array([3.0 * i, 0.0, 10.0]) for i in range(n)]
    s = AutopilotCfg(rate_hz=400.0, control_decimation=decimation)
    with AutopilotFleet(n, base, s, start_enu=starts, airborne=True) as fleet:
        fleet.advance(0.5)  # settle
        load = os.getloadavg()[0]  # a shared 2-core machine: the figure depends on it
        t0 = time.perf_counter()
        for _ in range(round(seconds / 0.02)):
            fleet.advance(0.02)
        wall = time.perf_counter() - t0
        drift = float(np.max(np.abs(fleet.states_enu()[:, Q_Z] - 10.0)))
    steps = n * seconds * s.rate_hz
    return {"vehicles": n, "rate_hz": s.rate_hz, "control_hz": s.rate_hz / s.control_decimation,
            "sim_s": seconds, "wall_s": wall, "vehicle_steps_per_s": steps / wall,
            "steps_per_s_per_vehicle": steps / wall / n, "realtime_factor": seconds / wall,
            "target_realtime_factor": 10.0, "hover_max_z_error_m": drift,
            "load_avg_1min_before": load}


def main(args: Any) -> int:
    """`args.out` (path of the JSON, default bench/autopilot.json), `args.seconds` (length of
    each stream measurement, default 5)."""
    out = Path(getattr(args, "out", None) or "bench/autopilot.json")
    seconds = float(getattr(args, "seconds", None) or 5.0)
    res: dict = {"physics": _physics(6, seconds),
                 "physics_control_100hz": _physics(6, seconds, decimation=4)}
    res["stream"] = [_stream(n, seconds, r) for n in (6, 24) for r in (20.0, 100.0)]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    p = res["physics"]
    print(f"JSBSim + autopilot, {p['vehicles']} vehicles at {p['rate_hz']:.0f} Hz: "
          f"{p['steps_per_s_per_vehicle']:.0f} steps/s per vehicle, "
          f"{p['realtime_factor']:.1f}x real time (target 10x) with control at "
          f"{p['control_hz']:.0f} Hz; {res['physics_control_100hz']['realtime_factor']:.1f}x "
          f"with control at 100 Hz")
    for s in res["stream"]:
        lat = s["latency_ms"]
        print(f"{s['vehicles']:>2} vehicles, bridge {s['rate_hz']:.0f} Hz: setpoint -> MAVLink "
              f"bytes median {lat.get('median', float('nan')):.2f} ms, p99 "
              f"{lat.get('p99', float('nan')):.2f} ms; stream {s['per_vehicle_hz']['median']:.1f}"
              f" Hz per vehicle (min {s['per_vehicle_hz']['min']:.1f}), "
              f"{s['total_msgs_per_s']:.0f} msg/s in all")
    print(f"written to {out}")
    return 0
