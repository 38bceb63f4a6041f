"""One MAVLink connection per vehicle (pymavlink), its GCS heartbeat, signing, and the
per-profile start-up state machines that bring an autopilot to the point where it obeys
SET_POSITION_TARGET_LOCAL_NED.

Not thread safe: one thread (the bridge's vehicle worker) owns a :class:`VehicleLink` and its
:class:`Startup`. MAVLink 2 is used on every link (the v20 dialect is bound per connection, so
pymavlink's process-wide dialect switch and its ``MAVLINK20`` environment variable stay
untouched).

Signing: pymavlink 2.4.50's ``check_signature`` stores a stream's timestamp *before* comparing
the signature, so one forged packet with a huge timestamp makes every later real packet of that
stream "old" (REFERENCE §5). :class:`VehicleLink` replaces it, per connection, with a check that
verifies the signature first and only then compares and stores the timestamp.

Clock skew: a link's signing clock starts at ``wallclock()`` (so ``$RDV_CLOCK_OFFSET_S``
skews it) and advances with ``time.monotonic()`` (:class:`SigningClock`). The first validly
signed packet of a new stream gives the peer's apparent clock offset (its timestamp minus ours,
s), kept in ``peer_clock_offset_s`` and logged as a warning above 0.25 s (docs/SECURITY.md).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import math
import os
import struct
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agents.wallclock import wallclock
from bridge.setpoints import (
    PX4_OFFBOARD_MAIN,
    NonFiniteError,
    PositionTargetNED,
    arducopter_mode_number,
    mode_name,
    px4_custom_mode,
)

log = logging.getLogger(__name__)

__all__ = [
    "GCS_SYSID",
    "LINK_REJECTS",
    "MAVLINK_EPOCH_S",
    "SKEW_WARN_S",
    "STATES",
    "SigningClock",
    "Startup",
    "StartupConfig",
    "VehicleLink",
    "VehicleStatus",
    "check_stream_timestamp",
    "load_signing_key",
    "signing_timestamp_now",
]

GCS_SYSID = 255
DEFAULT_COMPONENT = mavlink2.MAV_COMP_ID_MISSIONPLANNER  # 190
URL_SCHEMES = ("udpout:", "udpin:", "tcp:", "tcpin:")
#: reasons an incoming packet is dropped by the link
LINK_REJECTS: tuple[str, ...] = ("unsigned", "badsig", "old_timestamp", "foreign", "bad_data")
_SIG_LEN = 13
_RESULT_NAMES = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                 4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}
_CMD_NAMES = {mavlink2.MAV_CMD_DO_SET_MODE: "DO_SET_MODE",
              mavlink2.MAV_CMD_COMPONENT_ARM_DISARM: "ARM",
              mavlink2.MAV_CMD_NAV_TAKEOFF: "TAKEOFF",
              mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL: "SET_MESSAGE_INTERVAL"}


#: MAVLink 2 signing timestamps count 10 us units from 2015-01-01 00:00:00 UTC
MAVLINK_EPOCH_S = 1420070400
#: a new stream more than 1 min (in 10 us units) behind our timestamp is rejected
NEW_STREAM_WINDOW = 6_000_000
#: a peer clock offset above this (s) is logged as a warning
SKEW_WARN_S = 0.25


def signing_timestamp_now() -> int:
    """``wallclock()`` as a MAVLink 2 signing timestamp (10 us units since 2015-01-01
    UTC), so a process's ``$RDV_CLOCK_OFFSET_S`` skews its signing clock too."""
    return max(0, int((wallclock() - MAVLINK_EPOCH_S) * 100_000))


class SigningClock:
    """The signing clock of one link: :func:`signing_timestamp_now` when the link is made,
    then advanced by ``time.monotonic()`` (never backwards, whatever the wall clock does).

    pymavlink's link timestamp only moves by +1 per packet sent and to the largest accepted
    peer timestamp, so after minutes it lags the clock and a peer's "offset" against it would
    be meaningless. :meth:`advance` applies the MAVLink rule "the link timestamp is the larger
    of the stored one and the clock" before every send and every timestamp check.
    """

    def __init__(self) -> None:
        self.start = signing_timestamp_now()
        self._mono0 = time.monotonic()

    def now(self) -> int:
        return self.start + int((time.monotonic() - self._mono0) * 100_000)

    def advance(self, signing: Any) -> int:
        """``signing.timestamp = max(signing.timestamp, now())``; returns it."""
        signing.timestamp = max(int(signing.timestamp), self.now())
        return int(signing.timestamp)

    def install(self, mav: Any) -> None:
        """Advance ``mav``'s link timestamp before each packet it sends (``mav.send``)."""
        send = mav.send

        def _send(*args: Any, **kw: Any) -> None:
            self.advance(mav.signing)
            send(*args, **kw)

        mav.send = _send


