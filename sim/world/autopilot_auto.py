"""AUTO: flying a stored mission item by item, as ArduCopter 4.5 does, against a small
navigation interface the vehicle implements (so the sequencing is tested without flying).

Items (sim/world/autopilot_mission.py refuses the others at upload):
- NAV_TAKEOFF: climb to its altitude above where it is (done at once if already there);
- NAV_WAYPOINT: fly there (latitude/longitude 0: where it is; altitude 0: its height now),
  then wait param1 s; reached within WPNAV_RADIUS of it once the reference is there;
- NAV_LOITER_TIME: fly there, hold param1 s; NAV_LOITER_UNLIM: fly there, hold for good;
- NAV_LAND: fly there at its height (0, 0: where it is), land; the disarm on touchdown resets
  the mission to item 1, still active and not reported reached (as ArduCopter);
- NAV_RETURN_TO_LAUNCH: the RTL procedure, done when disarmed;
- DO_CHANGE_SPEED: param2 m/s (> 0) becomes the horizontal speed, at once.
Each item is announced ("Mission: <seq> <name>"); a reached one is reported by
MISSION_ITEM_REACHED (and "Reached command #<seq>" for waypoints and loiters). After the last
item the vehicle holds where it is (or rests, disarmed) and the mission is complete.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np

from bridge.mavlink.mission import ARDUPILOT_COMMAND_NAMES, MissionItem
from sim.world.autopilot_mission import (
    CMD_DO_CHANGE_SPEED,
    CMD_LAND,
    CMD_LOITER_TIME,
    CMD_LOITER_UNLIM,
    CMD_RTL,
    CMD_TAKEOFF,
    CMD_WAYPOINT,
)

__all__ = ["AutoMission", "Navigator"]


class Navigator(Protocol):
    """What AUTO asks of the vehicle."""

    def position(self) -> np.ndarray: ...  # ENU (3,) m, now
    def locate(self, item: MissionItem) -> np.ndarray: ...  # the item's ENU point
    def go_to(self, pos_enu: np.ndarray) -> None: ...  # shaped move, current speed
    def hold(self) -> None: ...  # stop and hold where the reference comes to rest
    def arrived(self) -> bool: ...  # the reference is at the goal, the vehicle within radius
    def start_land(self) -> None: ...  # descend where it is; disarm on touchdown
    def start_rtl(self) -> None: ...
    def set_speed(self, speed_mps: float) -> None: ...
    def armed(self) -> bool: ...


class AutoMission:
    """The mission being flown: ``items`` with seq 0 (home) included, starting at ``seq``;
    ``say`` announces a text, ``reached`` reports an item reached."""

    def __init__(self, items: list[MissionItem], seq: int, nav: Navigator,
                 say: Callable[[str], None], reached: Callable[[int], None]) -> None:
        self.items = items
        self.nav = nav
        self._say, self._reached = say, reached
        self.seq = seq if 1 <= seq < len(items) else 1
        self.complete = False
        self._phase = ""  # what the current item waits for
        self._since = 0.0

    @property
    def item(self) -> MissionItem:
        return self.items[self.seq]

    def start(self, now: float) -> None:
        """Begin the current item (on entering AUTO, or after the previous one)."""
        while True:
            it = self.item
            name = ARDUPILOT_COMMAND_NAMES.get(it.command, str(it.command))
            self._say(f"Mission: {it.seq} {name}")
            if it.command != CMD_DO_CHANGE_SPEED:
                break
            if it.param2 > 0:
                self.nav.set_speed(float(it.param2))
            self._reached(it.seq)
            if not self._next():
                return
        self._begin(it, now)

    def _begin(self, it: MissionItem, now: float) -> None:
        nav = self.nav
        self._since = now
        if it.command == CMD_TAKEOFF:
            goal = nav.locate(it)
            here = nav.position()
            goal[:2] = here[:2]
            if here[2] >= goal[2] - 0.1:
                self._phase = "done"
            else:
                nav.go_to(goal)
                self._phase = "takeoff"
        elif it.command in (CMD_WAYPOINT, CMD_LOITER_TIME, CMD_LOITER_UNLIM, CMD_LAND):
            goal = nav.locate(it)
            if it.command == CMD_LAND:
                goal[2] = nav.position()[2]
            nav.go_to(goal)
            self._phase = "travel"
        elif it.command == CMD_RTL:
            nav.start_rtl()
            self._phase = "disarm"

    def _next(self) -> bool:
        """On to the next item; False (and the mission complete) after the last."""
        if self.seq + 1 >= len(self.items):
            self.complete = True
            self.seq = 0
            return False
        self.seq += 1
        return True

    def _done(self, now: float, text: bool) -> None:
        seq = self.item.seq
        if text:
            self._say(f"Reached command #{seq}")
        self._reached(seq)
        if self._next():
            self.start(now)
        elif self.nav.armed():
            self.nav.hold()

    def update(self, now: float) -> None:
        """One step: has the current item finished?"""
        if self.complete:
            return
        it, nav, ph = self.item, self.nav, self._phase
        if ph == "done" or (ph == "takeoff" and nav.arrived()):
            self._done(now, text=False)
        elif ph == "travel" and nav.arrived():
            if it.command == CMD_LAND:
                nav.start_land()
                self._phase = "disarm"
            elif it.command == CMD_LOITER_UNLIM:
                self._phase = "forever"
            else:
                self._phase, self._since = "wait", now
        elif ph == "wait" and now - self._since >= max(0.0, float(it.param1)):
            self._done(now, text=True)
        elif ph == "disarm" and not nav.armed():
            if it.command == CMD_LAND:  # ArduCopter resets the mission on a landing's disarm:
                self.seq, self._phase = 1, "landed"  # not reached, not complete, from item 1
            else:
                self._done(now, text=False)
