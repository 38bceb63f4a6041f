"""Scripted MAVSDK-Python sessions (its sync API): telemetry and parameters; action and
offboard; a MissionRaw mission. Results are MAVSDK's own result names; positions come from
the relay's record, as in the pymavlink sessions.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from conformance_pymavlink import M_PER_DEG, offset_latlon
from conformance_targets import Target, ned, rel, settle

try:
    import mavsdk
    from mavsdk.plugins.action import Action, ActionError
    from mavsdk.plugins.mission_raw import MissionItem, MissionRaw, MissionRawError
    from mavsdk.plugins.offboard import Offboard, OffboardError, PositionNedYaw, VelocityNedYaw
    from mavsdk.plugins.param import Param, ParamError
    from mavsdk.plugins.telemetry import Telemetry
except ImportError:  # the dev extras install it; the tests skip without it
    mavsdk = None


def _wait(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        if cond():
            return
        time.sleep(0.1)
    raise AssertionError(f"MAVSDK: {what} not within {timeout_s} s")


@contextmanager
def connected(target: Target) -> Iterator[Any]:
    cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
    with mavsdk.Mavsdk(cfg) as m:
        url = target.url.replace("udpout:", "udpout://")
        assert m.add_any_connection(url) == mavsdk.ConnectionResult.SUCCESS
        system = m.first_autopilot(30.0)
        assert system is not None, f"MAVSDK found no autopilot on {target.name}"
        tel = Telemetry(system)  # ArduPilot streams little until asked (REFERENCE 5)
        for rate in (tel.set_rate_health, tel.set_rate_position, tel.set_rate_home):
            rate(2.0)
        yield system


def _result(fn: Callable[[], Any]) -> str:
    try:
        fn()
    except (ActionError, ParamError, MissionRawError, OffboardError) as e:
        return e.result.name
    return "SUCCESS"


def _take_off(target: Target, tel: Any, act: Any, obs: dict[str, Any]) -> tuple[tuple, Any]:
    """Armable, arm, take off to 5 m, settle: (where it started, its home)."""
    _wait(lambda: tel.health().is_armable, 90.0, "armable")
    start, home = ned(target), tel.home()
    act.set_takeoff_altitude(5.0)
    obs["mavsdk.action.arm"] = _result(act.arm)
    obs["mavsdk.action.takeoff"] = _result(act.takeoff)
    _wait(lambda: tel.position().relative_altitude_m > 4.7, 30.0, "5 m")
    settle(target, 1.0, 20.0)
    return start, home


def params_session(target: Target) -> dict[str, Any]:
    """Telemetry health on the ground and the parameter plugin's typed access."""
    obs: dict[str, Any] = {}
    with connected(target) as system:
        tel, par = Telemetry(system), Param(system)
        _wait(lambda: tel.health().is_home_position_ok and tel.health().is_global_position_ok,
              60.0, "a healthy position and home")
        h = tel.health()
        obs["mavsdk.health"] = [h.is_global_position_ok, h.is_home_position_ok,
                                h.is_local_position_ok]
        obs["mavsdk.armed"] = tel.armed()
        obs["mavsdk.flight_mode.start"] = tel.flight_mode().name
        obs["mavsdk.param.get_int.RTL_ALT"] = par.get_param_int("RTL_ALT")
        obs["mavsdk.param.get_float.GUID_TIMEOUT"] = round(par.get_param_float("GUID_TIMEOUT"), 3)
        obs["mavsdk.param.get_int.SYSID_THISMAV"] = par.get_param_int("SYSID_THISMAV")
        obs["mavsdk.param.get_float.RTL_ALT"] = _result(lambda: par.get_param_float("RTL_ALT"))
        obs["mavsdk.param.set_int.RTL_ALT"] = _result(lambda: par.set_param_int("RTL_ALT", 700))
        obs["mavsdk.param.after_set.RTL_ALT"] = par.get_param_int("RTL_ALT")
        obs["mavsdk.param.set_float.WPNAV_SPEED_UP"] = _result(
            lambda: par.set_param_float("WPNAV_SPEED_UP", 200.0))
        obs["mavsdk.param.out_of_range"] = _result(lambda: par.set_param_int("RTL_ALT", 999999))
        par.set_param_int("RTL_ALT", 1500)
        par.set_param_float("WPNAV_SPEED_UP", 250.0)
    return obs


