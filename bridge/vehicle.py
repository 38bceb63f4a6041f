"""One follower's vehicle in the bridge: its setpoint slot, filled on Zenoh's thread, and the
worker thread that owns its MAVLink link.

The worker sends the GCS heartbeat, runs the profile's start-up machine
(:class:`bridge.startup.Startup`), streams the latest *fresh* setpoint at ``bridge.rate_hz``
(and at once when a new one arrives), and publishes telemetry. Fresh means: accepted by
``wire.decode_for_key`` (rejects counted by reason), seq increasing (``wire.SeqGuard``), step
not older than the last accepted step, and arrived less than ``bridge.stale_s`` ago. When the
follower's setpoints stop or go stale the worker stops streaming -- it never repeats a dead
controller's last command -- and, if configured, sends one BRAKE/LOITER request, so the
autopilot's own failsafe acts.
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import socket
import threading
import time
from typing import Any

import msgpack
import numpy as np

from agents import wire
from agents.bus import Bus
from agents.config import BridgeCfg
from agents.wallclock import first_seq
from bridge.frame_map import FrameMap
from bridge.link import VehicleLink, VehicleStatus
from bridge.mavlink.frames import NonFiniteError, telemetry_state
from bridge.setpoints import SetpointProfile, setpoint_at, setpoint_to_target
from bridge.start_phase import StartPhase
from bridge.startup import Startup

log = logging.getLogger(__name__)

__all__ = ["INFO_MESSAGES", "TelemetrySeq", "Vehicle"]

#: a vehicle's MAVLink messages republished as they are (informational)
INFO_MESSAGES: tuple[str, ...] = ("SYS_STATUS", "COMMAND_ACK", "STATUSTEXT",
                                  "EXTENDED_SYS_STATE")


def _summary_ms(xs: list[float]) -> dict[str, float]:
    if not xs:
        return {"n": 0}
    a = np.asarray(xs) * 1e3
    return {"n": len(xs), "mean": float(a.mean()), "std": float(a.std()),
            "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max())}


class TelemetrySeq:
    """One seq counter across every vehicle's telemetry (sender ``bridge``), so a receiver's
    SeqGuard on (sender, kind) accepts all of them."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seq = first_seq()

    def next(self) -> int:
        with self._lock:
            self._seq += 1
            return self._seq - 1


