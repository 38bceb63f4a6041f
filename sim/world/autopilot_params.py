"""The emulated autopilot's parameters: ArduCopter's names, types, units and ranges for every
knob the emulator honours, their values, and the refusal of a value it cannot honour. Pure.

A parameter is stored in ArduCopter's own unit (RTL_ALT in cm as an INT32, LAND_SPEED in cm/s
as an INT16, ...); the properties at the end give the emulator its knobs in SI units, with the
enable parameters applied (a failsafe or fence that is off reads as 0). Initial values come from
the `autopilot` config section where it has the knob (its "0: off" becomes the enable
parameter 0 and ArduCopter's default value), else ArduCopter 4.5's defaults. The allowed range
of a value is ArduCopter's documented range, cut to what the emulator can honour: the config
field's range and the flight controller's limits (a WPNAV_SPEED above the controller's 5 m/s
would not be flown). Unlike ArduCopter, which stores any value it is sent, a value outside that
range is refused and the parameter keeps its value (:meth:`ParamTable.set`).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from agents.config import AutopilotCfg
from bridge.mavlink.params import INT8, INT16, INT32, REAL32, TYPE_NAMES, integer_range
from sim.world.flightcontrol import ControlGains

__all__ = ["MAV_PARAM_ERROR_DOES_NOT_EXIST", "MAV_PARAM_ERROR_READ_ONLY",
           "MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE", "ParamSpec", "ParamTable", "SetResult"]

MAV_PARAM_ERROR_DOES_NOT_EXIST, MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE = 1, 2
MAV_PARAM_ERROR_READ_ONLY = 5

FS_GCS_OFF, FS_GCS_RTL, FS_GCS_LAND = 0, 1, 5
FENCE_REPORT, FENCE_RTL, FENCE_LAND = 0, 1, 2
FENCE_TYPE_ALT_MAX, FENCE_TYPE_CIRCLE = 1, 2


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: ArduCopter's name, MAV_PARAM_TYPE, unit, allowed range (or choices) and
    what the emulator does with it."""

    name: str
    ptype: int
    unit: str
    lo: float
    hi: float
    doc: str
    choices: tuple[int, ...] | None = None
    read_only: bool = False

    def rule(self) -> str:
        if self.read_only:
            return "read-only"
        if self.choices is not None:
            return "one of " + ", ".join(map(str, self.choices))
        return f"[{_num(self.lo)}, {_num(self.hi)}]"


@dataclass(frozen=True)
class SetResult:
    """What a PARAM_SET did: ``error`` 0 when stored, else a MAV_PARAM_ERROR with ``text``."""

    error: int
    text: str = ""

    @property
    def ok(self) -> bool:
        return self.error == 0


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() else f"{v:g}"


def _field_range(name: str, scale: float) -> tuple[float, float]:
    """The config field's [lo, hi] in the parameter's unit (lo 0 = "off" excluded upstream)."""
    f = next(f for f in dataclasses.fields(AutopilotCfg) if f.name == name)
    lo, hi = f.metadata.get("lo"), f.metadata.get("hi")
    return (-math.inf if lo is None else lo * scale, math.inf if hi is None else hi * scale)


def _cut(ac: tuple[float, float], *others: tuple[float, float]) -> tuple[float, float]:
    lo, hi = ac
    for o_lo, o_hi in others:
        lo, hi = max(lo, o_lo), min(hi, o_hi)
    return lo, hi


