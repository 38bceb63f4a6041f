"""The shaped reference for ground-station targets, GUIDED targets read as ArduCopter reads
them, and RTL's return height."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bridge.mavlink.targets import arducopter_mask_use
from sim.world.autopilot_rtl import CLIMB, LAND, LOITER, RETURN, Rtl, return_height
from sim.world.autopilot_targets import STOP, Where, global_position, local_target
from sim.world.motion import MoveLimits, ShapedMove, YawSlew, approach_speed
from sim.world.quadrotor import Home

LIM = MoveLimits(speed_xy=5.0, speed_up=2.5, speed_down=1.5, accel_xy=2.5, accel_z=1.0)


def _fly(sh: ShapedMove, seconds: float, dt: float = 0.005) -> list[tuple]:
    out = []
    for _ in range(round(seconds / dt)):
        out.append(sh.step(dt))
    return out


def test_a_position_move_keeps_its_limits_and_ends_on_the_goal() -> None:
    sh = ShapedMove()
    sh.start((0.0, 0.0, 5.0), (0.0, 0.0, 0.0))
    sh.go_to((30.0, 0.0, 8.0), LIM)
    steps = _fly(sh, 20.0)
    speeds = [math.hypot(v[0], v[1]) for _, v, _ in steps]
    accels = [math.hypot(a[0], a[1]) for _, _, a in steps]
    assert max(speeds) == pytest.approx(5.0, abs=1e-9)  # WPNAV_SPEED reached, never passed
    assert max(accels) <= 2.5 + 1e-9
    assert max(v[2] for _, v, _ in steps) <= 2.5 + 1e-9
    assert max(p[0] for p, _, _ in steps) <= 30.0 + 1e-6  # no overshoot
    assert steps[-1][0] == [30.0, 0.0, 8.0] and sh.remaining_m() == 0.0
    assert approach_speed(0.0, 2.5) == 0.0
    knee = 2.5 / 9.0
    assert approach_speed(knee, 2.5) == pytest.approx(math.sqrt(2.5 * knee))  # continuous


def test_a_velocity_target_then_stop_covers_speed_times_time() -> None:
    sh = ShapedMove()
    sh.start((0.0, 0.0, 5.0), (0.0, 0.0, 0.0))
    sh.fly((1.0, 0.0, 0.0), LIM)
    _fly(sh, 3.0)
    sh.stop()
    _fly(sh, 2.0)
    # the acceleration and the deceleration mirror each other: 1 m/s for 3 s is 3 m
    assert sh.p[0] == pytest.approx(3.0, abs=0.01) and sh.v == [0.0, 0.0, 0.0]
    sh.fly((10.0, 10.0, -9.0), LIM)  # clipped to the limits
    _fly(sh, 10.0)
    assert math.hypot(sh.v[0], sh.v[1]) == pytest.approx(5.0) and sh.v[2] == -1.5
    assert sh.course() == pytest.approx(math.pi / 4)


def test_yaw_turns_at_sixty_degrees_a_second_the_short_way() -> None:
    y = YawSlew(math.radians(170))
    y.target = math.radians(-170)  # 20 degrees away across +-180
    for _ in range(100):
        y.step(0.01)
    assert y.yaw == pytest.approx(math.radians(-170), abs=1e-9)
    y.target = 0.0
    y.step(1.0)
    assert abs(math.degrees(y.yaw)) == pytest.approx(110.0)


WHERE = Where(np.array([10.0, 20.0, 5.0]), math.pi / 2, np.array([1.0, 2.0, 0.3]), Home())


def test_local_frames_as_arducopter_reads_them() -> None:
    pos = arducopter_mask_use(0x0DF8)
    vel = arducopter_mask_use(0x0DC7)
    # the vehicle faces north (ENU yaw pi/2): body forward is north, right is east
    t = local_target(8, pos, (3.0, 2.0, 0.0), (0, 0, 0), (0, 0, 0), 0.0, 0.0, WHERE)
    np.testing.assert_allclose(t.pos, [12.0, 23.0, 5.0])
    east = Where(WHERE.pos_enu, 0.0, WHERE.home_enu, WHERE.origin)  # facing east
    t = local_target(9, pos, (0.0, 2.0, 0.0), (0, 0, 0), (0, 0, 0), 0.0, 0.0, east)
    np.testing.assert_allclose(t.pos, [10.0, 18.0, 5.0], atol=1e-12)  # right of east: south
    t = local_target(8, vel, (0, 0, 0), (1.0, 0.0, 0.0), (0, 0, 0), 0.0, 0.0, east)
    np.testing.assert_allclose(t.vel, [1.0, 0.0, 0.0], atol=1e-12)
    assert t.shaped and t.times_out and t.pos is None
    t = local_target(7, pos, (1.0, 1.0, -1.0), (0, 0, 0), (0, 0, 0), 0.0, 0.0, east)
    np.testing.assert_allclose(t.pos, [11.0, 21.0, 6.0])  # an offset, not rotated
    t = local_target(1, arducopter_mask_use(0x09F8), (1.0, 2.0, -3.0), (0, 0, 0), (0, 0, 0),
                     math.pi / 2, 0.0, WHERE)
    np.testing.assert_allclose(t.pos, [2.0, 1.0, 3.0])
    assert t.yaw == pytest.approx(0.0) and t.shaped and not t.times_out
    # a yaw in a body frame is relative to the heading (NED: clockwise)
    t = local_target(8, arducopter_mask_use(0x09F8), (0, 0, 0), (0, 0, 0), (0, 0, 0),
                     math.pi / 2, 0.0, WHERE)
    assert t.yaw == pytest.approx(0.0)
    full = local_target(1, arducopter_mask_use(0x0C00), (1, 2, 3), (1, 0, 0), (0, 1, 0), 0.0,
                        0.0, WHERE)
    assert not full.shaped and full.times_out  # the MPC's targets: flown as given
    assert local_target(0, pos, (0, 0, 0), (0, 0, 0), (0, 0, 0), 0.0, 0.0, WHERE) is STOP


def test_global_frames_put_altitude_above_sea_level_home_or_terrain() -> None:
    o = Home(43.0, 10.0, 100.0)
    where = Where(np.zeros(3), 0.0, np.array([0.0, 0.0, 2.0]), o)
    north = round((43.0 + 5.0 / 111092.0) * 1e7)
    p = global_position(6, north, 100000000, 6.0, where)
    assert p is not None and p[1] == pytest.approx(5.0, abs=0.01) and p[2] == 8.0
    assert global_position(5, 430000000, 100000000, 106.0, where)[2] == 6.0
    assert global_position(11, 430000000, 100000000, 4.0, where)[2] == 4.0
    assert global_position(1, 0, 0, 0.0, where) is None


def test_rtl_climbs_to_rtl_alt_returns_loiters_and_lands() -> None:
    assert return_height(4.0, 12.8, 6.0, 3.0) == 6.0  # RTL_ALT, not less
    assert return_height(4.0, 0.5, 15.0, 3.0) == 6.5  # the cone near home: 2.5 m up
    assert return_height(20.0, 50.0, 15.0, 3.0) == 20.0  # never down
    assert return_height(1.0, 0.0, 1.0, 0.0) == 2.0  # RTL_ALT_MIN
    r = Rtl(np.array([8.0, -6.0, 4.0]), np.array([0.0, 0.0, 0.0]), 6.0, 3.0, 5.0)
    np.testing.assert_allclose(r.goal(), [8.0, -6.0, 6.0])  # straight up first
    assert r.advance(False, 0.0) == CLIMB and r.advance(True, 1.0) == RETURN
    np.testing.assert_allclose(r.goal(), [0.0, 0.0, 6.0])
    assert r.advance(True, 5.0) == LOITER
    assert r.advance(True, 9.9) == LOITER and r.advance(True, 10.0) == LAND
