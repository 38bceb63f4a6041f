"""The emulated autopilot's mission: the items it can fly, and the mission protocol's upload,
download and clear as ArduCopter answers them. Pure: each handler returns the replies to send
(:class:`Reply`), time is passed in.

- Upload: MISSION_COUNT -> MISSION_REQUEST for seq 0, 1, ... (ArduPilot 4.5 asks with
  MISSION_REQUEST; MISSION_ITEM and MISSION_ITEM_INT are both taken) -> MISSION_ACK. An item
  the emulator cannot fly is refused by its MISSION_ACK result (MAV_MISSION_UNSUPPORTED for
  its command, MAV_MISSION_UNSUPPORTED_FRAME for a local frame) and the stored mission is kept
  (ArduCopter resizes its stored mission when the upload starts, so a failed upload leaves a
  mix of old and new items there). A request not answered is sent
  again after `RETRY_S`; after `RETRIES` the upload is cancelled (MISSION_ACK
  OPERATION_CANCELLED).
- Download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT (or MISSION_REQUEST)
  -> MISSION_ITEM_INT (or MISSION_ITEM). Seq 0 is home, as ArduPilot reports it.
- MISSION_CLEAR_ALL -> MISSION_ACK ACCEPTED. Fence and rally lists are empty (count 0) and
  uploads of them are refused (UNSUPPORTED).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from bridge.mavlink.mission import (
    MAV_MISSION_ACCEPTED,
    MAV_MISSION_ERROR,
    MAV_MISSION_INVALID_SEQUENCE,
    MAV_MISSION_NO_SPACE,
    MAV_MISSION_OPERATION_CANCELLED,
    MAV_MISSION_UNSUPPORTED,
    MAV_MISSION_UNSUPPORTED_FRAME,
    MISSION_TYPE_ALL,
    MISSION_TYPE_MISSION,
    MissionItem,
)

__all__ = ["FLOWN_COMMANDS", "MAX_ITEMS", "RETRIES", "RETRY_S", "MissionProtocol", "Reply",
           "item_result", "stored"]

CMD_WAYPOINT, CMD_LOITER_UNLIM, CMD_LOITER_TIME, CMD_RTL, CMD_LAND, CMD_TAKEOFF = (
    16, 17, 19, 20, 21, 22)
CMD_DO_CHANGE_SPEED = 178
#: the commands AUTO flies (the others are refused at upload)
FLOWN_COMMANDS = (CMD_WAYPOINT, CMD_LOITER_UNLIM, CMD_LOITER_TIME, CMD_RTL, CMD_LAND,
                  CMD_TAKEOFF, CMD_DO_CHANGE_SPEED)
_LOCATED = (CMD_WAYPOINT, CMD_LOITER_UNLIM, CMD_LOITER_TIME, CMD_LAND, CMD_TAKEOFF)
_FRAMES = (0, 2, 3, 5, 6, 10, 11)  # global frames and MAV_FRAME_MISSION (ArduPilot takes it)
_FRAME_STORED = {5: 0, 6: 3, 11: 10}
_YAW_NAN = (CMD_WAYPOINT, CMD_LAND, CMD_TAKEOFF)  # their param4 (yaw) may be NaN: "unused"
MAV_MISSION_INVALID_PARAM1 = 6
MAX_ITEMS = 500
RETRY_S = 1.0
RETRIES = 5


@dataclass(frozen=True)
class Reply:
    """A message to send: its name and its fields (besides the target ids)."""

    msg: str
    fields: dict = field(default_factory=dict)


def item_result(item: MissionItem) -> int:
    """MAV_MISSION_ACCEPTED if AUTO can fly ``item`` (seq 0, home, always), else the result
    that refuses it: a NaN parameter other than param4 of a waypoint, takeoff or land is
    MAV_MISSION_INVALID_PARAM<n>, as ArduPilot's sanity check answers."""
    if item.seq == 0:
        return MAV_MISSION_ACCEPTED
    may_be_nan = (4,) if item.command in _YAW_NAN else ()
    for n, v in enumerate((item.param1, item.param2, item.param3, item.param4), start=1):
        if math.isnan(v) and n not in may_be_nan:
            return MAV_MISSION_INVALID_PARAM1 + n - 1
    if item.command not in FLOWN_COMMANDS:
        return MAV_MISSION_UNSUPPORTED
    if item.command in _LOCATED and item.frame not in _FRAMES:
        return MAV_MISSION_UNSUPPORTED_FRAME
    return MAV_MISSION_ACCEPTED


def stored(item: MissionItem) -> MissionItem:
    """The item as ArduCopter keeps it, and so gives it back: a command without a location in
    MAV_FRAME_GLOBAL, the _INT global frames as their float twins (ArduPilot stores the
    altitude's reference, not the frame)."""
    if item.command not in _LOCATED:
        return replace(item, frame=0)
    return replace(item, frame=_FRAME_STORED.get(item.frame, item.frame))