def _specs(g: ControlGains) -> list[ParamSpec]:
    """Every parameter, ranges cut to the config fields' and the controller's limits."""
    def cfg(name: str, scale: float, ac: tuple[float, float]) -> tuple[float, float]:
        return _cut(ac, _field_range(name, scale))

    cm = 100.0
    return [
        ParamSpec("ARMING_CHECK", INT32, "bitmask", 0, 2**31 - 1,
                  "kept; the emulator's only arming check is the mode (no pre-arm checks to "
                  "skip)"),
        ParamSpec("DISARM_DELAY", INT8, "s", *cfg("auto_disarm_s", 1.0, (0, 127)),
                  "armed on the ground without taking off this long: disarmed (0: never)"),
        ParamSpec("FENCE_ACTION", INT8, "", 0, 2,
                  "on a breach: 0 report only, 1 RTL, 2 LAND", choices=(0, 1, 2)),
        ParamSpec("FENCE_ALT_MAX", REAL32, "m", *cfg("fence_alt_max_m", 1.0, (10, 1000)),
                  "highest height above home (FENCE_TYPE bit 0)"),
        ParamSpec("FENCE_ENABLE", INT8, "", 0, 1, "the fence is checked (0: off)",
                  choices=(0, 1)),
        ParamSpec("FENCE_RADIUS", REAL32, "m", *cfg("fence_radius_m", 1.0, (30, 10000)),
                  "horizontal distance from home (FENCE_TYPE bit 1)"),
        ParamSpec("FENCE_TYPE", INT8, "bitmask", 0, 3,
                  "bit 0 maximum altitude, bit 1 circle (polygons and the minimum altitude "
                  "are not emulated)", choices=(0, 1, 2, 3)),
        ParamSpec("FS_GCS_ENABLE", INT8, "", 0, 5,
                  "GCS heartbeat loss while armed and flying: 0 nothing, 1 RTL, 5 LAND",
                  choices=(FS_GCS_OFF, FS_GCS_RTL, FS_GCS_LAND)),
        ParamSpec("FS_GCS_TIMEOUT", REAL32, "s", *cfg("gcs_timeout_s", 1.0, (2, 120)),
                  "no GCS heartbeat for this long: the GCS failsafe"),
        ParamSpec("GUID_TIMEOUT", REAL32, "s", 0.1, 5.0,
                  "a GUIDED velocity or acceleration target older than this: the vehicle "
                  "stops and holds (position targets never time out)"),
        ParamSpec("LAND_ALT_LOW", INT16, "cm", 100, 10000,
                  "LAND descends at WPNAV_SPEED_DN above this height, at LAND_SPEED below"),
        ParamSpec("LAND_SPEED", INT16, "cm/s", *cfg("land_speed_mps", cm, (30, 200)),
                  "final descent speed of LAND and RTL"),
        ParamSpec("RTL_ALT", INT32, "cm", *cfg("rtl_alt_m", cm, (30, 300000)),
                  "RTL climbs to this height above home (at least) before returning"),
        ParamSpec("RTL_CONE_SLOPE", REAL32, "", 0.0, 10.0,
                  "near home RTL climbs less: at most slope x distance (below 0.5: off)"),
        ParamSpec("RTL_LOIT_TIME", INT32, "ms", 0, 60000,
                  "RTL hovers above home this long before descending"),
        ParamSpec("RTL_SPEED", INT16, "cm/s", 0, g.max_vel_xy * cm,
                  "RTL's horizontal speed (0: WPNAV_SPEED)"),
        ParamSpec("SYSID_THISMAV", INT16, "", 1, 255,
                  "this vehicle's system id (vehicle index + 1)", read_only=True),
        ParamSpec("WPNAV_ACCEL", REAL32, "cm/s/s", 50, min(500, g.max_acc_xy * cm),
                  "horizontal acceleration of GUIDED position and velocity moves, AUTO, RTL"),
        ParamSpec("WPNAV_ACCEL_Z", REAL32, "cm/s/s", 50, min(500, g.max_acc_z * cm),
                  "vertical acceleration of the same moves"),
        ParamSpec("WPNAV_RADIUS", REAL32, "cm", 5, 1000,
                  "an AUTO waypoint is reached within this distance"),
        ParamSpec("WPNAV_SPEED", REAL32, "cm/s", 20, min(2000, g.max_vel_xy * cm),
                  "horizontal speed of GUIDED position moves, AUTO and RTL (DO_CHANGE_SPEED "
                  "changes it in flight)"),
        ParamSpec("WPNAV_SPEED_DN", REAL32, "cm/s", 10, min(500, g.max_vel_down * cm),
                  "descent speed of the same moves, and of LAND above LAND_ALT_LOW"),
        ParamSpec("WPNAV_SPEED_UP", REAL32, "cm/s", 10, min(1000, g.max_vel_up * cm),
                  "climb speed of the same moves and of NAV_TAKEOFF"),
        ParamSpec("WP_YAW_BEHAVIOR", INT8, "", 0, 3,
                  "yaw when a target gives none: 0 keep, 1 face the direction of travel, 2 "
                  "the same except in RTL, 3 as 1", choices=(0, 1, 2, 3)),
    ]


