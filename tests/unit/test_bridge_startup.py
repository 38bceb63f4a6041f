"""The bridge's start-up machines (bridge.startup.Startup) against scripted MAVLink: a stand-in
ArduCopter that boots as the real 4.5.6 SITL was measured to (docs/BRIDGE.md: heartbeat at
once, EKF constant-position flags, position and prearm only after ≈ 41 s, arming refused with
"Arm: Need Position Estimate" before that, a disarm DISARM_DELAY after an arm without takeoff),
messages folded through VehicleStatus as the bridge does. Time is passed in: no I/O, no sleep.
"""

from __future__ import annotations

import itertools
import math

import pytest

from agents.config import BridgeCfg, ConfigError
from bridge.link import VehicleStatus
from bridge.mavlink.connection import mavlink2 as m
from bridge.mavlink.modes import px4_custom_mode
from bridge.startup import Startup

CMD_MODE, CMD_ARM, CMD_TAKEOFF, CMD_INTERVAL = 176, 400, 22, 511
PREARM = m.MAV_SYS_STATUS_PREARM_CHECK
ACCEPTED, FAILED = m.MAV_RESULT_ACCEPTED, m.MAV_RESULT_FAILED


class Copter:
    """A scripted ArduCopter: what it sends at time t, and how it answers commands."""

    def __init__(self, ekf_ready_s: float = 41.6, prearm_ok_s: float = 42.4,
                 disarm_delay_s: float = 10.0) -> None:
        self.ekf_ready_s, self.prearm_ok_s = ekf_ready_s, prearm_ok_s
        self.disarm_delay_s = disarm_delay_s
        self.mode, self.armed, self.alt = 0, False, 0.0
        self.armed_at: float | None = None
        self.climb_to: float | None = None
        self.silent_from = math.inf  # heartbeats stop (link lost) from then
        self.out: list = []  # messages due to the bridge
        self.commands: list[tuple[float, int, tuple[float, ...]]] = []
        self._last_hb = -math.inf

    # the link the machine drives
    name = "copter"

    def command_long(self, command: int, *params: float) -> None:
        self.commands.append((self.t, command, params))
        if command == CMD_INTERVAL:
            return
        result = ACCEPTED
        if command == CMD_MODE:
            self.mode = int(params[1])
        elif command == CMD_ARM:
            if self.t < self.ekf_ready_s:
                result = FAILED
                self.out.append(m.MAVLink_statustext_message(3, b"Arm: Need Position Estimate"))
            else:
                self.armed, self.armed_at = True, self.t
        elif command == CMD_TAKEOFF:
            if self.armed and self.mode == 4:
                self.climb_to = float(params[6])
            else:
                result = FAILED
        self.out.append(m.MAVLink_command_ack_message(command, result))

    def set_mode(self, _base: int, custom: int) -> None:
        self.mode = custom

    def sent(self, cmd: int) -> list[float]:
        return [t for t, c, _ in self.commands if c == cmd]

    def step(self, t: float) -> list:
        """Advance to ``t`` and return the messages it sent meanwhile."""
        self.t = t
        if self.armed and self.climb_to is None and t - self.armed_at >= self.disarm_delay_s:
            self.armed = False
            self.out.append(m.MAVLink_statustext_message(6, b"Disarming motors"))
        if self.climb_to is not None:
            self.alt = min(self.climb_to, self.alt + 0.1)
        if t - self._last_hb >= 1.0 and t < self.silent_from:
            self._last_hb = t
            base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                m.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
            self.out.append(m.MAVLink_heartbeat_message(2, 3, base, self.mode, 3, 3))
        if t >= 5.0 and t < self.silent_from:
            ready = t >= self.ekf_ready_s
            self.out.append(m.MAVLink_ekf_status_report_message(0x033F if ready else 0x00A7,
                                                                0, 0, 0, 0, 0))
            health = PREARM if t >= self.prearm_ok_s else 0
            self.out.append(m.MAVLink_sys_status_message(PREARM, PREARM, health, *[0] * 10))
            if ready:
                self.out.append(m.MAVLink_local_position_ned_message(
                    int(t * 1e3), 0.0, 0.0, -self.alt, 0.0, 0.0, 0.0))
        out, self.out = self.out, []
        return out


