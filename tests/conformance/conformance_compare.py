"""Comparing a session's observations on the emulator with ArduCopter's (live, or as recorded
from the SITL in `REFERENCE`): answers, modes and types exactly, positions and moves within
0.2 m, headings within 5 degrees, heights within 0.2 m; every kind of request ArduCopter
answers must be answered (the emulator may answer more). The differences left on purpose are
`KNOWN_DIFFERENCES`, each with its reason; docs/AUTOPILOT.md's table lists the same keys (a
test holds them together).
"""

from __future__ import annotations

import fnmatch
import json
import math
from pathlib import Path
from typing import Any

REFERENCE = Path(__file__).with_name("arducopter_4_5_6.json")
POSITION_TOL_M = 0.2
YAW_TOL_DEG = 5.0

#: observation key (a glob) -> why the emulator answers otherwise
KNOWN_DIFFERENCES: dict[str, str] = {
    "param.value.FS_GCS_ENABLE": "the fleet's GCS failsafe is on by default (autopilot."
                                 "gcs_timeout_s 5 s, acting by LAND: 5); ArduCopter's is off",
    "param.value.FENCE_*": "the fleet's geofence runs by default (a 500 m circle, 120 m up, "
                           "LAND on a breach); ArduCopter's is off (the SITL's copter.parm "
                           "sets FENCE_RADIUS 150), with polygons it does not emulate",
    "param.value.WPNAV_SPEED": "5 m/s, the emulator's flight controller's limit; ArduCopter "
                               "10 m/s",
    "param.set_out_of_range.*": "a value the emulator cannot honour is refused (PARAM_ERROR, "
                                "the whole reason in STATUSTEXT, the old value again); "
                                "ArduCopter stores any value",
    "param.read_unknown.answered": "an unknown name gets PARAM_ERROR; ArduCopter stays silent",
    "ftp.opcode": "no files: MAVFTP gets a NAK at once so a GCS falls back to the parameter "
                  "protocol; ArduCopter serves its files",
    "mavsdk.param.out_of_range": "as param.set_out_of_range: MAVSDK sees the refusal",
    "mavproxy.params_received_by": "the parameter protocol (the emulator's 24) instead of "
                                   "MAVFTP (ArduCopter's 1390)",
}


def known(key: str) -> str | None:
    for pattern, reason in KNOWN_DIFFERENCES.items():
        if fnmatch.fnmatchcase(key, pattern):
            return reason
    return None


def _close(key: str, a: Any, b: Any) -> bool:
    if key.startswith(("pos.", "move.")):
        return a is not None and b is not None and math.dist(a, b) <= POSITION_TOL_M
    if key.startswith("yaw."):
        return a is not None and b is not None and \
            abs(math.remainder(a - b, 360.0)) <= YAW_TOL_DEG
    if key.startswith("height."):
        return a is not None and b is not None and abs(a - b) <= POSITION_TOL_M
    return a == b


def compare(got: dict[str, Any], ref: dict[str, Any]) -> list[str]:
    """Every difference between the emulator's observations and ArduCopter's that is not a
    known one, as text. Both are compared as the recording stores them (tuples as lists)."""
    got, ref = json.loads(json.dumps(got)), json.loads(json.dumps(ref))
    out = []
    for key in sorted(set(ref) | set(got)):
        if key.startswith("answered."):  # only what ArduCopter answers must be answered
            if ref.get(key) and got.get(key) is False:
                out.append(f"{key}: ArduCopter answers it, the emulator does not")
            continue
        if key not in got or key not in ref:
            out.append(f"{key}: only on {'the emulator' if key in got else 'ArduCopter'}")
        elif not _close(key, got[key], ref[key]) and known(key) is None:
            out.append(f"{key}: emulator {got[key]!r}, ArduCopter {ref[key]!r}")
    return out