def check_stream_timestamp(signing: Any, clock: SigningClock, stream: tuple[int, int, int],
                           stamp: int) -> tuple[bool, float | None]:
    """The MAVLink 2 timestamp rules for a packet whose signature was verified: ``(accepted,
    offset_s)``; ``offset_s`` (the packet's timestamp minus our link timestamp, s: positive when
    the peer's clock is ahead of ours) is given for a stream not accepted before, else None.

    Rejected: a timestamp <= the stream's last, or a new stream > 1 min behind us. The stream
    then stays "new" (nothing stored), so once the peer has accepted one of our packets and
    adopted our larger timestamp (the rule below, on its side) its next packets are accepted:
    the protocol heals a skew in either direction after one accepted packet.
    """
    own = clock.advance(signing)
    last = signing.stream_timestamps.get(stream)
    if last is not None:
        if stamp <= last:
            return False, None
        offset = None
    else:
        offset = (stamp - own) / 100_000
        if stamp + NEW_STREAM_WINDOW < own:
            return False, offset
    signing.stream_timestamps[stream] = stamp
    signing.timestamp = max(own, stamp)
    return True, offset


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte MAVLink 2 signing key in ``path``: 32 raw bytes, or 64 hex digits (text)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as err:
        raise ValueError(f"signing key file {str(p)!r}: {err.strerror}") from None
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(f"signing key file {str(p)!r} must hold 32 raw bytes or 64 hex digits, "
                     f"got {len(data)} bytes")


def note_stream_offset(offsets: dict, rejected: set, stream: tuple[int, int, int],
                       offset: float, ok: bool, who: str) -> bool:
    """A validly signed packet of a new stream: keep the peer's clock offset (`offsets`, once
    per stream: the first packet accepted after a rejection keeps the first value) and log
    the skew and the heal (`rejected`: the streams refused as > 1 min behind so far).
    True when this was the stream's first offset."""
    first = stream not in offsets
    if first:
        offsets[stream] = offset
        if ok and abs(offset) > SKEW_WARN_S:
            log.warning("%s: signed stream %s: peer clock offset %+.3f s (its signing clock "
                        "minus ours)", who, stream, offset)
    if not ok and stream not in rejected:
        rejected.add(stream)
        log.warning("%s: new signed stream %s rejected: its timestamp is %+.3f s from ours "
                    "(more than 60 s behind); accepted once it adopts our timestamp",
                    who, stream, offset)
    elif ok and stream in rejected:
        rejected.discard(stream)
        log.info("%s: signed stream %s accepted after adopting our timestamp (%+.3f s from "
                 "ours now)", who, stream, offset)
    return first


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
        self.conn: Any = mavutil.mavlink_connection(
            url, source_system=GCS_SYSID, source_component=component, retries=3)
        mav = mavlink2.MAVLink(self.conn, srcSystem=GCS_SYSID, srcComponent=component)
        mav.robust_parsing = True
        self.conn.mav = mav
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        self.conn.first_byte = False  # no auto-switch (it would set MAVLINK20 process-wide)
        self.dead = False  # a TCP peer closed the connection (no silent busy loop on EOF)
        if url.startswith("tcp"):
            self.conn.handle_eof = self._on_eof
            self.conn.handle_disconnect = self._on_eof
        self.signing = signing_key is not None
        self._sig_failed = False
        self.peer_clock_offset_s: float | None = None
        self.peer_clock_offsets: dict[tuple[int, int, int], float] = {}
        self._rejected_streams: set[tuple[int, int, int]] = set()
        self.clock = SigningClock()
        if signing_key is not None:
            self.conn.setup_signing(signing_key, sign_outgoing=True,
                                    allow_unsigned_callback=self._allow_unsigned,
                                    initial_timestamp=self.clock.start,
                                    link_id=link_id & 0xFF)
            mav.check_signature = self._check_signature
            self.clock.install(mav)

    def _on_eof(self) -> None:
        if not self.dead:
            log.error("%s: connection closed by the vehicle", self.name)
        self.dead = True

    # -- signing
    def _check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """Signature first, timestamp second: a forged packet never touches stream state."""
        signing = self.conn.mav.signing
        key = signing.secret_key
        if key is None or len(msgbuf) < _SIG_LEN:
            self._reject_sig("badsig")
            return False
        expected = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            self._reject_sig("badsig")
            return False
        link_id = msgbuf[-13]
        tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
        stamp = tlow + (thigh << 32)
        stream = (link_id, src_system, src_component)
        ok, offset = check_stream_timestamp(signing, self.clock, stream, stamp)
        if offset is not None:
            self._note_offset(stream, offset, ok)
        if not ok:
            self._reject_sig("old_timestamp")
        return ok

    def _note_offset(self, stream: tuple[int, int, int], offset: float, ok: bool) -> None:
        first = note_stream_offset(self.peer_clock_offsets, self._rejected_streams, stream,
                                   offset, ok, self.name)
        if first:
            self.peer_clock_offset_s = offset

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


