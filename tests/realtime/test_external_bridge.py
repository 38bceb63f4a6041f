"""The bridge's external-plant features through real sockets (Zenoh peers on loopback,
multicast scouting off; a fake ArduCopter-like vehicle on UDP 127.0.0.1, from
tests/realtime/test_bridge.py): the frame map both ways, the start phase (the start flown
before the follower's first setpoint, the bridge alive only once the vehicle is there), the
setpoint's lead, and the run's end action on the world's last message."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("pymavlink")

from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from test_bridge import RUN, Bridge, FakeVehicle, _buses, _wait

from agents import wire
from agents.config import load_config
from bridge.mavlink.modes import arducopter_mode_number

ORIGIN = (1.0, 2.0, -3.0)  # the vehicle's home in the world frame (3 m below the deck)
# FakeVehicle sits at NED (4, 3, -takeoff height): local ENU (3, 4, h); a start of world
# (4, 6, 5) is local (3, 4, 8): it takes off to 8 m and is there
START = (4.0, 6.0, 5.0)


class StillVehicle(FakeVehicle):
    """A fake vehicle that hovers still wherever it is."""

    VEL_NED = (0.0, 0.0, 0.0)


def _settings(url: str):
    return load_config(None, [
        'bridge.profile="emulator"', f'bridge.vehicles=["{url}"]', "bridge.rate_hz=20.0",
        "bridge.stale_s=0.5", "bridge.ack_timeout_s=0.5",
        f"bridge.origins_enu_m=[{list(ORIGIN)}]", f"bridge.start_enu_m=[{list(START)}]",
        "bridge.start_tol_m=0.3", "bridge.lead_s=0.1", 'bridge.end_action="land"']).bridge


def test_start_phase_frame_map_lead_and_end_action() -> None:
    vehicle = StillVehicle(1)
    alive: list[bool] = []
    telemetry: list[wire.Telemetry] = []
    lock = threading.Lock()

    def on_tel(key: str, payload: bytes) -> None:
        with lock:
            telemetry.append(wire.decode_for_key(key, payload))

    try:
        with _buses() as (abus, bbus):
            abus.watch_liveliness(wire.key_alive(RUN, wire.BRIDGE),
                                  lambda k, up: alive.append(up))
            abus.subscribe(wire.key_telemetry(RUN, "f1"), on_tel)
            bridge = Bridge(_settings(vehicle.url), bbus, ["f1"])
            _wait(lambda: bool(alive), 10.0, "the bridge alive at the start")
            with vehicle.lock:  # the start, in the vehicle's own frame
                _, m = vehicle.targets[-1]
            assert (m.x, m.y, m.z) == pytest.approx((4.0, 3.0, -8.0), abs=1e-4)
            _wait(lambda: bool(telemetry), 5.0, "telemetry")
            with lock:
                state = telemetry[-1].state
            assert state[:3] == pytest.approx(START, abs=1e-4)  # published in the world's

            # the follower's setpoint, world frame, moving east at 1 m/s: sent minus the
            # origin and moved to the moment it is sent (up to lead_s before it is due)
            abus.prepare([wire.key_setpoint(RUN, "f1"), wire.key_ack(RUN, wire.WORLD)])
            t_put = time.monotonic()
            sp = wire.Setpoint(wire.Header("f1", 1, 1, 0.2), np.array([6.0, 6.0, 5.0]),
                               np.array([1.0, 0.0, 0.0]), np.zeros(3), 0.0)
            abus.put(wire.key_setpoint(RUN, "f1"), wire.encode(sp))
            _wait(lambda: any(abs(t.y - 5.0) < 0.2 for _, t in list(vehicle.targets)), 5.0,
                  "the follower's setpoint at the vehicle")
            with vehicle.lock:
                first = next((ts, t) for ts, t in vehicle.targets if abs(t.y - 5.0) < 0.2)
            ts, t = first
            assert (t.x, t.z) == pytest.approx((4.0, -8.0), abs=1e-4)
            assert t.y == pytest.approx(5.0 - 0.1, abs=0.03)  # east 5 m, 0.1 s early
            assert ts - t_put < 0.5

            abus.put(wire.key_ack(RUN, wire.WORLD), wire.encode(
                wire.StepAck(wire.Header(wire.WORLD, 1, 7, 1.4), 7)))
            land = arducopter_mode_number("LAND")
            _wait(lambda: vehicle.custom_mode == land, 5.0, "LAND at the run's end")
            n_end = len(vehicle.targets)
            time.sleep(0.6)  # stale by now: no BRAKE, no more targets
            assert vehicle.custom_mode == land
            assert len(vehicle.targets) == n_end
            stats = bridge.stop()["vehicles"]["f1"]
        assert stats["start_reached_s"] is not None and stats["ended_s"] is not None
        assert stats["origin_enu_m"] == list(ORIGIN)
        assert stats["start_error_m"] <= 0.3
        assert mavlink2.MAV_CMD_DO_SET_MODE in vehicle.commands
    finally:
        vehicle.close()


def test_the_start_is_not_reached_while_the_vehicle_still_moves() -> None:
    vehicle = FakeVehicle(1)  # VEL_NED (0.5, -0.25, 0.1): never still
    alive: list[bool] = []
    try:
        with _buses() as (abus, bbus):
            abus.watch_liveliness(wire.key_alive(RUN, wire.BRIDGE),
                                  lambda k, up: alive.append(up))
            bridge = Bridge(_settings(vehicle.url), bbus, ["f1"])
            _wait(lambda: len(vehicle.targets) >= 20, 10.0, "the start streamed")
            time.sleep(0.5)
            assert not alive  # the clock would not start
            stats = bridge.stop()["vehicles"]["f1"]
        assert stats["start_reached_s"] is None
        # stopped before the world's end: the end action all the same, as it stops
        assert stats["ended_s"] is not None
        _wait(lambda: vehicle.custom_mode == arducopter_mode_number("LAND"), 2.0, "LAND")
    finally:
        vehicle.close()
