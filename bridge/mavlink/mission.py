"""The mission protocol's items and results (MISSION_ITEM, MISSION_ITEM_INT, MISSION_ACK,
MISSION_CURRENT) as values. Pure.

An item travels as MISSION_ITEM_INT (latitude and longitude as degrees x 1e7 in int32 ``x``,
``y``) or as the older MISSION_ITEM (degrees as float32): :func:`item_from_message` reads
either into one :class:`MissionItem`, with ``x``/``y`` as the integers of MISSION_ITEM_INT.
Seq 0 of an ArduPilot mission is its home position; ``MISSION_CURRENT.total`` counts the items
after it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

__all__ = [
    "ARDUPILOT_COMMAND_NAMES",
    "MAV_MISSION_ACCEPTED",
    "MAV_MISSION_DENIED",
    "MAV_MISSION_ERROR",
    "MAV_MISSION_INVALID_SEQUENCE",
    "MAV_MISSION_NO_SPACE",
    "MAV_MISSION_OPERATION_CANCELLED",
    "MAV_MISSION_UNSUPPORTED",
    "MAV_MISSION_UNSUPPORTED_FRAME",
    "MISSION_STATE_ACTIVE",
    "MISSION_STATE_COMPLETE",
    "MISSION_STATE_NOT_STARTED",
    "MISSION_STATE_NO_MISSION",
    "MISSION_STATE_PAUSED",
    "MISSION_TYPE_ALL",
    "MISSION_TYPE_FENCE",
    "MISSION_TYPE_MISSION",
    "MISSION_TYPE_RALLY",
    "RESULT_NAMES",
    "MissionItem",
    "item_from_message",
]

MISSION_TYPE_MISSION, MISSION_TYPE_FENCE, MISSION_TYPE_RALLY, MISSION_TYPE_ALL = 0, 1, 2, 255
MAV_MISSION_ACCEPTED, MAV_MISSION_ERROR, MAV_MISSION_UNSUPPORTED_FRAME = 0, 1, 2
MAV_MISSION_UNSUPPORTED, MAV_MISSION_NO_SPACE, MAV_MISSION_INVALID_SEQUENCE = 3, 4, 13
MAV_MISSION_DENIED, MAV_MISSION_OPERATION_CANCELLED = 14, 15
RESULT_NAMES = {0: "ACCEPTED", 1: "ERROR", 2: "UNSUPPORTED_FRAME", 3: "UNSUPPORTED",
                4: "NO_SPACE", 5: "INVALID", 13: "INVALID_SEQUENCE", 14: "DENIED",
                15: "OPERATION_CANCELLED"}
MISSION_STATE_NO_MISSION, MISSION_STATE_NOT_STARTED, MISSION_STATE_ACTIVE = 1, 2, 3
MISSION_STATE_PAUSED, MISSION_STATE_COMPLETE = 4, 5
#: how ArduPilot names a command in its "Mission: <n> <name>" text
ARDUPILOT_COMMAND_NAMES = {16: "WP", 17: "LoitUnlim", 19: "LoitTime", 20: "RTL", 21: "Land",
                           22: "Takeoff", 178: "ChangeSpeed"}


@dataclass(frozen=True)
class MissionItem:
    """One mission item as MISSION_ITEM_INT carries it (``x``/``y``: degrees x 1e7 in a
    global frame; ``z`` m)."""

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = MISSION_TYPE_MISSION

    def renumbered(self, seq: int) -> MissionItem:
        return replace(self, seq=seq)

    def int_args(self, target_system: int, target_component: int) -> tuple:
        """Positional arguments of ``mav.mission_item_int_send``."""
        return (target_system, target_component, self.seq, self.frame, self.command,
                self.current, self.autocontinue, self.param1, self.param2, self.param3,
                self.param4, self.x, self.y, self.z, self.mission_type)

    def float_args(self, target_system: int, target_component: int) -> tuple:
        """Positional arguments of ``mav.mission_item_send`` (degrees as floats)."""
        return (target_system, target_component, self.seq, self.frame, self.command,
                self.current, self.autocontinue, self.param1, self.param2, self.param3,
                self.param4, self.x / 1e7, self.y / 1e7, self.z, self.mission_type)


def item_from_message(msg: Any) -> MissionItem:
    """A MISSION_ITEM or MISSION_ITEM_INT as a :class:`MissionItem`; ValueError for a
    non-finite number or a latitude/longitude outside int32 when scaled."""
    is_int = msg.get_type() == "MISSION_ITEM_INT"
    params = [float(getattr(msg, f"param{i}")) for i in range(1, 5)]
    z = float(msg.z)
    if is_int:
        x, y = int(msg.x), int(msg.y)
    else:
        fx, fy = float(msg.x), float(msg.y)
        if not (math.isfinite(fx) and math.isfinite(fy)):
            raise ValueError("mission item x/y is not finite")
        x, y = round(fx * 1e7), round(fy * 1e7)
        if not (abs(x) < 2**31 and abs(y) < 2**31):
            raise ValueError("mission item x/y outside int32 when scaled by 1e7")
    # NaN params are allowed by the protocol ("unused"); z must be a number
    if not math.isfinite(z):
        raise ValueError("mission item z is not finite")
    return MissionItem(int(msg.seq), int(msg.frame), int(msg.command), int(msg.current),
                       int(msg.autocontinue), *params, x, y, z,
                       int(getattr(msg, "mission_type", MISSION_TYPE_MISSION)))
