"""The mission protocol of the emulated autopilot (upload, download, clear, refusals, the
retry timer) and AUTO's sequencing against a scripted navigator."""

from __future__ import annotations

import numpy as np

from bridge.mavlink.mission import (
    MAV_MISSION_ACCEPTED,
    MAV_MISSION_ERROR,
    MAV_MISSION_INVALID_SEQUENCE,
    MAV_MISSION_OPERATION_CANCELLED,
    MAV_MISSION_UNSUPPORTED,
    MAV_MISSION_UNSUPPORTED_FRAME,
    MissionItem,
)
from sim.world.autopilot_auto import AutoMission
from sim.world.autopilot_mission import RETRIES, RETRY_S, MissionProtocol, item_result

HOME = MissionItem(0, 0, 16, x=430000000, y=100000000, z=0.0)


def _mission() -> list[MissionItem]:
    return [HOME, MissionItem(1, 3, 22, z=5.0),
            MissionItem(2, 3, 16, param1=2.0, x=430000900, y=100000000, z=6.0),
            MissionItem(3, 3, 19, param1=3.0, x=430000900, y=100001200, z=6.0),
            MissionItem(4, 3, 20)]


def _upload(proto: MissionProtocol, items: list[MissionItem], now: float = 0.0) -> list:
    out = proto.on_count(len(items), 0, now)
    replies = list(out)
    while out and out[0].msg == "MISSION_REQUEST":
        out = proto.on_item(items[out[0].fields["seq"]], now)
        replies += out
    return replies


def test_upload_download_and_clear() -> None:
    changes = []
    proto = MissionProtocol(lambda: HOME.renumbered(0), changes.append)
    replies = _upload(proto, _mission())
    asked = [r.fields["seq"] for r in replies if r.msg == "MISSION_REQUEST"]
    assert asked == [0, 1, 2, 3, 4]
    assert replies[-2].msg == "MISSION_ACK" and replies[-2].fields["type"] == MAV_MISSION_ACCEPTED
    assert replies[-1].fields == {"text": "Flight plan received"}
    assert proto.count == 5 and len(changes) == 1
    assert proto.on_request_list(0)[0].fields == {"count": 5, "mission_type": 0}
    assert proto.on_request_list(1)[0].fields["count"] == 0  # no fence stored
    got = proto.on_request(2, 0, as_int=True)[0]
    assert got.msg == "MISSION_ITEM_INT" and got.fields["item"].command == 16
    assert proto.on_request(1, 0, as_int=False)[0].msg == "MISSION_ITEM"
    assert proto.on_request(9, 0, True)[0].fields["type"] == MAV_MISSION_INVALID_SEQUENCE
    assert proto.on_clear_all(0)[0].fields["type"] == MAV_MISSION_ACCEPTED
    assert proto.count == 0 and len(changes) == 2


def test_items_it_cannot_fly_are_refused_and_the_stored_mission_kept() -> None:
    proto = MissionProtocol(lambda: HOME)
    _upload(proto, _mission())
    nan = float("nan")
    for bad, result in ((MissionItem(1, 3, 12345, z=5.0), MAV_MISSION_UNSUPPORTED),
                        (MissionItem(1, 1, 16, z=-5.0), MAV_MISSION_UNSUPPORTED_FRAME),
                        (MissionItem(1, 3, 19, param4=nan, z=5.0), 9),  # INVALID_PARAM4
                        (MissionItem(1, 3, 16, param1=nan, z=5.0), 6)):  # INVALID_PARAM1
        assert item_result(bad) == result
        replies = _upload(proto, [HOME, bad])
        assert replies[-1].msg == "MISSION_ACK" and replies[-1].fields["type"] == result
        assert proto.count == 5 and not proto.uploading
    assert item_result(MissionItem(1, 3, 16, param4=nan, z=5.0)) == MAV_MISSION_ACCEPTED
    # an item outside an upload, as ArduCopter answers it
    assert proto.on_item(MissionItem(3, 3, 16), 0.0)[0].fields["type"] == MAV_MISSION_ERROR
    # a fence upload: refused, an empty one accepted
    assert proto.on_count(3, 1, 0.0)[0].fields == {"type": MAV_MISSION_UNSUPPORTED,
                                                   "mission_type": 1}
    assert proto.on_count(0, 1, 0.0)[0].fields["type"] == MAV_MISSION_ACCEPTED
    # a count of 0 clears it
    assert proto.on_count(0, 0, 0.0)[0].fields["type"] == MAV_MISSION_ACCEPTED
    assert proto.count == 0


