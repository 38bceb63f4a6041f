"""The MAVLink bridge process (`rdv bridge`): followers' setpoints from Zenoh -> each vehicle's
autopilot as SET_POSITION_TARGET_LOCAL_NED; the vehicles' telemetry -> Zenoh.

Per follower i (agent ``agents[i]``, vehicle sysid i+1) one worker thread owns the MAVLink link:
it sends the GCS heartbeat, runs the profile's start-up machine (``bridge.link.Startup``),
streams the latest *fresh* setpoint at ``rate_hz`` (and at once when a new one arrives), and
publishes telemetry. Fresh means: accepted by ``wire.decode_for_key`` (rejects counted by
reason), seq increasing (``wire.SeqGuard``), step not older than the last accepted step, and
arrived less than ``stale_s`` ago. When a follower's setpoints stop or go stale the bridge stops
streaming to its vehicle -- it never repeats a dead controller's last command -- and, if
configured, sends one BRAKE/LOITER request, so the autopilot's own failsafe acts.

Keys: subscribes ``rdv/<run>/setpoint/<agent>``; publishes ``rdv/<run>/telemetry/<agent>``
(``wire.Telemetry``, sender ``wire.BRIDGE``, one seq counter across vehicles so a receiver's
SeqGuard on (sender, kind) accepts all of them; header step = the last setpoint step forwarded
for that vehicle) and ``rdv/<run>/mavlink/<agent>/<MSGNAME>`` (msgpack dicts, informational)
for SYS_STATUS, COMMAND_ACK, STATUSTEXT, EXTENDED_SYS_STATE.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import select
import signal
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from agents import wire
from agents.bus import Bus
from agents.wallclock import first_seq
from bridge.link import (
    DEFAULT_COMPONENT,
    URL_SCHEMES,
    Startup,
    StartupConfig,
    VehicleLink,
    VehicleStatus,
    load_signing_key,
)
from bridge.setpoints import (
    CONTENTS,
    PROFILES,
    NonFiniteError,
    ProfileError,
    SetpointProfile,
    setpoint_to_target,
    telemetry_state,
)

log = logging.getLogger(__name__)

__all__ = ["INFO_MESSAGES", "STALE_ACTIONS", "BridgeSettings", "main",
           "run_bridge"]

INFO_MESSAGES: tuple[str, ...] = ("SYS_STATUS", "COMMAND_ACK", "STATUSTEXT",
                                  "EXTENDED_SYS_STATE")
STALE_ACTIONS: tuple[str, ...] = ("auto", "none", "brake", "loiter")
_SCHEMES = tuple(s.rstrip(":") for s in URL_SCHEMES)


# ----------------------------------------------------------------------------- settings


def _range(name: str, value: Any, lo: float, hi: float, *, integer: bool = False,
           lo_open: bool = False) -> None:
    kind = int if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, kind) or not math.isfinite(value):
        raise ValueError(f"BridgeSettings.{name} must be a finite "
                         f"{'integer' if integer else 'number'}, got {value!r}")
    low_ok = value > lo if lo_open else value >= lo
    if not (low_ok and value <= hi):
        lb = "(" if lo_open else "["
        raise ValueError(f"BridgeSettings.{name} = {value!r} outside {lb}{lo}, {hi}]")


@dataclass(frozen=True)
class BridgeSettings:
    """Validated bridge configuration; errors name the field and the allowed range.

    Vehicles: either ``vehicles`` (one MAVLink URL per follower, in follower order), or
    ``base_port`` with vehicle i at ``<base_scheme>:<base_host>:<base_port + port_spacing*i>``
    (ArduPilot SITL instance N: ``tcp`` on 5760 + 10 N).
    """

    profile: str = "emulator"                 # emulator | ardupilot | px4
    vehicles: tuple[str, ...] = ()
    base_port: int | None = None              # 1..65535
    base_scheme: str = "udpout"               # udpout | udpin | tcp | tcpin
    base_host: str = "127.0.0.1"
    port_spacing: int = 10                    # 1..1000
    rate_hz: float = 20.0                     # 1..100 setpoint stream rate
    stale_s: float = 0.5                      # (0, 10] arrival age beyond which a setpoint is dead
    telemetry_hz: float = 10.0                # 0.5..100 cap on Telemetry publications per vehicle
    heartbeat_hz: float = 1.0                 # 0.2..10 GCS heartbeat
    signing_key_file: str | None = None       # 32 raw bytes or 64 hex digits
    component: int = DEFAULT_COMPONENT        # 1..255 our MAVLink component id
    content: str = "pos_vel_acc"              # pos | pos_vel | pos_vel_acc
    use_yaw: bool = True
    frame: int = 1                            # MAV_FRAME_LOCAL_NED only
    stale_action: str = "auto"                # auto (brake on ardupilot) | none | brake | loiter
    takeoff: bool = True                      # emulator/ardupilot: NAV_TAKEOFF before streaming
    takeoff_min_m: float = 1.0                # 0..100
    takeoff_timeout_s: float = 20.0           # 1..300
    ack_timeout_s: float = 1.0                # 0.05..30
    retries: int = 3                          # 0..20 re-sends of an unconfirmed command
    heartbeat_timeout_s: float = 30.0         # 0.5..600 wait for the vehicle's heartbeat
    prestream_s: float = 1.2                  # (1, 10] px4: stream before OFFBOARD
    lockstep: bool = False                    # a lockstep simulator: see docs/BRIDGE.md

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"BridgeSettings.profile {self.profile!r} not one of {PROFILES}")
        object.__setattr__(self, "vehicles", tuple(self.vehicles))
        for url in self.vehicles:
            if not isinstance(url, str) or not url.startswith(URL_SCHEMES):
                raise ValueError(f"BridgeSettings.vehicles: {url!r} must start with one of "
                                 f"{URL_SCHEMES}")
        if self.base_port is not None:
            _range("base_port", self.base_port, 1, 65535, integer=True)
        if self.base_scheme not in _SCHEMES:
            raise ValueError(f"BridgeSettings.base_scheme {self.base_scheme!r} not one of "
                             f"{_SCHEMES}")
        if not isinstance(self.base_host, str) or not self.base_host or ":" in self.base_host:
            raise ValueError(f"BridgeSettings.base_host {self.base_host!r} must be a host name")
        _range("port_spacing", self.port_spacing, 1, 1000, integer=True)
        _range("rate_hz", self.rate_hz, 1.0, 100.0)
        _range("stale_s", self.stale_s, 0.0, 10.0, lo_open=True)
        _range("telemetry_hz", self.telemetry_hz, 0.5, 100.0)
        _range("heartbeat_hz", self.heartbeat_hz, 0.2, 10.0)
        _range("component", self.component, 1, 255, integer=True)
        if self.content not in CONTENTS:
            raise ValueError(f"BridgeSettings.content {self.content!r} not one of {CONTENTS}")
        if not all(isinstance(b, bool) for b in (self.use_yaw, self.takeoff, self.lockstep)):
            raise ValueError("BridgeSettings.use_yaw, takeoff and lockstep must be bools")
        if self.stale_action not in STALE_ACTIONS:
            raise ValueError(f"BridgeSettings.stale_action {self.stale_action!r} not one of "
                             f"{STALE_ACTIONS}")
        if self.profile == "px4" and self.stale_action in ("brake", "loiter"):
            raise ValueError("BridgeSettings.stale_action must be 'auto' or 'none' for px4 "
                             "(PX4's own offboard-loss failsafe COM_OF_LOSS_T acts)")
        _range("takeoff_min_m", self.takeoff_min_m, 0.0, 100.0)
        _range("takeoff_timeout_s", self.takeoff_timeout_s, 1.0, 300.0)
        _range("ack_timeout_s", self.ack_timeout_s, 0.05, 30.0)
        _range("retries", self.retries, 0, 20, integer=True)
        _range("heartbeat_timeout_s", self.heartbeat_timeout_s, 0.5, 600.0)
        _range("prestream_s", self.prestream_s, 1.0, 10.0, lo_open=True)
        if self.signing_key_file is not None and not isinstance(self.signing_key_file, str):
            raise ValueError("BridgeSettings.signing_key_file must be a path string")
        try:
            self.setpoint_profile()
        except ProfileError as err:
            raise ValueError(f"BridgeSettings: {err}") from None

    def setpoint_profile(self) -> SetpointProfile:
        return SetpointProfile(self.profile, self.frame, self.content, self.use_yaw)

    def resolved_stale_action(self) -> str:
        if self.stale_action != "auto":
            return self.stale_action
        return "brake" if self.profile == "ardupilot" else "none"

    def startup_config(self) -> StartupConfig:
        return StartupConfig(
            heartbeat_timeout_s=self.heartbeat_timeout_s, ack_timeout_s=self.ack_timeout_s,
            retries=self.retries, takeoff=self.takeoff, takeoff_min_m=self.takeoff_min_m,
            takeoff_timeout_s=self.takeoff_timeout_s, prestream_s=self.prestream_s,
            stale_action=self.resolved_stale_action(), telemetry_hz=self.telemetry_hz)

    def urls(self, n: int) -> list[str]:
        """The MAVLink URL of each of ``n`` vehicles."""
        if self.vehicles:
            if len(self.vehicles) != n:
                raise ValueError(f"BridgeSettings.vehicles has {len(self.vehicles)} URLs for "
                                 f"{n} followers")
            return list(self.vehicles)
        if self.base_port is None:
            raise ValueError("BridgeSettings: give vehicles (URLs) or base_port")
        last = self.base_port + self.port_spacing * (n - 1)
        if last > 65535:
            raise ValueError(f"BridgeSettings.base_port {self.base_port} + {self.port_spacing}"
                             f"*{n - 1} = {last} > 65535")
        return [f"{self.base_scheme}:{self.base_host}:{self.base_port + self.port_spacing * i}"
                for i in range(n)]


# ----------------------------------------------------------------------------- per vehicle


def _summary_ms(xs: list[float]) -> dict[str, float]:
    if not xs:
        return {"n": 0}
    a = np.asarray(xs) * 1e3
    return {"n": len(xs), "mean": float(a.mean()), "std": float(a.std()),
            "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


class _TelemetrySeq:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seq = first_seq()

    def next(self) -> int:
        with self._lock:
            self._seq += 1
            return self._seq - 1


class _Vehicle:
    """One follower's setpoint slot (filled on Zenoh's thread) and its MAVLink worker."""

    _MAX_SAMPLES = 20000

    def __init__(self, index: int, agent: str, url: str, link: VehicleLink,
                 settings: BridgeSettings, bus: Bus, run: str, tseq: _TelemetrySeq) -> None:
        self.index, self.agent, self.url, self.link = index, agent, url, link
        self.s = settings
        self.bus, self.run, self.tseq = bus, run, tseq
        self.key = wire.key_setpoint(run, agent)
        self.tkey = wire.key_telemetry(run, agent)
        self.profile = settings.setpoint_profile()
        self.status = VehicleStatus(settings.profile)
        self.machine = Startup(settings.profile, link, self.status, settings.startup_config(),
                               name=f"{agent}/sysid{index + 1}")
        self.rejects = wire.RejectCounter()
        self._seq = wire.SeqGuard()
        self._lock = threading.Lock()
        self._latest: wire.Setpoint | None = None
        self._arrival = -math.inf
        self._new = False
        self._last_step: int | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.received = 0
        self.stale_dropped = 0
        self.forwarded = 0
        self.stale_events = 0
        self.stale_requests = 0
        self.telemetry_published = 0
        self.telemetry_rejected = 0
        self.info_published = 0
        self.errors = 0
        self.last_telemetry: float | None = None
        self.controller_seen = False   # the follower's liveliness token was seen
        self.controller_lost = 0       # times it vanished (its setpoint dropped at once)
        self.lost_at: float | None = None
        self.last_send_at: float | None = None
        self.forwarded_step = 0
        self.latency: list[float] = []      # arrival on Zenoh -> MAVLink send, new setpoints
        self.intervals: list[float] = []    # between consecutive setpoint sends
        self._last_sent: float | None = None
        self._t0 = time.monotonic()

    # -- Zenoh thread
    def on_sample(self, key: str, payload: bytes) -> None:
        now = time.monotonic()
        try:
            msg = wire.decode_for_key(key, payload)
            if not isinstance(msg, wire.Setpoint):  # decode_for_key enforces the kind
                raise wire.WireError("kind", type(msg).__name__)
            with self._lock:
                self._seq.check(msg)
                if self._last_step is not None and msg.header.step < self._last_step:
                    self.stale_dropped += 1
                    raise wire.WireError("stale", f"step {msg.header.step} < last "
                                         f"{self._last_step}")
                self._last_step = msg.header.step
                self._latest, self._arrival, self._new = msg, now, True
                self.received += 1
        except wire.WireError as err:
            with self._lock:
                self.rejects.record(err)
            log.debug("%s: dropped setpoint on %s: %s", self.agent, key, err)
            return
        with contextlib.suppress(OSError):  # buffer full (already awake) or closing
            self._wake_w.send(b"\0")

    def on_alive(self, up: bool) -> None:
        """The follower's liveliness: when its process dies its last setpoint is dropped now,
        not after `stale_s`, so the autopilot's own failsafe sees the stream stop."""
        with self._lock:
            if up:
                self.controller_seen = True
                return
            if not self.controller_seen:
                return
            self.controller_seen = False
            self.controller_lost += 1
            self.lost_at = time.monotonic()
            self._latest, self._arrival, self._new = None, -math.inf, False
        log.warning("%s: its controller is gone: streaming stopped", self.agent)
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")

    def _take(self) -> tuple[wire.Setpoint | None, float, bool]:
        with self._lock:
            new, self._new = self._new, False
            return self._latest, self._arrival, new

    # -- worker thread
    def serve(self, stop: threading.Event) -> None:
        period = 1.0 / self.s.rate_hz
        hb_period = 1.0 / self.s.heartbeat_hz
        next_hb = time.monotonic()
        next_send = next_hb
        was_fresh = False
        pending_new = False
        while not stop.is_set():
            now = time.monotonic()
            timeout = 0.05
            if self.link.dead:  # TCP closed by the vehicle: nothing more to do on this link
                stop.wait(0.2)
                continue
            try:
                if now >= next_hb:
                    self.link.send_heartbeat()
                    next_hb += hb_period
                    if next_hb <= now:
                        next_hb = now + hb_period
                for msg in self.link.recv_all():
                    self._handle(msg, now)
                sp, arrival, new = self._take()
                pending_new = pending_new or new
                fresh = sp is not None and now - arrival <= self.s.stale_s
                if was_fresh and not fresh:
                    self.stale_events += 1
                    log.warning("%s: setpoints stale (%.2f s old): streaming stopped",
                                self.agent, now - arrival)
                    if self.machine.on_stale(now):
                        self.stale_requests += 1
                was_fresh = fresh
                self.machine.poll(now, float(sp.pos_m[2]) if fresh and sp is not None else None)
                if not self.machine.streaming:
                    pending_new = False  # absorbed: sent (late) only as the latest value
                elif fresh and sp is not None and (pending_new or now >= next_send):
                    self._send(sp, now, arrival if pending_new else None)
                    next_send = now + period if pending_new else next_send + period
                    if next_send <= now:
                        next_send = now + period
                    pending_new = False
                deadlines = [next_hb]
                if fresh:
                    deadlines.append(arrival + self.s.stale_s + 1e-3)
                    if self.machine.streaming:
                        deadlines.append(next_send)
                timeout = min(max(min(deadlines) - time.monotonic(), 0.0), 0.05)
            except NonFiniteError as err:  # cannot pass wire validation; dropped if it does
                self.errors += 1
                with self._lock:
                    self.rejects.record("nonfinite")
                    self._latest = None
                log.error("%s: not sent: %s", self.agent, err)
            except (OSError, ValueError) as err:
                self.errors += 1
                log.exception("%s: link error: %s", self.agent, err)
                timeout = 0.05
            fds = [self._wake_r.fileno()] if self.link.dead else [
                self.link.fileno(), self._wake_r.fileno()]
            try:
                ready, _, _ = select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                stop.wait(0.05)
                continue
            if self._wake_r.fileno() in ready:
                with contextlib.suppress(OSError):
                    while self._wake_r.recv(4096):
                        pass

    def _send(self, sp: wire.Setpoint, now: float, arrival: float | None) -> None:
        # lockstep: time_boot_ms carries the setpoint's stamp (the simulated time it is due),
        # so the simulator can tell that this step's target has reached the autopilot
        ms = (round(sp.header.stamp * 1000) if self.s.lockstep
              else int((now - self._t0) * 1000))
        target = setpoint_to_target(sp, self.profile, ms)
        self.link.send_target(target)
        sent = time.monotonic()
        self.last_send_at = sent
        self.forwarded += 1
        self.forwarded_step = int(sp.header.step)
        if arrival is not None and len(self.latency) < self._MAX_SAMPLES:
            self.latency.append(sent - arrival)
        if self._last_sent is not None and len(self.intervals) < self._MAX_SAMPLES:
            self.intervals.append(sent - self._last_sent)
        self._last_sent = sent

    def _handle(self, msg: Any, now: float) -> None:
        mtype = self.status.update(msg, now)
        if mtype == "COMMAND_ACK":
            self.machine.on_ack(int(msg.command), int(msg.result))
        if mtype in INFO_MESSAGES:
            self._publish_info(mtype, msg)
        elif mtype == "LOCAL_POSITION_NED":
            self._publish_telemetry(now)

    def _publish_info(self, mtype: str, msg: Any) -> None:
        body = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
        payload = msgpack.packb({"sender": wire.BRIDGE, "agent": self.agent, "msg": mtype,
                                 "stamp": time.monotonic(), "fields": body}, use_bin_type=True)
        self.bus.put(wire.key_mavlink(self.run, self.agent, mtype), payload)
        self.info_published += 1

    def _publish_telemetry(self, now: float) -> None:
        st = self.status
        if st.pos_ned is None or st.att_ned is None or st.custom_mode is None:
            return
        if not self.s.lockstep and self.last_telemetry is not None and \
                now - self.last_telemetry < 0.999 / self.s.telemetry_hz:
            return  # lockstep: every sample (the agents step on the step boundary's one)
        try:
            state = telemetry_state(st.pos_ned, st.vel_ned, st.att_ned)
            header = wire.Header(wire.BRIDGE, self.tseq.next(), self.forwarded_step,
                                 float(time.monotonic()))
            payload = wire.encode(wire.Telemetry(header, state, int(st.armed), st.mode,
                                                 st.time_boot_ms / 1000.0))
        except (wire.WireError, NonFiniteError) as err:
            self.telemetry_rejected += 1
            log.debug("%s: telemetry not published: %s", self.agent, err)
            return
        self.bus.put(self.tkey, payload)
        self.telemetry_published += 1
        self.last_telemetry = now

    def stats(self) -> dict[str, Any]:
        now = time.monotonic()
        with self._lock:
            rejects = self.rejects.as_dict()
        return {
            "agent": self.agent, "url": self.url, "sysid": self.index + 1,
            "state": self.machine.state,
            "transitions": [s for _, s in self.machine.transitions],
            "mode": self.status.mode, "armed": self.status.armed,
            "setpoints_received": self.received, "setpoints_forwarded": self.forwarded,
            "stale_dropped": self.stale_dropped, "stale_events": self.stale_events,
            "stale_requests": self.stale_requests,
            "rejects": rejects, "rejects_total": sum(rejects.values()),
            "link_rejects": dict(self.link.rejects),
            "mavlink_sent": dict(self.link.sent),
            "mavlink_sent_total": sum(self.link.sent.values()),
            # the vehicle's signing clock minus ours, s, from its first signed packet
            "peer_clock_offset_s": self.link.peer_clock_offset_s,
            "telemetry_published": self.telemetry_published,
            "telemetry_rejected": self.telemetry_rejected,
            "info_published": self.info_published,
            "last_telemetry_s": self.last_telemetry,
            "last_telemetry_age_s": None if self.last_telemetry is None
            else now - self.last_telemetry,
            "latency_ms": _summary_ms(self.latency),
            "send_interval_ms": _summary_ms(self.intervals),
            "vehicle_heartbeat_age_s": None if self.status.last_heartbeat is None
            else now - self.status.last_heartbeat,
            "errors": self.errors, "link_dead": self.link.dead,
            "controller_lost": self.controller_lost,
            "lost_to_last_send_ms": None if self.lost_at is None or self.last_send_at is None
            else (self.last_send_at - self.lost_at) * 1e3,
        }

    def close(self) -> None:
        for s in (self._wake_r, self._wake_w):
            s.close()
        self.link.close()


