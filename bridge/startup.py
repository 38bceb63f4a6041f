"""The per-profile start-up state machines that bring an autopilot to the point where it obeys
SET_POSITION_TARGET_LOCAL_NED when the vehicle, not a clock, says it can (a position estimate,
prearm checks, fresh setpoints), then follow it (a disarm, a silent link, a mode lost while the
setpoints were stale). Driven by the bridge's vehicle worker (one thread owns a
:class:`Startup`); pure but for the link's commands, time passed in.
"""

from __future__ import annotations

import logging
import math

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


STATES: tuple[str, ...] = ("WAIT_HEARTBEAT", "WAIT_READY", "WAIT_SETPOINT", "PRESTREAM",
                           "SET_MODE", "ARM", "TAKEOFF", "CLIMB", "STREAMING", "BACKOFF",
                           "FAILED")
#: where each profile goes once it hears the vehicle
_AFTER_HEARTBEAT = {"emulator": "SET_MODE", "ardupilot": "WAIT_READY", "px4": "WAIT_READY"}
#: where it goes once the vehicle can arm
_AFTER_READY = {"ardupilot": "WAIT_SETPOINT", "px4": "PRESTREAM"}
#: what the bridge asks ArduPilot/PX4 to stream (beyond their defaults): the telemetry, and
#: what says whether it can arm
_INTERVALS = (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_ATTITUDE,
              mavlink2.MAVLINK_MSG_ID_SYS_STATUS, mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT)
_REFUSED = (mavlink2.MAV_RESULT_TEMPORARILY_REJECTED, mavlink2.MAV_RESULT_DENIED,
            mavlink2.MAV_RESULT_FAILED)