def _run(copter: Copter, cfg: BridgeCfg, until_s: float, fresh_from: float = 0.0,
         fresh_alt: float = 3.0, machine: Startup | None = None, t0: float = 0.0) -> Startup:
    """Poll the machine every 0.1 s (bounded by ``until_s``), setpoints fresh from
    ``fresh_from`` on; returns the machine."""
    status = machine.status if machine else VehicleStatus(cfg.profile)
    machine = machine or Startup(copter, status, cfg, name="copter")
    for k in range(round((until_s - t0) / 0.1) + 1):
        t = t0 + 0.1 * k
        for msg in copter.step(t):
            if status.update(msg, t) == "COMMAND_ACK":
                machine.on_ack(int(msg.command), int(msg.result))
        machine.poll(t, fresh_alt if t >= fresh_from else None)
    return machine


def _states(machine: Startup) -> list[str]:
    return [s for _, s in machine.transitions]


def _first(machine: Startup, state: str) -> float:
    return next(t for t, s in machine.transitions if s == state)


def test_fresh_boot_arms_only_once_the_position_estimate_and_prearm_are_there() -> None:
    copter = Copter()
    machine = _run(copter, BridgeCfg(profile="ardupilot"), 60.0)
    assert machine.state == "STREAMING" and "FAILED" not in _states(machine)
    assert copter.sent(CMD_ARM) and min(copter.sent(CMD_ARM)) >= copter.prearm_ok_s
    assert _first(machine, "WAIT_SETPOINT") >= copter.prearm_ok_s
    # SYS_STATUS and EKF_STATUS_REPORT are asked for, with the telemetry
    asked = {int(p[0]) for _, c, p in copter.commands if c == CMD_INTERVAL}
    assert {m.MAVLINK_MSG_ID_SYS_STATUS, m.MAVLINK_MSG_ID_EKF_STATUS_REPORT} <= asked
    assert _states(machine)[:5] == ["WAIT_READY", "WAIT_SETPOINT", "SET_MODE", "ARM",
                                    "TAKEOFF"]


def test_gps_origin_alone_is_not_a_position_estimate() -> None:
    status = VehicleStatus("ardupilot")
    status.update(m.MAVLink_gps_global_origin_message(0, 0, 0), 1.0)
    assert status.position_ready(1.0, 2.0) == (False, "no LOCAL_POSITION_NED")
    status.update(m.MAVLink_local_position_ned_message(0, 0, 0, 0, 0, 0, 0), 1.0)
    status.update(m.MAVLink_ekf_status_report_message(0x00A7, 0, 0, 0, 0, 0), 1.0)
    assert not status.position_ready(1.0, 2.0)[0]  # constant-position mode: no GPS yet
    status.update(m.MAVLink_ekf_status_report_message(0x033F, 0, 0, 0, 0, 0), 1.0)
    status.update(m.MAVLink_sys_status_message(PREARM, PREARM, 0, *[0] * 10), 1.0)
    status.update(m.MAVLink_statustext_message(3, b"PreArm: Compass not calibrated"), 1.0)
    ok, why = status.position_ready(1.0, 2.0)
    assert not ok and "PreArm: Compass not calibrated" in why
    status.update(m.MAVLink_sys_status_message(PREARM, PREARM, PREARM, *[0] * 10), 1.5)
    assert status.position_ready(1.5, 2.0) == (True, "")
    assert not status.position_ready(3.5, 2.0)[0]  # the estimate is 2.5 s old


def test_late_setpoints_wait_unarmed_then_take_off_at_once() -> None:
    copter = Copter(ekf_ready_s=6.0, prearm_ok_s=7.0)
    machine = _run(copter, BridgeCfg(profile="ardupilot"), 50.0, fresh_from=40.0)
    assert machine.state == "STREAMING" and "FAILED" not in _states(machine)
    assert min(copter.sent(CMD_ARM)) >= 40.0  # nothing armed while waiting
    takeoff = min(copter.sent(CMD_TAKEOFF))
    assert takeoff - min(copter.sent(CMD_ARM)) <= 0.3  # at once: within three polls
    assert copter.climb_to == 3.0


def test_a_disarm_in_any_state_goes_back_to_waiting_and_re_arms_on_fresh_setpoints() -> None:
    copter = Copter(ekf_ready_s=6.0, prearm_ok_s=7.0)
    cfg = BridgeCfg(profile="ardupilot", takeoff=False)  # armed, no takeoff: it disarms
    machine = _run(copter, cfg, 20.0, fresh_from=8.0)
    assert "WAIT_READY" in _states(machine)[2:]  # noticed the disarm at ≈ 18 s
    first_arm = min(copter.sent(CMD_ARM))
    machine = _run(copter, cfg, 40.0, fresh_from=8.0, machine=machine, t0=20.1)
    arms = copter.sent(CMD_ARM)
    assert len(arms) >= 2 and arms[1] - first_arm >= copter.disarm_delay_s
    assert machine.state == "STREAMING" and "FAILED" not in _states(machine)