# ----------------------------------------------------------------------------- run


def run_bridge(settings: BridgeSettings, bus: Bus, run: str, agents: Sequence[str],
               stop: threading.Event) -> dict[str, Any]:
    """Serve until ``stop`` is set; return the stats (see docs/BRIDGE.md).

    ``agents[i]`` is follower i, vehicle sysid i+1 at ``settings.urls(len(agents))[i]``.
    Links, subscriptions and the liveliness token are released on every exit path; ``bus`` is
    the caller's to close.
    """
    agents = list(agents)
    if not agents:
        raise ValueError("run_bridge: no agents")
    if len(set(agents)) != len(agents):
        raise ValueError(f"run_bridge: duplicate agents in {agents}")
    for a in agents:
        wire.key_setpoint(run, a)  # raises WireError for bad names
    urls = settings.urls(len(agents))
    key = load_signing_key(settings.signing_key_file) if settings.signing_key_file else None
    tseq = _TelemetrySeq()
    vehicles: list[_Vehicle] = []
    subs: list[Any] = []
    threads: list[threading.Thread] = []
    token = None
    t_start = time.monotonic()
    worker_stop = threading.Event()
    try:
        for i, (agent, url) in enumerate(zip(agents, urls, strict=True)):
            link = VehicleLink(url, i + 1, component=settings.component, signing_key=key,
                               link_id=i, name=f"{agent}@{url}")
            try:
                vehicles.append(_Vehicle(i, agent, url, link, settings, bus, run, tseq))
            except Exception:
                link.close()
                raise
            log.info("%s: vehicle sysid %d on %s (profile %s)", agent, i + 1, url,
                     settings.profile)
        bus.prepare([wire.key_telemetry(run, a) for a in agents])
        for v in vehicles:
            subs.append(bus.subscribe(v.key, v.on_sample))
        by_agent = {v.agent: v for v in vehicles}

        def on_alive(k: str, up: bool) -> None:
            v = by_agent.get(wire.process_of(k))
            if v is not None:
                v.on_alive(up)

        subs.append(bus.watch_liveliness(wire.any_alive(run), on_alive))
        if not settings.lockstep:
            token = bus.declare_token(wire.key_alive(run, wire.BRIDGE))
        for v in vehicles:
            t = threading.Thread(target=v.serve, args=(worker_stop,), name=f"bridge-{v.agent}",
                                 daemon=True)
            t.start()
            threads.append(t)
        while not stop.wait(0.02 if token is None else 0.2):
            if not all(t.is_alive() for t in threads):
                log.error("a vehicle worker died; stopping the bridge")
                break
            # lockstep: alive (to the simulator) once every link streams, so its clock starts
            # with the setpoint path complete
            if token is None and all(v.machine.streaming for v in vehicles):
                token = bus.declare_token(wire.key_alive(run, wire.BRIDGE))
                log.info("bridge: every vehicle streams; alive")
    finally:
        worker_stop.set()
        for s in subs:
            s.undeclare()
        if token is not None:
            token.undeclare()
        for t in threads:
            t.join(timeout=2.0)
        stats = {"profile": settings.profile, "rate_hz": settings.rate_hz,
                 "stale_s": settings.stale_s, "signing": key is not None,
                 "run_s": time.monotonic() - t_start,
                 "vehicles": {v.agent: v.stats() for v in vehicles}}
        for v in vehicles:
            v.close()
    log.info("bridge stopped: %s", {a: (s["setpoints_forwarded"], s["state"])
                                    for a, s in stats["vehicles"].items()})
    return stats


