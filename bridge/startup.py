"""The per-profile start-up state machines that bring an autopilot to the point where it obeys
SET_POSITION_TARGET_LOCAL_NED, then watch for re-entry. Driven by the bridge's vehicle worker
(one thread owns a :class:`Startup`); no I/O of its own but the link's commands.
"""

from __future__ import annotations

import logging
import math
import time

from agents.config import BridgeCfg
from bridge.link import VehicleLink, VehicleStatus
from bridge.mavlink.connection import mavlink2
from bridge.mavlink.modes import PX4_OFFBOARD_MAIN, arducopter_mode_number, px4_custom_mode

log = logging.getLogger(__name__)

__all__ = ["STATES", "Startup"]

_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                 4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}
_CMD_NAMES = {mavlink2.MAV_CMD_DO_SET_MODE: "DO_SET_MODE",
              mavlink2.MAV_CMD_COMPONENT_ARM_DISARM: "ARM",
              mavlink2.MAV_CMD_NAV_TAKEOFF: "TAKEOFF",
              mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL: "SET_MESSAGE_INTERVAL"}


STATES: tuple[str, ...] = ("WAIT_HEARTBEAT", "WAIT_ORIGIN", "PRESTREAM", "SET_MODE", "ARM",
                           "TAKEOFF", "CLIMB", "STREAMING", "FAILED")


