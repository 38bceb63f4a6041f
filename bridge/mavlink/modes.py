"""Flight modes as the autopilots number them: ArduCopter's custom_mode table and PX4's main
and sub modes (HEARTBEAT custom_mode), with names valid on the wire. Pure."""

from __future__ import annotations

__all__ = [
    "ARDUCOPTER_MODES",
    "PX4_AUTO_SUB_MODES",
    "PX4_MAIN_MODES",
    "PX4_OFFBOARD_MAIN",
    "arducopter_mode_number",
    "mode_name",
    "px4_custom_mode",
    "px4_decode",
]

ARDUCOPTER_MODES: dict[int, str] = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE",
    16: "POSHOLD", 17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS",
    21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID",
    26: "AUTOROTATE", 27: "AUTO_RTL",
}
_ARDUCOPTER_NUMBERS = {v: k for k, v in ARDUCOPTER_MODES.items()}

PX4_MAIN_MODES: dict[int, str] = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO",
                                  6: "OFFBOARD", 7: "STABILIZED", 8: "RATTITUDE"}
PX4_AUTO_SUB_MODES: dict[int, str] = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION",
                                      5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET", 9: "PRECLAND"}
PX4_OFFBOARD_MAIN = 6


def arducopter_mode_number(name: str) -> int:
    """ArduCopter custom_mode for a mode name ("GUIDED" -> 4)."""
    try:
        return _ARDUCOPTER_NUMBERS[name]
    except KeyError:
        raise ValueError(f"unknown ArduCopter mode {name!r}") from None


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode as it appears in HEARTBEAT: main mode in bits 16-23, sub mode 24-31."""
    return ((main & 0xFF) << 16) | ((sub & 0xFF) << 24)


def px4_decode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 HEARTBEAT custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_name(autopilot: str, custom_mode: int) -> str:
    """A mode name valid as a wire name (``wire.NAME_RE``) for ``custom_mode`` of a profile
    (px4, or ArduCopter numbering for every other)."""
    if autopilot == "px4":
        main, sub = px4_decode(custom_mode)
        name = PX4_MAIN_MODES.get(main, f"MAIN_{main}")
        if main == 4:
            name = f"AUTO_{PX4_AUTO_SUB_MODES.get(sub, str(sub))}"
        return name
    return ARDUCOPTER_MODES.get(int(custom_mode), f"MODE_{int(custom_mode) & 0xFFFFFFFF}")
