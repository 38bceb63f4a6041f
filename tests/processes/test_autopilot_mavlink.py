"""Emulated autopilots over real MAVLink on 127.0.0.1, their time driven by the test (lockstep):
pymavlink and MAVSDK requests as a client sends them. The autopilots at wall-clock pace are in
tests/realtime/test_wallclock_autopilot.py."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from support import POS_YAW_MASK, VEL_MASK, gcs_heartbeat, mav, mavlink_client, target_ned

from agents.bus import free_port
from agents.config import AutopilotCfg
from sim.world.autopilot import GUIDED, LAND, AutopilotFleet


def _lockstep(fleet: AutopilotFleet, c: Any, seconds: float,
              send: Callable[[float], None] | None = None, dt: float = 0.02) -> list[Any]:
    """Run the fleet in simulated time as fast as it goes, exchanging messages each step."""
    got = []
    steps = round(seconds / dt)
    for k in range(steps):
        if send is not None:
            send(k * dt)
        fleet.poll()
        fleet.advance(dt)
        m = c.recv_match(blocking=False)
        while m is not None:
            got.append(m)
            m = c.recv_match(blocking=False)
    return got


def _acks(msgs: list[Any], command: int) -> list[int]:
    return [m.result for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command]


def _takeoff_lockstep(fleet: AutopilotFleet, c: Any, alt: float = 5.0) -> None:
    c.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                            mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, 0, 0, 0, 0, 0)
    c.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    c.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, alt)
    msgs = _lockstep(fleet, c, 6.0, lambda _t: gcs_heartbeat(c))
    assert _acks(msgs, mav.MAV_CMD_NAV_TAKEOFF) == [mav.MAV_RESULT_ACCEPTED]
    assert fleet.vehicles[0].state_enu()[2] == pytest.approx(alt, abs=0.2)


def test_type_masks_velocity_target_and_mode_gating_lockstep() -> None:
    with AutopilotFleet(1, free_port()) as fleet:
        c = mavlink_client(fleet.ports[0])
        try:
            ap = fleet.vehicles[0]
            target_ned(c, 1.0, 1.0, -3.0)  # not GUIDED yet: ignored, as ArduCopter
            _lockstep(fleet, c, 0.1)
            assert ap.counters.setpoints_ignored_mode == 1
            _takeoff_lockstep(fleet, c)

            def vel(_t: float) -> None:
                gcs_heartbeat(c)
                target_ned(c, 0.0, 0.0, 0.0, mask=VEL_MASK, vn=1.0, ve=-0.5, vd=0.0)

            _lockstep(fleet, c, 3.0, vel)
            v = ap.state_enu()[3:6]
            np.testing.assert_allclose(v, [-0.5, 1.0, 0.0], atol=0.05)  # ENU
            for bad in (0x0DFC, 0x0FFF, 0x0C00 | 0x0200):  # partial group, nothing, force
                target_ned(c, 0.0, 0.0, -5.0, mask=bad)
            target_ned(c, 0.0, 0.0, 1e9)  # absurdly far
            _lockstep(fleet, c, 0.1, vel)
            assert ap.counters.setpoints_refused == 3
            assert ap.counters.setpoints_invalid == 1

            def pos_yaw(_t: float) -> None:
                gcs_heartbeat(c)
                target_ned(c, 2.0, 1.0, -4.0, mask=POS_YAW_MASK, yaw=math.pi / 2)  # face east

            _lockstep(fleet, c, 6.0, pos_yaw)
            x = ap.state_enu()
            np.testing.assert_allclose(x[0:3], [1.0, 2.0, 4.0], atol=0.1)
            assert x[8] == pytest.approx(0.0, abs=0.05)  # ENU yaw 0 = facing east
        finally:
            c.close()


def test_gcs_heartbeat_loss_and_geofence_land_lockstep() -> None:
    settings = AutopilotCfg(gcs_timeout_s=1.0, fence_alt_max_m=8.0)
    with AutopilotFleet(1, free_port(), settings) as fleet:
        c = mavlink_client(fleet.ports[0])
        try:
            ap = fleet.vehicles[0]
            _takeoff_lockstep(fleet, c)
            msgs = _lockstep(fleet, c, 1.5)  # no heartbeats any more
            texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
            assert any("GCS heartbeat lost" in t for t in texts)
            assert ap.mode == LAND
            msgs = _lockstep(fleet, c, 12.0)
            assert ap.landed and not ap.armed
            states = [m.landed_state for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"]
            assert mav.MAV_LANDED_STATE_LANDING in states
            assert states[-1] == mav.MAV_LANDED_STATE_ON_GROUND

            _takeoff_lockstep(fleet, c)

            def climb(t: float) -> None:
                target_ned(c, 0.0, 3.0, -10.0)
                if t % 1.0 < 0.02:
                    gcs_heartbeat(c)

            msgs = _lockstep(fleet, c, 4.0, climb)
            texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
            assert any("geofence" in t for t in texts)
            assert ap.mode == LAND and ap.state_enu()[2] < 9.0
            assert ap.counters.failsafes >= 2
        finally:
            c.close()


def test_land_on_moving_deck_is_carried_lockstep() -> None:
    """GUIDED follow of a deck at 1 m/s, descent onto it, disarm: carried by the deck."""
    with AutopilotFleet(1, free_port()) as fleet:
        c = mavlink_client(fleet.ports[0])
        try:
            ap = fleet.vehicles[0]
            _takeoff_lockstep(fleet, c, alt=4.0)
            deck_v = np.array([1.0, 0.0, 0.0])
            clock = {"t": 0.0}

            def centre() -> np.ndarray:
                return np.array([-3.0, 0.0]) + deck_v[:2] * clock["t"]

            def follow(_t: float, descend: bool = False) -> None:
                clock["t"] += 0.02
                ctr = centre()
                fleet.set_deck(1.0, deck_v, ctr, 1.5)
                gcs_heartbeat(c)
                z = max(3.0 - 0.5 * (_t if descend else 0.0), 0.8)  # ENU, ends below the deck
                target_ned(c, ctr[1], ctr[0], -z, mask=0x0DC0, vn=0.0, ve=1.0,
                            vd=0.5 if descend and z > 0.8 else 0.0)

            _lockstep(fleet, c, 8.0, follow)
            assert np.linalg.norm(ap.state_enu()[0:2] - centre()) < 0.1
            _lockstep(fleet, c, 6.0, lambda t: follow(t, descend=True))
            assert ap.quad.on_deck and ap.landed
            assert np.linalg.norm(ap.state_enu()[0:2] - centre()) < 0.15
            c.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0,
                                    0)

            def deck_only(_t: float) -> None:
                clock["t"] += 0.02
                fleet.set_deck(1.0, deck_v, centre(), 1.5)
                gcs_heartbeat(c)

            msgs = _lockstep(fleet, c, 0.5, deck_only)
            assert _acks(msgs, mav.MAV_CMD_COMPONENT_ARM_DISARM) == [mav.MAV_RESULT_ACCEPTED]
            before = ap.state_enu()[0:2] - centre()
            msgs = _lockstep(fleet, c, 3.0, deck_only)
            after = ap.state_enu()[0:2] - centre()
            np.testing.assert_allclose(after, before, atol=0.03)
            assert not ap.armed and ap.state_enu()[2] == pytest.approx(1.0)
            np.testing.assert_allclose(ap.state_enu()[3:6], deck_v, atol=1e-9)
            states = [m.landed_state for m in msgs if m.get_type() == "EXTENDED_SYS_STATE"]
            assert states and set(states) == {mav.MAV_LANDED_STATE_ON_GROUND}
        finally:
            c.close()


def test_rtl_returns_home_and_lands_lockstep() -> None:
    with AutopilotFleet(1, free_port(), AutopilotCfg(rtl_alt_m=6.0)) as fleet:
        c = mavlink_client(fleet.ports[0])
        try:
            ap = fleet.vehicles[0]
            _takeoff_lockstep(fleet, c, alt=4.0)

            def away(_t: float) -> None:
                gcs_heartbeat(c)
                target_ned(c, 8.0, -6.0, -4.0)

            _lockstep(fleet, c, 6.0, away)
            np.testing.assert_allclose(ap.state_enu()[0:3], [-6.0, 8.0, 4.0], atol=0.1)
            c.mav.command_long_send(1, 1, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH, 0, 0, 0, 0, 0, 0,
                                    0, 0)
            tops = []

            def home(_t: float) -> None:
                gcs_heartbeat(c)
                tops.append(ap.state_enu()[2])

            msgs = _lockstep(fleet, c, 30.0, home)
            assert _acks(msgs, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH) == [mav.MAV_RESULT_ACCEPTED]
            assert max(tops) == pytest.approx(6.0, abs=0.3)  # climbed to RTL_ALT first
            assert ap.landed and not ap.armed
            assert np.linalg.norm(ap.state_enu()[0:2]) < 1.0  # home is where it armed
        finally:
            c.close()


def test_malformed_requests_never_stop_the_vehicle_lockstep() -> None:
    with AutopilotFleet(1, free_port()) as fleet:
        c = mavlink_client(fleet.ports[0])
        try:
            ap = fleet.vehicles[0]
            nan = math.nan
            c.mav.command_long_send(1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                    mav.MAVLINK_MSG_ID_ATTITUDE, nan, 0, 0, 0, 0, 0)
            c.mav.command_long_send(1, 1, mav.MAV_CMD_REQUEST_MESSAGE, 0, nan, 0, 0, 0, 0, 0, 0)
            c.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, nan, nan, 0, 0, 0, 0, 0)
            acks = [m for m in _lockstep(fleet, c, 0.1) if m.get_type() == "COMMAND_ACK"]
            assert len(acks) == 3
            c.mav.param_set_send(1, 1, b"FS_GCS_TIMEOUT", nan, mav.MAV_PARAM_TYPE_REAL32)
            for _ in range(20):  # not in GUIDED: dropped unread, as ArduCopter
                target_ned(c, 0.0, 0.0, -5.0, frame=mav.MAV_FRAME_GLOBAL)
            _lockstep(fleet, c, 0.1)
            assert ap.counters.setpoints_ignored_mode == 20
            c.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0,
                                    mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED, 0, 0, 0, 0, 0)
            for _ in range(20):  # a frame it does not follow: refused (it stops), said once
                target_ned(c, 0.0, 0.0, -5.0, frame=mav.MAV_FRAME_GLOBAL)
            msgs = _lockstep(fleet, c, 1.0)
            assert len([m for m in msgs if m.get_type() == "COMMAND_ACK"]) == 1
            assert ap.params.gcs_timeout_s == 5.0
            assert ap.counters.params_refused == 1
            assert ap.counters.setpoints_refused == 20
            texts = [m.text for m in msgs if m.get_type() == "STATUSTEXT" and "frame" in m.text]
            assert len(texts) == 1  # refusals are announced at most once a second
            att = [m for m in msgs if m.get_type() == "ATTITUDE"]
            assert len(att) >= 15  # telemetry unaffected
        finally:
            c.close()


def test_signing_rejects_unsigned_and_accepts_signed() -> None:
    key = bytes(range(32))
    with AutopilotFleet(1, free_port(), signing_key=key) as fleet:
        ap = fleet.vehicles[0]
        unsigned = mavlink_client(fleet.ports[0])
        signed = mavlink_client(fleet.ports[0], key)
        forger = mavlink_client(fleet.ports[0], bytes(32))
        try:
            unsigned.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0,
                                           0, 0, 0, 0, 0)
            msgs = _lockstep(fleet, unsigned, 0.3)
            assert not ap.armed and ap.counters.unsigned_rejected >= 1
            assert _acks(msgs, mav.MAV_CMD_COMPONENT_ARM_DISARM) == []
            signed.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0,
                                         0, 0, 0, 0, 0)
            msgs = _lockstep(fleet, signed, 0.3)
            assert ap.armed
            assert _acks(msgs, mav.MAV_CMD_COMPONENT_ARM_DISARM) == [mav.MAV_RESULT_ACCEPTED]
            assert signed.mav.signing.goodsig_count > 0  # replies are signed with the key
            # A forged packet on the same stream with a far-future timestamp must not lock
            # the genuine sender out (pymavlink stores the timestamp before checking).
            forger.mav.signing.link_id = signed.mav.signing.link_id
            forger.mav.signing.timestamp = signed.mav.signing.timestamp + 10**12
            forger.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0,
                                         0, 0, 0, 0, 0)
            _lockstep(fleet, signed, 0.1)
            assert ap.armed
            signed.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0,
                                         0, 0, 0, 0, 0)
            _lockstep(fleet, signed, 0.3)
            assert not ap.armed  # the genuine disarm still went through
        finally:
            unsigned.close()
            signed.close()
            forger.close()


def test_mavsdk_requests_are_answered() -> None:
    """What a MAVSDK-like client asks at connection: every COMMAND_LONG gets an ACK."""
    with AutopilotFleet(1, free_port()) as fleet:
        c = mavlink_client(fleet.ports[0])
        try:
            for cmd, p1 in ((mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
                            (mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION),
                            (mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE),
                            (mav.MAV_CMD_REQUEST_MESSAGE, 9999),
                            (mav.MAV_CMD_DO_SET_SERVO, 1)):
                c.mav.command_long_send(1, 1, cmd, 0, p1, 100000, 0, 0, 0, 0, 0)
            c.mav.param_request_list_send(1, 1)
            c.mav.param_request_read_send(1, 1, b"FS_GCS_TIMEOUT", -1)
            msgs = _lockstep(fleet, c, 0.5)
            kinds = {m.get_type() for m in msgs}
            assert {"AUTOPILOT_VERSION", "HOME_POSITION", "PARAM_VALUE"} <= kinds
            assert len([m for m in msgs if m.get_type() == "COMMAND_ACK"]) == 5
            assert _acks(msgs, mav.MAV_CMD_DO_SET_SERVO) == [mav.MAV_RESULT_UNSUPPORTED]
            att = [m for m in msgs if m.get_type() == "ATTITUDE"]
            assert len(att) >= 4  # 10 Hz after SET_MESSAGE_INTERVAL(100 ms) over 0.5 s
        finally:
            c.close()


def test_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="telemetry_hz"):
        AutopilotCfg(telemetry_hz=500.0)
    with pytest.raises(ValueError, match="setpoint_timeout_s"):
        AutopilotCfg(setpoint_timeout_s=math.nan)
    with pytest.raises(ValueError, match="signing_key"):
        AutopilotFleet(1, free_port(), signing_key=b"short")
    with pytest.raises(ValueError, match="settings given for 2 vehicles"):
        AutopilotFleet(2, free_port(), [AutopilotCfg()])
    slow = AutopilotCfg(telemetry_hz=5.0)
    with AutopilotFleet(2, free_port(), [AutopilotCfg(), slow]) as fleet:
        assert fleet.vehicles[1].settings is slow and fleet.vehicles[1].sysid == 2


def test_airborne_start_timed_targets_and_motor_cut_on_deck_lockstep() -> None:
    """The autopilot plant's start (armed, GUIDED, hovering), a timed target (time_boot_ms =
    when it is due, flown back along its velocity until then), and a cut on the deck."""
    start = np.array([0.0, 0.0, 3.0])
    with AutopilotFleet(1, free_port(), start_enu=[start], airborne=True,
                        timed_targets=True) as fleet:
        ap = fleet.vehicles[0]
        assert ap.armed and ap.mode == GUIDED and not ap.landed
        c = mavlink_client(fleet.ports[0])
        try:
            _lockstep(fleet, c, 1.0, lambda _t: gcs_heartbeat(c))
            np.testing.assert_allclose(ap.state_enu()[0:3], start, atol=0.05)  # hovers
            # a target due 1 s ahead, moving east at 1 m/s: at its due time the vehicle is
            # there, not 1 m ahead of the trajectory through it
            due_ms = round(ap.time_s * 1000) + 1000
            c.mav.set_position_target_local_ned_send(
                due_ms, 1, 1, mav.MAV_FRAME_LOCAL_NED, 0x0DC0, 0.0, 1.0, -3.0, 0.0, 1.0, 0.0,
                0.0, 0.0, 0.0, 0.0, 0.0)
            _lockstep(fleet, c, 1.0, lambda _t: gcs_heartbeat(c))
            assert ap.last_target_ms == due_ms
            x = ap.state_enu()
            # (from rest it is still catching up the 1 m/s: untimed, it would be ~1 m ahead)
            assert x[0] == pytest.approx(1.0, abs=0.15) and x[3] == pytest.approx(1.0, abs=0.5)
            ap.report_now()
            got = _lockstep(fleet, c, 0.02)
            stamps = [m.time_boot_ms for m in got if m.get_type() == "LOCAL_POSITION_NED"]
            assert due_ms in stamps  # the sample of this instant, to the ms
            # the deck's touchdown switch: it falls onto the deck below and is carried
            fleet.set_deck(2.9, (0.5, 0.0, 0.0), x[0:2], 2.0)
            ap.cut_motors("test: cut")
            _lockstep(fleet, c, 1.5, lambda _t: fleet.set_deck(
                2.9, (0.5, 0.0, 0.0), x[0:2], 2.0))
            assert not ap.armed and ap.quad.on_deck
            assert ap.state_enu()[3] == pytest.approx(0.5, abs=1e-6)
            assert [m for _, m in ap.mode_log][:2] == ["STABILIZE", "GUIDED"]
        finally:
            c.close()
