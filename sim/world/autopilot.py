"""Emulated ArduCopter-like autopilots: JSBSim flight dynamics behind real MAVLink over UDP.

Each vehicle owns one pymavlink `udpin` endpoint on 127.0.0.1 and behaves like a small
ArduCopter SITL: heartbeat and telemetry streams, ArduCopter mode numbers, arming, takeoff,
GUIDED position/velocity/acceleration targets, LAND/RTL/BRAKE, failsafes and optional
MAVLink 2 signing. Time is simulated: `advance(dt)` runs the controller and JSBSim for dt and
emits whatever is due, `poll()` handles received messages without blocking. A lockstep
simulator calls both; `sim.runtime.autopilotd` calls them at wall-clock pace.

NED on the wire, ENU inside: x_ned = y_enu, y_ned = x_enu, z_ned = -z_enu,
yaw_ned = pi/2 - yaw_enu.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from agents.config import AutopilotCfg
from agents.layout import Q_PSI, Q_Z, QPOS, QVEL
from bridge.mavlink.connection import mavlink2, open_mavlink2
from bridge.mavlink.frames import (
    enu_to_ned,
    ned_to_enu,
    state_to_ned,
    yaw_ned_to_enu,
    yaw_rate_ned_to_enu,
)
from bridge.mavlink.modes import arducopter_mode_number, mode_name
from bridge.mavlink.signing import Verifier, install_signing
from bridge.mavlink.targets import MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED, mask_use
from sim.world.flightcontrol import ControlGains, FlightController, FlightTarget
from sim.world.quadrotor import AirframeParams, Deck, Home, JSBSimQuad

log = logging.getLogger(__name__)
mav = mavlink2  # constants and MAVError of the MAVLink 2 dialect every vehicle speaks

# the ArduCopter modes this autopilot flies, by their custom_mode numbers
STABILIZE, GUIDED, LOITER, RTL, LAND, BRAKE = (arducopter_mode_number(m) for m in (
    "STABILIZE", "GUIDED", "LOITER", "RTL", "LAND", "BRAKE"))
SUPPORTED_MODES = (STABILIZE, GUIDED, LOITER, RTL, LAND, BRAKE)
ARMABLE_MODES = (STABILIZE, GUIDED, LOITER, BRAKE)

_SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_AHRS
            | mav.MAV_SYS_STATUS_PREARM_CHECK)
_CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                 | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                 | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT)
_FW_VERSION = (4 << 24) | (5 << 16) | (0 << 8) | 255  # "4.5.0 official"

# Streamed messages and their ids (SET_MESSAGE_INTERVAL can change each one).
STREAMS = {
    "SYS_STATUS": mav.MAVLINK_MSG_ID_SYS_STATUS,
    "ATTITUDE": mav.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "GLOBAL_POSITION_INT": mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "EXTENDED_SYS_STATE": mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "GPS_RAW_INT": mav.MAVLINK_MSG_ID_GPS_RAW_INT,
    "HOME_POSITION": mav.MAVLINK_MSG_ID_HOME_POSITION,
}
_STREAM_BY_ID = {v: k for k, v in STREAMS.items()}


# Parameters visible over PARAM_* (ArduCopter names) and the settings fields they map to.
_PARAMS: dict[str, tuple[str, float]] = {
    "GUID_TIMEOUT": ("setpoint_timeout_s", 1.0),
    "FS_GCS_TIMEOUT": ("gcs_timeout_s", 1.0),
    "FENCE_RADIUS": ("fence_radius_m", 1.0),
    "FENCE_ALT_MAX": ("fence_alt_max_m", 1.0),
    "LAND_SPEED": ("land_speed_mps", 100.0),  # cm/s
    "RTL_ALT": ("rtl_alt_m", 100.0),  # cm
    "DISARM_DELAY": ("auto_disarm_s", 1.0),
}


@dataclass
class Counters:
    """What the vehicle accepted and refused (for tests and run logs)."""

    setpoints_accepted: int = 0
    setpoints_ignored_mode: int = 0  # valid, but not in GUIDED (dropped, as ArduCopter)
    setpoints_refused: int = 0  # unsupported frame or type_mask
    setpoints_invalid: int = 0  # non-finite or out of range
    unsigned_rejected: int = 0  # unsigned, or signed but refused (bad signature or timestamp)
    signing_old_rejected: int = 0  # valid signature, timestamp refused as old (replay, skew)
    bad_packets: int = 0
    commands: int = 0
    failsafes: int = 0
    control_faults: int = 0  # non-finite controller output (kept the previous thrusts)
    # the GCS's signing clock minus ours (s, positive when the GCS's is ahead), from the
    # first validly signed packet of its latest new stream (None: none yet, or unsigned)
    peer_clock_offset_s: float | None = None


def _finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


class EmulatedAutopilot:
    """One emulated ArduCopter on `udpin:127.0.0.1:<port>` with JSBSim dynamics.

    `origin` is the EKF origin (LOCAL_POSITION_NED is relative to it, and so is the ENU frame
    of `state_enu`); the ArduPilot home (RTL target, fence centre) is set where it arms.
    """

    def __init__(self, index: int, port: int, settings: AutopilotCfg | None = None,
                 origin: Home | None = None, start_enu: np.ndarray | None = None,
                 host: str = "127.0.0.1", airborne: bool = False, *,
                 gains: ControlGains | None = None, signing_key: bytes | None = None,
                 timed_targets: bool = False) -> None:
        """`settings`: the `autopilot` config section (its parameters); `airborne`: start armed
        in GUIDED, hovering at `start_enu` (a scenario that begins in flight, as the paper's
        does), instead of disarmed on the surface; `gains`: its controller's (default:
        ArduCopter-like); `signing_key` (32 bytes): unsigned input is then rejected;
        `timed_targets`: a target's time_boot_ms is the (simulated) time it is due, and until
        then the position target is flown back along its velocity and acceleration (a lockstep
        simulator's bridge sends x(t+1) at t; without this the position loop would chase a
        point dt ahead)."""
        if signing_key is not None and (not isinstance(signing_key, bytes)
                                        or len(signing_key) != 32):
            raise ValueError("the autopilot's signing_key must be 32 bytes or None")
        self.settings = settings or AutopilotCfg()
        self.timed_targets = timed_targets
        s = self.settings
        self.index = index
        self.sysid = index + 1
        self.port = port
        self.origin = origin or Home()
        self.dt = 1.0 / s.rate_hz
        x0 = np.zeros(9)
        if start_enu is not None:
            x0[: len(start_enu)] = np.asarray(start_enu, dtype=float)
        self.quad = JSBSimQuad(self.origin, self.dt, AirframeParams(), start_enu=x0)
        self.ctrl = FlightController(self.quad.params, gains or ControlGains(),
                                     gravity=self.quad.gravity)
        self.counters = Counters()
        self.conn = open_mavlink2(f"udpin:{host}:{port}", self.sysid, 1)
        self._verifier = Verifier(f"vehicle {self.sysid}")
        if signing_key is not None:
            install_signing(self.conn, signing_key, self._verifier.clock,
                            self._check_signature, self._allow_unsigned)
        self._t = 0.0
        self._step = 0
        self._accum = 0.0
        self.armed = False
        self.mode = STABILIZE
        self.home_enu = x0[QPOS].copy()
        self._sp: FlightTarget | None = None
        self._sp_t: float | None = None  # last GUIDED target (None: no stream started)
        self._hold = x0[QPOS].copy()
        self._hold_yaw = float(x0[Q_PSI])
        self._takeoff_alt: float | None = None
        self._land_z: float | None = None
        self._rtl_phase = 0
        self._brake_fs_t: float | None = None
        self._gcs_t: float | None = None
        self._armed_t = 0.0
        self._landed_t: float | None = 0.0  # since when on a surface (None: airborne)
        self._fence_breached = False
        self._gcs_lost = False
        self._fs_active = False
        self._intervals = {mid: 1.0 / s.telemetry_hz for mid in STREAMS.values()}
        self._intervals[mav.MAVLINK_MSG_ID_GPS_RAW_INT] = 0.2
        self._intervals[mav.MAVLINK_MSG_ID_HOME_POSITION] = 1.0
        self._next = {mid: 0.0 for mid in self._intervals}
        self._next_hb = 0.0
        self._due_t = 0.0  # earliest of _next_hb and the finite streams' _next: before it,
        # _emit_due has nothing to do (it runs at the control rate, the streams at <= 50 Hz)
        self._refusal = ("", -math.inf)
        self._closed = False
        self.last_target_ms: int | None = None  # time_boot_ms of the last accepted target
        self._sp_due: float | None = None  # timed_targets: when the target is due (s)
        self.mode_log: list[tuple[float, str]] = [(0.0, self.mode_name)]
        if airborne and not self.quad.landed:
            self._start_airborne()

    # ------------------------------------------------------------------ public API
    @property
    def time_s(self) -> float:
        """Simulated time since construction (s)."""
        return self._t

    @property
    def landed(self) -> bool:
        return self.quad.landed

    @property
    def mode_name(self) -> str:
        return mode_name("emulator", self.mode)

    def state_enu(self) -> np.ndarray:
        """True vehicle state (9,) [p, v, phi, theta, psi], ENU about the origin."""
        return self.quad.state_enu()

    def set_deck(self, height_m: float, vel_enu: np.ndarray | tuple[float, ...],
                 centre_enu: np.ndarray | tuple[float, ...], radius_m: float) -> None:
        """The moving platform this step (ENU, m and m/s); call each step as the boat moves."""
        v = tuple(float(a) for a in vel_enu)
        v3 = (*v, 0.0, 0.0, 0.0)[:3]
        c = tuple(float(a) for a in centre_enu)[:2]
        self.quad.set_deck(Deck(float(height_m), v3, c, float(radius_m)))

    def clear_deck(self) -> None:
        self.quad.set_deck(None)

    def report_now(self) -> None:
        """Send ATTITUDE then LOCAL_POSITION_NED of this instant (time_boot_ms rounded to the
        ms), so a lockstep simulator's step boundary has a telemetry sample of its own."""
        self._send_by_id(mav.MAVLINK_MSG_ID_ATTITUDE, exact_ms=True)
        self._send_by_id(mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, exact_ms=True)

    def beat(self) -> None:
        """A heartbeat now, outside the simulated-time schedule (a client's handshake before
        the simulator's clock starts)."""
        self._send_heartbeat()

    def cut_motors(self, text: str) -> None:
        """Force-disarm (the deck's touchdown switch): the vehicle falls onto whatever is below
        it and rests there; nothing moves it but JSBSim and the contact model."""
        if self.armed:
            self._disarm(text)

    def reset_state(self, x_enu: np.ndarray) -> None:
        """Teleport to an ENU state (9,), disarmed in STABILIZE (scenario restarts)."""
        self.quad.teleport(x_enu)
        self.ctrl.reset()
        if self.armed:
            self._disarm("Reset")
        self._set_mode(STABILIZE)

    def advance(self, dt_s: float) -> None:
        """Run control and JSBSim for dt_s of simulated time, emitting telemetry as it falls due."""
        if not (math.isfinite(dt_s) and dt_s >= 0.0):
            raise ValueError(f"dt_s={dt_s} must be finite and >= 0")
        self._accum += dt_s
        n = int(self._accum / self.dt + 1e-9)
        self._accum -= n * self.dt
        dec = self.settings.control_decimation
        for _ in range(n):
            if self._step % dec == 0:
                self._control(dec * self.dt)
                self._supervise()
                self._emit_due()
            self.quad.run(1)
            self._step += 1
            self._t += self.dt

    def poll(self, max_messages: int = 500) -> int:
        """Handle every MAVLink message waiting on the socket; returns how many were handled."""
        handled = 0
        while handled < max_messages and not self._closed:
            try:
                msg = self.conn.recv_msg()
            except mav.MAVError as e:
                if "signature" not in str(e):  # rejected signing is counted by the callback
                    self.counters.bad_packets += 1
                continue
            except OSError:
                break
            if msg is None:
                break
            handled += 1
            self._reply_to_last_sender()
            if msg.get_type() == "BAD_DATA":
                self.counters.bad_packets += 1
                continue
            try:
                self._handle(msg)
            except (ValueError, TypeError, OverflowError, AttributeError, UnicodeDecodeError) as e:
                self.counters.bad_packets += 1  # a malformed field must not stop the vehicle
                log.warning("vehicle %d: dropped %s: %s", self.sysid, msg.get_type(), e)
        return handled

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self.conn.close()

    def __enter__(self) -> EmulatedAutopilot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _start_airborne(self) -> None:
        q = self.quad
        q.spin_up(np.full(4, q.params.mass_kg * q.gravity / 4.0))
        self.mode = GUIDED
        self.armed = True
        self._armed_t = self._t
        self._landed_t = None
        self.home_enu = q.state_enu()[QPOS].copy()
        self.mode_log.append((self._t, self.mode_name))

    # ------------------------------------------------------------------ control
    def _control(self, dt: float) -> None:
        q = self.quad
        x = q.state_enu()
        if not self.armed:
            q.set_inputs(np.zeros(4))
            self.ctrl.reset()
            return
        sp = self._mode_setpoint(x, dt)
        if q.landed and not self._wants_climb(x, sp):
            q.set_inputs(np.full(4, 0.05 * q.params.rotor_max_n))  # spinning at idle
            self.ctrl.reset()
            return
        out = self.ctrl.update(x, q.rates_flu(), sp, dt, integrate=not q.landed)
        if not all(map(math.isfinite, out.thrusts_n.tolist())):  # never hand JSBSim NaN/inf
            self.counters.control_faults += 1
            self.ctrl.reset()
            return
        q.set_inputs(out.thrusts_n)

    def _wants_climb(self, x: np.ndarray, sp: FlightTarget) -> bool:
        surface = self.quad.surface_height(x[0], x[1])[0]
        if sp.pos_enu is not None and sp.pos_enu[2] > surface + 0.02:
            return True
        if sp.vel_enu is not None and sp.vel_enu[2] > 0.05:
            return True
        return sp.acc_enu is not None and sp.acc_enu[2] > 0.05

    def _mode_setpoint(self, x: np.ndarray, dt: float) -> FlightTarget:
        m = self.mode
        if m == GUIDED:
            if self._sp is not None and self._sp_due is not None:
                return self._timed(self._sp, self._t - self._sp_due)
            if self._sp is not None:
                return self._sp
            return FlightTarget(pos_enu=self._hold.copy(), yaw_rad=self._hold_yaw)
        if m == LAND:
            if self._land_z is None:
                self._land_z = float(x[Q_Z])
            surface = self.quad.surface_height(x[0], x[1])[0]
            self._land_z = max(self._land_z - self.settings.land_speed_mps * dt, surface - 1.0)
            return FlightTarget(pos_enu=np.array([self._hold[0], self._hold[1], self._land_z]),
                            vel_enu=np.array([0.0, 0.0, -self.settings.land_speed_mps]),
                            yaw_rad=self._hold_yaw)
        if m == RTL:
            h = self.home_enu
            alt = max(self.settings.rtl_alt_m + h[2], self._hold[2])
            if self._rtl_phase == 0:
                if x[Q_Z] > alt - 0.5:
                    self._rtl_phase = 1
                return FlightTarget(pos_enu=np.array([self._hold[0], self._hold[1], alt]),
                                yaw_rad=self._hold_yaw)
            if math.hypot(x[0] - h[0], x[1] - h[1]) < 1.0:
                self._set_mode(LAND, "RTL: home reached, landing")
            return FlightTarget(pos_enu=np.array([h[0], h[1], alt]), yaw_rad=self._hold_yaw)
        return FlightTarget(pos_enu=self._hold.copy(), yaw_rad=self._hold_yaw)

    @staticmethod
    def _timed(sp: FlightTarget, lag_s: float) -> FlightTarget:
        """The target's trajectory sample `lag_s` after its due time (-1 s <= lag < 0); from
        the due time on, the target itself (as an untimed one)."""
        if sp.pos_enu is None or sp.vel_enu is None or not -1.0 <= lag_s < 0.0:
            return sp
        a = np.zeros(3) if sp.acc_enu is None else sp.acc_enu
        return FlightTarget(pos_enu=sp.pos_enu + sp.vel_enu * lag_s + 0.5 * a * lag_s * lag_s,
                        vel_enu=sp.vel_enu + a * lag_s, acc_enu=sp.acc_enu,
                        yaw_rad=sp.yaw_rad, yaw_rate_rad_s=sp.yaw_rate_rad_s)

    def _set_mode(self, mode: int, reason: str = "") -> None:
        x = self.quad.state_enu()
        self._hold = x[QPOS].copy()
        self._hold_yaw = float(x[Q_PSI])
        self._land_z = None
        self._rtl_phase = 0
        if mode != BRAKE:
            self._brake_fs_t = None
        if mode == GUIDED and self.mode != GUIDED:
            self._sp = None
            self._sp_t = None
        changed = mode != self.mode
        self.mode = mode
        if changed:
            self.mode_log.append((self._t, self.mode_name))
            self._send_heartbeat()  # tell the GCS now rather than at the next 1 Hz beat
        if reason:
            self.statustext(reason)

    # ------------------------------------------------------------------ failsafes
    def _failsafe(self, mode: int, text: str) -> None:
        self.counters.failsafes += 1
        self._fs_active = True
        self.statustext(text, mav.MAV_SEVERITY_CRITICAL)  # the reason first, then the mode
        self._set_mode(mode)
        log.warning("vehicle %d: %s", self.sysid, text)

    def _supervise(self) -> None:
        s = self.settings
        t = self._t
        q = self.quad
        if q.landed:
            if self._landed_t is None:
                self._landed_t = t
                if self.armed:
                    self.statustext("Touchdown on deck" if q.on_deck else "Touchdown")
        else:
            self._landed_t = None
        if not self.armed:
            return
        if q.landed and self._landed_t is not None:
            if self.mode in (LAND, RTL) and t - self._landed_t > 0.5:
                self._disarm("Land complete, disarmed")
            elif (s.auto_disarm_s > 0 and t - max(self._armed_t, self._landed_t) > s.auto_disarm_s
                  and self._takeoff_alt is None and self._sp is None):
                self._disarm("Auto disarm: no takeoff")
            return
        x = q.state_enu()
        if (self.mode == GUIDED and s.setpoint_timeout_s > 0 and self._sp_t is not None
                and t - self._sp_t > s.setpoint_timeout_s):
            self._failsafe(BRAKE, f"Failsafe: setpoint lost {s.setpoint_timeout_s:.1f}s, BRAKE")
            self._brake_fs_t = t
        if (self.mode == BRAKE and self._brake_fs_t is not None
                and t - self._brake_fs_t > s.brake_hold_s):
            self._failsafe(LAND, "Failsafe: no setpoints after BRAKE, LAND")
        if (s.gcs_timeout_s > 0 and self._gcs_t is not None and not self._gcs_lost
                and t - self._gcs_t > s.gcs_timeout_s):
            self._gcs_lost = True
            if self.mode != LAND:
                self._failsafe(LAND, "Failsafe: GCS heartbeat lost, LAND")
        d = math.hypot(x[0] - self.home_enu[0], x[1] - self.home_enu[1])
        breach = ((s.fence_radius_m > 0 and d > s.fence_radius_m)
                  or (s.fence_alt_max_m > 0 and x[Q_Z] - self.home_enu[2] > s.fence_alt_max_m))
        if breach and not self._fence_breached:
            self._fence_breached = True
            if self.mode != LAND:
                self._failsafe(LAND, "Failsafe: geofence breach, LAND")
        elif not breach:
            self._fence_breached = False

    def _arm(self) -> None:
        self.armed = True
        self._armed_t = self._t
        self._takeoff_alt = None
        self._fs_active = False
        self._gcs_lost = False
        self.home_enu = self.quad.state_enu()[QPOS].copy()
        self._set_mode(self.mode)
        self.statustext("Arming motors")
        self._send_heartbeat()
        self._send_home()

    def _disarm(self, text: str = "Disarming motors") -> None:
        self.armed = False
        self._takeoff_alt = None
        self._sp = None
        self._sp_t = None
        self.statustext(text)
        self._send_heartbeat()

    # ------------------------------------------------------------------ receiving
    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """The MAVLink edge's check (signature before the stream timestamp, so one forged
        packet with a huge timestamp cannot block the stream), counted here."""
        why = self._verifier.check(self.conn.mav.signing, msgbuf, src_system, src_component)
        if why == "old_timestamp":
            self.counters.signing_old_rejected += 1
        self.counters.peer_clock_offset_s = self._verifier.first_offset
        return why is None

    def _allow_unsigned(self, _mav: Any, _msg_id: int) -> bool:
        self.counters.unsigned_rejected += 1
        return False

    def _reply_to_last_sender(self) -> None:
        """pymavlink's UDP server answers every client it has seen; keep only the latest."""
        clients = getattr(self.conn, "clients", None)
        alive = getattr(self.conn, "clients_last_alive", None)
        if clients and alive and len(clients) > 1:
            last = max(clients, key=lambda a: alive.get(a, 0.0))
            self.conn.clients = {last}
            self.conn.clients_last_alive = {last: alive.get(last, 0.0)}

    def _for_me(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        return ts in (0, self.sysid)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.type == mav.MAV_TYPE_GCS:
                self._gcs_t = self._t
                self._gcs_lost = False
            return
        if not self._for_me(msg):
            return
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is not None:
            handler(msg)

    def _on_set_mode(self, msg: Any) -> None:
        if msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            self._request_mode(int(msg.custom_mode))

    def _request_mode(self, mode: int) -> int:
        if mode not in SUPPORTED_MODES:
            self.statustext(f"Mode {mode} not supported", mav.MAV_SEVERITY_WARNING)
            return mav.MAV_RESULT_FAILED
        if mode != self.mode:
            self._fs_active = False
            self._set_mode(mode)
        return mav.MAV_RESULT_ACCEPTED

    def _on_command_long(self, msg: Any) -> None:
        self._command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                    msg.param5, msg.param6, msg.param7],
                      msg.get_srcSystem(), msg.get_srcComponent())

    def _on_command_int(self, msg: Any) -> None:
        self._command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                    float(msg.x), float(msg.y), msg.z],
                      msg.get_srcSystem(), msg.get_srcComponent())

    def _command(self, cmd: int, p: list[float], src_sys: int, src_comp: int) -> None:
        self.counters.commands += 1
        try:
            result = self._do_command(cmd, p)
        except (ValueError, OverflowError):
            result = mav.MAV_RESULT_DENIED
        self._send(self.conn.mav.command_ack_send, cmd, result, 0, 0, src_sys, src_comp)

    def _do_command(self, cmd: int, p: list[float]) -> int:
        """COMMAND_LONG / COMMAND_INT ``cmd`` with its 7 params: the MAV_RESULT to ack."""
        c = mav
        done = {c.MAV_CMD_NAV_LAND: lambda: self._request_mode(LAND),
                c.MAV_CMD_NAV_RETURN_TO_LAUNCH: lambda: self._request_mode(RTL),
                c.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
                    lambda: self._send_by_id(c.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
                c.MAV_CMD_GET_HOME_POSITION: self._send_home,
                c.MAV_CMD_DO_CHANGE_SPEED: lambda: None}.get(cmd)
        if done is not None:  # carried out (or a no-op), and always acknowledged so
            done()
            return c.MAV_RESULT_ACCEPTED
        handler = {c.MAV_CMD_COMPONENT_ARM_DISARM: self._cmd_arm,
                   c.MAV_CMD_DO_SET_MODE: self._cmd_set_mode,
                   c.MAV_CMD_NAV_TAKEOFF: self._cmd_takeoff,
                   c.MAV_CMD_REQUEST_MESSAGE: self._cmd_request_message,
                   c.MAV_CMD_SET_MESSAGE_INTERVAL: self._cmd_set_interval,
                   c.MAV_CMD_GET_MESSAGE_INTERVAL: self._cmd_get_interval}.get(cmd)
        return c.MAV_RESULT_UNSUPPORTED if handler is None else handler(p)

    def _cmd_arm(self, p: list[float]) -> int:
        c = mav
        force = abs(p[1] - 21196.0) < 0.5
        if p[0] > 0.5:
            if self.armed:
                return c.MAV_RESULT_ACCEPTED
            if self.mode not in ARMABLE_MODES and not force:
                self.statustext("Arm: Mode not armable", c.MAV_SEVERITY_WARNING)
                return c.MAV_RESULT_FAILED
            self._arm()
            return c.MAV_RESULT_ACCEPTED
        if not self.armed:
            return c.MAV_RESULT_ACCEPTED
        if not self.quad.landed and not force:
            self.statustext("Disarm refused: flying", c.MAV_SEVERITY_WARNING)
            return c.MAV_RESULT_DENIED
        self._disarm()
        return c.MAV_RESULT_ACCEPTED

    def _cmd_set_mode(self, p: list[float]) -> int:
        if int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._request_mode(int(p[1]))
        return mav.MAV_RESULT_UNSUPPORTED

    def _cmd_takeoff(self, p: list[float]) -> int:
        c, q = mav, self.quad
        alt = float(p[6])
        if self.mode != GUIDED or not self.armed or not q.landed:
            self.statustext("Takeoff refused: need GUIDED, armed, landed",
                            c.MAV_SEVERITY_WARNING)
            return c.MAV_RESULT_FAILED
        alt_max = self.settings.fence_alt_max_m or 1000.0
        if not (math.isfinite(alt) and 0.5 <= alt <= alt_max):
            self.statustext("Takeoff refused: altitude out of range", c.MAV_SEVERITY_WARNING)
            return c.MAV_RESULT_DENIED
        x = q.state_enu()
        self._takeoff_alt = alt
        self._sp = None
        self._sp_t = None
        self._hold = np.array([x[0], x[1], q.surface_height(x[0], x[1])[0] + alt])
        self._hold_yaw = float(x[Q_PSI])
        self.statustext(f"Takeoff to {alt:.1f} m")
        return c.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: list[float]) -> int:
        return mav.MAV_RESULT_ACCEPTED if self._send_by_id(int(p[0])) \
            else mav.MAV_RESULT_UNSUPPORTED

    def _cmd_set_interval(self, p: list[float]) -> int:
        c = mav
        mid, us = int(p[0]), float(p[1])
        if not math.isfinite(us):
            return c.MAV_RESULT_DENIED
        if mid not in self._intervals:
            return c.MAV_RESULT_UNSUPPORTED
        if us < 0:
            self._intervals[mid] = math.inf
        elif us == 0:
            self._intervals[mid] = 1.0 / self.settings.telemetry_hz
        else:
            self._intervals[mid] = max(us * 1e-6, 0.02)
        self._next[mid] = self._t
        self._due_t = -math.inf  # re-plan at the next control step
        return c.MAV_RESULT_ACCEPTED

    def _cmd_get_interval(self, p: list[float]) -> int:
        mid = int(p[0])
        iv = self._intervals.get(mid)
        us = 0 if iv is None else (-1 if math.isinf(iv) else int(iv * 1e6))
        self._send(self.conn.mav.message_interval_send, mid, us)
        return mav.MAV_RESULT_ACCEPTED

    def _on_set_position_target_local_ned(self, msg: Any) -> None:
        self._position_target(msg)

    def _on_set_position_target_global_int(self, msg: Any) -> None:
        self._refuse("SET_POSITION_TARGET_GLOBAL_INT not supported")

    def _position_target(self, msg: Any) -> None:
        s = self.settings
        mask = int(msg.type_mask)
        frame = int(msg.coordinate_frame)
        if frame not in (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED):
            self._refuse(f"Target frame {frame} not supported")
            return
        use = mask_use(mask)
        if use is None:
            self._refuse(f"Target type_mask 0x{mask:04X} not supported")
            return
        pos = (msg.x, msg.y, msg.z)
        vel = (msg.vx, msg.vy, msg.vz)
        acc = (msg.afx, msg.afy, msg.afz)
        ok = ((not use.pos or (_finite(*pos) and max(map(abs, pos)) <= s.max_target_distance_m))
              and (not use.vel or (_finite(*vel) and math.hypot(*vel) <= s.max_target_speed_mps))
              and (not use.acc or (_finite(*acc)
                                   and math.hypot(*acc) <= s.max_target_accel_mps2)))
        if use.yaw and not (_finite(msg.yaw) and abs(msg.yaw) <= 4 * math.pi):
            ok = False
        if use.yaw_rate and not (_finite(msg.yaw_rate) and abs(msg.yaw_rate) <= 10.0):
            ok = False
        if not ok:
            self.counters.setpoints_invalid += 1
            return
        if self.mode != GUIDED:
            self.counters.setpoints_ignored_mode += 1
            return
        sp = FlightTarget()
        if use.pos:
            p = ned_to_enu(pos)
            sp.pos_enu = p + self.quad.state_enu()[QPOS] if frame == MAV_FRAME_LOCAL_OFFSET_NED \
                else p
        if use.vel:
            sp.vel_enu = ned_to_enu(vel)
        if use.acc:
            sp.acc_enu = ned_to_enu(acc)
        if use.yaw:
            sp.yaw_rad = yaw_ned_to_enu(msg.yaw)
        elif not use.yaw_rate:
            sp.yaw_rad = self._sp.yaw_rad if self._sp is not None else self._hold_yaw
        if use.yaw_rate:
            sp.yaw_rate_rad_s = yaw_rate_ned_to_enu(msg.yaw_rate)
        self._sp = sp
        self._sp_t = self._t
        self._takeoff_alt = None
        self.last_target_ms = int(msg.time_boot_ms)
        self._sp_due = self.last_target_ms / 1000.0 if self.timed_targets else None
        self.counters.setpoints_accepted += 1

    def _refuse(self, text: str) -> None:
        """Count a refused target; say why at most once a second (streams repeat at 10+ Hz)."""
        self.counters.setpoints_refused += 1
        if text != self._refusal[0] or self._t - self._refusal[1] >= 1.0:
            self._refusal = (text, self._t)
            self.statustext(text, mav.MAV_SEVERITY_WARNING)

    def _on_param_request_list(self, msg: Any) -> None:
        for i, name in enumerate(_PARAMS):
            self._send_param(name, i)

    def _on_param_request_read(self, msg: Any) -> None:
        names = list(_PARAMS)
        pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        pid = pid.rstrip("\x00")
        if pid in _PARAMS:
            self._send_param(pid, names.index(pid))
        elif 0 <= msg.param_index < len(names) and not pid:
            self._send_param(names[msg.param_index], msg.param_index)

    def _on_param_set(self, msg: Any) -> None:
        pid = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        pid = pid.rstrip("\x00")
        if pid not in _PARAMS:
            self.statustext(f"Unknown parameter {pid}", mav.MAV_SEVERITY_WARNING)
            return
        fld, scale = _PARAMS[pid]
        try:
            self.settings = replace(self.settings, **{fld: float(msg.param_value) / scale})
        except ValueError as e:
            self.statustext(str(e)[:50], mav.MAV_SEVERITY_WARNING)
        self._send_param(pid, list(_PARAMS).index(pid))

    def _send_param(self, name: str, index: int) -> None:
        fld, scale = _PARAMS[name]
        self._send(self.conn.mav.param_value_send, name.encode(),
                   float(getattr(self.settings, fld)) * scale,
                   mav.MAV_PARAM_TYPE_REAL32, len(_PARAMS), index)

    def _on_mission_request_list(self, msg: Any) -> None:
        self._send(self.conn.mav.mission_count_send, msg.get_srcSystem(),
                   msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0))

    def _on_timesync(self, msg: Any) -> None:
        if msg.tc1 == 0:
            self._send(self.conn.mav.timesync_send, int(self._t * 1e9) + 1, msg.ts1)

    # ------------------------------------------------------------------ sending
    def _send(self, fn: Any, *args: Any) -> None:
        if self._closed:
            return
        try:
            fn(*args)
        except (OSError, mav.MAVError, ValueError, OverflowError) as e:
            log.debug("vehicle %d: send failed: %s", self.sysid, e)

    def statustext(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        """Announce an event to the GCS (truncated to the 50 characters MAVLink allows)."""
        self._send(self.conn.mav.statustext_send, severity, text.encode()[:50])

    def _emit_due(self) -> None:
        t = self._t
        if t < self._due_t:
            return
        if t >= self._next_hb:
            self._next_hb = t + 1.0 / self.settings.heartbeat_hz
            self._send_heartbeat()
        due = self._next_hb
        for mid, iv in self._intervals.items():
            if math.isinf(iv):
                continue
            if t >= self._next[mid]:
                self._next[mid] = max(self._next[mid] + iv, t)
                self._send_by_id(mid)
            due = min(due, self._next[mid])
        self._due_t = due

    def _send_heartbeat(self) -> None:
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        if self.mode == GUIDED:
            base |= mav.MAV_MODE_FLAG_GUIDED_ENABLED
        if self._fs_active and self.armed:
            status = mav.MAV_STATE_CRITICAL
        else:
            status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
        self._send(self.conn.mav.heartbeat_send, mav.MAV_TYPE_QUADROTOR,
                   mav.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode, status)

    def _landed_state(self) -> int:
        if self.quad.landed:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if self.mode == LAND:
            return mav.MAV_LANDED_STATE_LANDING
        if self._takeoff_alt is not None and self.quad.state_enu()[2] < self._hold[2] - 0.3:
            return mav.MAV_LANDED_STATE_TAKEOFF
        return mav.MAV_LANDED_STATE_IN_AIR

    def _send_by_id(self, mid: int, exact_ms: bool = False) -> bool:
        """Send one message by id; False if this autopilot does not produce it."""
        m = self.conn.mav
        x = self.quad.state_enu()
        ms = (round(self._t * 1000) if exact_ms else int(self._t * 1000)) & 0xFFFFFFFF
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            self._send_heartbeat()
        elif mid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            self._send(m.sys_status_send, _SENSORS, _SENSORS, _SENSORS, 200, 16000, 1000,
                       90, 0, 0, 0, 0, 0, 0)
        elif mid == mav.MAVLINK_MSG_ID_ATTITUDE:
            w = self.quad.rates_flu()
            self._send(m.attitude_send, ms, *state_to_ned(x)[2], w[0], -w[1], -w[2])
        elif mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p, v, _ = state_to_ned(x)
            self._send(m.local_position_ned_send, ms, *p, *v)
        elif mid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = self.origin.to_geodetic(x[QPOS])
            hdg = round(math.degrees(math.pi / 2 - x[Q_PSI]) * 100) % 36000
            v_ned = enu_to_ned(x[QVEL]) * 100  # cm/s
            self._send(m.global_position_int_send, ms, round(lat * 1e7),
                       round(lon * 1e7), round(alt * 1000),
                       round((x[Q_Z] - self.home_enu[2]) * 1000),
                       *(_i16(c) for c in v_ned), hdg)
        elif mid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            self._send(m.extended_sys_state_send, mav.MAV_VTOL_STATE_UNDEFINED,
                       self._landed_state())
        elif mid == mav.MAVLINK_MSG_ID_GPS_RAW_INT:
            lat, lon, alt = self.origin.to_geodetic(x[QPOS])
            v_east, v_north = x[QVEL][:2]
            vg = math.hypot(v_east, v_north)
            cog = round(math.degrees(math.atan2(v_east, v_north)) * 100) % 36000
            self._send(m.gps_raw_int_send, int(self._t * 1e6), 3, round(lat * 1e7),
                       round(lon * 1e7), round(alt * 1000), 80, 120,
                       int(min(vg * 100, 65534)), cog, 14)
        elif mid == mav.MAVLINK_MSG_ID_HOME_POSITION:
            self._send_home()
        elif mid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send(m.autopilot_version_send, _CAPABILITIES, _FW_VERSION, 0, 0, 0,
                       [0] * 8, [0] * 8, [0] * 8, 0, 0, self.sysid)
        else:
            return False
        return True

    def _send_home(self) -> None:
        h = self.home_enu
        lat, lon, alt = self.origin.to_geodetic(h)
        self._send(self.conn.mav.home_position_send, round(lat * 1e7),
                   round(lon * 1e7), round(alt * 1000), *enu_to_ned(h),
                   [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(self._t * 1e6))


def _i16(v: float) -> int:
    return int(max(-32767, min(32767, round(v))))


class AutopilotFleet:
    """Several emulated autopilots in one process, one UDP port each (base_port + 10 i),
    all sharing one EKF origin so their LOCAL_POSITION_NED are in one frame."""

    def __init__(self, n: int, base_port: int,
                 settings: AutopilotCfg | Sequence[AutopilotCfg] | None = None,
                 origin: Home | None = None,
                 start_enu: Sequence[np.ndarray] | np.ndarray | None = None,
                 spacing_m: float = 3.0, airborne: bool = False, **vehicle: Any) -> None:
        """`settings` is shared or one per vehicle; `start_enu` gives each vehicle's start
        position (3,) or state (9,), else they stand `spacing_m` apart along east; `vehicle`:
        the rest of `EmulatedAutopilot`'s keywords (gains, signing_key, timed_targets)."""
        if not (1 <= n <= 32):
            raise ValueError(f"n={n} vehicles must be in [1, 32]")
        if not (base_port >= 1024 and base_port + 10 * (n - 1) <= 65535):
            raise ValueError(f"base_port={base_port} leaves no room for {n} vehicles")
        if isinstance(settings, AutopilotCfg) or settings is None:
            per_vehicle = [settings or AutopilotCfg()] * n
        else:
            per_vehicle = list(settings)
        if len(per_vehicle) != n:
            raise ValueError(f"{len(per_vehicle)} settings given for {n} vehicles")
        if start_enu is not None and len(start_enu) != n:
            raise ValueError(f"{len(start_enu)} start positions given for {n} vehicles")
        self.settings = per_vehicle[0]
        self.origin = origin or Home()
        self.vehicles: list[EmulatedAutopilot] = []
        try:
            for i in range(n):
                x0 = (np.asarray(start_enu[i], dtype=float) if start_enu is not None
                      else np.array([spacing_m * i, 0.0, 0.0]))
                self.vehicles.append(EmulatedAutopilot(i, base_port + 10 * i, per_vehicle[i],
                                                       self.origin, x0, airborne=airborne,
                                                       **vehicle))
        except BaseException:
            self.close()  # no half-built fleet holding sockets
            raise

    @property
    def ports(self) -> list[int]:
        return [v.port for v in self.vehicles]

    @property
    def time_s(self) -> float:
        return self.vehicles[0].time_s

    def advance(self, dt_s: float) -> None:
        """Advance every vehicle by dt_s of simulated time."""
        for v in self.vehicles:
            v.advance(dt_s)

    def poll(self) -> int:
        return sum(v.poll() for v in self.vehicles)

    def report_now(self) -> None:
        """Every vehicle's telemetry sample of this instant (see `EmulatedAutopilot`)."""
        for v in self.vehicles:
            v.report_now()

    def states_enu(self) -> np.ndarray:
        """(n, 9) true states, ENU."""
        return np.array([v.state_enu() for v in self.vehicles])

    def set_deck(self, height_m: float, vel_enu: np.ndarray | tuple[float, ...],
                 centre_enu: np.ndarray | tuple[float, ...], radius_m: float) -> None:
        for v in self.vehicles:
            v.set_deck(height_m, vel_enu, centre_enu, radius_m)

    def close(self) -> None:
        for v in self.vehicles:
            v.close()

    def __enter__(self) -> AutopilotFleet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = ["BRAKE", "GUIDED", "LAND", "LOITER", "RTL", "STABILIZE", "AutopilotFleet",
           "Counters", "EmulatedAutopilot"]