class ParamTable:
    """The parameters of one vehicle: ``settings`` (the `autopilot` section) and ``gains``
    (its controller's limits) decide initial values and ranges; ``sysid`` is SYSID_THISMAV."""

    def __init__(self, settings: AutopilotCfg, sysid: int,
                 gains: ControlGains | None = None) -> None:
        g = gains or ControlGains()
        self.specs = {p.name: p for p in _specs(g)}
        self.names = sorted(self.specs)
        self._index = {n: i for i, n in enumerate(self.names)}
        s = settings
        self._v: dict[str, float] = {
            "ARMING_CHECK": 1, "DISARM_DELAY": round(s.auto_disarm_s),
            "FENCE_ACTION": FENCE_LAND, "FENCE_ALT_MAX": s.fence_alt_max_m or 100.0,
            "FENCE_ENABLE": int(s.fence_radius_m > 0 or s.fence_alt_max_m > 0),
            "FENCE_RADIUS": s.fence_radius_m or 150.0,
            "FENCE_TYPE": (FENCE_TYPE_ALT_MAX if s.fence_alt_max_m > 0 else 0)
            | (FENCE_TYPE_CIRCLE if s.fence_radius_m > 0 else 0),
            "FS_GCS_ENABLE": FS_GCS_LAND if s.gcs_timeout_s > 0 else FS_GCS_OFF,
            "FS_GCS_TIMEOUT": s.gcs_timeout_s or 5.0, "GUID_TIMEOUT": 3.0,
            "LAND_ALT_LOW": 1000, "LAND_SPEED": round(s.land_speed_mps * 100),
            "RTL_ALT": round(s.rtl_alt_m * 100), "RTL_CONE_SLOPE": 3.0, "RTL_LOIT_TIME": 5000,
            "RTL_SPEED": 0, "SYSID_THISMAV": sysid, "WPNAV_ACCEL": 250.0,
            "WPNAV_ACCEL_Z": 100.0, "WPNAV_RADIUS": 200.0,
            "WPNAV_SPEED": min(1000.0, g.max_vel_xy * 100), "WPNAV_SPEED_DN": 150.0,
            "WPNAV_SPEED_UP": 250.0, "WP_YAW_BEHAVIOR": 2,
        }
        self._v = {k: float(v) for k, v in self._v.items()}
        missing = set(self.specs) ^ set(self._v)
        if missing:
            raise AssertionError(f"parameters without a value or a spec: {sorted(missing)}")

    # ------------------------------------------------------------------ the protocol's view
    @property
    def count(self) -> int:
        return len(self.names)

    def __contains__(self, name: str) -> bool:
        return name in self.specs

    def index(self, name: str) -> int:
        return self._index[name]

    def value(self, name: str) -> float:
        return self._v[name]

    def ptype(self, name: str) -> int:
        return self.specs[name].ptype

    def set(self, name: str, value: float) -> SetResult:
        """Store ``value`` (rounded for integer types) if the emulator can honour it, else
        refuse it with the whole reason and keep the old value."""
        spec = self.specs.get(name)
        if spec is None:
            return SetResult(MAV_PARAM_ERROR_DOES_NOT_EXIST, f"Unknown parameter {name}")
        if spec.read_only:
            if value == self._v[name]:
                return SetResult(0)
            return SetResult(MAV_PARAM_ERROR_READ_ONLY,
                             f"{name} is read-only here ({spec.doc})")
        v = float(value)
        if not math.isfinite(v):
            return SetResult(MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE, f"{name}: {v} is not a number")
        if integer_range(spec.ptype) is not None:
            v = float(round(v))
        ok = v in spec.choices if spec.choices is not None else spec.lo <= v <= spec.hi
        if not ok:
            unit = f" {spec.unit}" if spec.unit and spec.unit != "bitmask" else ""
            return SetResult(MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE,
                             f"{name} {_num(v)} refused: allowed {spec.rule()}{unit} "
                             f"({TYPE_NAMES[spec.ptype]}); {spec.doc}")
        self._v[name] = v
        return SetResult(0)

    def describe(self) -> list[tuple[str, str, str, str, str, str]]:
        """(name, type, unit, initial value, allowed, meaning) of each parameter."""
        return [(n, TYPE_NAMES[self.specs[n].ptype], self.specs[n].unit, _num(self._v[n]),
                 self.specs[n].rule(), self.specs[n].doc) for n in self.names]

    # ------------------------------------------------------------------ the emulator's knobs
    @property
    def guid_timeout_s(self) -> float:
        return self._v["GUID_TIMEOUT"]

    @property
    def gcs_timeout_s(self) -> float:
        """GCS heartbeat timeout, s (0: the failsafe is off)."""
        return self._v["FS_GCS_TIMEOUT"] if self._v["FS_GCS_ENABLE"] != FS_GCS_OFF else 0.0

    @property
    def gcs_action_rtl(self) -> bool:
        return self._v["FS_GCS_ENABLE"] == FS_GCS_RTL

    def _fence_on(self, bit: int) -> bool:
        return bool(self._v["FENCE_ENABLE"]) and bool(int(self._v["FENCE_TYPE"]) & bit)

    @property
    def fence_enabled(self) -> bool:
        return bool(self._v["FENCE_ENABLE"]) and int(self._v["FENCE_TYPE"]) != 0

    @property
    def fence_radius_m(self) -> float:
        """Horizontal fence radius, m (0: not checked)."""
        return self._v["FENCE_RADIUS"] if self._fence_on(FENCE_TYPE_CIRCLE) else 0.0

    @property
    def fence_alt_max_m(self) -> float:
        """Fence height above home, m (0: not checked)."""
        return self._v["FENCE_ALT_MAX"] if self._fence_on(FENCE_TYPE_ALT_MAX) else 0.0

    @property
    def fence_action(self) -> int:
        return int(self._v["FENCE_ACTION"])

    @property
    def land_speed_mps(self) -> float:
        return self._v["LAND_SPEED"] / 100.0

    @property
    def land_alt_low_m(self) -> float:
        return self._v["LAND_ALT_LOW"] / 100.0

    @property
    def rtl_alt_m(self) -> float:
        return self._v["RTL_ALT"] / 100.0

    @property
    def rtl_cone_slope(self) -> float:
        return self._v["RTL_CONE_SLOPE"]

    @property
    def rtl_loiter_s(self) -> float:
        return self._v["RTL_LOIT_TIME"] / 1000.0

    @property
    def rtl_speed_mps(self) -> float:
        return (self._v["RTL_SPEED"] or self._v["WPNAV_SPEED"]) / 100.0

    @property
    def auto_disarm_s(self) -> float:
        return self._v["DISARM_DELAY"]

    @property
    def wp_speed_mps(self) -> float:
        return self._v["WPNAV_SPEED"] / 100.0

    @property
    def wp_speed_up_mps(self) -> float:
        return self._v["WPNAV_SPEED_UP"] / 100.0

    @property
    def wp_speed_down_mps(self) -> float:
        return self._v["WPNAV_SPEED_DN"] / 100.0

    @property
    def wp_accel_mps2(self) -> float:
        return self._v["WPNAV_ACCEL"] / 100.0

    @property
    def wp_accel_z_mps2(self) -> float:
        return self._v["WPNAV_ACCEL_Z"] / 100.0

    @property
    def wp_radius_m(self) -> float:
        return self._v["WPNAV_RADIUS"] / 100.0

    @property
    def wp_yaw_behavior(self) -> int:
        return int(self._v["WP_YAW_BEHAVIOR"])