# ----------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rdv bridge", description="Stream the followers' setpoints to their autopilots "
        "as MAVLink SET_POSITION_TARGET_LOCAL_NED and republish the vehicles' telemetry.")
    p.add_argument("--run-id", required=True, help="the run's key prefix rdv/<run>/...")
    p.add_argument("--router-port", type=int, required=True,
                   help="the Zenoh router on 127.0.0.1 (client mode, like the other daemons)")
    who = p.add_mutually_exclusive_group()
    who.add_argument("--agents", nargs="+", metavar="NAME", help="follower names, in order")
    who.add_argument("--followers", type=int, help="M followers named f1..fM (default 1)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--vehicles", nargs="+", metavar="URL",
                       help="one MAVLink URL per follower: udpout:H:P, udpin:H:P, tcp:H:P")
    where.add_argument("--base-port", type=int, help="vehicle i at base-port + spacing*i")
    p.add_argument("--scheme", default="udpout", choices=_SCHEMES, help="with --base-port")
    p.add_argument("--host", default="127.0.0.1", help="with --base-port")
    p.add_argument("--port-spacing", type=int, default=10)
    p.add_argument("--profile", default="emulator", choices=PROFILES)
    p.add_argument("--rate-hz", type=float, default=20.0)
    p.add_argument("--stale-s", type=float, default=0.5)
    p.add_argument("--telemetry-hz", type=float, default=10.0)
    p.add_argument("--signing-key", metavar="FILE", help="MAVLink 2 signing key (32 bytes)")
    p.add_argument("--component", type=int, default=DEFAULT_COMPONENT)
    p.add_argument("--content", default="pos_vel_acc", choices=CONTENTS)
    p.add_argument("--no-yaw", action="store_true", help="ignore the setpoints' yaw")
    p.add_argument("--stale-action", default="auto", choices=STALE_ACTIONS)
    p.add_argument("--no-takeoff", action="store_true", help="stream without NAV_TAKEOFF")
    p.add_argument("--lockstep", action="store_true",
                   help="a lockstep simulator: every telemetry sample is published, the "
                   "setpoint's stamp goes in time_boot_ms, alive once every link streams")
    p.add_argument("--stats", metavar="FILE", help="write the stats as JSON at exit")
    p.add_argument("--pki", metavar="DIR",
                   help="the secure profile: connect over mutual TLS (tls/127.0.0.1:PORT) "
                   "with DIR's bridge.pem/bridge.key and ca.pem (see rdv pki)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``rdv bridge``: parse, open a Zenoh client to the router, serve until SIGINT/SIGTERM."""
    args = _parser().parse_args(None if argv is None else list(argv))
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        settings = BridgeSettings(
            profile=args.profile, vehicles=tuple(args.vehicles or ()), base_port=args.base_port,
            base_scheme=args.scheme, base_host=args.host, port_spacing=args.port_spacing,
            rate_hz=args.rate_hz, stale_s=args.stale_s, telemetry_hz=args.telemetry_hz,
            signing_key_file=args.signing_key, component=args.component, content=args.content,
            use_yaw=not args.no_yaw, stale_action=args.stale_action,
            takeoff=not args.no_takeoff, lockstep=args.lockstep)
        agents = args.agents or [f"f{i}" for i in range(1, (args.followers or 1) + 1)]
        if args.vehicles and len(args.vehicles) != len(agents) and not args.agents \
                and args.followers is None:
            agents = [f"f{i}" for i in range(1, len(args.vehicles) + 1)]
        settings.urls(len(agents))
        if not 1 <= args.router_port <= 65535:
            raise ValueError(f"--router-port {args.router_port} outside 1..65535")
    except ValueError as err:
        log.error("bad arguments: %s", err)
        return 2
    from agents.bus import BusConfig, open_retrying

    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.warning("signal %d: stopping", signum)
        stop.set()

    old: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    stats: dict[str, Any] = {}
    try:
        if args.pki:  # its own certificate: the router lets it put telemetry only
            from agents.security import tls_extra

            cfg = BusConfig(mode="client", connect=(f"tls/127.0.0.1:{args.router_port}",),
                            extra=tls_extra(Path(args.pki), wire.BRIDGE, listen=False))
        else:
            cfg = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{args.router_port}",))
        # started with the run, it may come up before the sim's router listens
        with open_retrying(cfg, timeout_s=30.0) as bus:
            stats = run_bridge(settings, bus, args.run_id, agents, stop)
    except (ValueError, OSError, wire.WireError) as err:
        log.error("bridge failed: %s", err)
        return 1
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if args.stats and stats:
            with open(args.stats, "w", encoding="utf-8") as f:
                json.dump(stats, f, indent=1, default=str)
    return 0
