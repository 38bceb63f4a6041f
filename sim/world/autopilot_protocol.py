"""The one statement of what the emulated autopilot answers: every MAVLink message it acts on
and every command it implements, with what it answers, the messages it streams, and (through
sim/world/autopilot_params.py) its parameters. The emulator dispatches from these tables (a
message here is handled by ``_on_<name>``, a command by ``_cmd_<name>``; anything else is
ignored, or for a command answered UNSUPPORTED), and docs/AUTOPILOT.md's protocol section is
:func:`reference_markdown`, checked by a test.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as _m

__all__ = ["COMMANDS", "MESSAGES", "ON_REQUEST", "STREAMED", "STREAM_GROUPS",
           "reference_markdown"]

#: received message -> what the vehicle does and answers (as ArduCopter 4.5, unless stated)
MESSAGES: dict[str, str] = {
    "HEARTBEAT": "from a MAV_TYPE_GCS: feeds the GCS failsafe (FS_GCS_*); no answer",
    "SET_MODE": "custom mode (ArduCopter numbers); a COMMAND_ACK whose command is SET_MODE's "
                "message id (11), as ArduPilot answers it",
    "COMMAND_LONG": "the commands below; COMMAND_ACK always (UNSUPPORTED for any other)",
    "COMMAND_INT": "the commands below (DO_REPOSITION only this way); COMMAND_ACK always",
    "SET_POSITION_TARGET_LOCAL_NED": "GUIDED only (else dropped, as ArduCopter): frames 1, 7, "
                                     "8, 9, masks as ArduCopter reads them; another frame or "
                                     "mask stops the vehicle (plus a STATUSTEXT); no answer",
    "SET_POSITION_TARGET_GLOBAL_INT": "GUIDED only: frames 0, 3, 5, 6, 10, 11 (altitude above "
                                      "sea level, home, terrain); else as above",
    "SET_ATTITUDE_TARGET": "not emulated: STATUSTEXT refusal, counted",
    "MISSION_COUNT": "upload: MISSION_REQUEST for each item, then MISSION_ACK",
    "MISSION_ITEM_INT": "an upload's item (next MISSION_REQUEST or MISSION_ACK); current = 2: "
                        "GUIDED fly-to, current = 3: GUIDED altitude change, MISSION_ACK "
                        "ACCEPTED (ERROR outside GUIDED)",
    "MISSION_ITEM": "as MISSION_ITEM_INT (degrees as floats)",
    "MISSION_REQUEST_LIST": "MISSION_COUNT (fence and rally: 0)",
    "MISSION_REQUEST_INT": "MISSION_ITEM_INT of that seq (0: home)",
    "MISSION_REQUEST": "MISSION_ITEM of that seq",
    "MISSION_CLEAR_ALL": "MISSION_ACK ACCEPTED",
    "MISSION_SET_CURRENT": "MISSION_CURRENT (AUTO goes on from there)",
    "MISSION_ACK": "ends a download; no answer",
    "PARAM_REQUEST_LIST": "PARAM_VALUE of every parameter",
    "PARAM_REQUEST_READ": "PARAM_VALUE (by name or index); PARAM_ERROR DOES_NOT_EXIST for "
                          "another (ArduCopter: silence)",
    "PARAM_SET": "PARAM_VALUE with the value it has; a value it cannot honour is refused: "
                 "PARAM_ERROR and the whole reason in STATUSTEXT first (ArduCopter stores "
                 "any value)",
    "REQUEST_DATA_STREAM": "the group's messages at that rate (0: off); no answer",
    "FILE_TRANSFER_PROTOCOL": "NAK at once (no files), so MAVFTP falls back",
    "AUTOPILOT_VERSION_REQUEST": "AUTOPILOT_VERSION",
    "TIMESYNC": "TIMESYNC (tc1 = its time, ts1 echoed)",
}

#: command id -> (name without MAV_CMD_, what it does and the COMMAND_ACK result)
COMMANDS: dict[int, tuple[str, str]] = {
    _m.MAV_CMD_COMPONENT_ARM_DISARM: (
        "COMPONENT_ARM_DISARM", "arm in STABILIZE, GUIDED, LOITER, BRAKE (21196 forces), else "
        "FAILED; disarm in flight only with 21196 (DENIED)"),
    _m.MAV_CMD_DO_SET_MODE: ("DO_SET_MODE", "custom mode; unknown FAILED; armed, AUTO FAILED "
                                            "without a mission or, on the ground, without a "
                                            "takeoff item first (disarmed: any mode, as "
                                            "ArduCopter)"),
    _m.MAV_CMD_NAV_TAKEOFF: ("NAV_TAKEOFF", "param7 m above the surface; GUIDED, armed, landed "
                                            "(else FAILED); climbs at WPNAV_SPEED_UP"),
    _m.MAV_CMD_NAV_LAND: ("NAV_LAND", "LAND"),
    _m.MAV_CMD_NAV_RETURN_TO_LAUNCH: ("NAV_RETURN_TO_LAUNCH", "RTL"),
    _m.MAV_CMD_MISSION_START: ("MISSION_START", "AUTO (FAILED as DO_SET_MODE AUTO would be)"),
    _m.MAV_CMD_DO_SET_MISSION_CURRENT: ("DO_SET_MISSION_CURRENT", "the current item; DENIED "
                                                                  "outside the mission"),
    _m.MAV_CMD_DO_REPOSITION: ("DO_REPOSITION", "COMMAND_INT, global frame: GUIDED fly-to "
                                                "(flag 1 switches to GUIDED, else DENIED "
                                                "outside it); lat/lon 0, relative alt 0, a "
                                                "local frame: DENIED; COMMAND_LONG: "
                                                "UNSUPPORTED"),
    _m.MAV_CMD_DO_CHANGE_SPEED: ("DO_CHANGE_SPEED", "param2 m/s horizontal speed in GUIDED, "
                                                    "AUTO, RTL; FAILED elsewhere"),
    _m.MAV_CMD_CONDITION_YAW: ("CONDITION_YAW", "heading param1 deg (param4 1: relative, "
                                                "param3 -1 counter-clockwise) in GUIDED, AUTO"),
    _m.MAV_CMD_DO_SET_HOME: ("DO_SET_HOME", "param1 1: here, else param5-7; HOME_POSITION"),
    _m.MAV_CMD_DO_FENCE_ENABLE: ("DO_FENCE_ENABLE", "FENCE_ENABLE = param1 (0, 1)"),
    _m.MAV_CMD_REQUEST_MESSAGE: ("REQUEST_MESSAGE", "that message now; FAILED for one it does "
                                                    "not produce"),
    _m.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: ("REQUEST_AUTOPILOT_CAPABILITIES",
                                                "AUTOPILOT_VERSION"),
    _m.MAV_CMD_GET_HOME_POSITION: ("GET_HOME_POSITION", "HOME_POSITION"),
    _m.MAV_CMD_SET_MESSAGE_INTERVAL: ("SET_MESSAGE_INTERVAL", "a streamed message's interval "
                                                              "(>= 20 ms; -1 stops, 0 "
                                                              "default); DENIED for another"),
    _m.MAV_CMD_GET_MESSAGE_INTERVAL: ("GET_MESSAGE_INTERVAL", "MESSAGE_INTERVAL"),
}

#: streamed messages (default: `autopilot.telemetry_hz`; GPS_RAW_INT 5 Hz, HOME_POSITION and
#: MISSION_CURRENT 1 Hz; EKF_STATUS_REPORT and BATTERY_STATUS only when asked), by name
STREAMED: dict[str, int] = {
    "SYS_STATUS": _m.MAVLINK_MSG_ID_SYS_STATUS,
    "ATTITUDE": _m.MAVLINK_MSG_ID_ATTITUDE,
    "LOCAL_POSITION_NED": _m.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "GLOBAL_POSITION_INT": _m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "EXTENDED_SYS_STATE": _m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "GPS_RAW_INT": _m.MAVLINK_MSG_ID_GPS_RAW_INT,
    "HOME_POSITION": _m.MAVLINK_MSG_ID_HOME_POSITION,
    "MISSION_CURRENT": _m.MAVLINK_MSG_ID_MISSION_CURRENT,
    "EKF_STATUS_REPORT": _m.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
    "BATTERY_STATUS": _m.MAVLINK_MSG_ID_BATTERY_STATUS,
}
#: streamed only once a ground station asks (MAVSDK's health and battery do)
ON_REQUEST = (_m.MAVLINK_MSG_ID_EKF_STATUS_REPORT, _m.MAVLINK_MSG_ID_BATTERY_STATUS)

#: REQUEST_DATA_STREAM's groups -> the streamed messages ArduCopter puts in them
STREAM_GROUPS: dict[int, tuple[int, ...]] = {
    _m.MAV_DATA_STREAM_ALL: tuple(STREAMED.values()),
    _m.MAV_DATA_STREAM_RAW_SENSORS: (),
    _m.MAV_DATA_STREAM_EXTENDED_STATUS: (_m.MAVLINK_MSG_ID_SYS_STATUS,
                                         _m.MAVLINK_MSG_ID_GPS_RAW_INT,
                                         _m.MAVLINK_MSG_ID_MISSION_CURRENT),
    _m.MAV_DATA_STREAM_POSITION: (_m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                                  _m.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    _m.MAV_DATA_STREAM_EXTRA1: (_m.MAVLINK_MSG_ID_ATTITUDE,),
    _m.MAV_DATA_STREAM_EXTRA2: (),
    _m.MAV_DATA_STREAM_EXTRA3: (_m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                                _m.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
                                _m.MAVLINK_MSG_ID_BATTERY_STATUS),
}


def reference_markdown() -> str:
    """docs/AUTOPILOT.md's protocol section: received messages, commands, streams and the
    parameter table (with the default config's initial values)."""
    from agents.config import AutopilotCfg
    from sim.world.autopilot_params import ParamTable

    out = ["Generated from `sim/world/autopilot_protocol.py` and `sim/world/autopilot_params.py`"
           " by `python -m sim.cli.docgen`; do not edit by hand.", "",
           "| received | what it does, what it answers |", "|---|---|"]
    out += [f"| {name} | {text} |" for name, text in MESSAGES.items()]
    out += ["", "| command | id | what it does, COMMAND_ACK |", "|---|---|---|"]
    out += [f"| MAV_CMD_{name} | {cid} | {text} |" for cid, (name, text) in COMMANDS.items()]
    out += ["", "Streamed: " + ", ".join(STREAMED) + " (each at `autopilot.telemetry_hz`, but "
            "GPS_RAW_INT 5 Hz, HOME_POSITION and MISSION_CURRENT 1 Hz, EKF_STATUS_REPORT and "
            "BATTERY_STATUS only once asked for), HEARTBEAT at "
            "`autopilot.heartbeat_hz`; sent when due: COMMAND_ACK, PARAM_VALUE, PARAM_ERROR, "
            "MISSION_REQUEST, MISSION_COUNT, MISSION_ITEM(_INT), MISSION_ACK, "
            "MISSION_ITEM_REACHED, MISSION_CURRENT, STATUSTEXT (long texts in MAVLink 2 "
            "chunks), HOME_POSITION, AUTOPILOT_VERSION, MESSAGE_INTERVAL, "
            "FILE_TRANSFER_PROTOCOL, TIMESYNC.", "",
            "| parameter | type | unit | initial | allowed | what the emulator does |",
            "|---|---|---|---|---|---|"]
    for name, typ, unit, value, rule, doc in ParamTable(AutopilotCfg(), 1).describe():
        out.append(f"| {name} | {typ} | {unit} | {value} | {rule} | {doc} |")
    return "\n".join(out) + "\n"
