"""Scripted pymavlink sessions: what a ground-station script asks and what it gets back, as
observations keyed by what was asked (the same keys on either autopilot).

Positions (``pos.*``) are NED metres relative to where the vehicle stood when the session
began; the moves of a relative command (``move.*``: body and offset frames, velocities) from
where it was when the command went; headings (``yaw.*``) degrees. A move is measured once the
vehicle has settled (slower than 5 cm/s for a second).
"""

from __future__ import annotations

import math
import time
from typing import Any

from conformance_targets import Target, rel, settle
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.mavlink.connection import open_mavlink2
from sim.world.autopilot_params import ParamTable

M_PER_DEG = 0.011131884502145034 * 1e7  # ArduPilot's LOCATION_SCALING_FACTOR, per degree
CAPABILITY_BITS = {n[len("MAV_PROTOCOL_CAPABILITY_"):]: v for n, v in vars(mav).items()
                   if n.startswith("MAV_PROTOCOL_CAPABILITY_") and isinstance(v, int)
                   and not n.endswith("ENUM_END")}


def connect(target: Target) -> Any:
    return open_mavlink2(target.url, 255, 190)


class Gcs:
    """A pymavlink ground station on a target: heartbeats at 1 Hz while it waits, answers
    read from its own connection, positions from the relay's record."""

    def __init__(self, target: Target) -> None:
        self.target = target
        self.tap = target.tap
        self.c = connect(target)
        self._hb = 0.0
        self.inbox: list[Any] = []
        self.beat()
        hb = self.wait_msg(lambda m: m.get_type() == "HEARTBEAT"
                           and m.get_srcComponent() == 1, 20.0, "a heartbeat")
        self.sysid = hb.get_srcSystem()

    def beat(self) -> None:
        now = time.monotonic()
        if now - self._hb >= 1.0:
            self._hb = now
            self.c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def pump(self, seconds: float) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            self._read(0.05)

    def _read(self, timeout: float) -> None:
        self.beat()
        m = self.c.recv_match(blocking=True, timeout=timeout)
        while m is not None:
            if m.get_type() != "BAD_DATA":
                self.inbox.append(m)
            m = self.c.recv_match(blocking=False)

    def wait_msg(self, pred: Any, timeout_s: float, what: str) -> Any:
        t0 = time.monotonic()
        seen = 0
        while time.monotonic() - t0 < timeout_s:
            for m in self.inbox[seen:]:
                if pred(m):
                    return m
            seen = len(self.inbox)
            self._read(0.05)
        raise AssertionError(f"{self.target.name}: no {what} within {timeout_s} s")

    def maybe_msg(self, pred: Any, timeout_s: float) -> Any:
        try:
            return self.wait_msg(pred, timeout_s, "")
        except AssertionError:
            return None

    def fresh(self) -> None:
        self.inbox.clear()

    def command(self, cmd: int, *p: float, timeout_s: float = 3.0) -> int | None:
        self.fresh()
        params = [*p, *([0.0] * (7 - len(p)))]
        self.c.mav.command_long_send(self.sysid, 1, cmd, 0, *params)
        ack = self.maybe_msg(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd,
                             timeout_s)
        return None if ack is None else int(ack.result)

    def command_int(self, frame: int, cmd: int, p1: float, p2: float, p3: float, p4: float,
                    x: int, y: int, z: float) -> int | None:
        self.fresh()
        self.c.mav.command_int_send(self.sysid, 1, frame, cmd, 0, 0, p1, p2, p3, p4, x, y, z)
        ack = self.maybe_msg(lambda m: m.get_type() == "COMMAND_ACK" and m.command == cmd, 3.0)
        return None if ack is None else int(ack.result)

    # ------------------------------------------------------------------ the vehicle's state
    def ned(self) -> tuple[float, float, float]:
        m = self.tap.last("LOCAL_POSITION_NED")
        return (m.x, m.y, m.z)

    def speed(self) -> float:
        m = self.tap.last("LOCAL_POSITION_NED")
        return math.sqrt(m.vx ** 2 + m.vy ** 2 + m.vz ** 2)

    def yaw_deg(self) -> float:
        return math.degrees(self.tap.last("ATTITUDE").yaw)

    def mode(self) -> int:
        return int(self.tap.last("HEARTBEAT").custom_mode)

    def armed(self) -> bool:
        return bool(self.tap.last("HEARTBEAT").base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    def settle(self, min_s: float, max_s: float) -> None:
        settle(self.target, min_s, max_s, self.pump)

    def until(self, cond: Any, timeout_s: float, what: str) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            self.pump(0.1)
            if cond():
                return
        raise AssertionError(f"{self.target.name}: {what} not within {timeout_s} s")

    def close(self) -> None:
        self.c.close()


def offset_latlon(lat: float, lon: float, north_m: float, east_m: float) -> tuple[int, int]:
    """degrees x 1e7 of a point north_m, east_m from (lat, lon), as ArduPilot scales it."""
    dlat = north_m / M_PER_DEG
    dlon = east_m / (M_PER_DEG * math.cos(math.radians(lat)))
    return round((lat + dlat) * 1e7), round((lon + dlon) * 1e7)


# ----------------------------------------------------------------------------- sessions


def protocol_session(target: Target) -> dict[str, Any]:
    """Requests answered on the ground, disarmed: capabilities, command results, parameter
    types and values, a parameter out of range, MAVFTP, the mission protocol."""
    g = Gcs(target)
    obs: dict[str, Any] = {}
    try:
        g.fresh()
        obs["ack.request_autopilot_version"] = g.command(
            mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        av = g.wait_msg(lambda m: m.get_type() == "AUTOPILOT_VERSION", 3.0, "AUTOPILOT_VERSION")
        obs["caps"] = sorted(n for n, b in CAPABILITY_BITS.items()
                             if av.capabilities & b and n not in ("FTP", "TERRAIN",
                                                                  "FLIGHT_TERMINATION",
                                                                  "COMPASS_CALIBRATION",
                                                                  "MISSION_FENCE",
                                                                  "MISSION_RALLY",
                                                                  "SET_ATTITUDE_TARGET"))
        obs["version"] = [(av.flight_sw_version >> s) & 0xFF for s in (24, 16, 8)]
        for key, args in {
                "request_message_unknown": (mav.MAV_CMD_REQUEST_MESSAGE, 9999),
                "get_home_position": (mav.MAV_CMD_GET_HOME_POSITION,),
                "request_protocol_version": (mav.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1),
                "set_message_interval_unknown": (mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1e5),
                "takeoff_disarmed": (mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5),
                "change_speed_disarmed": (mav.MAV_CMD_DO_CHANGE_SPEED, 1, 3, -1),
                "mission_start_no_mission": (mav.MAV_CMD_MISSION_START,),
                "set_mission_current_no_mission": (mav.MAV_CMD_DO_SET_MISSION_CURRENT, 2),
                "reposition_as_command_long": (mav.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 43, 10,
                                               5),
                "set_mode_auto_no_mission": (mav.MAV_CMD_DO_SET_MODE, 1, 3),
        }.items():
            obs[f"ack.{key}"] = g.command(*args)
        obs["ack.reposition_not_guided"] = g.command_int(
            6, mav.MAV_CMD_DO_REPOSITION, -1, 0, 0, 0, 430000000, 100000000, 5)
        g.fresh()
        g.c.mav.set_mode_send(g.sysid, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0)  # STABILIZE
        ack = g.maybe_msg(lambda m: m.get_type() == "COMMAND_ACK", 2.0)
        obs["ack.set_mode_message"] = None if ack is None else [ack.command, ack.result]
        obs.update(_params(g))
        obs.update(_ftp(g))
        obs.update(_missions(g))
    finally:
        g.close()
    return obs


def _read_param(g: Gcs, name: str) -> Any:
    g.fresh()
    g.c.mav.param_request_read_send(g.sysid, 1, name.encode(), -1)
    return g.maybe_msg(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 3.0)


def _params(g: Gcs) -> dict[str, Any]:
    obs: dict[str, Any] = {}
    from agents.config import AutopilotCfg

    for name in ParamTable(AutopilotCfg(), 1).names:
        pv = _read_param(g, name)
        obs[f"param.type.{name}"] = None if pv is None else int(pv.param_type)
        obs[f"param.value.{name}"] = None if pv is None else round(float(pv.param_value), 3)
    g.fresh()
    g.c.mav.param_set_send(g.sysid, 1, b"RTL_ALT", 600, mav.MAV_PARAM_TYPE_INT32)
    pv = g.maybe_msg(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "RTL_ALT", 3.0)
    obs["param.set.RTL_ALT"] = None if pv is None else [pv.param_value, pv.param_type]
    g.fresh()
    g.c.mav.param_set_send(g.sysid, 1, b"RTL_ALT", 999999, mav.MAV_PARAM_TYPE_INT32)
    pv = g.maybe_msg(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "RTL_ALT", 3.0)
    obs["param.set_out_of_range.RTL_ALT"] = None if pv is None else pv.param_value
    obs["param.set_out_of_range.answered"] = pv is not None
    g.c.mav.param_set_send(g.sysid, 1, b"RTL_ALT", 1500, mav.MAV_PARAM_TYPE_INT32)
    g.pump(0.5)
    g.fresh()
    g.c.mav.param_request_read_send(g.sysid, 1, b"NO_SUCH_PARAM", -1)
    obs["param.read_unknown.answered"] = g.maybe_msg(
        lambda m: m.get_type() in ("PARAM_VALUE", "PARAM_ERROR"), 1.5) is not None
    return obs


def _ftp(g: Gcs) -> dict[str, Any]:
    path = b"@PARAM/param.pck?withdefaults=1"
    head = bytes([1, 0, 0, 4, len(path), 0, 0, 0, 0, 0, 0, 0])  # OpenFileRO
    g.fresh()
    t0 = time.monotonic()
    g.c.mav.file_transfer_protocol_send(0, g.sysid, 1, list((head + path).ljust(251, b"\0")))
    m = g.maybe_msg(lambda m: m.get_type() == "FILE_TRANSFER_PROTOCOL", 3.0)
    out = {"ftp.answered": m is not None, "ftp.answer_s_below_1": (time.monotonic() - t0) < 1.0}
    out["ftp.opcode"] = None if m is None else int(m.payload[3])
    if m is not None and m.payload[3] == 128:  # ArduPilot opened a session: close it
        g.c.mav.file_transfer_protocol_send(0, g.sysid, 1,
                                            [2, 0, m.payload[2], 1] + [0] * 247)
        g.pump(0.3)
    return out


def mission_items(lat: float, lon: float) -> list[tuple]:
    """Home and four items: takeoff 5 m, a waypoint 10 m north, 3 s loiter 8 m east of it,
    RTL; (seq, frame, command, p1, x, y, z)."""
    wp = offset_latlon(lat, lon, 10.0, 0.0)
    lo = offset_latlon(lat, lon, 10.0, 8.0)
    return [(0, 0, 16, 0, round(lat * 1e7), round(lon * 1e7), 0.0),
            (1, 3, 22, 0, 0, 0, 5.0), (2, 3, 16, 0, *wp, 6.0), (3, 3, 19, 3, *lo, 6.0),
            (4, 3, 20, 0, 0, 0, 0.0)]


def upload(g: Gcs, items: list[tuple]) -> tuple[list[int], int | None]:
    """The seqs requested and the MISSION_ACK type of one upload."""
    g.fresh()
    g.c.mav.mission_count_send(g.sysid, 1, len(items), 0)
    asked: list[int] = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 10.0:
        m = g.maybe_msg(lambda m: m.get_type() in ("MISSION_REQUEST", "MISSION_REQUEST_INT",
                                                   "MISSION_ACK"), 3.0)
        if m is None:
            return asked, None
        g.fresh()
        if m.get_type() == "MISSION_ACK":
            return asked, int(m.type)
        asked.append(int(m.seq))
        seq, frame, cmd, p1, x, y, z = items[m.seq]
        g.c.mav.mission_item_int_send(g.sysid, 1, seq, frame, cmd, 0, 1, p1, 0, 0, 0, x, y, z,
                                      0)
    return asked, None


def _missions(g: Gcs) -> dict[str, Any]:
    gp = g.tap.last("GLOBAL_POSITION_INT")
    lat, lon = gp.lat / 1e7, gp.lon / 1e7
    items = mission_items(lat, lon)
    obs: dict[str, Any] = {}
    obs["mission.upload.requested"], obs["mission.upload.ack"] = upload(g, items)
    mc = g.wait_msg(lambda m: m.get_type() == "MISSION_CURRENT", 5.0, "MISSION_CURRENT") \
        if g.tap.last("MISSION_CURRENT") is None else g.tap.last("MISSION_CURRENT")
    g.pump(1.2)
    mc = g.tap.last("MISSION_CURRENT") or mc
    obs["mission.current"] = [mc.seq, mc.total, mc.mission_state, mc.mission_mode]
    g.fresh()
    g.c.mav.mission_request_list_send(g.sysid, 1, 0)
    cnt = g.maybe_msg(lambda m: m.get_type() == "MISSION_COUNT", 3.0)
    obs["mission.download.count"] = None if cnt is None else int(cnt.count)
    got = []
    for seq in range(1, 5):
        g.fresh()
        g.c.mav.mission_request_int_send(g.sysid, 1, seq, 0)
        it = g.maybe_msg(lambda m: m.get_type() == "MISSION_ITEM_INT", 3.0)
        got.append(None if it is None else [it.seq, it.frame, it.command, round(it.z, 2)])
    g.c.mav.mission_ack_send(g.sysid, 1, 0, 0)
    obs["mission.download.items"] = got
    for key, bad in (("unknown_command", (1, 3, 12345, 0, 0, 0, 5.0)),
                     ("local_frame", (1, 1, 16, 0, 1, 1, -5.0)),
                     ("nan_hold_time", (1, 3, 16, math.nan, *items[2][4:6], 6.0))):
        obs[f"mission.upload.{key}.ack"] = upload(g, [items[0], bad])[1]
    for mtype in (1, 2):
        g.fresh()
        g.c.mav.mission_request_list_send(g.sysid, 1, mtype)
        cnt = g.maybe_msg(lambda m: m.get_type() == "MISSION_COUNT", 3.0)
        obs[f"mission.count.type{mtype}"] = None if cnt is None else int(cnt.count)
    g.fresh()
    g.c.mav.mission_clear_all_send(g.sysid, 1, 0)
    ack = g.maybe_msg(lambda m: m.get_type() == "MISSION_ACK", 3.0)
    obs["mission.clear.ack"] = None if ack is None else int(ack.type)
    g.fresh()
    g.c.mav.mission_request_list_send(g.sysid, 1, 0)
    cnt = g.maybe_msg(lambda m: m.get_type() == "MISSION_COUNT", 3.0)
    obs["mission.cleared.count"] = None if cnt is None else int(cnt.count)
    return obs


def _target(g: Gcs, frame: int, mask: int, pos: tuple = (0, 0, 0), vel: tuple = (0, 0, 0),
            yaw: float = 0.0) -> None:
    g.c.mav.set_position_target_local_ned_send(0, g.sysid, 1, frame, mask, *pos, *vel,
                                               0, 0, 0, yaw, 0)


def takeoff(g: Gcs, alt: float = 5.0) -> dict[str, Any]:
    obs: dict[str, Any] = {}
    g.c.mav.command_long_send(g.sysid, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0)
    g.until(lambda: g.mode() == 4, 10.0, "GUIDED")
    ack = None
    for _ in range(20):  # the SITL refuses until its EKF is ready
        ack = g.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if ack == 0:
            break
        g.pump(2.0)
    obs["ack.arm_guided"] = ack
    obs["ack.takeoff"] = g.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, alt)
    g.until(lambda: -g.ned()[2] > alt - 0.3, 30.0, "the takeoff height")
    g.settle(1.0, 20.0)
    return obs


def guided_session(target: Target) -> dict[str, Any]:
    """GUIDED from a script: takeoff, local and body frames, velocity, global targets,
    DO_REPOSITION, a guided mission item, RTL to RTL_ALT."""
    g = Gcs(target)
    obs: dict[str, Any] = {}
    try:
        start = g.ned()
        gp = g.tap.last("GLOBAL_POSITION_INT")
        lat, lon = gp.lat / 1e7, gp.lon / 1e7
        obs.update(takeoff(g))
        obs["pos.takeoff"] = rel(start, g.ned())
        here = g.ned()  # face north first: the body-frame moves below depend on the heading
        _target(g, 1, 0x09F8, here, yaw=0.0)
        g.until(lambda: abs(g.yaw_deg()) < 2.0, 15.0, "facing north")
        g.settle(0.5, 10.0)
        moves = [("body_position_3_2_0", 8, 0x0DF8, (3, 2, 0), (0, 0, 0), 0.0),
                 ("body_velocity_1_0_0", 8, 0x0FC7, (0, 0, 0), (1, 0, 0), 0.0),
                 ("local_offset_1_1_0", 7, 0x0DF8, (1, 1, 0), (0, 0, 0), 0.0)]
        for name, frame, mask, pos, vel, yaw in moves:
            before = g.ned()
            _target(g, frame, mask, pos, vel, yaw)
            g.settle(2.0, 25.0)
            obs[f"move.{name}"] = rel(before, g.ned())
            obs[f"yaw.{name}"] = round(g.yaw_deg(), 1)
        _target(g, 1, 0x09F8, g.ned(), yaw=math.pi / 2)  # face east
        g.until(lambda: abs(g.yaw_deg() - 90) < 2.0, 15.0, "facing east")
        g.settle(0.5, 10.0)
        for name, frame, pos in (("body_forward_2_facing_east", 8, (2, 0, 0)),
                                 ("body_offset_right_2_facing_east", 9, (0, 2, 0))):
            before = g.ned()
            _target(g, frame, 0x0DF8, pos)
            g.settle(2.0, 25.0)
            obs[f"move.{name}"] = rel(before, g.ned())
        x, y = offset_latlon(lat, lon, 5.0, 0.0)
        g.c.mav.set_position_target_global_int_send(0, g.sysid, 1, 6, 0x0DF8, x, y, 7.0,
                                                    0, 0, 0, 0, 0, 0, 0, 0)
        g.settle(2.0, 25.0)
        obs["pos.global_int_rel_5N_7m"] = rel(start, g.ned())
        x, y = offset_latlon(lat, lon, 0.0, 3.0)
        obs["ack.reposition_3E_6m"] = g.command_int(3, mav.MAV_CMD_DO_REPOSITION, -1, 1, 0, 0,
                                                    x, y, 6.0)
        g.settle(2.0, 25.0)
        obs["pos.reposition_3E_6m"] = rel(start, g.ned())
        for key, frame, z, xy in (("reposition_zero_latlon", 6, 5.0, (0, 0)),
                                  ("reposition_zero_alt", 6, 0.0, (x, y)),
                                  ("reposition_local_frame", 1, 5.0, (x, y))):
            obs[f"ack.{key}"] = g.command_int(frame, mav.MAV_CMD_DO_REPOSITION, -1, 1, 0, 0,
                                              *xy, z)
        x, y = offset_latlon(lat, lon, -2.0, 0.0)
        g.fresh()
        g.c.mav.mission_item_int_send(g.sysid, 1, 0, 3, 16, 2, 0, 0, 0, 0, 0, x, y, 4.0, 0)
        ack = g.maybe_msg(lambda m: m.get_type() == "MISSION_ACK", 3.0)
        obs["mission.guided_item.ack"] = None if ack is None else int(ack.type)
        g.settle(2.0, 25.0)
        obs["pos.guided_item_2S_4m"] = rel(start, g.ned())
        before = g.ned()
        g.c.mav.set_position_target_global_int_send(0, g.sysid, 1, 6, 0x0DC7, 0, 0, 0,
                                                    0.5, 0.5, 0, 0, 0, 0, 0, 0)
        g.settle(2.0, 25.0)
        obs["move.global_velocity_half_half"] = rel(before, g.ned())
        obs["ack.change_speed_guided"] = g.command(mav.MAV_CMD_DO_CHANGE_SPEED, 1, 3, -1)
        g.c.mav.param_set_send(g.sysid, 1, b"RTL_ALT", 600, mav.MAV_PARAM_TYPE_INT32)
        _target(g, 1, 0x0DF8, (start[0] + 8, start[1] - 6, start[2] - 4))
        g.settle(2.0, 25.0)
        obs.update(_rtl(g, start))
    finally:
        g.close()
    return obs


def _rtl(g: Gcs, start: tuple[float, float, float]) -> dict[str, Any]:
    """RTL from where the vehicle is, RTL_ALT already 6 m: how high it went, the modes it
    reported low down, where it landed; RTL_ALT back to its default."""
    obs: dict[str, Any] = {"ack.rtl": g.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)}
    top, modes_low = 0.0, set()
    t0 = time.monotonic()
    while g.armed() and time.monotonic() - t0 < 90.0:
        g.pump(0.1)
        h = -(g.ned()[2] - start[2])
        top = max(top, h)
        if h < 2.0 and g.armed():
            modes_low.add(g.mode())
    obs["height.rtl_top"] = round(top, 2)
    obs["rtl.modes_below_2m"] = sorted(modes_low)
    obs["rtl.disarmed"] = not g.armed()
    obs["pos.rtl_landed"] = rel(start, g.ned())
    g.c.mav.param_set_send(g.sysid, 1, b"RTL_ALT", 1500, mav.MAV_PARAM_TYPE_INT32)
    g.pump(0.5)
    return obs


