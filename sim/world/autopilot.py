"""Emulated ArduCopter-like autopilots: JSBSim flight dynamics behind real MAVLink over UDP.

Each vehicle owns one pymavlink `udpin` endpoint on 127.0.0.1 and answers a ground station as
ArduCopter 4.5 does: heartbeat and telemetry streams, ArduCopter mode numbers and parameters,
arming, takeoff, GUIDED targets in the local, body and global frames, DO_REPOSITION, missions
flown in AUTO, LAND/RTL/BRAKE/LOITER, failsafes and optional MAVLink 2 signing. Which message
and command it answers, and with what, is stated once in sim/world/autopilot_protocol.py.
Time is simulated: `advance(dt)` runs the controller and JSBSim for dt and emits whatever is
due, `poll()` handles received messages without blocking. A lockstep simulator calls both;
`sim.runtime.autopilotd` calls them at wall-clock pace.

The fleet's own path is untouched by the ground-station features: a target carrying position
and velocity (the MPC's x*(1|t)) is flown as given (timed, when `timed_targets`), while a
ground station's position-only or velocity-only target is flown along the shaped reference of
sim/world/motion.py, as ArduCopter shapes it.

NED on the wire, ENU inside: x_ned = y_enu, y_ned = x_enu, z_ned = -z_enu,
yaw_ned = pi/2 - yaw_enu.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.config import AutopilotCfg
from agents.layout import Q_PSI, Q_Z, QPOS, QVEL
from bridge.mavlink.connection import mavlink2, open_mavlink2
from bridge.mavlink.frames import enu_to_ned, state_to_ned
from bridge.mavlink.ftp import (
    ERR_FAIL,
    ERR_FILE_NOT_FOUND,
    OP_LIST_DIRECTORY,
    OP_OPEN_FILE_RO,
    nak_payload,
    parse_header,
)
from bridge.mavlink.mission import (
    MAV_MISSION_ACCEPTED,
    MAV_MISSION_ERROR,
    MISSION_STATE_ACTIVE,
    MISSION_STATE_COMPLETE,
    MISSION_STATE_NO_MISSION,
    MISSION_STATE_NOT_STARTED,
    MissionItem,
    item_from_message,
)
from bridge.mavlink.modes import arducopter_mode_number, mode_name
from bridge.mavlink.params import decode_param_id
from bridge.mavlink.signing import Verifier, install_signing
from bridge.mavlink.statustext import chunks
from bridge.mavlink.targets import arducopter_mask_use
from sim.world.autopilot_auto import AutoMission
from sim.world.autopilot_mission import CMD_TAKEOFF, CMD_WAYPOINT, MissionProtocol, Reply
from sim.world.autopilot_params import FENCE_LAND, FENCE_REPORT, ParamTable
from sim.world.autopilot_protocol import (
    COMMANDS,
    MESSAGES,
    ON_REQUEST,
    STREAM_GROUPS,
    STREAMED,
)
from sim.world.autopilot_rtl import LAND as RTL_LAND
from sim.world.autopilot_rtl import LOITER as RTL_LOITER
from sim.world.autopilot_rtl import Rtl
from sim.world.autopilot_targets import STOP, GuidedTarget, Where, global_position, local_target
from sim.world.flightcontrol import ControlGains, FlightController, FlightTarget
from sim.world.motion import MoveLimits, ShapedMove, YawSlew
from sim.world.quadrotor import AirframeParams, Deck, Home, JSBSimQuad

log = logging.getLogger(__name__)
mav = mavlink2  # constants and MAVError of the MAVLink 2 dialect every vehicle speaks

# the ArduCopter modes this autopilot flies, by their custom_mode numbers
STABILIZE, AUTO, GUIDED, LOITER, RTL, LAND, BRAKE = (arducopter_mode_number(m) for m in (
    "STABILIZE", "AUTO", "GUIDED", "LOITER", "RTL", "LAND", "BRAKE"))
SUPPORTED_MODES = (STABILIZE, AUTO, GUIDED, LOITER, RTL, LAND, BRAKE)
ARMABLE_MODES = (STABILIZE, GUIDED, LOITER, BRAKE)
_NAV_MODES = (AUTO, GUIDED, RTL, LAND)  # ArduCopter's "autopilot" modes: GUIDED_ENABLED set

# SYS_STATUS: what is emulated (no RC receiver, terrain or logging, unlike a SITL)
_SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
            | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_AHRS
            | mav.MAV_SYS_STATUS_SENSOR_BATTERY | mav.MAV_SYS_STATUS_PREARM_CHECK
            | mav.MAV_SYS_STATUS_GEOFENCE)
_POSITION_CONTROL = (mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                     | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL)
_CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                 | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
                 | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                 | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                 | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                 | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                 | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
_EKF_FLAGS = (mav.EKF_ATTITUDE | mav.EKF_VELOCITY_HORIZ | mav.EKF_VELOCITY_VERT
              | mav.EKF_POS_HORIZ_REL | mav.EKF_POS_HORIZ_ABS | mav.EKF_POS_VERT_ABS
              | mav.EKF_PRED_POS_HORIZ_REL | mav.EKF_PRED_POS_HORIZ_ABS)
# the ArduCopter release whose answers it gives (tools branch on it): "4.5.6 official"
_FW_VERSION = (4 << 24) | (5 << 16) | (6 << 8) | 255

_STREAM_BY_ID = {v: k for k, v in STREAMED.items()}
STREAMS = STREAMED  # the streamed messages by name (SET_MESSAGE_INTERVAL changes each one)
_FTP_NOT_FOUND = (OP_OPEN_FILE_RO, OP_LIST_DIRECTORY)


@dataclass
class Counters:
    """What the vehicle accepted and refused (for tests and run logs)."""

    setpoints_accepted: int = 0
    setpoints_ignored_mode: int = 0  # valid, but not in GUIDED (dropped, as ArduCopter)
    setpoints_refused: int = 0  # a frame or type_mask ArduCopter does not follow (it stops)
    setpoints_invalid: int = 0  # non-finite or out of range
    unsigned_rejected: int = 0  # unsigned, or signed but refused (bad signature or timestamp)
    signing_old_rejected: int = 0  # valid signature, timestamp refused as old (replay, skew)
    bad_packets: int = 0
    commands: int = 0
    failsafes: int = 0
    control_faults: int = 0  # non-finite controller output (kept the previous thrusts)
    params_refused: int = 0  # PARAM_SET of an unknown name or a value it cannot honour
    mission_refused: int = 0  # MISSION_ACK other than ACCEPTED sent
    # the GCS's signing clock minus ours (s, positive when the GCS's is ahead), from the
    # first validly signed packet of its latest new stream (None: none yet, or unsigned)
    peer_clock_offset_s: float | None = None


def _finite(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)


def _parse_out(text: str) -> tuple[str, int] | None:
    """``host:port`` -> an address to send to (the config has checked it)."""
    if not text:
        return None
    host, port = text.rsplit(":", 1)
    return host, int(port)


class _AutoNav:
    """The vehicle as AUTO's navigator (sim/world/autopilot_auto.Navigator)."""

    def __init__(self, ap: EmulatedAutopilot) -> None:
        self.ap = ap

    def position(self) -> np.ndarray:
        return self.ap.quad.state_enu()[QPOS].copy()

    def locate(self, item: MissionItem) -> np.ndarray:
        return self.ap._locate(item)

    def go_to(self, pos_enu: np.ndarray) -> None:
        self.ap._auto_land_xy = None
        self.ap._shape_to(pos_enu)

    def hold(self) -> None:
        self.ap._auto_land_xy = None
        self.ap._shape_stop()

    def arrived(self) -> bool:
        return self.ap._arrived()

    def start_land(self) -> None:
        x = self.ap.quad.state_enu()
        self.ap._auto_land_xy = x[:2].copy()
        self.ap._land_z = None

    def start_rtl(self) -> None:
        self.ap._start_rtl()

    def set_speed(self, speed_mps: float) -> None:
        self.ap._speed_xy = min(speed_mps, self.ap.gains.max_vel_xy)

    def armed(self) -> bool:
        return self.ap.armed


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
        self.gains = gains or ControlGains()
        self.ctrl = FlightController(self.quad.params, self.gains, gravity=self.quad.gravity)
        self.params = ParamTable(s, self.sysid, self.gains)
        self.counters = Counters()
        self._open_link(host, port, signing_key)
        self._t = 0.0
        self._step = 0
        self._accum = 0.0
        self.armed = False
        self.mode = STABILIZE
        self.home_enu = x0[QPOS].copy()
        self._init_flight(x0)
        self.mission = MissionProtocol(self._home_item, self._mission_changed)
        self._peer = (255, 190)  # the ground station of the last mission message
        self._mission_seq = 0  # MISSION_CURRENT.seq
        self._mission_done = False
        self._init_streams()
        self._refusal = ("", -math.inf)
        self._text_id = 0
        self._closed = False
        self.last_target_ms: int | None = None  # time_boot_ms of the last accepted target
        self._sp_due: float | None = None  # timed_targets: when the target is due (s)
        self.mode_log: list[tuple[float, str]] = [(0.0, self.mode_name)]
        if airborne and not self.quad.landed:
            self._start_airborne()

    def _open_link(self, host: str, port: int, signing_key: bytes | None) -> None:
        """The vehicle's MAVLink socket; a listening ground station (`gcs_out`) among its
        clients from the start; signing when keyed."""
        self.conn = open_mavlink2(f"udpin:{host}:{port}", self.sysid, 1)
        self._out = _parse_out(self.settings.gcs_out)
        if self._out is not None:  # heard by a listening ground station from the start
            self.conn.clients.add(self._out)
            self.conn.clients_last_alive[self._out] = math.inf
        self._verifier = Verifier(f"vehicle {self.sysid}")
        if signing_key is not None:
            install_signing(self.conn, signing_key, self._verifier.clock,
                            self._check_signature, self._allow_unsigned)

    def _init_flight(self, x0: np.ndarray) -> None:
        """The modes' and failsafes' state of a vehicle standing at ``x0`` (ENU state)."""
        self._armed_yaw = float(x0[Q_PSI])
        # GUIDED: a target flown as given (`_sp`, the MPC's), or the shaped reference
        self._sp: FlightTarget | None = None
        self._sp_t: float | None = None  # last GUIDED target (None: none since GUIDED began)
        self._stream = False  # two targets within setpoint_timeout_s: a stream has started
        self._vel_t: float | None = None  # last velocity/acceleration target (GUID_TIMEOUT)
        self._shaped = False
        self._shaper = ShapedMove()
        self._yaw = YawSlew(float(x0[Q_PSI]))
        self._yaw_cmd: float | None = None  # a target's yaw for shaped flight (None: auto)
        self._yaw_rate_cmd = 0.0
        self._speed_xy: float | None = None  # DO_CHANGE_SPEED in this mode
        self._hold = x0[QPOS].copy()
        self._hold_yaw = float(x0[Q_PSI])
        self._takeoff_alt: float | None = None
        self._land_z: float | None = None
        self._rtl: Rtl | None = None
        self._auto: AutoMission | None = None
        self._auto_land_xy: np.ndarray | None = None
        self._brake_fs_t: float | None = None
        self._gcs_t: float | None = None
        self._armed_t = 0.0
        self._landed_t: float | None = 0.0  # since when on a surface (None: airborne)
        self._fence_breached = False
        self._gcs_lost = False
        self._fs_active = False

    def _init_streams(self) -> None:
        """Each streamed message's interval (s; inf: off until asked) and next due time."""
        s = self.settings
        self._intervals = {mid: 1.0 / s.telemetry_hz for mid in STREAMED.values()}
        self._intervals[mav.MAVLINK_MSG_ID_GPS_RAW_INT] = 0.2
        self._intervals[mav.MAVLINK_MSG_ID_HOME_POSITION] = 1.0
        self._intervals[mav.MAVLINK_MSG_ID_MISSION_CURRENT] = 1.0
        for mid in ON_REQUEST:
            self._intervals[mid] = math.inf
        self._next = {mid: 0.0 for mid in self._intervals}
        self._next_hb = 0.0
        self._due_t = 0.0  # earliest of _next_hb and the finite streams' _next: before it,
        # _emit_due has nothing to do (it runs at the control rate, the streams at <= 50 Hz)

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
        for reply in self.mission.poll(self._t):
            self._send_reply(reply, *self._peer)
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
            if self._vel_t is not None and self._t - self._vel_t > self.params.guid_timeout_s:
                self._guid_timeout()
            if self._shaped:
                return self._shaped_setpoint(dt)
            if self._sp is not None and self._sp_due is not None:
                return self._timed(self._sp, self._t - self._sp_due)
            if self._sp is not None:
                return self._sp
            return FlightTarget(pos_enu=self._hold.copy(), yaw_rad=self._hold_yaw)
        if m == LAND:
            return self._land_setpoint(x, dt, self._hold[:2])
        if m == RTL:
            return self._rtl_setpoint(x, dt)
        if m == AUTO:
            return self._auto_setpoint(x, dt)
        return FlightTarget(pos_enu=self._hold.copy(), yaw_rad=self._hold_yaw)

    def _land_setpoint(self, x: np.ndarray, dt: float, xy: np.ndarray) -> FlightTarget:
        """Descend at LAND_SPEED (WPNAV_SPEED_DN above LAND_ALT_LOW) holding ``xy``."""
        p = self.params
        surface = self.quad.surface_height(x[0], x[1])[0]
        if self._land_z is None:
            self._land_z = float(x[Q_Z])
        speed = p.wp_speed_down_mps if x[Q_Z] - surface > p.land_alt_low_m \
            else p.land_speed_mps
        self._land_z = max(self._land_z - speed * dt, surface - 1.0)
        return FlightTarget(pos_enu=np.array([xy[0], xy[1], self._land_z]),
                        vel_enu=np.array([0.0, 0.0, -speed]), yaw_rad=self._hold_yaw)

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

    # --- the shaped reference (ground-station moves, takeoff, AUTO, RTL)
    def _limits(self) -> MoveLimits:
        p = self.params
        speed = self._speed_xy if self._speed_xy is not None else (
            p.rtl_speed_mps if self._rtl is not None else p.wp_speed_mps)
        return MoveLimits(speed, p.wp_speed_up_mps, p.wp_speed_down_mps, p.wp_accel_mps2,
                      p.wp_accel_z_mps2)

    def _begin_shaped(self) -> None:
        """Start the reference on the vehicle unless it is already flying one."""
        if not self._shaped:
            x = self.quad.state_enu()
            self._shaper.start(x[QPOS], x[QVEL])
            self._yaw.reset(float(x[Q_PSI]))
            self._shaped = True
            self._sp = None

    def _shape_to(self, pos: np.ndarray) -> None:
        self._begin_shaped()
        self._shaper.go_to(pos, self._limits())

    def _shape_stop(self) -> None:
        self._begin_shaped()
        self._shaper.stop(self._limits())

    def _arrived(self) -> bool:
        """The reference is at its goal and the vehicle within WPNAV_RADIUS of it."""
        if self._shaper.goal is None or self._shaper.remaining_m() > 0.01:
            return False
        return math.dist(self.quad.state_enu()[QPOS], self._shaper.goal) \
            <= self.params.wp_radius_m

    def _shaped_setpoint(self, dt: float, face: bool = True) -> FlightTarget:
        p, v, a = self._shaper.step(dt)
        if self._yaw_cmd is not None:
            self._yaw.target = self._yaw_cmd
        elif self._yaw_rate_cmd:
            self._yaw.target = self._yaw.yaw + self._yaw_rate_cmd * dt
        elif face and self.params.wp_yaw_behavior != 0:
            course = self._shaper.course()
            if course is not None:
                self._yaw.target = course
        return FlightTarget(pos_enu=np.array(p), vel_enu=np.array(v), acc_enu=np.array(a),
                        yaw_rad=self._yaw.step(dt))

    def _guid_timeout(self) -> None:
        """GUID_TIMEOUT: a velocity or acceleration target went stale: stop (position kept)."""
        self._vel_t = None
        if self._sp is not None and self._sp.pos_enu is not None:
            self._sp = FlightTarget(pos_enu=self._sp.pos_enu, yaw_rad=self._sp.yaw_rad)
        else:
            self._shape_stop()
        self._yaw_rate_cmd = 0.0

    # --- RTL and AUTO
    def _start_rtl(self) -> None:
        p = self.params
        x = self.quad.state_enu()
        self._rtl = Rtl(x[QPOS], self.home_enu, p.rtl_alt_m, p.rtl_cone_slope, p.rtl_loiter_s)
        self._land_z = None
        self._shape_to(self._rtl.goal())

    def _rtl_setpoint(self, x: np.ndarray, dt: float) -> FlightTarget:
        r = self._rtl
        if r is None:
            self._start_rtl()
            r = self._rtl
        assert r is not None
        if r.phase == RTL_LAND:
            return self._land_setpoint(x, dt, r.home[:2])
        before = r.phase
        if r.advance(self._arrived(), self._t) != before:
            if r.phase == RTL_LAND:
                return self._land_setpoint(x, dt, r.home[:2])
            self._shape_to(r.goal())
            if r.phase == RTL_LOITER and self.params.rtl_loiter_s > 0:
                self._yaw_cmd = self._armed_yaw  # ArduCopter turns back to its armed heading
        return self._shaped_setpoint(dt, face=self.params.wp_yaw_behavior in (1, 3))

    def _auto_setpoint(self, x: np.ndarray, dt: float) -> FlightTarget:
        a = self._auto
        if a is not None and self.armed:
            a.update(self._t)
            self._mission_seq = a.seq
            if a.complete and not self._mission_done:
                self._mission_done = True
                self._send_mission_current()
        if self._rtl is not None:
            return self._rtl_setpoint(x, dt)
        if self._auto_land_xy is not None:
            return self._land_setpoint(x, dt, self._auto_land_xy)
        if not self._shaped:
            self._shape_stop()
        return self._shaped_setpoint(dt)

    def _locate(self, item: MissionItem) -> np.ndarray:
        """A mission item's point, ENU: latitude and longitude 0 mean here, altitude 0 this
        height (as ArduCopter's loc_from_cmd); MAV_FRAME_MISSION counts as above home."""
        x = self.quad.state_enu()
        frame = 3 if item.frame == 2 else item.frame
        if item.x == 0 and item.y == 0:
            lat, lon, _ = self.origin.to_geodetic(x[QPOS])
            lat_e7, lon_e7 = round(lat * 1e7), round(lon * 1e7)
        else:
            lat_e7, lon_e7 = item.x, item.y
        p = global_position(frame, lat_e7, lon_e7, item.z, self._where())
        if p is None:  # refused at upload; never flown
            return x[QPOS].copy()
        if item.z == 0 and item.command != CMD_TAKEOFF:
            p[2] = x[Q_Z]
        return p

    def _where(self) -> Where:
        x = self.quad.state_enu()
        return Where(x[QPOS].copy(), float(x[Q_PSI]), self.home_enu.copy(), self.origin)

    def _set_mode(self, mode: int, reason: str = "") -> None:
        x = self.quad.state_enu()
        self._hold = x[QPOS].copy()
        self._hold_yaw = float(x[Q_PSI])
        self._land_z = None
        self._rtl = None
        self._auto_land_xy = None
        self._shaped = False
        self._yaw_cmd = None
        self._yaw_rate_cmd = 0.0
        self._vel_t = None
        if mode != self.mode:
            self._speed_xy = None
        if mode != BRAKE:
            self._brake_fs_t = None
        if mode == GUIDED and self.mode != GUIDED:
            self._sp = None
            self._sp_t = None
            self._stream = False
        changed = mode != self.mode
        self.mode = mode
        self._auto = None
        if mode == AUTO:
            self._start_auto()
        if changed:
            self.mode_log.append((self._t, self.mode_name))
            self._send_heartbeat()  # tell the GCS now rather than at the next 1 Hz beat
            self._send_mission_current()
        if reason:
            self.statustext(reason)

    def _start_auto(self) -> None:
        if self.mission.count <= 1:  # nothing to fly (AUTO disarmed, unchecked): complete
            self._mission_done, self._mission_seq = True, 0
            return
        if self._mission_done or not 1 <= self._mission_seq < self.mission.count:
            self._mission_seq = 1
        self._mission_done = False
        self._auto = AutoMission(list(self.mission.items), self._mission_seq, _AutoNav(self),
                                 self.statustext, self._item_reached)
        self._auto.start(self._t)
        self._mission_seq = self._auto.seq

    def _item_reached(self, seq: int) -> None:
        self._send(self.conn.mav.mission_item_reached_send, seq)

    # ------------------------------------------------------------------ failsafes
    def _failsafe(self, mode: int, text: str) -> None:
        self.counters.failsafes += 1
        self._fs_active = True
        self.statustext(text, mav.MAV_SEVERITY_CRITICAL)  # the reason first, then the mode
        self._set_mode(mode)
        log.warning("vehicle %d: %s", self.sysid, text)

    def _supervise(self) -> None:
        s = self.settings
        p = self.params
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
            landing = self.mode in (LAND, RTL) or (
                self.mode == AUTO and (self._rtl is not None or self._auto_land_xy is not None))
            if landing and t - self._landed_t > 0.5:
                self._disarm("Land complete, disarmed")
            elif (p.auto_disarm_s > 0 and t - max(self._armed_t, self._landed_t) > p.auto_disarm_s
                  and self._takeoff_alt is None and self._sp is None and not self._shaped
                  and self.mode != AUTO):
                self._disarm("Auto disarm: no takeoff")
            return
        x = q.state_enu()
        if (self.mode == GUIDED and s.setpoint_timeout_s > 0 and self._stream
                and self._sp_t is not None and t - self._sp_t > s.setpoint_timeout_s):
            self._failsafe(BRAKE, f"Failsafe: setpoint lost {s.setpoint_timeout_s:.1f}s, BRAKE")
            self._brake_fs_t = t
        if (self.mode == BRAKE and self._brake_fs_t is not None
                and t - self._brake_fs_t > s.brake_hold_s):
            self._failsafe(LAND, "Failsafe: no setpoints after BRAKE, LAND")
        timeout = p.gcs_timeout_s
        if (timeout > 0 and self._gcs_t is not None and not self._gcs_lost
                and t - self._gcs_t > timeout):
            self._gcs_lost = True
            if p.gcs_action_rtl and self.mode not in (RTL, LAND):
                self._failsafe(RTL, "Failsafe: GCS heartbeat lost, RTL")
            elif not p.gcs_action_rtl and self.mode != LAND:
                self._failsafe(LAND, "Failsafe: GCS heartbeat lost, LAND")
        breach = self._fence_breach(x)
        if breach and not self._fence_breached:
            self._fence_breached = True
            action = p.fence_action
            if action == FENCE_REPORT:
                self.statustext("Geofence breach (report only)", mav.MAV_SEVERITY_CRITICAL)
            elif action == FENCE_LAND and self.mode != LAND:
                self._failsafe(LAND, "Failsafe: geofence breach, LAND")
            elif action != FENCE_LAND and self.mode not in (RTL, LAND):
                self._failsafe(RTL, "Failsafe: geofence breach, RTL")
        elif not breach:
            self._fence_breached = False

    def _fence_breach(self, x: np.ndarray) -> bool:
        p = self.params
        d = math.hypot(x[0] - self.home_enu[0], x[1] - self.home_enu[1])
        return ((p.fence_radius_m > 0 and d > p.fence_radius_m)
                or (p.fence_alt_max_m > 0 and x[Q_Z] - self.home_enu[2] > p.fence_alt_max_m))

    def _arm(self) -> None:
        self.armed = True
        self._armed_t = self._t
        self._takeoff_alt = None
        self._fs_active = False
        self._gcs_lost = False
        x = self.quad.state_enu()
        self.home_enu = x[QPOS].copy()
        self._armed_yaw = float(x[Q_PSI])
        self._set_mode(self.mode)
        self.statustext("Arming motors")
        self._send_heartbeat()
        self._send_home()

    def _disarm(self, text: str = "Disarming motors") -> None:
        self.armed = False
        self._takeoff_alt = None
        self._sp = None
        self._sp_t = None
        self._shaped = False
        self.statustext(text)
        self._send_heartbeat()
        if self.mode == AUTO and self._auto is not None:
            self._auto.update(self._t)  # a landing or RTL item ends with the disarm
            self._mission_seq = self._auto.seq
            self._mission_done = self._mission_done or self._auto.complete
            self._send_mission_current()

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
        """pymavlink's UDP server answers every client it has seen; keep only the latest (and
        the configured ground station, `gcs_out`)."""
        clients = getattr(self.conn, "clients", None)
        alive = getattr(self.conn, "clients_last_alive", None)
        keep = 2 if self._out is not None else 1
        if clients and alive and len(clients) > keep:
            last = max((a for a in clients if a != self._out),
                       key=lambda a: alive.get(a, 0.0))
            self.conn.clients = {last} | ({self._out} if self._out else set())
            self.conn.clients_last_alive = {a: alive.get(a, 0.0) for a in self.conn.clients}

    def _for_me(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        return ts in (0, self.sysid)

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        if kind in MESSAGES and self._for_me(msg):
            getattr(self, f"_on_{kind.lower()}")(msg)

    def _on_heartbeat(self, msg: Any) -> None:
        if msg.type == mav.MAV_TYPE_GCS:
            self._gcs_t = self._t
            self._gcs_lost = False

    def _on_set_mode(self, msg: Any) -> None:
        result = mav.MAV_RESULT_UNSUPPORTED
        if msg.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = self._request_mode(int(msg.custom_mode))
        # ArduPilot answers SET_MODE with a COMMAND_ACK whose command is the message's id
        self._send(self.conn.mav.command_ack_send, mav.MAVLINK_MSG_ID_SET_MODE, result, 0, 0,
                   msg.get_srcSystem(), msg.get_srcComponent())

    def _request_mode(self, mode: int) -> int:
        if mode not in SUPPORTED_MODES:
            self.statustext(f"Mode {mode} not supported", mav.MAV_SEVERITY_WARNING)
            return mav.MAV_RESULT_FAILED
        if mode == AUTO and self.mode != AUTO and self.armed:  # disarmed: no checks (as
            why = self._auto_refusal()                         # ArduCopter)
            if why:
                self.statustext(f"Mode change to AUTO failed: {why}", mav.MAV_SEVERITY_WARNING)
                return mav.MAV_RESULT_FAILED
        if mode != self.mode:
            self._fs_active = False
            self._set_mode(mode)
        return mav.MAV_RESULT_ACCEPTED

    def _auto_refusal(self) -> str:
        """Why AUTO cannot start now ("" if it can), as ArduCopter words it."""
        if self.mission.count <= 1:
            return "init failed"
        seq = self._mission_seq if 1 <= self._mission_seq < self.mission.count else 1
        if self.armed and self.quad.landed and \
                self.mission.items[seq].command != CMD_TAKEOFF:
            return "Missing Takeoff Cmd"
        return ""

    # --- commands
    def _on_command_long(self, msg: Any) -> None:
        self._command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                    msg.param5, msg.param6, msg.param7],
                      msg.get_srcSystem(), msg.get_srcComponent(), None)

    def _on_command_int(self, msg: Any) -> None:
        self._command(msg.command, [msg.param1, msg.param2, msg.param3, msg.param4,
                                    float(msg.x), float(msg.y), msg.z],
                      msg.get_srcSystem(), msg.get_srcComponent(), int(msg.frame))

    def _command(self, cmd: int, p: list[float], src_sys: int, src_comp: int,
                 frame: int | None) -> None:
        """Every command addressed to it gets a COMMAND_ACK (UNSUPPORTED for one it does not
        implement); ``frame`` is COMMAND_INT's (None for COMMAND_LONG)."""
        self.counters.commands += 1
        entry = COMMANDS.get(int(cmd))
        try:
            if entry is None:
                result = mav.MAV_RESULT_UNSUPPORTED
            else:
                result = getattr(self, f"_cmd_{entry[0].lower()}")(p, frame)
        except (ValueError, OverflowError):
            result = mav.MAV_RESULT_DENIED
        self._send(self.conn.mav.command_ack_send, cmd, result, 0, 0, src_sys, src_comp)

    def _cmd_component_arm_disarm(self, p: list[float], _frame: int | None) -> int:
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

    def _cmd_do_set_mode(self, p: list[float], _frame: int | None) -> int:
        if int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return self._request_mode(int(p[1]))
        return mav.MAV_RESULT_UNSUPPORTED

    def _cmd_nav_takeoff(self, p: list[float], _frame: int | None) -> int:
        c = mav
        q = self.quad
        alt = float(p[6])
        if self.mode != GUIDED or not self.armed or not q.landed:
            self.statustext("Takeoff refused: need GUIDED, armed, landed",
                            c.MAV_SEVERITY_WARNING)
            return c.MAV_RESULT_FAILED
        alt_max = self.params.fence_alt_max_m or 1000.0
        if not (math.isfinite(alt) and 0.5 <= alt <= alt_max):
            self.statustext("Takeoff refused: altitude out of range", c.MAV_SEVERITY_WARNING)
            return c.MAV_RESULT_DENIED
        x = q.state_enu()
        self._takeoff_alt = alt
        self._sp = None
        self._sp_t = None
        self._stream = False
        self._hold = np.array([x[0], x[1], q.surface_height(x[0], x[1])[0] + alt])
        self._hold_yaw = float(x[Q_PSI])
        self._shaped = False
        self._shape_to(self._hold)
        self._yaw_cmd = self._hold_yaw
        self.statustext(f"Takeoff to {alt:.1f} m")
        return c.MAV_RESULT_ACCEPTED

    def _cmd_nav_land(self, p: list[float], _frame: int | None) -> int:
        return self._request_mode(LAND)

    def _cmd_nav_return_to_launch(self, p: list[float], _frame: int | None) -> int:
        return self._request_mode(RTL)

    def _cmd_mission_start(self, p: list[float], _frame: int | None) -> int:
        if self.mode == AUTO:
            return mav.MAV_RESULT_ACCEPTED
        return self._request_mode(AUTO)

    def _cmd_do_set_mission_current(self, p: list[float], _frame: int | None) -> int:
        seq = int(p[0])
        if not 0 <= seq < self.mission.count:
            return mav.MAV_RESULT_DENIED
        self._set_mission_seq(seq)
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_do_change_speed(self, p: list[float], _frame: int | None) -> int:
        speed = float(p[1])
        if self.mode not in (GUIDED, AUTO, RTL) or not (math.isfinite(speed) and speed > 0):
            return mav.MAV_RESULT_FAILED
        if int(p[0]) in (2, 3):  # climb / descent speed: not changed here
            return mav.MAV_RESULT_FAILED
        self._speed_xy = min(speed, self.gains.max_vel_xy)
        if self._shaped:
            self._shaper.limits = self._limits()
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_do_reposition(self, p: list[float], frame: int | None) -> int:
        c = mav
        if frame is None:  # ArduCopter takes it as COMMAND_INT only
            return c.MAV_RESULT_UNSUPPORTED
        change = int(p[1]) & c.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        if self.mode != GUIDED and not change:
            return c.MAV_RESULT_DENIED
        lat_e7, lon_e7, alt = int(p[4]), int(p[5]), float(p[6])
        if not (abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000) \
                or not math.isfinite(alt):
            return c.MAV_RESULT_DENIED
        pos = global_position(frame, lat_e7, lon_e7, alt, self._where())
        if pos is None:
            self.statustext(f"Unknown mavlink coordinate frame {frame}")
            return c.MAV_RESULT_DENIED
        if (lat_e7 == 0 and lon_e7 == 0) or (alt == 0 and frame in (3, 6)):
            return c.MAV_RESULT_DENIED  # ArduCopter's sanitize() changed it: refused
        if not self._within_reach(pos):
            return c.MAV_RESULT_DENIED
        if self.mode != GUIDED and self._request_mode(GUIDED) != c.MAV_RESULT_ACCEPTED:
            return c.MAV_RESULT_FAILED
        self._accept_guided(GuidedTarget(pos=pos), timestamp_ms=None)
        return c.MAV_RESULT_ACCEPTED

    def _cmd_condition_yaw(self, p: list[float], _frame: int | None) -> int:
        angle, direction, relative = float(p[0]), float(p[2]), float(p[3])
        if not (0.0 <= angle <= 360.0 and relative in (0.0, 1.0)):
            return mav.MAV_RESULT_FAILED
        here = float(self.quad.state_enu()[Q_PSI])
        if relative:
            sign = -1.0 if direction < 0 else 1.0  # NED: positive is clockwise
            yaw = here - sign * math.radians(angle)
        else:
            yaw = math.pi / 2.0 - math.radians(angle)
        yaw = math.remainder(yaw, 2.0 * math.pi)
        if self.mode in (GUIDED, AUTO):
            if self.mode == GUIDED and not self._shaped:
                if self._sp is not None:
                    self._sp = FlightTarget(self._sp.pos_enu, self._sp.vel_enu, self._sp.acc_enu,
                                        yaw)
                else:
                    self._hold_yaw = yaw
            else:
                self._yaw_cmd = yaw
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_do_set_home(self, p: list[float], frame: int | None) -> int:
        x = self.quad.state_enu()
        if p[0] >= 0.5:
            self.home_enu = x[QPOS].copy()
        else:
            pos = global_position(0 if frame is None else frame,
                                  round(p[4] * 1e7) if frame is None else int(p[4]),
                                  round(p[5] * 1e7) if frame is None else int(p[5]),
                                  float(p[6]), self._where())
            if pos is None or not _finite(*pos) or not self._within_reach(pos):
                return mav.MAV_RESULT_DENIED
            self.home_enu = pos
        self._send_home()
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_do_fence_enable(self, p: list[float], _frame: int | None) -> int:
        value = int(p[0])
        if value not in (0, 1):
            return mav.MAV_RESULT_FAILED
        self.params.set("FENCE_ENABLE", value)
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, p: list[float], _frame: int | None) -> int:
        mid = int(p[0])
        if mid == mav.MAVLINK_MSG_ID_PARAM_VALUE:  # param2: the index
            return mav.MAV_RESULT_FAILED
        return mav.MAV_RESULT_ACCEPTED if self._send_by_id(mid) else mav.MAV_RESULT_FAILED

    def _cmd_request_autopilot_capabilities(self, p: list[float], _frame: int | None) -> int:
        self._send_by_id(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_get_home_position(self, p: list[float], _frame: int | None) -> int:
        self._send_home()
        return mav.MAV_RESULT_ACCEPTED

    def _cmd_set_message_interval(self, p: list[float], _frame: int | None) -> int:
        mid, us = int(p[0]), float(p[1])
        if not math.isfinite(us):
            return mav.MAV_RESULT_DENIED
        if mid not in self._intervals:
            return mav.MAV_RESULT_DENIED
        self._set_interval(mid, us)
        return mav.MAV_RESULT_ACCEPTED

    def _set_interval(self, mid: int, us: float) -> None:
        if us < 0:
            self._intervals[mid] = math.inf
        elif us == 0:
            self._intervals[mid] = 1.0 / self.settings.telemetry_hz
        else:
            self._intervals[mid] = max(us * 1e-6, 0.02)
        self._next[mid] = self._t
        self._due_t = -math.inf  # re-plan at the next control step

    def _cmd_get_message_interval(self, p: list[float], _frame: int | None) -> int:
        mid = int(p[0])
        iv = self._intervals.get(mid)
        us = 0 if iv is None else (-1 if math.isinf(iv) else int(iv * 1e6))
        self._send(self.conn.mav.message_interval_send, mid, us)
        return mav.MAV_RESULT_ACCEPTED

    def _on_request_data_stream(self, msg: Any) -> None:
        """The old stream request (MAVProxy sends it): a group's rate for its messages here."""
        ids = STREAM_GROUPS.get(int(msg.req_stream_id))
        if ids is None:
            return
        rate = float(msg.req_message_rate)
        for mid in ids:
            if not msg.start_stop or rate <= 0:
                self._set_interval(mid, -1.0)
            else:
                self._set_interval(mid, 1e6 / min(rate, 50.0))

    # --- GUIDED targets
    def _within_reach(self, pos: np.ndarray) -> bool:
        return bool(np.all(np.isfinite(pos))) and \
            float(np.max(np.abs(pos))) <= self.settings.max_target_distance_m

    def _on_set_position_target_local_ned(self, msg: Any) -> None:
        self._position_target(msg, local=True)

    def _on_set_position_target_global_int(self, msg: Any) -> None:
        self._position_target(msg, local=False)

    def _position_target(self, msg: Any, local: bool) -> None:
        s = self.settings
        mask, frame = int(msg.type_mask), int(msg.coordinate_frame)
        use = arducopter_mask_use(mask)
        pos = (msg.x, msg.y, msg.z) if local else (float(msg.lat_int), float(msg.lon_int),
                                                    msg.alt)
        vel = (msg.vx, msg.vy, msg.vz)
        acc = (msg.afx, msg.afy, msg.afz)
        if use is not None:
            ok = ((not use.pos or _finite(*pos))
                  and (not use.vel or (_finite(*vel)
                                       and math.hypot(*vel) <= s.max_target_speed_mps))
                  and (not use.acc or (_finite(*acc)
                                       and math.hypot(*acc) <= s.max_target_accel_mps2))
                  and (not use.yaw or (_finite(msg.yaw) and abs(msg.yaw) <= 4 * math.pi))
                  and (not use.yaw_rate or (_finite(msg.yaw_rate) and abs(msg.yaw_rate) <= 10)))
            if not ok:
                self.counters.setpoints_invalid += 1
                return
        if self.mode != GUIDED:
            self.counters.setpoints_ignored_mode += 1
            return
        if use is None:
            self._refuse(f"Target type_mask 0x{mask:04X} not followed: stopping")
            self._accept_guided(STOP, None)
            return
        where = self._where()
        if local:
            target = local_target(frame, use, pos, vel, acc, msg.yaw, msg.yaw_rate, where)
        else:
            p = global_position(frame, int(msg.lat_int), int(msg.lon_int), float(msg.alt),
                                where) if use.pos else np.zeros(3)
            if p is None:
                target = STOP
            else:
                t = local_target(1, use, (0.0, 0.0, 0.0), vel, acc, msg.yaw, msg.yaw_rate,
                                 where)
                target = GuidedTarget(p if use.pos else None, t.vel, t.acc, t.yaw, t.yaw_rate)
        if target is STOP:
            self._refuse(f"Target frame {frame} not followed: stopping")
            self._accept_guided(STOP, None)
            return
        if target.pos is not None and not self._within_reach(target.pos):
            self.counters.setpoints_invalid += 1
            return
        self._accept_guided(target, int(msg.time_boot_ms))

    def _accept_guided(self, target: GuidedTarget, timestamp_ms: int | None) -> None:
        """Fly ``target`` in GUIDED: shaped if it is a ground station's position-only or
        velocity-only target, as given otherwise; :data:`STOP` stops and holds."""
        t = self._t
        self._takeoff_alt = None
        if target is STOP:
            self._shape_stop()
            self._vel_t = None
            return
        if self._sp_t is not None and t - self._sp_t <= self.settings.setpoint_timeout_s:
            self._stream = True
        self._sp_t = t
        self._vel_t = t if target.times_out else None
        self._yaw_rate_cmd = target.yaw_rate or 0.0
        if target.shaped:
            self._yaw_cmd = target.yaw
            if target.pos is not None:
                self._shape_to(target.pos)
            else:
                self._begin_shaped()
                self._shaper.fly(target.vel, self._limits())
        else:
            self._shaped = False
            sp = FlightTarget(target.pos, target.vel, target.acc)
            if target.yaw is not None:
                sp.yaw_rad = target.yaw
            elif target.yaw_rate is None:
                sp.yaw_rad = self._sp.yaw_rad if self._sp is not None else self._hold_yaw
            if target.yaw_rate is not None:
                sp.yaw_rate_rad_s = target.yaw_rate
            self._sp = sp
        if timestamp_ms is not None:
            self.last_target_ms = timestamp_ms
            self._sp_due = timestamp_ms / 1000.0 if self.timed_targets else None
        else:
            self._sp_due = None
        self.counters.setpoints_accepted += 1

    def _refuse(self, text: str) -> None:
        """Count a refused target; say why at most once a second (streams repeat at 10+ Hz)."""
        self.counters.setpoints_refused += 1
        if text != self._refusal[0] or self._t - self._refusal[1] >= 1.0:
            self._refusal = (text, self._t)
            self.statustext(text, mav.MAV_SEVERITY_WARNING)

    def _on_set_attitude_target(self, msg: Any) -> None:
        self._refuse("SET_ATTITUDE_TARGET not supported by this emulator")

    # --- parameters
    def _on_param_request_list(self, msg: Any) -> None:
        for name in self.params.names:
            self._send_param(name)

    def _on_param_request_read(self, msg: Any) -> None:
        pid = decode_param_id(msg.param_id)
        names = self.params.names
        if pid in self.params:
            self._send_param(pid)
        elif not pid and 0 <= msg.param_index < len(names):
            self._send_param(names[msg.param_index])
        else:
            self._send(self.conn.mav.param_error_send, msg.get_srcSystem(),
                       msg.get_srcComponent(), pid.encode(), int(msg.param_index),
                       mav.MAV_PARAM_ERROR_DOES_NOT_EXIST)

    def _on_param_set(self, msg: Any) -> None:
        pid = decode_param_id(msg.param_id)
        res = self.params.set(pid, float(msg.param_value))
        if not res.ok:
            self.counters.params_refused += 1
            index = self.params.index(pid) if pid in self.params else -1
            self._send(self.conn.mav.param_error_send, msg.get_srcSystem(),
                       msg.get_srcComponent(), pid.encode(), index, res.error)
            self.statustext(res.text, mav.MAV_SEVERITY_WARNING)
        if pid in self.params:  # the value it has now, refused or not
            self._send_param(pid)

    def _send_param(self, name: str) -> None:
        t = self.params
        self._send(self.conn.mav.param_value_send, name.encode(), t.value(name),
                   t.ptype(name), t.count, t.index(name))

    # --- missions
    def _home_item(self) -> MissionItem:
        lat, lon, alt = self.origin.to_geodetic(self.home_enu)
        return MissionItem(0, 0, CMD_WAYPOINT, x=round(lat * 1e7), y=round(lon * 1e7),
                           z=float(alt))

    def _mission_changed(self, items: list[MissionItem]) -> None:
        """A new mission: not started (seq 0) until AUTO runs it; a completed one stays
        reported complete, as ArduCopter does."""
        self._mission_seq = 0
        self._send_mission_current()

    def _set_mission_seq(self, seq: int) -> None:
        self._mission_seq = seq
        self._mission_done = False
        if self.mode == AUTO and seq >= 1:
            self._set_mode(AUTO)  # restart from there
        self._send_mission_current()

    def _mission_replies(self, msg: Any, replies: list[Reply]) -> None:
        self._peer = (msg.get_srcSystem(), msg.get_srcComponent())
        for r in replies:
            self._send_reply(r, *self._peer)

    def _send_reply(self, r: Reply, sysid: int, compid: int) -> None:
        m, f = self.conn.mav, r.fields
        if r.msg == "MISSION_ACK":
            if f["type"] != MAV_MISSION_ACCEPTED:
                self.counters.mission_refused += 1
            self._send(m.mission_ack_send, sysid, compid, f["type"], f["mission_type"])
        elif r.msg == "MISSION_REQUEST":
            self._send(m.mission_request_send, sysid, compid, f["seq"], f["mission_type"])
        elif r.msg == "MISSION_COUNT":
            self._send(m.mission_count_send, sysid, compid, f["count"], f["mission_type"])
        elif r.msg == "MISSION_ITEM_INT":
            self._send(m.mission_item_int_send, *f["item"].int_args(sysid, compid))
        elif r.msg == "MISSION_ITEM":
            self._send(m.mission_item_send, *f["item"].float_args(sysid, compid))
        elif r.msg == "STATUSTEXT":
            self.statustext(f["text"])

    def _on_mission_count(self, msg: Any) -> None:
        self._mission_replies(msg, self.mission.on_count(
            int(msg.count), int(getattr(msg, "mission_type", 0)), self._t))

    def _on_mission_item_int(self, msg: Any) -> None:
        item = item_from_message(msg)
        if item.current == 2:
            self._guided_item(msg, item)
        elif item.current == 3:
            self._guided_item(msg, item, alt_only=True)
        else:
            self._mission_replies(msg, self.mission.on_item(item, self._t))

    _on_mission_item = _on_mission_item_int

    def _guided_item(self, msg: Any, item: MissionItem, alt_only: bool = False) -> None:
        """A guided "fly to" (current = 2) or "change altitude" (current = 3) item: MISSION_ACK
        ACCEPTED in GUIDED, ERROR otherwise (as ArduCopter)."""
        result = MAV_MISSION_ERROR
        if self.mode == GUIDED and (alt_only or item.command == CMD_WAYPOINT):
            pos = global_position(item.frame, item.x, item.y, item.z, self._where())
            if pos is not None and _finite(*pos):
                if alt_only:
                    here = self._shaper.goal if self._shaped and self._shaper.goal else \
                        self.quad.state_enu()[QPOS]
                    pos = np.array([here[0], here[1], pos[2]])
                if (item.x != 0 or item.y != 0 or alt_only) and self._within_reach(pos):
                    self._accept_guided(GuidedTarget(pos=pos), None)
                    result = MAV_MISSION_ACCEPTED
        self._mission_replies(msg, [Reply("MISSION_ACK", {"type": result, "mission_type": 0})])

    def _on_mission_request_list(self, msg: Any) -> None:
        self._mission_replies(msg, self.mission.on_request_list(
            int(getattr(msg, "mission_type", 0))))

    def _on_mission_request_int(self, msg: Any) -> None:
        self._mission_replies(msg, self.mission.on_request(
            int(msg.seq), int(getattr(msg, "mission_type", 0)), as_int=True))

    def _on_mission_request(self, msg: Any) -> None:
        self._mission_replies(msg, self.mission.on_request(
            int(msg.seq), int(getattr(msg, "mission_type", 0)), as_int=False))

    def _on_mission_clear_all(self, msg: Any) -> None:
        self._mission_replies(msg, self.mission.on_clear_all(
            int(getattr(msg, "mission_type", 0))))

    def _on_mission_set_current(self, msg: Any) -> None:
        if 0 <= int(msg.seq) < self.mission.count:
            self._set_mission_seq(int(msg.seq))
        else:
            self._send_mission_current()

    def _on_mission_ack(self, msg: Any) -> None:
        """The end of a download: nothing to answer."""

    # --- the rest
    def _on_file_transfer_protocol(self, msg: Any) -> None:
        """No files here: every request gets a NAK at once, so MAVFTP falls back now."""
        head = parse_header(msg.payload)
        error = ERR_FILE_NOT_FOUND if head.opcode in _FTP_NOT_FOUND else ERR_FAIL
        self._send(self.conn.mav.file_transfer_protocol_send, 0, msg.get_srcSystem(),
                   msg.get_srcComponent(), list(nak_payload(head, error)))

    def _on_autopilot_version_request(self, msg: Any) -> None:
        self._send_by_id(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)

    def _on_timesync(self, msg: Any) -> None:
        if msg.tc1 == 0:
            self._send(self.conn.mav.timesync_send, int(self._t * 1e9) + 1, msg.ts1)

    # ------------------------------------------------------------------ sending
    def _send(self, fn: Any, *args: Any) -> None:
        if self._closed:
            return
        try:
            fn(*args)
        except (OSError, mav.MAVError, ValueError, OverflowError, TypeError) as e:
            log.debug("vehicle %d: send failed: %s", self.sysid, e)

    def statustext(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        """Announce an event to the GCS: a text over 50 characters goes in MAVLink 2 chunks
        that share an id, so it arrives whole."""
        if len(text) > 50:
            self._text_id = self._text_id % 0xFFFF + 1
        for chunk, text_id, seq in chunks(text, self._text_id or 1):
            self._send(self.conn.mav.statustext_send, severity, chunk, text_id, seq)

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
        if self.mode in _NAV_MODES:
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
        if self.mode == LAND or self._land_z is not None:
            return mav.MAV_LANDED_STATE_LANDING
        if self._takeoff_alt is not None and self.quad.state_enu()[2] < self._hold[2] - 0.3:
            return mav.MAV_LANDED_STATE_TAKEOFF
        return mav.MAV_LANDED_STATE_IN_AIR

    def _sensors(self) -> tuple[int, int, int]:
        """SYS_STATUS present, enabled and healthy bits: the geofence is present always (as in
        ArduCopter), enabled while FENCE_ENABLE is set, unhealthy while breached; position
        control is enabled in every mode but STABILIZE."""
        enabled = _SENSORS & ~mav.MAV_SYS_STATUS_GEOFENCE
        if self.params.fence_enabled:
            enabled |= mav.MAV_SYS_STATUS_GEOFENCE
        if self.mode == STABILIZE:
            enabled &= ~_POSITION_CONTROL
        health = _SENSORS & ~(mav.MAV_SYS_STATUS_GEOFENCE if self._fence_breached else 0)
        return _SENSORS, enabled, health

    def _mission_state(self) -> int:
        if self.mission.count <= 1:
            return MISSION_STATE_NO_MISSION
        if self._mission_done:
            return MISSION_STATE_COMPLETE
        if self.mode == AUTO:
            return MISSION_STATE_ACTIVE
        return MISSION_STATE_NOT_STARTED

    def _send_mission_current(self) -> None:
        self._send(self.conn.mav.mission_current_send, self._mission_seq,
                   max(self.mission.count - 1, 0), self._mission_state(),
                   int(self.mode == AUTO))

    def _send_by_id(self, mid: int, exact_ms: bool = False) -> bool:
        """Send one message by id; False if this autopilot does not produce it."""
        m = self.conn.mav
        x = self.quad.state_enu()
        ms = (round(self._t * 1000) if exact_ms else int(self._t * 1000)) & 0xFFFFFFFF
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            self._send_heartbeat()
        elif mid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            self._send(m.sys_status_send, *self._sensors(), 200, 16000, 1000,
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
            self._send(m.extended_sys_state_send, mav.MAV_VTOL_STATE_MC,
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
        elif mid == mav.MAVLINK_MSG_ID_MISSION_CURRENT:
            self._send_mission_current()
        elif mid == mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT:  # a healthy EKF using GPS
            self._send(m.ekf_status_report_send, _EKF_FLAGS, 0.01, 0.01, 0.01, 0.01, 0.0, 0.0)
        elif mid == mav.MAVLINK_MSG_ID_BATTERY_STATUS:  # the constant 16 V of SYS_STATUS
            self._send(m.battery_status_send, 0, mav.MAV_BATTERY_FUNCTION_ALL,
                       mav.MAV_BATTERY_TYPE_LIPO, 32767, [16000] + [65535] * 9, -1, -1, -1,
                       90, 0, mav.MAV_BATTERY_CHARGE_STATE_OK, [0, 0, 0, 0], 0, 0)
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


__all__ = ["AUTO", "BRAKE", "GUIDED", "LAND", "LOITER", "RTL", "STABILIZE", "STREAMS",
           "AutopilotFleet", "Counters", "EmulatedAutopilot"]
