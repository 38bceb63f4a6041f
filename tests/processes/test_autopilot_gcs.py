"""The emulated autopilot for ground stations, in lockstep over real MAVLink on 127.0.0.1: a
listening GCS finds it (autopilot.gcs_out), a mission is uploaded and flown in AUTO, MAVFTP is
refused at once. (tests/conformance compares the same behaviours with ArduCopter's.)"""

from __future__ import annotations

import math
import socket
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agents.bus import free_port
from agents.config import AutopilotCfg, ConfigError
from bridge.mavlink.connection import open_mavlink2
from sim.runtime.autopilotd import parse_args
from sim.world.autopilot import AUTO, AutopilotFleet

M_PER_DEG = 111318.84502145034  # ArduPilot's scaling, per degree of latitude


def _conn(url: str) -> Any:
    return open_mavlink2(url, 255, 190)


def _step(fleet: AutopilotFleet, c: Any, seconds: float, dt: float = 0.02) -> list[Any]:
    got = []
    for k in range(round(seconds / dt)):
        if k % 50 == 0:
            c.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        fleet.poll()
        fleet.advance(dt)
        m = c.recv_match(blocking=False)
        while m is not None:
            got.append(m)
            m = c.recv_match(blocking=False)
    return got


def _free_udp() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_listening_ground_station_hears_the_vehicle_and_commands_it() -> None:
    gcs_port = _free_udp()
    listener = _conn(f"udpin:127.0.0.1:{gcs_port}")  # sends nothing before it hears one
    try:
        with AutopilotFleet(2, free_port(), AutopilotCfg(gcs_out=f"127.0.0.1:{gcs_port}")) as f:
            for _ in range(60):
                f.poll()
                f.advance(0.02)
            beats = [listener.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
                     for _ in range(4)]
            assert {b.get_srcSystem() for b in beats if b is not None} == {1, 2}
            listener.target_system = 2
            listener.mav.command_long_send(2, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0,
                                           0, 0, 0, 0)
            got = _step(f, listener, 0.3)
            acks = [m for m in got if m.get_type() == "COMMAND_ACK"
                    and m.get_srcSystem() == 2]
            assert [a.result for a in acks] == [mav.MAV_RESULT_ACCEPTED]
            assert f.vehicles[1].armed and not f.vehicles[0].armed
    finally:
        listener.close()
    with pytest.raises(ConfigError, match="gcs_out"):
        AutopilotCfg(gcs_out="no-port")
    with pytest.raises(SystemExit):
        parse_args(["--out", "127.0.0.1:0"])
    assert parse_args(["--out", "127.0.0.1:14550"]).settings.gcs_out == "127.0.0.1:14550"


def _item(c: Any, seq: int, frame: int, cmd: int, p1: float = 0.0, north: float = 0.0,
          east: float = 0.0, z: float = 0.0, located: bool = True) -> None:
    x = round((43.0 + north / M_PER_DEG) * 1e7) if located else 0
    y = round((10.0 + east / (M_PER_DEG * math.cos(math.radians(43.0)))) * 1e7) \
        if located else 0
    c.mav.mission_item_int_send(1, 1, seq, frame, cmd, 0, 1, p1, 0, 0, 0, x, y, z, 0)


def test_a_mission_is_uploaded_and_flown_in_auto_then_lands() -> None:
    with AutopilotFleet(1, free_port(), start_enu=[np.array([0.0, 0.0, 0.0])]) as fleet:
        ap = fleet.vehicles[0]
        c = _conn(f"udpout:127.0.0.1:{fleet.ports[0]}")
        try:
            plan = [(0, 0, 16, 0, 0, 0, 0), (1, 3, 22, 0, 0, 0, 5.0),
                    (2, 3, 16, 0, 10.0, 0, 6.0), (3, 3, 19, 3.0, 10.0, 8.0, 6.0),
                    (4, 3, 21, 0, 10.0, 8.0, 0.0)]
            c.mav.mission_count_send(1, 1, len(plan), 0)
            asked, acks = [], []
            for _ in range(100):
                for m in _step(fleet, c, 0.02):
                    if m.get_type() == "MISSION_REQUEST":
                        asked.append(m.seq)
                        seq, frame, cmd, p1, n, e, z = plan[m.seq]
                        _item(c, seq, frame, cmd, p1, n, e, z, located=cmd not in (22,))
                    elif m.get_type() == "MISSION_ACK":
                        acks.append(m.type)
                if acks:
                    break
            assert asked == [0, 1, 2, 3, 4] and acks == [mav.MAV_MISSION_ACCEPTED]
            # disarmed, AUTO is taken (as ArduCopter) and waits at its takeoff item
            c.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, AUTO, 0, 0, 0, 0, 0)
            _step(fleet, c, 0.5)
            assert ap.mode == AUTO and ap.landed
            got = []
            for cmd, p in ((mav.MAV_CMD_DO_SET_MODE, (1, 4)),
                           (mav.MAV_CMD_COMPONENT_ARM_DISARM, (1,)),
                           (mav.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 5.0)),
                           (mav.MAV_CMD_DO_SET_MODE, (1, AUTO))):
                c.mav.command_long_send(1, 1, cmd, 0, *p, *([0] * (7 - len(p))))
                got = _step(fleet, c, 0.2 if cmd != mav.MAV_CMD_NAV_TAKEOFF else 8.0)
            got += _step(fleet, c, 40.0)
            reached = [m.seq for m in got if m.get_type() == "MISSION_ITEM_REACHED"]
            texts = [m.text for m in got if m.get_type() == "STATUSTEXT"]
            assert reached == [1, 2, 3]  # the landing's disarm is not "reached" (ArduCopter)
            assert "Mission: 3 LoitTime" in texts and "Reached command #3" in texts
            assert not ap.armed and ap.landed and ap.mode == AUTO
            np.testing.assert_allclose(ap.state_enu()[0:2], [8.0, 10.0], atol=0.1)
            cur = [m for m in got if m.get_type() == "MISSION_CURRENT"][-1]
            assert (cur.seq, cur.total, cur.mission_state) == (1, 4, 3)  # starts over
        finally:
            c.close()


def test_mavftp_gets_a_nak_at_once_and_a_bad_item_its_refusal() -> None:
    with AutopilotFleet(1, free_port()) as fleet:
        ap = fleet.vehicles[0]
        c = _conn(f"udpout:127.0.0.1:{fleet.ports[0]}")
        try:
            path = b"@PARAM/param.pck"
            head = bytes([9, 0, 0, 4, len(path), 0, 0, 0, 0, 0, 0, 0])
            c.mav.file_transfer_protocol_send(0, 1, 1, list((head + path).ljust(251, b"\0")))
            got = _step(fleet, c, 0.1)
            ftp = [m for m in got if m.get_type() == "FILE_TRANSFER_PROTOCOL"]
            assert len(ftp) == 1 and list(ftp[0].payload[:6]) == [10, 0, 0, 129, 1, 4]
            c.mav.mission_count_send(1, 1, 2, 0)
            _step(fleet, c, 0.05)
            _item(c, 0, 0, 16)
            _step(fleet, c, 0.05)
            c.mav.mission_item_int_send(1, 1, 1, 3, 16, 0, 1, math.nan, 0, 0, 0, 0, 0, 5, 0)
            got = _step(fleet, c, 0.1)
            acks = [m.type for m in got if m.get_type() == "MISSION_ACK"]
            assert acks == [mav.MAV_MISSION_INVALID_PARAM1]
            assert ap.mission.count == 0 and ap.counters.mission_refused == 1
        finally:
            c.close()