def _first(c: Any, pred: Any, timeout_s: float) -> Any:
    """The first message on ``c`` that ``pred`` takes within ``timeout_s`` (None if none)."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        m = c.recv_match(blocking=True, timeout=0.05)
        if m is not None and m.get_type() != "BAD_DATA" and pred(m):
            return m
    return None


def listen_session(target: Target) -> dict[str, Any]:
    """A ground station that only listens (SITL's SERIAL1 as a UDP client, the emulator's
    `autopilot.gcs_out`) hears the vehicle without sending first, then commands it on that
    link and gets the answers there."""
    c = target.listener
    t0, n = time.monotonic(), 0  # what it heard during earlier sessions: dropped
    while c.recv_match(blocking=False) is not None and n < 100_000 \
            and time.monotonic() - t0 < 5.0:
        n += 1
    obs: dict[str, Any] = {}
    hb = _first(c, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1, 10.0)
    obs["listen.heard"] = hb is not None
    if hb is None:
        return obs
    sysid = hb.get_srcSystem()
    obs["listen.heartbeat"] = [sysid, int(hb.type), int(hb.autopilot)]
    c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    c.mav.command_long_send(sysid, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0,
                            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
    ack = _first(c, lambda m: m.get_type() == "COMMAND_ACK"
                 and m.command == mav.MAV_CMD_REQUEST_MESSAGE, 3.0)
    obs["listen.ack.request_autopilot_version"] = None if ack is None else int(ack.result)
    c.mav.param_request_read_send(sysid, 1, b"SYSID_THISMAV", -1)
    pv = _first(c, lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "SYSID_THISMAV",
                3.0)
    obs["listen.param.SYSID_THISMAV"] = None if pv is None else \
        [round(float(pv.param_value)), int(pv.param_type)]
    c.mav.command_long_send(sysid, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                            mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 0, 0, 0, 0, 0)
    ack = _first(c, lambda m: m.get_type() == "COMMAND_ACK"
                 and m.command == mav.MAV_CMD_DO_SET_MODE, 3.0)
    obs["listen.ack.set_mode_guided"] = None if ack is None else int(ack.result)
    hb = _first(c, lambda m: m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 1
                and m.custom_mode == 4, 3.0)
    obs["listen.mode_guided_heard"] = hb is not None
    return obs
