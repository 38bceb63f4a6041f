"""One MAVLink connection per vehicle (pymavlink) from the bridge, its GCS heartbeat and
signing (bridge.mavlink.signing), and what the bridge knows of each vehicle from its messages.

Not thread safe: one thread (the bridge's vehicle worker) owns a :class:`VehicleLink`. MAVLink 2
is used on every link (bridge.mavlink.connection), and every packet in is checked: from our
vehicle only, signed when the link is (counted by reason in ``rejects``).
"""

from __future__ import annotations

import contextlib
import logging
import math
from collections import Counter
from dataclasses import dataclass, field, fields
from typing import Any

from agents.config import MAVLINK_SCHEMES
from bridge.mavlink.connection import mavlink2, open_mavlink2
from bridge.mavlink.frames import NonFiniteError
from bridge.mavlink.modes import mode_name
from bridge.mavlink.signing import Verifier, install_signing
from bridge.mavlink.targets import PositionTargetNED

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_COMPONENT", "GCS_SYSID", "LINK_REJECTS", "REFUSAL_PREFIXES", "URL_SCHEMES",
           "VehicleLink", "VehicleStatus"]

GCS_SYSID = 255
DEFAULT_COMPONENT = mavlink2.MAV_COMP_ID_MISSIONPLANNER  # 190
URL_SCHEMES = tuple(f"{s}:" for s in MAVLINK_SCHEMES)
#: reasons an incoming packet is dropped by the link
LINK_REJECTS: tuple[str, ...] = ("unsigned", "badsig", "old_timestamp", "foreign", "bad_data")