@dataclass
class VehicleStatus:
    """What the bridge knows of one vehicle, from its messages (monotonic times, s)."""

    autopilot: str
    last_heartbeat: float | None = None
    custom_mode: int | None = None
    armed: bool = False
    have_origin: bool = False
    pos_ned: tuple[float, float, float] | None = None
    vel_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    att_ned: tuple[float, float, float] | None = None
    time_boot_ms: int = 0
    acks: list[tuple[int, int]] = field(default_factory=list)

    @property
    def mode(self) -> str:
        return "UNKNOWN" if self.custom_mode is None else mode_name(self.autopilot,
                                                                    self.custom_mode)

    @property
    def alt_m(self) -> float | None:
        return None if self.pos_ned is None else -self.pos_ned[2]

    def update(self, msg: Any, now: float) -> str:
        """Fold one message in; returns its type."""
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            if msg.type == mavlink2.MAV_TYPE_GCS \
                    or msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
                return mtype  # another GCS or a peripheral, not the autopilot
            self.last_heartbeat = now
            self.custom_mode = int(msg.custom_mode)
            self.armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
        elif mtype == "LOCAL_POSITION_NED":
            vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if all(math.isfinite(v) for v in vals):
                self.pos_ned = (msg.x, msg.y, msg.z)
                self.vel_ned = (msg.vx, msg.vy, msg.vz)
                self.have_origin = True
                self.time_boot_ms = int(msg.time_boot_ms)
        elif mtype == "GPS_GLOBAL_ORIGIN":
            self.have_origin = True
        elif mtype == "ATTITUDE":
            vals = (msg.roll, msg.pitch, msg.yaw)
            if all(math.isfinite(v) for v in vals):
                self.att_ned = vals
        elif mtype == "COMMAND_ACK":
            self.acks.append((int(msg.command), int(msg.result)))
        return mtype


# ----------------------------------------------------------------------------- start-up


STATES: tuple[str, ...] = ("WAIT_HEARTBEAT", "WAIT_ORIGIN", "PRESTREAM", "SET_MODE", "ARM",
                           "TAKEOFF", "CLIMB", "STREAMING", "FAILED")


@dataclass(frozen=True)
class StartupConfig:
    """Timeouts and options of the start-up sequence (s unless stated)."""

    heartbeat_timeout_s: float = 30.0
    ack_timeout_s: float = 1.0
    retries: int = 3
    takeoff: bool = True
    takeoff_min_m: float = 1.0
    takeoff_timeout_s: float = 20.0
    prestream_s: float = 1.2
    stale_action: str = "none"   # none | brake | loiter (emulator/ardupilot only)
    telemetry_hz: float = 10.0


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

    def __init__(self, autopilot: str, link: VehicleLink, status: VehicleStatus,
                 cfg: StartupConfig, name: str = "") -> None:
        self.autopilot = autopilot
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
        act = self.cfg.stale_action
        if self.autopilot == "px4" or act == "none":
            return False
        mode = {"brake": "BRAKE", "loiter": "LOITER"}[act]
        log.warning("%s: setpoints stale, requesting %s", self.name, mode)
        self.link.command_long(mavlink2.MAV_CMD_DO_SET_MODE,
                               float(mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
                               float(arducopter_mode_number(mode)))
        return True
