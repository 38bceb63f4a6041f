"""The emulated autopilot's parameter table: ArduCopter's names and types, ranges cut to what
the emulator honours, the config as initial values, refusals with the whole reason."""

from __future__ import annotations

import math

import pytest

from agents.config import AutopilotCfg
from bridge.mavlink.params import INT8, INT16, INT32, REAL32
from sim.world.autopilot_params import (
    MAV_PARAM_ERROR_DOES_NOT_EXIST,
    MAV_PARAM_ERROR_READ_ONLY,
    MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE,
    ParamTable,
)
from sim.world.flightcontrol import ControlGains

# types as a real ArduCopter 4.5.6 SITL reports them (PARAM_VALUE.param_type)
ARDUCOPTER_TYPES = {
    "ARMING_CHECK": INT32, "DISARM_DELAY": INT8, "FENCE_ACTION": INT8,
    "FENCE_ALT_MAX": REAL32, "FENCE_ENABLE": INT8, "FENCE_RADIUS": REAL32, "FENCE_TYPE": INT8,
    "FS_GCS_ENABLE": INT8, "FS_GCS_TIMEOUT": REAL32, "GUID_TIMEOUT": REAL32,
    "LAND_ALT_LOW": INT16, "LAND_SPEED": INT16, "RTL_ALT": INT32, "RTL_CONE_SLOPE": REAL32,
    "RTL_LOIT_TIME": INT32, "RTL_SPEED": INT16, "SYSID_THISMAV": INT16,
    "WPNAV_ACCEL": REAL32, "WPNAV_ACCEL_Z": REAL32, "WPNAV_RADIUS": REAL32,
    "WPNAV_SPEED": REAL32, "WPNAV_SPEED_DN": REAL32, "WPNAV_SPEED_UP": REAL32,
    "WP_YAW_BEHAVIOR": INT8,
}


def test_names_and_types_are_arducopters_and_the_config_gives_the_values() -> None:
    t = ParamTable(AutopilotCfg(rtl_alt_m=6.0, land_speed_mps=0.7), sysid=3)
    assert {n: t.ptype(n) for n in t.names} == ARDUCOPTER_TYPES
    assert t.names == sorted(t.names) and t.count == len(ARDUCOPTER_TYPES)
    assert t.value("RTL_ALT") == 600 and t.rtl_alt_m == pytest.approx(6.0)  # cm, INT32
    assert t.value("LAND_SPEED") == 70 and t.land_speed_mps == pytest.approx(0.7)
    assert t.value("SYSID_THISMAV") == 3
    assert t.value("GUID_TIMEOUT") == 3.0 and t.value("WPNAV_SPEED_UP") == 250  # ArduCopter's
    # the default config's fence and GCS failsafe are on, acting by LAND
    assert t.value("FENCE_ENABLE") == 1 and t.value("FENCE_TYPE") == 3
    assert t.value("FENCE_ACTION") == 2 and t.value("FS_GCS_ENABLE") == 5
    assert (t.fence_radius_m, t.fence_alt_max_m, t.gcs_timeout_s) == (500.0, 120.0, 5.0)


def test_config_off_is_the_enable_parameter_off() -> None:
    t = ParamTable(AutopilotCfg(gcs_timeout_s=0.0, fence_radius_m=0.0, fence_alt_max_m=0.0), 1)
    assert t.value("FS_GCS_ENABLE") == 0 and t.gcs_timeout_s == 0.0
    assert t.value("FS_GCS_TIMEOUT") == 5.0  # ArduCopter's default shown, not used
    assert t.value("FENCE_ENABLE") == 0 and not t.fence_enabled
    assert t.fence_radius_m == 0.0 and t.fence_alt_max_m == 0.0
    assert t.set("FS_GCS_ENABLE", 1).ok and t.gcs_timeout_s == 5.0 and t.gcs_action_rtl
    assert t.set("FENCE_ENABLE", 1).ok and t.set("FENCE_TYPE", 2).ok
    assert t.fence_radius_m == 150.0 and t.fence_alt_max_m == 0.0  # circle only


def test_a_value_it_cannot_honour_is_refused_with_the_whole_reason() -> None:
    t = ParamTable(AutopilotCfg(), 1)
    res = t.set("RTL_ALT", 999999)
    assert res.error == MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE and t.value("RTL_ALT") == 1500
    assert "RTL_ALT 999999 refused: allowed [100, 50000] cm (INT32)" in res.text
    assert len(res.text) > 50  # the whole reason, not cut at one STATUSTEXT
    res = t.set("FS_GCS_ENABLE", 2)
    assert res.error == MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE and "one of 0, 1, 5" in res.text
    assert t.set("NO_SUCH", 1).error == MAV_PARAM_ERROR_DOES_NOT_EXIST
    assert t.set("SYSID_THISMAV", 9).error == MAV_PARAM_ERROR_READ_ONLY
    assert t.set("SYSID_THISMAV", 1).ok  # its own value is no change
    assert t.set("GUID_TIMEOUT", math.nan).error == MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
    assert t.set("RTL_ALT", 600.4).ok and t.value("RTL_ALT") == 600  # integer types round
    assert t.set("RTL_SPEED", 0).ok and t.rtl_speed_mps == t.wp_speed_mps


def test_speed_ranges_stop_at_the_flight_controllers_limits() -> None:
    t = ParamTable(AutopilotCfg(), 1, ControlGains(max_vel_xy=4.0))
    assert t.specs["WPNAV_SPEED"].hi == 400 and t.value("WPNAV_SPEED") == 400
    assert not t.set("WPNAV_SPEED", 1000).ok  # ArduCopter's default: more than it can fly
    assert t.set("WPNAV_SPEED", 250).ok and t.wp_speed_mps == 2.5
    assert t.specs["WPNAV_SPEED_DN"].hi == 200  # the default controller's 2 m/s descent


def test_describe_lists_every_parameter_once() -> None:
    rows = ParamTable(AutopilotCfg(), 1).describe()
    assert [r[0] for r in rows] == sorted(ARDUCOPTER_TYPES)
    assert all(r[4] and r[5] for r in rows)  # an allowed rule and a meaning each