def test_refused_commands_back_off_doubling_then_give_up_only_if_configured() -> None:
    copter = Copter(ekf_ready_s=1e9, prearm_ok_s=1e9)  # never ready to arm
    cfg = BridgeCfg(profile="emulator", backoff_s=1.0, backoff_max_s=4.0)
    machine = _run(copter, cfg, 30.0)  # the emulator profile skips the readiness checks
    arms = copter.sent(CMD_ARM)
    gaps = [round(b - a) for a, b in itertools.pairwise(arms)]
    assert gaps[:3] == [1, 2, 4] and max(gaps) <= 4 + 1  # ack at once: gap = the backoff
    assert machine.state != "FAILED" and machine.backoffs >= 5
    given_up = _run(Copter(ekf_ready_s=1e9), BridgeCfg(profile="emulator", give_up_s=10.0),
                    15.0)
    assert given_up.state == "FAILED" and not given_up.streaming
    assert _first(given_up, "FAILED") == pytest.approx(10.1, abs=0.15)


def test_unconfirmed_commands_are_bounded_then_back_off() -> None:
    class Deaf(Copter):
        def command_long(self, command: int, *params: float) -> None:
            self.commands.append((self.t, command, params))  # never answers

    copter = Deaf()
    machine = _run(copter, BridgeCfg(profile="emulator", retries=2, ack_timeout_s=0.5), 2.5)
    assert len(copter.sent(CMD_MODE)) == 3 and machine.backoffs == 1
    assert "BACKOFF" in _states(machine) and "FAILED" not in _states(machine)


def test_a_silent_vehicle_is_waited_for_again() -> None:
    copter = Copter(ekf_ready_s=6.0, prearm_ok_s=7.0)
    cfg = BridgeCfg(profile="ardupilot", heartbeat_timeout_s=3.0)
    machine = _run(copter, cfg, 20.0, fresh_from=8.0)
    assert machine.state == "STREAMING"
    copter.silent_from = 20.5
    machine = _run(copter, cfg, 30.0, fresh_from=8.0, machine=machine, t0=20.1)
    assert machine.state == "WAIT_HEARTBEAT" and not machine.streaming
    copter.silent_from = math.inf
    machine = _run(copter, cfg, 40.0, fresh_from=8.0, machine=machine, t0=30.1)
    assert machine.state == "STREAMING"  # still armed and at height: no new arm or takeoff
    assert len(copter.sent(CMD_ARM)) == 1


def test_stale_before_streaming_brakes_once_it_streams() -> None:
    copter = Copter(ekf_ready_s=6.0, prearm_ok_s=7.0)
    cfg = BridgeCfg(profile="ardupilot")
    machine = _run(copter, cfg, 8.5, fresh_from=8.0)
    assert machine.state in ("TAKEOFF", "CLIMB")
    machine.on_stale(8.6)  # the follower died during the climb
    machine = _run(copter, cfg, 20.0, fresh_from=1e9, machine=machine, t0=8.6)
    assert machine.state == "STREAMING" and machine.stale_requests == 1
    assert copter.mode == 17  # BRAKE


def test_a_dead_follower_brakes_then_lands_if_configured() -> None:
    copter = Copter(ekf_ready_s=6.0, prearm_ok_s=7.0)
    cfg = BridgeCfg(profile="ardupilot", stale_land_s=5.0)
    machine = _run(copter, cfg, 20.0, fresh_from=8.0)
    assert machine.state == "STREAMING"
    machine.on_stale(20.0)
    assert copter.mode == 17  # BRAKE at once
    machine = _run(copter, cfg, 24.9, fresh_from=1e9, machine=machine, t0=20.1)
    assert copter.mode == 17
    machine = _run(copter, cfg, 30.0, fresh_from=1e9, machine=machine, t0=25.0)
    assert copter.mode == 9 and machine.stale_requests == 2  # LAND, once
    with pytest.raises(ConfigError, match="stale_land_s"):
        BridgeCfg(profile="px4", stale_land_s=5.0)