class VehicleLink:
    """A pymavlink connection to one vehicle (sysid ``target_system``) from the GCS sysid 255.

    ``url``: ``udpout:HOST:PORT`` (the autopilot listens, e.g. a SITL's ``udpin``),
    ``udpin:HOST:PORT`` (we listen), ``tcp:HOST:PORT`` (ArduPilot SITL: 5760 + 10 N) or
    ``tcpin:HOST:PORT``. Counters: ``sent`` by message type, ``rejects`` by
    :data:`LINK_REJECTS` reason.
    """

    def __init__(self, url: str, target_system: int, *, component: int = DEFAULT_COMPONENT,
                 signing_key: bytes | None = None, link_id: int = 0, name: str = "") -> None:
        if not isinstance(url, str) or not url.startswith(URL_SCHEMES):
            raise ValueError(f"vehicle url {url!r} must start with one of {URL_SCHEMES}")
        if not 1 <= target_system <= 254:
            raise ValueError(f"target_system {target_system} outside 1..254")
        if not 1 <= component <= 255:
            raise ValueError(f"component {component} outside 1..255")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("signing key must be 32 bytes")
        self.url = url
        self.name = name or url
        self.target_system = target_system
        self.component = component
        self.sent: Counter[str] = Counter()
        self.rejects: Counter[str] = Counter({r: 0 for r in LINK_REJECTS})
        self._closed = False
        self.dead = False  # a TCP peer closed the connection (no silent busy loop on EOF)
        self.reconnects = 0  # times a closed TCP link was connected again
        self.signing = signing_key is not None
        self._key, self._link_id = signing_key, link_id
        self._sig_failed = False
        self.verifier = Verifier(self.name)
        self.conn: Any = self._open(retries=3)

    def _open(self, retries: int) -> Any:
        conn = open_mavlink2(self.url, GCS_SYSID, self.component, robust=True, retries=retries)
        if self.url.startswith("tcp"):
            conn.handle_eof = self._on_eof
            conn.handle_disconnect = self._on_eof
        if self._key is not None:
            install_signing(conn, self._key, self.verifier.clock, self._check_signature,
                            self._allow_unsigned, self._link_id)
        return conn

    @property
    def reconnectable(self) -> bool:
        """A link we connected (``tcp:``) can be connected again when the vehicle closes it
        (a SITL or a companion computer restarted); one we listen on or UDP cannot close."""
        return self.url.startswith("tcp:")

    def reopen(self) -> bool:
        """Connect a closed TCP link again: one attempt, no sleeping (the caller paces the
        attempts). True once it is up; counters, signing and its clock carry over."""
        if not self.dead:
            return True
        if self._closed or not self.reconnectable:
            return False
        try:
            conn = self._open(retries=0)
        except OSError as err:
            log.debug("%s: reconnect failed: %s", self.name, err)
            return False
        with contextlib.suppress(OSError):
            self.conn.close()
        self.conn, self.dead = conn, False
        self.reconnects += 1
        log.warning("%s: connected again (reconnect %d)", self.name, self.reconnects)
        return True

    def _on_eof(self) -> None:
        if not self.dead:
            log.error("%s: connection closed by the vehicle", self.name)
        self.dead = True

    @property
    def peer_clock_offset_s(self) -> float | None:
        """The vehicle's signing clock minus ours, s, from its latest new stream's first
        validly signed packet (None: none yet, or unsigned)."""
        return self.verifier.first_offset

    # -- signing
    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """Signature first, timestamp second: a forged packet never touches stream state."""
        why = self.verifier.check(self.conn.mav.signing, msgbuf, src_system, src_component)
        if why is not None:
            self._reject_sig(why)
        return why is None

    def _reject_sig(self, reason: str) -> None:
        self.rejects[reason] += 1
        self._sig_failed = True

    def _allow_unsigned(self, _mav: Any, _msg_id: int) -> bool:
        """Called for unsigned packets and after a failed signature check: accept none."""
        if self._sig_failed:
            self._sig_failed = False
        else:
            self.rejects["unsigned"] += 1
        return False

    # -- I/O
    def fileno(self) -> int:
        return int(self.conn.fd) if self.conn.fd is not None else int(self.conn.port.fileno())

    def recv_all(self, max_n: int = 256) -> list[Any]:
        """Every message available now (non-blocking), from our vehicle only."""
        out: list[Any] = []
        if self.dead:
            return out
        for _ in range(max_n):
            try:
                msg = self.conn.recv_msg()
            except (OSError, mavlink2.MAVError) as err:
                log.debug("%s: receive error %s", self.name, err)
                self.rejects["bad_data"] += 1
                if self.dead:
                    break
                continue
            if msg is None:
                break
            self._sig_failed = False
            mtype = msg.get_type()
            if mtype in ("BAD_DATA", "UNKNOWN"):
                if not (self.signing and "signature" in str(getattr(msg, "reason", ""))):
                    self.rejects["bad_data"] += 1
                continue
            if msg.get_srcSystem() != self.target_system:
                self.rejects["foreign"] += 1
                continue
            out.append(msg)
        return out

    def _count(self, mtype: str) -> None:
        self.sent[mtype] += 1

    def send_heartbeat(self) -> None:
        """The GCS heartbeat (1 Hz) that keeps the autopilot's GCS failsafe meaningful."""
        self.conn.mav.heartbeat_send(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID,
                                     0, 0, mavlink2.MAV_STATE_ACTIVE)
        self._count("HEARTBEAT")

    def send_target(self, target: PositionTargetNED) -> None:
        """SET_POSITION_TARGET_LOCAL_NED; re-checks finiteness (PositionTargetNED does too)."""
        args = target.send_args(self.target_system, 1)
        if not all(math.isfinite(a) for a in args[5:]):
            raise NonFiniteError("position target has a non-finite field")
        self.conn.mav.set_position_target_local_ned_send(*args)
        self._count("SET_POSITION_TARGET_LOCAL_NED")

    def command_long(self, command: int, *params: float, confirmation: int = 0) -> None:
        """COMMAND_LONG to the autopilot component (1); up to 7 params, the rest 0."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        if len(p) != 7 or not all(math.isfinite(x) for x in p):
            raise ValueError(f"command {command}: need <= 7 finite params, got {params}")
        self.conn.mav.command_long_send(self.target_system, 1, command, confirmation, *p)
        self._count("COMMAND_LONG")

    def set_mode(self, base_mode: int, custom_mode: int) -> None:
        """The SET_MODE message (id 11), for autopilots without MAV_CMD_DO_SET_MODE."""
        self.conn.mav.set_mode_send(self.target_system, base_mode, custom_mode)
        self._count("SET_MODE")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.conn.close()
        except OSError:
            log.debug("%s: close failed", self.name, exc_info=True)

    def __enter__(self) -> VehicleLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------- vehicle status


#: EKF_STATUS_REPORT flags a usable position needs (ArduPilot): horizontal position (relative
#: or absolute) and vertical position; and the ones that say it is not usable yet
EKF_NEED_HORIZ = (mavlink2.EKF_POS_HORIZ_REL | mavlink2.EKF_POS_HORIZ_ABS)
EKF_NEED_VERT = mavlink2.EKF_POS_VERT_ABS
EKF_NOT_YET = (mavlink2.EKF_CONST_POS_MODE | mavlink2.EKF_UNINITIALIZED)
#: STATUSTEXT prefixes of ArduPilot's arming refusals (the reason is the rest of the text)
REFUSAL_PREFIXES = ("PreArm:", "Arm:")


@dataclass
class VehicleStatus:
    """What the bridge knows of one vehicle, from its messages (monotonic times, s)."""

    autopilot: str
    last_heartbeat: float | None = None
    custom_mode: int | None = None
    armed: bool = False
    disarmed_at: float | None = None  # a heartbeat said disarmed after one said armed
    have_origin: bool = False
    pos_ned: tuple[float, float, float] | None = None
    pos_at: float | None = None  # arrival of the latest finite LOCAL_POSITION_NED
    vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    att_ned: tuple[float, float, float] | None = None
    time_boot_ms: int = 0
    ekf_flags: int | None = None  # the latest EKF_STATUS_REPORT's flags (ArduPilot)
    prearm_ok: bool | None = None  # SYS_STATUS's prearm bit, if the vehicle reports it
    refusal: str = ""  # the latest "PreArm:"/"Arm:" STATUSTEXT
    refusal_at: float | None = None
    acks: list[tuple[int, int]] = field(default_factory=list)

    @property
    def mode(self) -> str:
        return "UNKNOWN" if self.custom_mode is None else mode_name(self.autopilot,
                                                                    self.custom_mode)

    @property
    def alt_m(self) -> float | None:
        return None if self.pos_ned is None else -self.pos_ned[2]

    def forget(self) -> None:
        """A new connection (the vehicle may have rebooted): nothing is known of it until it
        speaks again."""
        fresh = VehicleStatus(self.autopilot)
        for f in fields(self):
            setattr(self, f.name, getattr(fresh, f.name))

    def position_ready(self, now: float, max_age_s: float) -> tuple[bool, str]:
        """Has the vehicle a position estimate to arm on, and do its prearm checks pass
        (not asked of a vehicle already armed)? (yes/no, and why not)."""
        if self.pos_at is None or now - self.pos_at > max_age_s:
            return False, "no LOCAL_POSITION_NED"
        if self.ekf_flags is not None:
            f = self.ekf_flags
            if not f & EKF_NEED_HORIZ or not f & EKF_NEED_VERT or f & EKF_NOT_YET:
                return False, f"EKF flags 0x{f:04x} (no position yet)"
        if self.prearm_ok is False and not self.armed:  # armed: nothing left to refuse
            return False, "prearm checks failing" + (f" ({self.refusal})" if self.refusal
                                                     else "")
        return True, ""

    def update(self, msg: Any, now: float) -> str:
        """Fold one message in; returns its type."""
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            if msg.type == mavlink2.MAV_TYPE_GCS \
                    or msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
                return mtype  # another GCS or a peripheral, not the autopilot
            self.last_heartbeat = now
            self.custom_mode = int(msg.custom_mode)
            armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
            if self.armed and not armed:
                self.disarmed_at = now
            self.armed = armed
        elif mtype == "LOCAL_POSITION_NED":
            self._local_position(msg, now)
        elif mtype == "GPS_GLOBAL_ORIGIN":
            self.have_origin = True
        elif mtype == "ATTITUDE":
            vals = (msg.roll, msg.pitch, msg.yaw)
            if all(math.isfinite(v) for v in vals):
                self.att_ned = vals
        elif mtype == "EKF_STATUS_REPORT":
            self.ekf_flags = int(msg.flags)
        elif mtype == "SYS_STATUS":
            self._sys_status(msg)
        elif mtype == "STATUSTEXT":
            text = str(msg.text).rstrip("\x00").strip()
            if text.startswith(REFUSAL_PREFIXES):
                self.refusal, self.refusal_at = text, now
        elif mtype == "COMMAND_ACK":
            self.acks.append((int(msg.command), int(msg.result)))
        return mtype

    def _local_position(self, msg: Any, now: float) -> None:
        vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
        if all(math.isfinite(v) for v in vals):
            self.pos_ned = (msg.x, msg.y, msg.z)
            self.vel_ned = (msg.vx, msg.vy, msg.vz)
            self.pos_at = now
            self.have_origin = True
            self.time_boot_ms = int(msg.time_boot_ms)

    def _sys_status(self, msg: Any) -> None:
        bit = mavlink2.MAV_SYS_STATUS_PREARM_CHECK
        if msg.onboard_control_sensors_present & bit \
                and msg.onboard_control_sensors_enabled & bit:
            self.prearm_ok = bool(msg.onboard_control_sensors_health & bit)