def known_differences(got: dict[str, Any], ref: dict[str, Any]) -> list[str]:
    """The observations that differ as `KNOWN_DIFFERENCES` says they do."""
    return sorted(k for k in set(got) & set(ref)
                  if not k.startswith("answered.") and not _close(k, got[k], ref[k])
                  and known(k) is not None)


def gaps(got: dict[str, Any], ref: dict[str, Any]) -> dict[str, float]:
    """How far apart each position, move or height (m) and heading (deg) observed on both
    is: the measured numbers docs/AUTOPILOT.md quotes."""
    out: dict[str, float] = {}
    for key in sorted(set(got) & set(ref)):
        a, b = got[key], ref[key]
        if a is None or b is None:
            continue
        if key.startswith(("pos.", "move.")):
            out[key] = round(math.dist(a, b), 3)
        elif key.startswith("height."):
            out[key] = round(abs(a - b), 3)
        elif key.startswith("yaw."):
            out[key] = round(abs(math.remainder(a - b, 360.0)), 1)
    return out


# a request's type -> the answer types that count (COMMAND_* also match the command)
_ANSWERS = {
    "COMMAND_LONG": ("COMMAND_ACK",), "COMMAND_INT": ("COMMAND_ACK",),
    "SET_MODE": ("COMMAND_ACK",),
    "PARAM_REQUEST_READ": ("PARAM_VALUE", "PARAM_ERROR"),
    "PARAM_REQUEST_LIST": ("PARAM_VALUE",), "PARAM_SET": ("PARAM_VALUE", "PARAM_ERROR"),
    "MISSION_COUNT": ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"),
    "MISSION_ITEM": ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"),
    "MISSION_ITEM_INT": ("MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"),
    "MISSION_REQUEST_LIST": ("MISSION_COUNT",),
    "MISSION_REQUEST": ("MISSION_ITEM", "MISSION_ITEM_INT", "MISSION_ACK"),
    "MISSION_REQUEST_INT": ("MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK"),
    "MISSION_CLEAR_ALL": ("MISSION_ACK",), "MISSION_SET_CURRENT": ("MISSION_CURRENT",),
    "FILE_TRANSFER_PROTOCOL": ("FILE_TRANSFER_PROTOCOL",), "TIMESYNC": ("TIMESYNC",),
    "AUTOPILOT_VERSION_REQUEST": ("AUTOPILOT_VERSION",),
}
ANSWER_WINDOW_S = 1.5


def answered(records: list[Any]) -> dict[str, bool]:
    """Each kind of request a client sent (``answered.<type>[:<command>]``, the relay's own
    left out) and whether the vehicle answered one of them within `ANSWER_WINDOW_S`."""
    out: dict[str, bool] = {}
    for i, r in enumerate(records):
        m = r.msg
        kind = m.get_type()
        if not r.up or kind not in _ANSWERS or m.get_srcSystem() == 254:
            continue
        if kind == "TIMESYNC" and m.tc1 != 0:
            continue  # an answer to the vehicle's own TIMESYNC
        cmd = getattr(m, "command", None) if kind.startswith("COMMAND") else None
        key = f"answered.{kind}" + (f":{cmd}" if cmd is not None else "")
        hit = False
        for a in records[i + 1:]:
            if a.t - r.t > ANSWER_WINDOW_S:
                break
            if a.up or a.msg.get_type() not in _ANSWERS[kind]:
                continue
            if cmd is not None and a.msg.command != cmd:
                continue
            if kind == "SET_MODE" and a.msg.command not in (11, 176):
                continue
            hit = True
            break
        out[key] = out.get(key, False) or hit
    return out


def load_reference(session: str) -> dict[str, Any]:
    data = json.loads(REFERENCE.read_text())
    return data["sessions"][session]


def save_reference(session: str, obs: dict[str, Any]) -> None:
    data = json.loads(REFERENCE.read_text()) if REFERENCE.exists() else {
        "autopilot": "ArduCopter 4.5.6 SITL (--model +, copter.parm, home 43,10,0,0)",
        "sessions": {}}
    data["sessions"][session] = obs
    REFERENCE.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