def test_emulator_sequence_is_unchanged_and_not_watched() -> None:
    copter = Copter(ekf_ready_s=0.0, prearm_ok_s=0.0)
    machine = _run(copter, BridgeCfg(profile="emulator", takeoff=False), 3.0)
    assert _states(machine) == ["SET_MODE", "ARM", "STREAMING"]
    assert not copter.sent(CMD_INTERVAL)
    copter.armed = False  # the emulator disarms a landed vehicle: the sim owns it
    machine = _run(copter, BridgeCfg(profile="emulator", takeoff=False), 6.0,
                   machine=machine, t0=3.1)
    assert machine.state == "STREAMING" and len(copter.sent(CMD_ARM)) == 1


def test_px4_waits_for_position_then_prestreams_before_offboard_and_arming() -> None:
    status = VehicleStatus("px4")
    link = Copter()
    machine = Startup(link, status, BridgeCfg(profile="px4", prestream_s=1.2), name="px4")
    link.t = 0.0
    status.update(m.MAVLink_heartbeat_message(2, 12, 0, px4_custom_mode(3), 3, 3), 0.0)
    machine.poll(0.0, 2.0)
    machine.poll(0.1, 2.0)
    assert machine.state == "WAIT_READY" and not machine.streaming
    status.update(m.MAVLink_local_position_ned_message(0, 0, 0, 0, 0, 0, 0), 0.2)
    machine.poll(0.2, 2.0)
    assert machine.state == "PRESTREAM" and machine.streaming
    for t in (0.3, 1.0, 1.6):
        machine.poll(t, 2.0)
    assert machine.state == "SET_MODE" and not link.sent(CMD_ARM)
    with pytest.raises(ConfigError, match="rate_hz"):
        BridgeCfg(profile="px4", rate_hz=2.0)


def test_timings_are_config_keys_with_ranges() -> None:
    with pytest.raises(ConfigError, match=r"bridge\.backoff_max_s"):
        BridgeCfg(backoff_s=5.0, backoff_max_s=1.0)
    with pytest.raises(ConfigError, match="give_up_s"):
        BridgeCfg(give_up_s=-1.0)
    with pytest.raises(ConfigError, match="position_max_age_s"):
        BridgeCfg(position_max_age_s=0.0)


def test_every_timing_is_a_flag_of_rdv_bridge() -> None:
    from bridge.daemon import SHORTHANDS, _parser, _settings

    timings = [f for f in BridgeCfg.__dataclass_fields__ if f.endswith(("_s", "_hz"))
               or f in ("retries", "takeoff_min_m")]
    flagged = {key for _, key, _ in SHORTHANDS}
    assert set(timings) <= flagged, set(timings) - flagged
    args = _parser().parse_args(["--run-id", "r", "--router-port", "7447", "--base-port",
                                 "5760", "--profile", "ardupilot", "--give-up-s", "120",
                                 "--backoff-s", "2", "--retries", "5", "--stale-land-s", "10"])
    settings, agents = _settings(args)
    assert (settings.give_up_s, settings.backoff_s, settings.retries, settings.stale_land_s) \
        == (120.0, 2.0, 5, 10.0) and agents == ["f1"]
    with pytest.raises(ConfigError, match=r"bridge\.give_up_s"):
        _settings(_parser().parse_args(["--run-id", "r", "--router-port", "7447",
                                        "--base-port", "5760", "--give-up-s", "-1"]))


def test_a_late_refusal_of_another_command_does_not_back_off() -> None:
    status = VehicleStatus("emulator")
    link = Copter()
    link.t = 0.0
    machine = Startup(link, status, BridgeCfg(profile="emulator", takeoff=False), name="e")
    status.update(m.MAVLink_heartbeat_message(2, 3, 1, 4, 3, 3), 0.0)  # GUIDED already
    machine.poll(0.0, 2.0)
    machine.poll(0.1, 2.0)
    assert machine.state == "ARM"
    machine.on_ack(CMD_MODE, FAILED)  # a late answer to an earlier DO_SET_MODE
    machine.poll(0.2, 2.0)
    assert machine.state == "ARM" and link.sent(CMD_ARM) == [0.0]


def test_an_armed_vehicle_is_not_held_back_by_its_prearm_bit() -> None:
    status = VehicleStatus("ardupilot")
    status.update(m.MAVLink_local_position_ned_message(0, 0, 0, -3, 0, 0, 0), 1.0)
    status.update(m.MAVLink_sys_status_message(PREARM, PREARM, 0, *[0] * 10), 1.0)
    assert not status.position_ready(1.0, 2.0)[0]
    status.update(m.MAVLink_heartbeat_message(2, 3, m.MAV_MODE_FLAG_SAFETY_ARMED, 4, 4, 3), 1.0)
    assert status.position_ready(1.0, 2.0) == (True, "")