class Vehicle:
    """One follower's setpoint slot (filled on Zenoh's thread) and its MAVLink worker."""

    _MAX_SAMPLES = 20000

    def __init__(self, index: int, agent: str, url: str, link: VehicleLink,
                 settings: BridgeCfg, bus: Bus, run: str, tseq: TelemetrySeq) -> None:
        self.index, self.agent, self.url, self.link = index, agent, url, link
        self.s = settings
        self.bus, self.run, self.tseq = bus, run, tseq
        self.key = wire.key_setpoint(run, agent)
        self.tkey = wire.key_telemetry(run, agent)
        self.profile = SetpointProfile.of(settings)
        self.status = VehicleStatus(settings.profile)
        self.machine = Startup(link, self.status, settings, name=f"{agent}/sysid{index + 1}")
        # the vehicle's local frame in the world's, its start phase, the run's end
        self.frame = FrameMap.of(settings.origins_enu_m, index)
        self.start = StartPhase(agent, np.asarray(settings.start_enu_m[index], float),
                                settings.start_tol_m) if settings.start_enu_m else None
        self._end_asked = False  # the run is over: set on Zenoh's thread, acted on by serve
        self.ended_at: float | None = None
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
        self._retry_at: float | None = None  # a closed TCP link is connected again then
        self._retry_gap = settings.backoff_s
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

    @property
    def at_start(self) -> bool:
        """At its start (latched), or it has none."""
        return self.start is None or self.start.reached

    def end_run(self) -> None:
        """The run is over (the world said so): the worker stops streaming and asks for the
        end action once (Zenoh's thread: only a flag and a wake-up here)."""
        self._end_asked = True
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")

    def _current(self, now: float) -> tuple[wire.Setpoint | None, float, bool]:
        """What the worker streams: nothing once the run ended; the start while the start
        phase runs; else the follower's latest setpoint (its arrival, whether it is new)."""
        sp, arrival, new = self._take()
        if self.ended_at is not None:
            return None, -math.inf, False
        if self.start is not None and self.start.active:
            if sp is None:
                return self.start.setpoint(now), now, False
            self.start.follower_began()
            log.info("%s: its follower's setpoints take over from the start phase", self.agent)
        return sp, arrival, new

    def finish(self, now: float) -> bool:
        """The run's end action (``bridge.end_action``), once, if the vehicle was flown;
        True when it was asked for now."""
        act = self.s.end_action
        if self.ended_at is not None or act == "none":
            return False
        self.ended_at = now
        if not self.machine.flown:
            return False
        self.machine.request_mode({"land": "LAND", "hold": "BRAKE"}[act], "the run is over")
        return True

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
            if self.link.dead and not self._reconnect(now):  # TCP closed by the vehicle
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
                if self._end_asked:
                    self.finish(now)
                sp, arrival, new = self._current(now)
                pending_new = pending_new or new
                fresh = sp is not None and now - arrival <= self.s.stale_s
                if was_fresh and not fresh and self.ended_at is None:
                    self.stale_events += 1
                    log.warning("%s: setpoints stale (%.2f s old): streaming stopped",
                                self.agent, now - arrival)
                    self.machine.on_stale(now)
                was_fresh = fresh
                # the takeoff height is the vehicle's own (its local frame)
                self.machine.poll(now, float(self.frame.to_local(sp.pos_m)[2])
                                  if fresh and sp is not None else None)
                if not self.machine.streaming:
                    pending_new = False  # absorbed: sent (late) only as the latest value
                elif fresh and sp is not None and (pending_new or now >= next_send):
                    self._send(sp, now, arrival if pending_new else None, arrival)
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

    def _reconnect(self, now: float) -> bool:
        """A TCP link the vehicle closed: connect again, paced like the start-up's backoff
        (``bridge.backoff_s`` doubled up to ``backoff_max_s``), for as long as the bridge
        runs. Once connected, nothing is known of the vehicle (it may have rebooted): the
        start-up machine begins again from its first heartbeat, which asks for its streams,
        and skips what the vehicle already is (armed, at height, in the mode)."""
        if not self.link.reconnectable:
            return False
        if self._retry_at is None:
            self._retry_gap = self.s.backoff_s
            self._retry_at = now + self._retry_gap
            return False
        if now < self._retry_at:
            return False
        if self.link.reopen():
            self._retry_at = None
            self.status.forget()
            self.machine.on_reconnect(now)
            return True
        self._retry_gap = min(2.0 * self._retry_gap, self.s.backoff_max_s)
        self._retry_at = now + self._retry_gap
        return False

    def _send(self, sp: wire.Setpoint, now: float, arrival: float | None,
              arrival_of: float | None = None) -> None:
        """Send ``sp`` now (``arrival``: when it came, if it is new; ``arrival_of``: when it
        came in any case, for ``lead_s``)."""
        # lockstep: time_boot_ms carries the setpoint's stamp (the simulated time it is due),
        # so the simulator can tell that this step's target has reached the autopilot
        ms = (round(sp.header.stamp * 1000) if self.s.lockstep
              else int((now - self._t0) * 1000))
        if self.s.lead_s > 0 and arrival_of is not None:  # the plan's state of this moment
            sp = setpoint_at(sp, now - (arrival_of + self.s.lead_s))
        target = setpoint_to_target(self.frame.setpoint_to_local(sp), self.profile, ms)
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
            state = self.frame.state_to_world(telemetry_state(st.pos_ned, st.vel_ned,
                                                              st.att_ned))
            if self.start is not None:
                self.start.observe(state[:3], state[3:6], now)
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
            "stale_requests": self.machine.stale_requests,
            "backoffs": self.machine.backoffs, "prearm_ok": self.status.prearm_ok,
            "ekf_flags": self.status.ekf_flags, "refusal": self.status.refusal,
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
            "link_reconnects": self.link.reconnects,
            "controller_lost": self.controller_lost,
            "origin_enu_m": list(self.frame.origin),
            "start_reached_s": None if self.start is None or self.start.reached_at is None
            else self.start.reached_at - self._t0,
            "start_error_m": None if self.start is None else self.start.reached_error_m,
            "ended_s": None if self.ended_at is None else self.ended_at - self._t0,
            "streaming_s": next((t - self._t0 for t, s in self.machine.transitions
                                 if s == "STREAMING"), None),
            "lost_to_last_send_ms": None if self.lost_at is None or self.last_send_at is None
            else (self.last_send_at - self.lost_at) * 1e3,
        }

    def close(self) -> None:
        for s in (self._wake_r, self._wake_w):
            s.close()
        self.link.close()
