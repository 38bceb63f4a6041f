"""Emulated autopilots at wall-clock pace over real MAVLink on 127.0.0.1: a fleet served by a
thread as a SITL would be, the standalone autopilot daemon, and MAVSDK flying it."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from support import gcs_heartbeat, mav, mavlink_client, target_ned

from agents.bus import free_port
from agents.config import AutopilotCfg
from sim.world.autopilot import BRAKE, GUIDED, LAND, AutopilotFleet


def _entered(ap: Any, mode: str) -> float:
    """When (the vehicle's simulated time, s) it last entered ``mode``."""
    return max(t for t, m in ap.mode_log if m == mode)


@contextmanager
def served_fleet(n: int, settings: AutopilotCfg) -> Iterator[AutopilotFleet]:
    """A fleet driven at real-time pace by a background thread."""
    port = free_port()
    fleet = AutopilotFleet(n, port, settings)
    stop = threading.Event()

    def loop() -> None:
        t0 = time.monotonic()
        sim_t = 0.0
        while not stop.is_set():
            fleet.poll()
            lag = time.monotonic() - t0 - sim_t
            if lag > 0.005:
                step = min(lag, 0.05)
                fleet.advance(step)
                sim_t += step
            else:
                time.sleep(0.002)

    th = threading.Thread(target=loop, daemon=True)
    th.start()
    try:
        yield fleet
    finally:
        stop.set()
        th.join(timeout=5.0)
        fleet.close()


class Pump:
    """Reads a client's messages while keeping a GCS heartbeat (1 Hz) and an optional
    setpoint stream (10 Hz) going, as a ground station would."""

    def __init__(self, c: Any) -> None:
        self.c = c
        self.setpoint: Callable[[], None] | None = None
        self.heartbeat = True
        self.last: dict[str, Any] = {}
        self.texts: list[tuple[float, str]] = []
        self._hb_t = 0.0
        self._sp_t = 0.0

    def until(self, cond: Callable[[Pump], bool], timeout_s: float, what: str) -> float:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            now = time.monotonic()
            if self.heartbeat and now - self._hb_t > 1.0:
                gcs_heartbeat(self.c)
                self._hb_t = now
            if self.setpoint is not None and now - self._sp_t > 0.1:
                self.setpoint()
                self._sp_t = now
            m = self.c.recv_match(blocking=True, timeout=0.02)
            while m is not None:
                self.last[m.get_type()] = m
                if m.get_type() == "STATUSTEXT":
                    self.texts.append((time.monotonic(), m.text))
                m = self.c.recv_match(blocking=False)
            if cond(self):
                return time.monotonic()
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")

    def ack(self, command: int, timeout_s: float = 3.0) -> int:
        self.last.pop("COMMAND_ACK", None)
        self.until(lambda p: "COMMAND_ACK" in p.last
                   and p.last["COMMAND_ACK"].command == command, timeout_s, f"ACK {command}")
        return int(self.last["COMMAND_ACK"].result)

    def mode(self) -> int:
        hb = self.last.get("HEARTBEAT")
        return -1 if hb is None else int(hb.custom_mode)

    def ned(self) -> np.ndarray:
        m = self.last["LOCAL_POSITION_NED"]
        return np.array([m.x, m.y, m.z])


def test_pymavlink_guided_flight_refusal_and_setpoint_loss_failsafe() -> None:
    settings = AutopilotCfg(telemetry_hz=20.0)
    with served_fleet(2, settings) as fleet:
        c = mavlink_client(fleet.ports[1])  # the second vehicle: sysid 2
        try:
            gcs_heartbeat(c)
            hb = c.wait_heartbeat(timeout=5)
            assert hb is not None and c.target_system == 2
            assert hb.type == mav.MAV_TYPE_QUADROTOR
            assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
            mapping = c.mode_mapping()
            assert mapping["GUIDED"] == 4 and mapping["BRAKE"] == 17 and mapping["LAND"] == 9
            p = Pump(c)
            c.set_mode("GUIDED")
            assert p.ack(mav.MAV_CMD_DO_SET_MODE) == mav.MAV_RESULT_ACCEPTED
            c.arducopter_arm()
            assert p.ack(mav.MAV_CMD_COMPONENT_ARM_DISARM) == mav.MAV_RESULT_ACCEPTED
            p.until(lambda p: p.mode() == GUIDED and p.last["HEARTBEAT"].base_mode
                    & mav.MAV_MODE_FLAG_SAFETY_ARMED, 3.0, "armed GUIDED heartbeat")
            assert p.last["HEARTBEAT"].base_mode & mav.MAV_MODE_FLAG_GUIDED_ENABLED
            c.mav.command_long_send(2, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 5.0)
            assert p.ack(mav.MAV_CMD_NAV_TAKEOFF) == mav.MAV_RESULT_ACCEPTED
            start = fleet.vehicles[1].state_enu()[0:3]  # spawned 3 m east of the origin
            p.until(lambda p: "LOCAL_POSITION_NED" in p.last and p.ned()[2] < -4.8, 12.0,
                    "takeoff to 5 m")
            assert p.last["EXTENDED_SYS_STATE"].landed_state in (
                mav.MAV_LANDED_STATE_IN_AIR, mav.MAV_LANDED_STATE_TAKEOFF)

            goal = np.array([4.0, start[0] + 2.0, -6.0])  # north, east, down
            p.setpoint = lambda: target_ned(c, *goal, sysid=2)
            p.until(lambda p: np.linalg.norm(p.ned() - goal) < 0.2, 12.0, "reach the target")
            ap = fleet.vehicles[1]
            np.testing.assert_allclose(ap.state_enu()[0:3], [goal[1], goal[0], -goal[2]],
                                       atol=0.2)
            # Not a number: dropped; a frame ArduCopter does not take in this message: the
            # vehicle stops where it is (and says why). Neither moves it away.
            target_ned(c, math.nan, 0.0, -6.0, sysid=2)
            target_ned(c, 0.0, 0.0, -6.0, frame=mav.MAV_FRAME_GLOBAL, sysid=2)
            p.until(lambda p: any("frame" in t for _, t in p.texts), 3.0, "refusal STATUSTEXT")
            assert ap.counters.setpoints_refused >= 1
            assert ap.counters.setpoints_invalid >= 1
            assert np.linalg.norm(p.ned() - goal) < 0.2

            # the failsafes' times on the vehicle's own clock (the fleet's pace, not ours)
            p.setpoint = None
            s_stop = ap.time_s
            p.until(lambda p: p.mode() == BRAKE, 3.0, "BRAKE after setpoint loss")
            timeout, hold = settings.setpoint_timeout_s, settings.brake_hold_s
            s_brake = _entered(ap, "BRAKE")
            assert 0.8 * timeout <= s_brake - s_stop <= 1.5 * timeout
            p.until(lambda p: any("setpoint lost" in t for _, t in p.texts), 1.0,
                    "the failsafe STATUSTEXT")
            held = p.ned()
            p.until(lambda p: p.mode() == LAND, 4.0, "LAND after the brake hold")
            assert 0.75 * hold <= _entered(ap, "LAND") - s_brake <= 1.5 * hold
            assert np.linalg.norm(held[0:2] - goal[0:2]) < 0.3
            p.until(lambda p: p.ned()[2] > -5.5, 3.0, "descending")
            assert fleet.vehicles[0].counters.setpoints_accepted == 0  # the other vehicle
        finally:
            c.close()


@contextmanager
def autopilot_process(n: int = 1) -> Iterator[tuple[int, subprocess.Popen[str]]]:
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "sim.runtime.autopilotd", "--vehicles", str(n),
                             "--base-port", str(port)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        yield port, proc
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(timeout=5)
        if proc.stdout is not None:
            proc.stdout.close()


def test_autopilot_main_serves_and_exits_cleanly_on_sigterm() -> None:
    with autopilot_process(2) as (port, proc):
        c = mavlink_client(port + 10)
        try:
            hb = None
            t0 = time.monotonic()
            while hb is None and time.monotonic() - t0 < 15.0:
                gcs_heartbeat(c)  # until the process listens and knows where to reply
                hb = c.wait_heartbeat(timeout=0.5)
            assert hb is not None and c.target_system == 2
        finally:
            c.close()
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", port))  # the port was released


def test_mavsdk_arm_takeoff_offboard_position_and_land() -> None:
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.action import Action
    from mavsdk.plugins.offboard import Offboard, PositionNedYaw
    from mavsdk.plugins.telemetry import FlightMode, Telemetry

    def wait(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if cond():
                return
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}")

    with autopilot_process(1) as (port, _proc):
        cfg = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        with mavsdk.Mavsdk(cfg) as m:
            assert m.add_any_connection(f"udpout://127.0.0.1:{port}") == \
                mavsdk.ConnectionResult.SUCCESS
            system = m.first_autopilot(20.0)
            assert system is not None
            tel, act, off = Telemetry(system), Action(system), Offboard(system)
            wait(lambda: tel.position().latitude_deg == pytest.approx(43.0, abs=1e-6), 10.0,
                 "a global position")
            assert not tel.armed()
            act.set_takeoff_altitude(4.0)
            act.arm()
            wait(tel.armed, 5.0, "armed")
            act.takeoff()
            wait(lambda: tel.position().relative_altitude_m > 3.8, 15.0, "takeoff to 4 m")
            off.set_position_ned(PositionNedYaw(3.0, 2.0, -4.0, 0.0))
            off.start()
            wait(lambda: tel.flight_mode() == FlightMode.OFFBOARD, 5.0, "GUIDED (offboard)")

            def near() -> bool:
                p = tel.position_velocity_ned().position
                return math.dist((p.north_m, p.east_m, p.down_m), (3.0, 2.0, -4.0)) < 0.2

            wait(near, 15.0, "the offboard position")
            off.stop()
            act.land()
            wait(lambda: tel.flight_mode() == FlightMode.LAND, 5.0, "LAND")
            wait(lambda: not tel.armed(), 20.0, "landed and disarmed")
            p = tel.position_velocity_ned().position
            assert abs(p.down_m) < 0.05
            assert math.dist((p.north_m, p.east_m), (3.0, 2.0)) < 0.3