def test_a_silent_ground_station_is_asked_again_then_the_upload_cancelled() -> None:
    proto = MissionProtocol(lambda: HOME)
    proto.on_count(3, 0, 0.0)
    proto.on_item(HOME, 0.0)  # seq 0 taken, seq 1 asked at t = 0
    assert proto.poll(RETRY_S * 0.5) == []
    again = [proto.poll(1.1 * RETRY_S * (k + 1)) for k in range(RETRIES)]
    assert all(r[0].msg == "MISSION_REQUEST" and r[0].fields["seq"] == 1 for r in again)
    last = proto.poll(1.1 * RETRY_S * (RETRIES + 1))
    assert last[0].fields["type"] == MAV_MISSION_OPERATION_CANCELLED
    assert not proto.uploading and proto.count == 0
    # a repeated item is not stored twice: the next one is asked for again
    proto.on_count(3, 0, 10.0)
    proto.on_item(HOME, 10.0)
    assert proto.on_item(HOME, 10.1)[0].fields["seq"] == 1


class FakeNav:
    """A navigator whose moves end when the test says so."""

    def __init__(self) -> None:
        self.pos = np.array([0.0, 0.0, 5.0])
        self.log: list[str] = []
        self.there = False
        self.is_armed = True
        self.speed = 0.0

    def position(self) -> np.ndarray:
        return self.pos.copy()

    def locate(self, item: MissionItem) -> np.ndarray:
        return np.array([item.y / 1e7, item.x / 1e7, item.z])  # degrees as metres, for tests

    def go_to(self, pos_enu: np.ndarray) -> None:
        self.log.append(f"go {pos_enu[2]:.0f}")
        self.there = False

    def hold(self) -> None:
        self.log.append("hold")

    def arrived(self) -> bool:
        return self.there

    def start_land(self) -> None:
        self.log.append("land")

    def start_rtl(self) -> None:
        self.log.append("rtl")

    def set_speed(self, speed_mps: float) -> None:
        self.speed = speed_mps

    def armed(self) -> bool:
        return self.is_armed


def test_auto_flies_takeoff_waypoint_loiter_and_rtl_in_order() -> None:
    nav, said, reached = FakeNav(), [], []
    items = _mission()
    items.insert(3, MissionItem(3, 2, 178, param2=3.0))  # DO_CHANGE_SPEED 3 m/s
    items = [it.renumbered(i) for i, it in enumerate(items)]
    auto = AutoMission(items, 1, nav, said.append, reached.append)
    auto.start(0.0)
    auto.update(0.0)  # already at 5 m: the takeoff is done at once
    assert reached == [1] and nav.log == ["go 6"]
    nav.there = True
    auto.update(1.0)  # arrived at the waypoint: it waits param1 = 2 s
    auto.update(2.9)
    assert reached == [1]
    auto.update(3.0)
    assert reached == [1, 2, 3] and nav.speed == 3.0  # the speed change goes at once
    nav.there = True
    auto.update(4.0)
    auto.update(7.0)
    assert reached == [1, 2, 3, 4] and nav.log[-1] == "rtl"
    nav.is_armed = False  # landed at home and disarmed: the mission is complete
    auto.update(40.0)
    assert reached == [1, 2, 3, 4, 5] and auto.complete and auto.seq == 0
    assert said[:2] == ["Mission: 1 Takeoff", "Mission: 2 WP"]
    assert "Reached command #2" in said and "Mission: 5 RTL" in said


def test_auto_lands_at_a_land_item_and_starts_over_when_disarmed() -> None:
    nav, reached = FakeNav(), []
    items = [HOME, MissionItem(1, 3, 21, x=430000000, y=100000000)]
    auto = AutoMission(items, 1, nav, lambda _t: None, reached.append)
    auto.start(0.0)
    assert nav.log == ["go 5"]  # flies there at its own height
    nav.there = True
    auto.update(1.0)
    assert nav.log[-1] == "land" and not reached
    nav.is_armed = False
    auto.update(20.0)  # ArduCopter resets the mission on that disarm: not reached, not done
    assert reached == [] and not auto.complete and auto.seq == 1