class Startup:
    """Brings one vehicle from "unknown" to STREAMING, then watches it.

    Profiles (every transition logged, every command bounded by ``retries`` x
    ``ack_timeout_s``):

    - emulator:  WAIT_HEARTBEAT -> SET_MODE(GUIDED) -> ARM -> TAKEOFF -> CLIMB -> STREAMING
      (a lockstep simulator owns these vehicles: no watching after start-up)
    - ardupilot: WAIT_HEARTBEAT -> WAIT_READY (a current LOCAL_POSITION_NED, EKF flags with a
      position, prearm checks passing) -> WAIT_SETPOINT (a fresh setpoint) -> SET_MODE(GUIDED)
      -> ARM -> TAKEOFF -> CLIMB -> STREAMING (position targets never time out: ``on_stale``)
    - px4:       WAIT_HEARTBEAT -> WAIT_READY -> PRESTREAM (fresh setpoints > 2 Hz for
      ``prestream_s``) -> SET_MODE(OFFBOARD) -> ARM -> STREAMING

    A refused command, or one unconfirmed after its retries, leads to BACKOFF (``backoff_s``,
    doubled each time up to ``backoff_max_s``) and the sequence begins again; FAILED (never
    streams) only after ``give_up_s`` without STREAMING. ArduPilot/PX4: a disarm seen in a
    heartbeat goes back to WAIT_READY (re-armed only with fresh setpoints), a heartbeat silent
    for ``heartbeat_timeout_s`` back to WAIT_HEARTBEAT. TAKEOFF/CLIMB are skipped when
    ``takeoff`` is off or the vehicle is already at height; a vehicle already armed skips ARM.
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
        self.stale_requests = 0  # BRAKE/LOITER/LAND requests sent
        self.backoffs = 0  # BACKOFF entered, in all
        self._entered: float | None = None  # set by the first poll: time is passed in
        self._since: float | None = None  # this start attempt began (give_up_s)
        self._attempts = 0
        self._last_send = -math.inf
        self._acked: int | None = None
        self._refused: tuple[int, int] | None = None
        self._takeoff_alt = 0.0
        self._fresh_since: float | None = None
        self._held = False  # setpoints went stale while streaming
        self._stale_pending = False  # went stale before STREAMING: act on reaching it
        self._stale_at: float | None = None  # the stale action was asked for then
        self._set_mode_msg = False
        self._started = False  # reached STREAMING since the last (re)start
        self._armed_at: float | None = None
        self._backoff_n = 0  # consecutive backoffs (reset by STREAMING)
        self._backoff_for = 0.0
        self._next_warn = math.inf

    # -- helpers
    @property
    def watches(self) -> bool:
        """Does the machine follow the vehicle after start-up (disarm, lost heartbeat)?"""
        return self.autopilot != "emulator"

    def _goto(self, state: str, now: float, why: str = "") -> None:
        log.info("%s: %s -> %s%s", self.name, self.state, state, f" ({why})" if why else "")
        self.state = state
        self.transitions.append((now, state))
        self._entered = now
        self._next_warn = now + self.cfg.heartbeat_timeout_s
        self._attempts = 0
        self._last_send = -math.inf
        self._acked = None
        self._refused = None
        if state == "STREAMING":
            self._started = True
            self._backoff_n = 0

    def _fail(self, now: float, why: str) -> None:
        log.error("%s: start-up failed in %s: %s", self.name, self.state, why)
        self._goto("FAILED", now, why)

    def _backoff(self, now: float, why: str) -> None:
        self._backoff_for = min(self.cfg.backoff_s * 2 ** self._backoff_n,
                                self.cfg.backoff_max_s)
        self._backoff_n += 1
        self.backoffs += 1
        log.warning("%s: %s in %s; again in %.1f s", self.name, why, self.state,
                    self._backoff_for)
        self._goto("BACKOFF", now, why)

    def _restart(self, now: float, state: str, why: str) -> None:
        """The vehicle left the state the stream needs (disarmed, link lost): start again."""
        self._started = False
        self._armed_at = None
        self._since = now
        self._goto(state, now, why)

    def on_reconnect(self, now: float) -> None:
        """The link was connected again: the vehicle may be a new boot (its stream rates,
        mode and arming unknown), so the sequence begins from its first heartbeat, which
        asks for the streams again."""
        self._restart(now, "WAIT_HEARTBEAT", "its link was connected again")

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
        elif result in _REFUSED and command != mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._refused = (command, result)

    def _refusal(self, now: float) -> str:
        """Why the last command was refused: its result and the vehicle's recent text."""
        cmd, res = self._refused or (0, 0)
        why = f"{_CMD_NAMES.get(cmd, cmd)} refused ({_RESULT_NAMES.get(res, res)})"
        s = self.status
        if s.refusal and s.refusal_at is not None and now - s.refusal_at <= 2.0:
            why += f": {s.refusal}"
        return why

    def _command(self, now: float, command: int, *params: float) -> None:
        """(Re)send ``command`` when due; BACKOFF once refused or the retries are used up."""
        if self._refused is not None and self._refused[0] == command:
            self._backoff(now, self._refusal(now))
            return
        if now - self._last_send < self.cfg.ack_timeout_s:
            return
        if self._attempts > self.cfg.retries:
            self._backoff(now, f"{_CMD_NAMES.get(command, command)} not confirmed after "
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
            self._backoff(now, f"mode {self.wanted_mode} not reported after {self._attempts} "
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
        """Ask for the telemetry and the readiness messages at the telemetry rate (no ACK
        needed; asked again after every heartbeat gap: a rebooted vehicle forgets)."""
        us = 1e6 / self.cfg.telemetry_hz
        for msg_id in _INTERVALS:
            self.link.command_long(mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, us)

    def _after_arm(self, now: float, sp_alt: float | None) -> None:
        if self._armed_at is None:
            self._armed_at = now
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

    def _in_state(self, now: float) -> float:
        """Seconds since the current state was entered."""
        return 0.0 if self._entered is None else now - self._entered

    def _waiting(self, now: float, what: str) -> None:
        """A warning every ``heartbeat_timeout_s`` while a wait goes on."""
        if now >= self._next_warn:
            self._next_warn = now + self.cfg.heartbeat_timeout_s
            log.warning("%s: still in %s after %.0f s: %s", self.name, self.state,
                        self._in_state(now), what)

    # -- the machine
    def poll(self, now: float, fresh_alt_m: float | None) -> None:
        """Advance; ``fresh_alt_m`` is the ENU height of the current fresh setpoint, or None."""
        if self._entered is None:
            self._entered = self._since = now
            self._next_warn = now + self.cfg.heartbeat_timeout_s
        if self.state == "FAILED" or self._watch(now):
            return
        if self.state != "STREAMING" and not self._started and self.cfg.give_up_s > 0 \
                and self._since is not None \
                and now - self._since > self.cfg.give_up_s:
            self._fail(now, f"not streaming after {self.cfg.give_up_s:.0f} s")
            return
        getattr(self, f"_poll_{self.state.lower()}")(now, fresh_alt_m)

    def _watch(self, now: float) -> bool:
        """ArduPilot/PX4: a disarm or a silent vehicle starts again (True if it did)."""
        s = self.status
        if not self.watches or self.state == "WAIT_HEARTBEAT":
            return False
        if s.last_heartbeat is not None and now - s.last_heartbeat > self.cfg.heartbeat_timeout_s:
            self._restart(now, "WAIT_HEARTBEAT", f"no heartbeat for "
                          f"{now - s.last_heartbeat:.1f} s")
            return True
        if self._armed_at is not None and s.disarmed_at is not None \
                and s.disarmed_at > self._armed_at:
            self._restart(now, "WAIT_READY", "the vehicle disarmed")
            return True
        return False

    def _poll_wait_heartbeat(self, now: float, _fresh: float | None) -> None:
        s = self.status
        if s.last_heartbeat is not None and \
                now - s.last_heartbeat <= self.cfg.heartbeat_timeout_s:
            if self.watches:
                self._request_intervals()
            self._goto(_AFTER_HEARTBEAT[self.autopilot], now,
                       f"heartbeat, mode {s.mode}, armed {s.armed}")
        else:
            self._waiting(now, "no heartbeat")

    def _poll_wait_ready(self, now: float, _fresh: float | None) -> None:
        ready, why = self.status.position_ready(now, self.cfg.position_max_age_s)
        if ready:
            self._goto(_AFTER_READY[self.autopilot], now, "position estimate, prearm ok")
        else:
            self._waiting(now, why)

    def _poll_wait_setpoint(self, now: float, fresh: float | None) -> None:
        if fresh is not None:
            self._goto("SET_MODE", now, "fresh setpoints")
        else:
            self._waiting(now, "no fresh setpoint")

    def _poll_prestream(self, now: float, fresh: float | None) -> None:
        if fresh is None:
            self._fresh_since = None
        elif self._fresh_since is None:
            self._fresh_since = now
        elif now - self._fresh_since >= self.cfg.prestream_s:
            self._goto("SET_MODE", now, f"streamed {self.cfg.prestream_s} s")

    def _not_fresh(self, now: float, fresh: float | None, what: str) -> bool:
        """ArduPilot/PX4 arm only on fresh setpoints, PX4 enters OFFBOARD only on a stream:
        back to waiting for them if stale."""
        if fresh is not None or self.autopilot == "emulator" \
                or (self._started and self.autopilot != "px4"):
            return False
        back = "PRESTREAM" if self.autopilot == "px4" else "WAIT_SETPOINT"
        self._goto(back, now, f"setpoints stale before {what}")
        return True

    def _poll_set_mode(self, now: float, fresh: float | None) -> None:
        s = self.status
        if self._not_fresh(now, fresh, self.wanted_mode):
            return
        if self._in_wanted_mode() or self._acked == mavlink2.MAV_CMD_DO_SET_MODE:
            if self._started:
                self._goto("STREAMING", now, f"mode {self.wanted_mode} again")
            elif s.armed:
                self._after_arm(now, fresh)
            else:
                self._goto("ARM", now, f"mode {self.wanted_mode}")
        elif self._set_mode_msg:
            self._mode_message(now)
        else:
            self._command(now, mavlink2.MAV_CMD_DO_SET_MODE, *self._set_mode_params())

    def _poll_arm(self, now: float, fresh: float | None) -> None:
        if self._not_fresh(now, fresh, "arming"):
            return
        if self.status.armed or self._acked == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            self._after_arm(now, fresh)
        else:
            self._command(now, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)

    def _poll_takeoff(self, now: float, _fresh: float | None) -> None:
        if self._acked == mavlink2.MAV_CMD_NAV_TAKEOFF:
            self._goto("CLIMB", now)
        else:  # param4 (yaw) 0, not NaN: nothing non-finite goes on the wire
            self._command(now, mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0,
                          self._takeoff_alt)

    def _poll_climb(self, now: float, _fresh: float | None) -> None:
        alt = self.status.alt_m
        if alt is not None and alt >= 0.9 * self._takeoff_alt:
            self._goto("STREAMING", now, f"at {alt:.2f} m")
        elif self._in_state(now) > self.cfg.takeoff_timeout_s:
            log.warning("%s: climb not confirmed in %.0f s, streaming anyway", self.name,
                        self.cfg.takeoff_timeout_s)
            self._goto("STREAMING", now, "climb timeout")

    def _poll_streaming(self, now: float, fresh: float | None) -> None:
        s = self.status
        if fresh is None:
            if self._stale_pending:  # stale since before STREAMING: act now
                self._stale_pending = False
                self._stale_request(now)
            elif self._stale_at is not None and self.cfg.stale_land_s > 0 \
                    and now - self._stale_at >= self.cfg.stale_land_s:
                self._stale_at = None  # once per stale period
                self._mode_request("LAND", f"setpoints stale {self.cfg.stale_land_s:.0f} s")
            return
        self._stale_pending = False
        self._stale_at = None
        if self._held:  # the controller is back after a stale period: restore the mode
            self._held = False
            if s.custom_mode is not None and not self._in_wanted_mode():
                self._goto("PRESTREAM" if self.autopilot == "px4" else "SET_MODE", now,
                           f"setpoints resumed in mode {s.mode}")

    def _poll_backoff(self, now: float, _fresh: float | None) -> None:
        if self._in_state(now) >= self._backoff_for:
            self._goto("WAIT_HEARTBEAT", now, "after backoff")

    def _poll_failed(self, _now: float, _fresh: float | None) -> None:
        return

    def on_stale(self, now: float) -> bool:
        """The follower's setpoints went stale: stop, and (emulator/ardupilot, if configured)
        request BRAKE or LOITER once -- now if streaming, else on reaching STREAMING while
        still stale. Returns True if a request was sent now."""
        self._held = True
        if self.state != "STREAMING":
            self._stale_pending = self._resolved_action() != "none"
            return False
        return self._stale_request(now)

    def _resolved_action(self) -> str:
        return "none" if self.autopilot == "px4" else self.cfg.resolved_stale_action()

    def _stale_request(self, now: float) -> bool:
        act = self._resolved_action()
        if act == "none":
            return False
        self._stale_at = now  # stale_land_s counts from here
        self._mode_request({"brake": "BRAKE", "loiter": "LOITER"}[act], "setpoints stale")
        return True

    @property
    def flown(self) -> bool:
        """Has this machine armed the vehicle or streamed to it (so an end action is its)?"""
        return self._started or self._armed_at is not None

    def request_mode(self, mode: str, why: str) -> None:
        """One request for an ArduCopter mode (the run's end: LAND or BRAKE)."""
        self._mode_request(mode, why)

    def _mode_request(self, mode: str, why: str) -> None:
        """One DO_SET_MODE to an ArduCopter mode (not retried: the heartbeat shows it)."""
        log.warning("%s: %s, requesting %s", self.name, why, mode)
        self.link.command_long(mavlink2.MAV_CMD_DO_SET_MODE,
                               float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                               float(arducopter_mode_number(mode)))
        self.stale_requests += 1