class Startup:
    """Brings one vehicle from "unknown" to STREAMING, then watches for re-entry.

    Profiles (every transition logged, every command bounded by ``retries`` x
    ``ack_timeout_s``; running out of them ends in FAILED, which never streams):

    - emulator:  WAIT_HEARTBEAT -> SET_MODE(GUIDED) -> ARM -> TAKEOFF -> CLIMB -> STREAMING
    - ardupilot: WAIT_HEARTBEAT -> WAIT_ORIGIN -> SET_MODE(GUIDED) -> ARM -> TAKEOFF -> CLIMB
      -> STREAMING (ArduCopter's position targets never time out: see ``on_stale``)
    - px4:       WAIT_HEARTBEAT -> PRESTREAM (fresh setpoints > 2 Hz for ``prestream_s``)
      -> SET_MODE(OFFBOARD) -> ARM -> STREAMING

    TAKEOFF/CLIMB are skipped when ``takeoff`` is off or the vehicle is already at height; a
    vehicle already armed skips ARM. After start-up the bridge never arms again by itself.
    """

    def __init__(self, link: VehicleLink, status: VehicleStatus, cfg: BridgeCfg,
                 name: str = "") -> None:
        """`cfg`: the bridge's settings (its profile, timeouts, retries and takeoff)."""
        self.autopilot = cfg.profile
        self.link = link
        self.status = status
        self.cfg = cfg
        self.name = name or link.name
        self.state = "WAIT_HEARTBEAT"
        self.transitions: list[tuple[float, str]] = []
        self._entered = time.monotonic()
        self._attempts = 0
        self._last_send = -math.inf
        self._acked: int | None = None
        self._takeoff_alt = 0.0
        self._fresh_since: float | None = None
        self._intervals_requested = False
        self._held = False  # setpoints went stale while streaming
        self._set_mode_msg = False
        self._started = False  # reached STREAMING once

    # -- helpers
    def _goto(self, state: str, now: float, why: str = "") -> None:
        log.info("%s: %s -> %s%s", self.name, self.state, state, f" ({why})" if why else "")
        self.state = state
        self.transitions.append((now, state))
        self._entered = now
        self._attempts = 0
        self._last_send = -math.inf
        self._acked = None
        if state == "STREAMING":
            self._started = True

    def _fail(self, now: float, why: str) -> None:
        log.error("%s: start-up failed in %s: %s", self.name, self.state, why)
        self._goto("FAILED", now, why)

    @property
    def wanted_mode(self) -> str:
        return "OFFBOARD" if self.autopilot == "px4" else "GUIDED"

    @property
    def streaming(self) -> bool:
        """May fresh setpoints be sent now?"""
        if self.autopilot == "px4":
            return self.state in ("PRESTREAM", "SET_MODE", "ARM", "STREAMING")
        return self.state == "STREAMING"

    def _in_wanted_mode(self) -> bool:
        return self.status.custom_mode is not None and self.status.mode == self.wanted_mode

    def on_ack(self, command: int, result: int) -> None:
        name = _CMD_NAMES.get(command, str(command))
        rname = _RESULT_NAMES.get(result, str(result))
        if result == mavlink2.MAV_RESULT_ACCEPTED:
            log.info("%s: %s accepted", self.name, name)
        elif command != mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            log.warning("%s: %s -> %s (in %s)", self.name, name, rname, self.state)
        if result == mavlink2.MAV_RESULT_ACCEPTED:
            self._acked = command
        elif command == mavlink2.MAV_CMD_DO_SET_MODE and result == mavlink2.MAV_RESULT_UNSUPPORTED:
            self._set_mode_msg = True  # an older autopilot: use the SET_MODE message

    def _command(self, now: float, command: int, *params: float) -> None:
        """(Re)send ``command`` when due; FAILED once the retries are used up."""
        if now - self._last_send < self.cfg.ack_timeout_s:
            return
        if self._attempts > self.cfg.retries:
            self._fail(now, f"{_CMD_NAMES.get(command, command)} not confirmed after "
                       f"{self._attempts} attempts")
            return
        self._attempts += 1
        self._last_send = now
        self.link.command_long(command, *params)

    def _mode_message(self, now: float) -> None:
        """The legacy SET_MODE message (no ACK: confirmed by the heartbeat), bounded too."""
        if now - self._last_send < self.cfg.ack_timeout_s:
            return
        if self._attempts > self.cfg.retries:
            self._fail(now, f"mode {self.wanted_mode} not reported after {self._attempts} "
                       "SET_MODE messages")
            return
        self._attempts += 1
        self._last_send = now
        flag, main, *sub = self._set_mode_params()
        custom = (px4_custom_mode(int(main), int(sub[0])) if self.autopilot == "px4"
                  else int(main))
        self.link.set_mode(int(flag), custom)

    def _set_mode_params(self) -> tuple[float, ...]:
        flag = float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.autopilot == "px4":
            return flag, float(PX4_OFFBOARD_MAIN), 0.0
        return flag, float(arducopter_mode_number("GUIDED"))

    def _request_intervals(self) -> None:
        """Ask for LOCAL_POSITION_NED and ATTITUDE at the telemetry rate (no ACK needed)."""
        if self._intervals_requested:
            return
        self._intervals_requested = True
        us = 1e6 / self.cfg.telemetry_hz
        for msg_id in (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                       mavlink2.MAVLINK_MSG_ID_ATTITUDE):
            self.link.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, us)

    def _after_arm(self, now: float, sp_alt: float | None) -> None:
        alt = self.status.alt_m
        if self.autopilot == "px4" or not self.cfg.takeoff:
            self._goto("STREAMING", now)
            return
        if sp_alt is None:
            return  # wait for a fresh setpoint to know the height
        self._takeoff_alt = max(sp_alt, self.cfg.takeoff_min_m)
        if alt is not None and alt >= 0.9 * self._takeoff_alt:
            self._goto("STREAMING", now, "already at height")
        else:
            self._goto("TAKEOFF", now, f"to {self._takeoff_alt:.2f} m")

    # -- the machine
    def poll(self, now: float, fresh_alt_m: float | None) -> None:
        """Advance; ``fresh_alt_m`` is the ENU height of the current fresh setpoint, or None."""
        st, s = self.state, self.status
        if st == "FAILED":
            return
        if st == "WAIT_HEARTBEAT":
            if s.last_heartbeat is not None:
                if self.autopilot != "emulator":
                    self._request_intervals()
                nxt = {"emulator": "SET_MODE", "ardupilot": "WAIT_ORIGIN",
                       "px4": "PRESTREAM"}[self.autopilot]
                self._goto(nxt, now, f"heartbeat, mode {s.mode}, armed {s.armed}")
            elif now - self._entered > self.cfg.heartbeat_timeout_s:
                self._fail(now, f"no heartbeat in {self.cfg.heartbeat_timeout_s} s")
        elif st == "WAIT_ORIGIN":
            if s.have_origin:
                self._goto("SET_MODE", now, "EKF origin / local position known")
            elif now - self._entered > self.cfg.heartbeat_timeout_s:
                self._fail(now, "no GPS_GLOBAL_ORIGIN / LOCAL_POSITION_NED")
        elif st == "PRESTREAM":
            if fresh_alt_m is None:
                self._fresh_since = None
            elif self._fresh_since is None:
                self._fresh_since = now
            elif now - self._fresh_since >= self.cfg.prestream_s:
                self._goto("SET_MODE", now, f"streamed {self.cfg.prestream_s} s")
        elif st == "SET_MODE":
            if self.autopilot == "px4" and fresh_alt_m is None:
                self._goto("PRESTREAM", now, "setpoints stale before OFFBOARD")
            elif self._in_wanted_mode() or self._acked == mavlink2.MAV_CMD_DO_SET_MODE:
                if self._started:
                    self._goto("STREAMING", now, f"mode {self.wanted_mode} again")
                elif s.armed:
                    self._after_arm(now, fresh_alt_m)
                else:
                    self._goto("ARM", now, f"mode {self.wanted_mode}")
            elif self._set_mode_msg:
                self._mode_message(now)
            else:
                self._command(now, mavlink2.MAV_CMD_DO_SET_MODE, *self._set_mode_params())
        elif st == "ARM":
            if self.autopilot == "px4" and fresh_alt_m is None:
                self._goto("PRESTREAM", now, "setpoints stale before arming")
            elif s.armed or self._acked == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
                self._after_arm(now, fresh_alt_m)
            else:
                self._command(now, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        elif st == "TAKEOFF":
            if self._acked == mavlink2.MAV_CMD_NAV_TAKEOFF:
                self._goto("CLIMB", now)
            else:
                # param4 (yaw) 0, not NaN: nothing non-finite goes on the wire
                self._command(now, mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0,
                              self._takeoff_alt)
        elif st == "CLIMB":
            alt = s.alt_m
            if alt is not None and alt >= 0.9 * self._takeoff_alt:
                self._goto("STREAMING", now, f"at {alt:.2f} m")
            elif now - self._entered > self.cfg.takeoff_timeout_s:
                log.warning("%s: climb not confirmed in %.0f s, streaming anyway", self.name,
                            self.cfg.takeoff_timeout_s)
                self._goto("STREAMING", now, "climb timeout")
        elif st == "STREAMING" and fresh_alt_m is not None and self._held:
            # the controller is back after a stale period: restore the offboard mode
            self._held = False
            if s.custom_mode is not None and not self._in_wanted_mode():
                self._goto("PRESTREAM" if self.autopilot == "px4" else "SET_MODE", now,
                           f"setpoints resumed in mode {s.mode}")

    def on_stale(self, now: float) -> bool:
        """The follower's setpoints went stale while streaming: stop, and (emulator/ardupilot,
        if configured) request BRAKE or LOITER once. Returns True if a request was sent."""
        self._held = True
        if self.state != "STREAMING":
            return False
        act = self.cfg.resolved_stale_action()
        if self.autopilot == "px4" or act == "none":
            return False
        mode = {"brake": "BRAKE", "loiter": "LOITER"}[act]
        log.warning("%s: setpoints stale, requesting %s", self.name, mode)
        self.link.command_long(mavlink2.MAV_CMD_DO_SET_MODE,
                               float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                               float(arducopter_mode_number(mode)))
        return True