def action_session(target: Target) -> dict[str, Any]:
    """Arm, takeoff, goto_location, hold, offboard position and velocity, RTL."""
    obs: dict[str, Any] = {}
    with connected(target) as system:
        tel, act, off = Telemetry(system), Action(system), Offboard(system)
        start, home = _take_off(target, tel, act, obs)
        obs["pos.mavsdk.takeoff"] = rel(start, ned(target))
        obs["mavsdk.flight_mode.after_takeoff"] = tel.flight_mode().name
        lat, lon = offset_latlon(home.latitude_deg, home.longitude_deg, 5.0, 3.0)
        amsl = home.absolute_altitude_m + 6.0
        obs["mavsdk.action.goto_location"] = _result(
            lambda: act.goto_location(lat / 1e7, lon / 1e7, amsl, 0.0))
        settle(target, 2.0, 30.0)
        obs["pos.mavsdk.goto_5N_3E_6m"] = rel(start, ned(target))
        obs["mavsdk.action.hold"] = _result(act.hold)
        time.sleep(1.0)
        obs["mavsdk.flight_mode.hold"] = tel.flight_mode().name
        here = ned(target)
        off.set_position_ned(PositionNedYaw(here[0] - 4.0, here[1], here[2], 0.0))
        obs["mavsdk.offboard.start"] = _result(off.start)
        settle(target, 2.0, 30.0)
        obs["mavsdk.flight_mode.offboard"] = tel.flight_mode().name
        obs["pos.mavsdk.offboard_position_4S"] = rel(start, ned(target))
        off.set_velocity_ned(VelocityNedYaw(0.0, -1.0, 0.0, 0.0))
        target.sleep(2.0)  # 2 m west
        off.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        settle(target, 1.0, 20.0)
        obs["pos.mavsdk.offboard_velocity_west"] = rel(start, ned(target))
        obs["mavsdk.offboard.stop"] = _result(off.stop)
        time.sleep(1.0)
        obs["mavsdk.flight_mode.after_offboard"] = tel.flight_mode().name
        Param(system).set_param_int("RTL_ALT", 600)  # (MAVSDK's own RTL call names RTL_ALT_M)
        obs["mavsdk.action.return_to_launch"] = _result(act.return_to_launch)
        _wait(lambda: tel.flight_mode().name == "RETURN_TO_LAUNCH", 5.0, "RTL")
        _wait(lambda: not tel.armed(), 120.0, "landed and disarmed")
        obs["pos.mavsdk.rtl_landed"] = rel(start, ned(target))
        Param(system).set_param_int("RTL_ALT", 1500)
    return obs


def mission_session(target: Target) -> dict[str, Any]:
    """MissionRaw: upload, download, start (from GUIDED in the air), progress, clear."""
    obs: dict[str, Any] = {}
    with connected(target) as system:
        tel, act, mis = Telemetry(system), Action(system), MissionRaw(system)
        _wait(lambda: tel.health().is_armable, 90.0, "armable")
        home = tel.home()
        lat0, lon0 = home.latitude_deg, home.longitude_deg
        wp = offset_latlon(lat0, lon0, 8.0, 0.0)
        lo = offset_latlon(lat0, lon0, 8.0, 6.0)
        here = (round(lat0 * 1e7), round(lon0 * 1e7))
        items = [MissionItem(0, 0, 16, 0, 1, 0, 0, 0, 0, *here, 0.0, 0),  # home (ArduPilot)
                 MissionItem(1, 6, 22, 1, 1, 0, 0, 0, math.nan, 0, 0, 5.0, 0),
                 MissionItem(2, 6, 16, 0, 1, 0, 0, 0, math.nan, wp[0], wp[1], 6.0, 0),
                 MissionItem(3, 6, 19, 0, 1, 2.0, 0, 0, 0, lo[0], lo[1], 6.0, 0),
                 MissionItem(4, 6, 21, 0, 1, 0, 0, 0, math.nan, lo[0], lo[1], 0.0, 0)]
        obs["mavsdk.mission.upload"] = _result(lambda: mis.upload_mission(items))
        got = mis.download_mission()
        obs["mavsdk.mission.download"] = [[it.command, it.frame, round(it.z, 2)]
                                          for it in got[1:]]
        start, _home = _take_off(target, tel, act, {})
        obs["mavsdk.mission.start"] = _result(mis.start_mission)
        _wait(lambda: tel.flight_mode().name == "MISSION", 5.0, "AUTO")
        seen = set()
        t0 = time.monotonic()
        while tel.armed() and time.monotonic() - t0 < 120.0:
            p = mis.mission_progress()
            seen.add((p.current, p.total))
            time.sleep(0.2)
        obs["mavsdk.mission.progress_seen"] = sorted(seen)[-1:]
        obs["mavsdk.mission.finished"] = bool(mis.is_mission_finished())
        obs["pos.mavsdk.mission_landed"] = rel(start, ned(target))
        obs["mavsdk.mission.clear"] = _result(mis.clear_mission)
        obs["mavsdk.mission.after_clear"] = len(mis.download_mission())
    return obs


__all__ = ["M_PER_DEG", "action_session", "mission_session", "params_session"]
