"""Unit tests of the MAVLink edge's and the bridge's pure conversions, and of the bridge
section's validation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents import wire
from agents.config import BridgeCfg
from bridge.mavlink.frames import (
    NonFiniteError,
    attitude_enu_to_ned,
    attitude_ned_to_enu,
    enu_to_ned,
    ned_to_enu,
    rotation_enu_flu,
    rotation_ned_frd,
    telemetry_state,
    wrap_pi,
    yaw_enu_to_ned,
    yaw_ned_to_enu,
)
from bridge.mavlink.modes import arducopter_mode_number, mode_name, px4_custom_mode, px4_decode
from bridge.mavlink.targets import (
    MASK_POS,
    MASK_POS_VEL,
    MASK_POS_VEL_ACC,
    MASK_YAW_IGNORE,
    PositionTargetNED,
)
from bridge.setpoints import ProfileError, SetpointProfile, setpoint_to_target, type_mask

# ENU <- NED axis map (also NED <- ENU) and FRD <- FLU body axis map
T = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
B = np.diag([1.0, -1.0, -1.0])


def _sp(pos=(1.0, 2.0, 3.0), vel=(0.1, 0.2, 0.3), acc=(0.01, 0.02, 0.03), yaw=0.3):
    return wire.Setpoint(wire.Header("f1", 0, 0, 0.0), np.array(pos), np.array(vel),
                         np.array(acc), yaw)


def test_enu_ned_vector_map_and_round_trip() -> None:
    v = np.array([1.0, 2.0, 3.0])
    assert np.array_equal(enu_to_ned(v), [2.0, 1.0, -3.0])
    rng = np.random.default_rng(1)
    for _ in range(100):
        x = rng.normal(size=3) * 100
        assert np.allclose(ned_to_enu(enu_to_ned(x)), x)
        assert np.allclose(enu_to_ned(x), T @ x)
    with pytest.raises(ValueError, match="shape"):
        enu_to_ned(np.zeros(4))


def test_yaw_conversion_and_wrapping() -> None:
    assert yaw_enu_to_ned(0.0) == pytest.approx(math.pi / 2)   # facing east = heading 90 deg
    assert yaw_enu_to_ned(math.pi / 2) == pytest.approx(0.0)   # facing north = heading 0
    assert yaw_enu_to_ned(math.pi) == pytest.approx(-math.pi / 2)  # west = heading 270 deg
    assert yaw_enu_to_ned(-math.pi / 2) == pytest.approx(-math.pi)  # south: wrapped to -pi
    for a in np.linspace(-20.0, 20.0, 401):
        w = yaw_enu_to_ned(a)
        assert -math.pi <= w < math.pi
        back = yaw_ned_to_enu(w)
        assert math.isclose(math.cos(back), math.cos(a), abs_tol=1e-9)
        assert math.isclose(math.sin(back), math.sin(a), abs_tol=1e-9)
    assert wrap_pi(math.pi) == -math.pi
    assert wrap_pi(3 * math.pi) == pytest.approx(-math.pi)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(NonFiniteError):
            wrap_pi(bad)


def test_attitude_convention_matches_rotation_matrices() -> None:
    """Project (phi, theta, psi) of FLU in ENU vs MAVLink (roll, pitch, yaw) of FRD in NED:
    the same physical attitude gives R_enu_flu = T R_ned_frd B."""
    rng = np.random.default_rng(2)
    for _ in range(200):
        roll, pitch, yaw = rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), rng.uniform(-4, 4)
        phi, theta, psi = attitude_ned_to_enu(roll, pitch, yaw)
        assert np.allclose(rotation_enu_flu(phi, theta, psi),
                           T @ rotation_ned_frd(roll, pitch, yaw) @ B, atol=1e-12)
        r2, p2, y2 = attitude_enu_to_ned(phi, theta, psi)
        assert (r2, p2) == pytest.approx((roll, pitch))
        assert math.cos(y2 - yaw) == pytest.approx(1.0)


def test_attitude_physical_meaning() -> None:
    # nose up in NED (pitch > 0) is theta < 0 in the project: thrust tilts backwards
    phi, theta, psi = attitude_ned_to_enu(0.0, 0.2, math.pi / 2)  # heading east, nose up
    assert theta == pytest.approx(-0.2) and psi == pytest.approx(0.0)
    thrust_world = rotation_enu_flu(phi, theta, psi) @ [0, 0, 1]
    assert thrust_world[0] < 0  # facing east, nose up: thrust points west
    # roll right (NED roll > 0) tilts thrust to the vehicle's right
    phi, theta, psi = attitude_ned_to_enu(0.2, 0.0, 0.0)  # heading north
    assert rotation_enu_flu(phi, theta, psi) @ [0, 0, 1] @ [1, 0, 0] > 0  # right of north: east


def test_type_masks() -> None:
    assert (MASK_POS, MASK_POS_VEL, MASK_POS_VEL_ACC) == (3576, 3520, 3072)
    assert type_mask("pos", False) == 0x0DF8
    assert type_mask("pos_vel", False) == 0x0DC0
    assert type_mask("pos_vel_acc", False) == 0x0C00
    assert type_mask("pos_vel_acc", True) == 0x0800
    assert type_mask("pos", True) == 0x0DF8 & ~MASK_YAW_IGNORE
    for content in ("pos", "pos_vel", "pos_vel_acc"):
        assert type_mask(content, True) & 0x0800  # yaw rate always ignored
        assert not type_mask(content, True) & 0x0007  # position always used
    with pytest.raises(ProfileError, match="content"):
        type_mask("vel", True)


def test_setpoint_to_target_fields() -> None:
    t = setpoint_to_target(_sp(), SetpointProfile("emulator"), 1234)
    assert t.coordinate_frame == 1 and t.type_mask == 0x0800 and t.time_boot_ms == 1234
    assert (t.x, t.y, t.z) == (2.0, 1.0, -3.0)
    assert (t.vx, t.vy, t.vz) == pytest.approx((0.2, 0.1, -0.3))
    assert (t.afx, t.afy, t.afz) == pytest.approx((0.02, 0.01, -0.03))
    assert t.yaw == pytest.approx(math.pi / 2 - 0.3) and t.yaw_rate == 0.0
    args = t.send_args(3, 1)
    assert args[:5] == (1234, 3, 1, 1, 0x0800) and len(args) == 16
    t = setpoint_to_target(_sp(), SetpointProfile("px4", content="pos", use_yaw=False))
    assert t.type_mask == MASK_POS and (t.vx, t.afx, t.yaw) == (0.0, 0.0, 0.0)


def test_bad_profiles_refused_with_clear_messages() -> None:
    with pytest.raises(ProfileError, match=r"frame 8 \(BODY_NED\).*use 1 \(LOCAL_NED\)"):
        SetpointProfile("px4", frame=8)
    with pytest.raises(ProfileError, match="frame 6"):
        SetpointProfile("ardupilot", frame=6)
    with pytest.raises(ProfileError, match="profile 'inav' not one of"):
        SetpointProfile("inav")
    with pytest.raises(ProfileError, match="content"):
        SetpointProfile("emulator", content="acc")
    with pytest.raises(ProfileError, match="use_yaw"):
        SetpointProfile("emulator", use_yaw=1)  # type: ignore[arg-type]


def test_nonfinite_never_produced() -> None:
    prof = SetpointProfile("emulator")
    for bad in (math.nan, math.inf, -math.inf):
        for field in ("pos", "vel", "acc"):
            kw = {field: (1.0, bad, 0.0)}
            with pytest.raises(NonFiniteError):
                setpoint_to_target(_sp(**kw), prof)
        with pytest.raises(NonFiniteError):
            setpoint_to_target(_sp(yaw=bad), prof)
    with pytest.raises(NonFiniteError):  # finite in float64, infinite as float32
        setpoint_to_target(_sp(pos=(1e39, 0.0, 0.0)), prof)
    with pytest.raises(NonFiniteError):
        PositionTargetNED(0, 1, 0x0800, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                          0.0, 0.0)
    rng = np.random.default_rng(3)
    for _ in range(200):
        sp = _sp(rng.normal(size=3) * 1e3, rng.normal(size=3) * 10, rng.normal(size=3),
                 float(rng.normal() * 10))
        args = setpoint_to_target(sp, prof).send_args(1, 1)
        assert all(math.isfinite(a) for a in args[5:])
    with pytest.raises(NonFiniteError):
        telemetry_state((0.0, 0.0, math.nan), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(NonFiniteError):
        telemetry_state((0.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, math.inf, 0.0))


def test_telemetry_state_round_trip_with_setpoint() -> None:
    """A vehicle at the target's NED position reports the setpoint's ENU position back."""
    sp = _sp(pos=(5.0, -3.0, 10.0), vel=(1.0, 2.0, -0.5), yaw=2.5)
    t = setpoint_to_target(sp, SetpointProfile("emulator"))
    roll, pitch = 0.05, -0.1
    x = telemetry_state((t.x, t.y, t.z), (t.vx, t.vy, t.vz), (roll, pitch, t.yaw))
    assert x.shape == (9,)
    assert np.allclose(x[0:3], sp.pos_m) and np.allclose(x[3:6], sp.vel_mps)
    assert x[6] == pytest.approx(roll) and x[7] == pytest.approx(-pitch)
    assert x[8] == pytest.approx(2.5)
    msg = wire.Telemetry(wire.Header(wire.BRIDGE, 0, 0, 0.0), x, 1, "GUIDED", 1.0)
    wire.validate(msg)


def test_mode_names() -> None:
    assert mode_name("emulator", 4) == "GUIDED"
    assert mode_name("ardupilot", 17) == "BRAKE"
    assert mode_name("ardupilot", 99) == "MODE_99"
    assert arducopter_mode_number("LOITER") == 5
    with pytest.raises(ValueError, match="unknown ArduCopter mode"):
        arducopter_mode_number("OFFBOARD")
    cm = px4_custom_mode(6)
    assert cm == 393216 and px4_decode(cm) == (6, 0) and mode_name("px4", cm) == "OFFBOARD"
    assert mode_name("px4", px4_custom_mode(4, 3)) == "AUTO_LOITER"
    assert mode_name("px4", px4_custom_mode(4, 6)) == "AUTO_LAND"
    for cm in (0, 4, 17, 99, px4_custom_mode(4, 3), px4_custom_mode(9)):
        for ap in ("emulator", "px4"):
            assert wire.NAME_RE.fullmatch(mode_name(ap, cm))


def test_bridge_settings_validation() -> None:
    s = BridgeCfg(base_port=14550)
    assert s.rate_hz == 20.0 and s.stale_s == 0.5
    assert s.urls(3) == ["udpout:127.0.0.1:14550", "udpout:127.0.0.1:14560",
                         "udpout:127.0.0.1:14570"]
    assert BridgeCfg(profile="ardupilot", base_scheme="tcp", base_port=5760).urls(2) == [
        "tcp:127.0.0.1:5760", "tcp:127.0.0.1:5770"]
    assert BridgeCfg(profile="ardupilot").resolved_stale_action() == "brake"
    assert BridgeCfg(profile="px4").resolved_stale_action() == "none"
    with pytest.raises(ValueError,
                       match=r"bridge\.rate_hz: 150\.0 is outside the allowed range \[1\.0, 100"):
        BridgeCfg(rate_hz=150.0)
    with pytest.raises(ValueError, match=r"rate_hz: 0.5 is outside"):
        BridgeCfg(rate_hz=0.5)
    with pytest.raises(ValueError, match=r"stale_s.*finite"):
        BridgeCfg(stale_s=math.nan)
    with pytest.raises(ValueError, match=r"stale_s: 0.0 is outside the allowed range \(0.0"):
        BridgeCfg(stale_s=0.0)
    with pytest.raises(ValueError, match="profile: 'apm' is not one of"):
        BridgeCfg(profile="apm")
    with pytest.raises(ValueError, match=r"bridge\.frame: 8 is not one of 1"):
        BridgeCfg(frame=8)
    with pytest.raises(ValueError, match="stale_action must be 'auto' or 'none' for px4"):
        BridgeCfg(profile="px4", stale_action="brake")
    with pytest.raises(ValueError, match="vehicles"):
        BridgeCfg(vehicles=["serial:/dev/x"])
    with pytest.raises(ValueError, match="2 URLs for 3 followers"):
        BridgeCfg(vehicles=["udpout:127.0.0.1:1", "udpout:127.0.0.1:2"]).urls(3)
    with pytest.raises(ValueError, match="give vehicles"):
        BridgeCfg().urls(1)
    with pytest.raises(ValueError, match="prestream_s"):
        BridgeCfg(prestream_s=1.0)
    with pytest.raises(ValueError, match="component"):
        BridgeCfg(component=0)
    with pytest.raises(ValueError, match="> 65535"):
        BridgeCfg(base_port=65530).urls(2)


# ----------------------------------------------------------------------------- the edge, both ends


def test_the_bridge_contents_are_the_edges_masks() -> None:
    from agents.config import SETPOINT_CONTENTS
    from bridge.mavlink.targets import CONTENT_MASKS, mask_use

    assert tuple(CONTENT_MASKS) == SETPOINT_CONTENTS
    # what the bridge sends, the emulator reads back as the groups it meant
    for content, use_yaw in [(c, y) for c in SETPOINT_CONTENTS for y in (False, True)]:
        use = mask_use(type_mask(content, use_yaw))
        assert use is not None
        assert (use.pos, use.vel, use.acc) == (True, content != "pos", content == "pos_vel_acc")
        assert use.yaw is use_yaw and not use.yaw_rate
    assert mask_use(0x0001) is None  # half the position group ignored
    assert mask_use(0x0200) is None  # force instead of acceleration
    assert mask_use(0x01FF) is None  # nothing used


def test_state_to_ned_and_telemetry_state_are_inverse() -> None:
    from bridge.mavlink.frames import state_to_ned

    rng = np.random.default_rng(5)
    for _ in range(50):
        x = np.concatenate([rng.normal(size=6) * 5, rng.uniform(-1.2, 1.2, 2),
                            rng.uniform(-3, 3, 1)])
        p, v, att = state_to_ned(x)
        back = telemetry_state(tuple(p), tuple(v), att)
        np.testing.assert_allclose(back[:8], x[:8], atol=1e-12)
        assert math.cos(back[8] - x[8]) == pytest.approx(1.0)


def test_the_emulators_modes_come_from_the_edges_table() -> None:
    from sim.world.autopilot import BRAKE, GUIDED, LAND, SUPPORTED_MODES

    assert (GUIDED, LAND, BRAKE) == (4, 9, 17)
    assert all(not mode_name("emulator", m).startswith("MODE_") for m in SUPPORTED_MODES)