def _ack(result: int, mission_type: int = MISSION_TYPE_MISSION) -> Reply:
    return Reply("MISSION_ACK", {"type": result, "mission_type": mission_type})


class MissionProtocol:
    """The mission store of one vehicle and its transfers with one ground station at a time.

    ``home_item`` gives seq 0 (home) when a download asks for it; ``on_change`` is called with
    the new items whenever the stored mission changes."""

    def __init__(self, home_item: Callable[[], MissionItem],
                 on_change: Callable[[list[MissionItem]], None] | None = None) -> None:
        self.items: list[MissionItem] = []  # seq 0 included once a mission exists
        self._home_item = home_item
        self._on_change = on_change or (lambda _items: None)
        self._upload: list[MissionItem] | None = None
        self._expected = 0
        self._count = 0
        self._asked_t = 0.0
        self._tries = 0

    @property
    def uploading(self) -> bool:
        return self._upload is not None

    @property
    def count(self) -> int:
        return len(self.items)

    def _store(self, items: list[MissionItem]) -> None:
        self.items = [stored(it).renumbered(i) for i, it in enumerate(items)]
        self._on_change(self.items)

    def _request(self, now: float) -> Reply:
        self._asked_t = now
        return Reply("MISSION_REQUEST", {"seq": self._expected,
                                         "mission_type": MISSION_TYPE_MISSION})

    # ------------------------------------------------------------------ upload
    def on_count(self, count: int, mission_type: int, now: float) -> list[Reply]:
        if mission_type != MISSION_TYPE_MISSION:
            return [_ack(MAV_MISSION_ACCEPTED if count == 0 else MAV_MISSION_UNSUPPORTED,
                         mission_type)]
        if count > MAX_ITEMS:
            return [_ack(MAV_MISSION_NO_SPACE)]
        if count <= 0:
            self._upload = None
            self._store([])
            return [_ack(MAV_MISSION_ACCEPTED), Reply("STATUSTEXT",
                                                      {"text": "Flight plan received"})]
        self._upload, self._count, self._expected, self._tries = [], count, 0, 0
        return [self._request(now)]

    def on_item(self, item: MissionItem, now: float) -> list[Reply]:
        if item.mission_type != MISSION_TYPE_MISSION:
            return [_ack(MAV_MISSION_UNSUPPORTED, item.mission_type)]
        if self._upload is None:
            return [_ack(MAV_MISSION_ERROR)]  # an item outside an upload (ArduCopter too)
        if item.seq != self._expected:
            if item.seq < self._expected:  # a repeat of one already taken: ask again
                return [self._request(now)]
            self._upload = None
            return [_ack(MAV_MISSION_INVALID_SEQUENCE)]
        result = item_result(item)
        if result != MAV_MISSION_ACCEPTED:
            self._upload = None
            return [_ack(result)]
        self._upload.append(item)
        self._expected += 1
        self._tries = 0
        if self._expected < self._count:
            return [self._request(now)]
        items, self._upload = self._upload, None
        self._store(items)
        return [_ack(MAV_MISSION_ACCEPTED),
                Reply("STATUSTEXT", {"text": "Flight plan received"})]

    def poll(self, now: float) -> list[Reply]:
        """Ask again for an item not received within `RETRY_S`; cancel after `RETRIES`."""
        if self._upload is None or now - self._asked_t < RETRY_S:
            return []
        self._tries += 1
        if self._tries > RETRIES:
            self._upload = None
            return [_ack(MAV_MISSION_OPERATION_CANCELLED)]
        return [self._request(now)]

    # ------------------------------------------------------------------ download, clear
    def on_request_list(self, mission_type: int) -> list[Reply]:
        n = self.count if mission_type == MISSION_TYPE_MISSION else 0
        return [Reply("MISSION_COUNT", {"count": n, "mission_type": mission_type})]

    def on_request(self, seq: int, mission_type: int, as_int: bool) -> list[Reply]:
        if mission_type != MISSION_TYPE_MISSION or not 0 <= seq < self.count:
            return [_ack(MAV_MISSION_INVALID_SEQUENCE, mission_type)]
        item = self._home_item() if seq == 0 else self.items[seq]
        return [Reply("MISSION_ITEM_INT" if as_int else "MISSION_ITEM", {"item": item})]

    def on_clear_all(self, mission_type: int) -> list[Reply]:
        if mission_type in (MISSION_TYPE_MISSION, MISSION_TYPE_ALL):
            self._upload = None
            self._store([])
        return [_ack(MAV_MISSION_ACCEPTED, mission_type)]
