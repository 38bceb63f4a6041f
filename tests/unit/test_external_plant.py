"""The external plant's pure parts: the bridge's frame map and start phase, the world's
telemetry tracks and its virtual deck, the fleet the launcher resolves, the config's rules,
and a landed follower's deck-riding setpoint. No sockets, no SITL."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agents import wire
from agents.config import ConfigError, load_config
from agents.follower import MODE_LANDED, StepOutput
from agents.policy import Decision, FollowerPolicy
from agents.rendezvous import start_positions
from bridge.frame_map import FrameMap
from bridge.setpoints import LEAD_SHIFT_MAX_S, setpoint_at
from bridge.start_phase import StartPhase
from sim.runtime.external import bridge_overrides, external_vehicles
from sim.runtime.seeds import world_stream
from sim.world.external_plant import ExternalWorld, TelemetryTrack

EXTERNAL = Path(__file__).resolve().parents[2] / "config" / "external.toml"


def _cfg(*sets: str):
    return load_config(EXTERNAL, ["scenario.followers=2", *sets])


# ---------------------------------------------------------------- the frame map


def test_frame_map_moves_positions_only_and_round_trips() -> None:
    fm = FrameMap.of([[0.0, 0.0, 0.0], [2.5, 4.0, -3.0]], 1)
    world = np.array([1.0, 2.0, 10.0])
    assert np.allclose(fm.to_local(world), [-1.5, -2.0, 13.0])  # 13 m above its home
    assert np.allclose(fm.to_world(fm.to_local(world)), world)
    sp = wire.Setpoint(wire.Header("f2", 1, 1, 0.2), world, np.array([1.0, 0, 0]),
                       np.array([0, 0.5, 0]), 0.3)
    local = fm.setpoint_to_local(sp)
    assert np.allclose(local.pos_m, [-1.5, -2.0, 13.0])
    assert np.array_equal(local.vel_mps, sp.vel_mps) and local.yaw_rad == sp.yaw_rad
    state = np.arange(9.0)
    out = fm.state_to_world(state)
    assert np.allclose(out[:3], state[:3] + np.array([2.5, 4.0, -3.0]))
    assert np.array_equal(out[3:], state[3:])


def test_frame_map_without_origins_is_the_identity() -> None:
    fm = FrameMap.of([], 3)
    sp = wire.Setpoint(wire.Header("f4", 1, 1, 0.2), np.ones(3), np.zeros(3), np.zeros(3), 0)
    assert fm.setpoint_to_local(sp) is sp
    with pytest.raises(ValueError, match="none for vehicle 3"):
        FrameMap.of([[0, 0, 0], [1, 1, 1]], 2)


# ---------------------------------------------------------------- the start phase


def test_start_phase_streams_the_start_until_the_follower_and_latches_reaching_it() -> None:
    ph = StartPhase("f1", np.array([0.0, 0.0, 13.0]), tol_m=0.3)
    sp = ph.setpoint(5.0)
    assert sp is not None and np.allclose(sp.pos_m, [0, 0, 13]) and sp.header.stamp == 5.0
    still, climbing = np.zeros(3), np.array([0.0, 0.0, 2.0])
    assert not ph.observe(np.array([0.0, 0.0, 11.0]), still, 6.0)
    assert ph.error_m == pytest.approx(2)
    assert not ph.observe(np.array([0.0, 0.0, 13.0]), climbing, 6.5)  # passing through
    assert ph.observe(np.array([0.1, 0.0, 12.8]), still, 7.0) and ph.reached_at == 7.0
    assert ph.reached_error_m == pytest.approx(np.hypot(0.1, 0.2))
    assert ph.observe(np.array([0.0, 0.0, 10.0]), still, 8.0)  # latched: it was there once
    assert ph.reached_at == 7.0
    ph.follower_began()
    assert ph.setpoint(9.0) is None  # over for good: a silent follower is a stale one


def test_a_setpoint_moved_along_its_motion_to_the_moment_it_is_sent() -> None:
    sp = wire.Setpoint(wire.Header("f1", 1, 1, 0.2), np.array([1.0, 0, 5]),
                       np.array([2.0, 0, 0]), np.array([1.0, 0, 0]), 0.1)
    early = setpoint_at(sp, -0.2)  # sent 0.2 s before it is due
    assert np.allclose(early.pos_m, [1.0 - 0.4 + 0.02, 0, 5])
    assert np.allclose(early.vel_mps, [1.8, 0, 0]) and early.yaw_rad == sp.yaw_rad
    assert setpoint_at(sp, 0.0) is sp
    far = setpoint_at(sp, 9.0)  # clipped
    assert np.allclose(far.pos_m[0], 1.0 + 2.0 * LEAD_SHIFT_MAX_S + 0.5 * LEAD_SHIFT_MAX_S ** 2)


# ---------------------------------------------------------------- telemetry tracks


def _state(p, v=(0.0, 0.0, 0.0)) -> np.ndarray:
    x = np.zeros(9)
    x[:3], x[3:6] = p, v
    return x


def test_track_interpolates_between_samples_and_flies_on_by_velocity_then_holds() -> None:
    tr = TelemetryTrack(max_age_s=0.5)
    assert tr.at(1.0) is None
    tr.add(1.0, _state((0, 0, 10), (1, 0, 0)))
    tr.add(1.1, _state((0.1, 0, 10), (1, 0, 0)))
    x, age = tr.at(1.05)
    assert np.allclose(x[:3], [0.05, 0, 10]) and age == 0.0
    x, age = tr.at(1.3)  # 0.2 s past the newest: flown on by its velocity
    assert np.allclose(x[:3], [0.3, 0, 10]) and age == pytest.approx(0.2)
    x, _ = tr.at(3.0)  # held after max_age_s
    assert np.allclose(x[:3], [0.6, 0, 10])
    x, _ = tr.at(0.5)  # before the oldest: the oldest
    assert np.allclose(x[:3], [0, 0, 10])
    tr.add(1.05, _state((9, 9, 9)))  # older than the newest: counted, not kept
    assert tr.out_of_order == 1 and tr.received == 2


class _Clock:
    """A fake wall clock: sleeping moves it."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


def test_world_samples_every_vehicle_at_each_substep_instant_of_the_step() -> None:
    cfg = _cfg()
    clk = _Clock()
    w = ExternalWorld(cfg, world_stream(0), clock=clk, sleep=clk.sleep)
    starts = start_positions(cfg)
    # vehicle 0 moves at 1 m/s east, vehicle 1 hovers; 50 Hz samples over the step
    for k in range(16):
        t = 100.0 + 0.02 * k
        w.on_telemetry(0, t, _state(starts[0] + [0.02 * k, 0, 0], (1, 0, 0)), "GUIDED")
        w.on_telemetry(1, t, _state(starts[1]), "GUIDED")
    w.report()  # the tick at 100.0
    assert np.allclose(w.x[0, :3], starts[0])
    fine_p, fine_pl, meas = w.advance(np.zeros(2), {}, w.names)
    assert clk.t == pytest.approx(100.2)  # it waited for the step's end
    h = cfg.scenario.dt / cfg.plant.substeps
    assert np.allclose(fine_p[:, 0, 0] - starts[0][0], h * np.arange(1, 11), atol=1e-9)
    assert np.allclose(fine_p[:, 1], starts[1])
    assert np.allclose(fine_pl[:, 2], 0.0)  # the deck is world z = 0
    assert len(meas.sweeps) == round(cfg.scenario.dt * cfg.predictor.meas_rate)
    assert w.modes == [["GUIDED", "GUIDED"]]
    assert w.report_json()["vehicles"]["f1"]["samples"] == 16


def test_a_step_is_the_interval_after_its_scheduled_tick() -> None:
    cfg = _cfg()
    clk = _Clock()
    w = ExternalWorld(cfg, world_stream(0), clock=clk, sleep=clk.sleep)
    clk.t = 100.03  # the tick due at 100.0 went out late: its step still ends at 100.2
    w.report(100.0)
    assert w.tick_wall == pytest.approx(100.0)
    w.advance(np.zeros(2), {}, w.names)
    assert clk.t == pytest.approx(100.2)
    clk.t = 103.0  # a step whose inputs came after its end (the cold first one): no wait
    w.report(100.2)
    w.advance(np.zeros(2), {}, w.names)
    assert clk.t == pytest.approx(103.0)


def test_world_waits_for_no_one_it_has_not_heard() -> None:
    cfg = _cfg()
    clk = _Clock()
    w = ExternalWorld(cfg, world_stream(0), clock=clk, sleep=clk.sleep)
    w.report()
    w.advance(np.zeros(2), {}, w.names)
    assert np.allclose(w.x[:, :3], start_positions(cfg))  # unheard: kept where they start
    assert w.missing and w.missing[0] == "f1:0"


# ---------------------------------------------------------------- the fleet and its bridge


def test_origins_default_to_the_start_circle_at_minus_the_deck_height() -> None:
    cfg = _cfg("external.deck_height_m=4.0")
    fleet = external_vehicles(cfg)
    starts = start_positions(cfg)
    assert fleet.urls is None
    assert np.allclose(fleet.origins[:, :2], starts[:, :2])
    assert np.allclose(fleet.origins[:, 2], -4.0)
    sets = bridge_overrides(cfg, fleet)
    got = load_config(None, ['bridge.profile="ardupilot"', *sets]).bridge
    assert np.allclose(got.origins_enu_m, fleet.origins, atol=1e-4)
    assert np.allclose(got.start_enu_m, starts, atol=1e-4)
    assert got.end_action == "land"
    px4 = _cfg('bridge.profile="px4"', "bridge.stale_land_s=0")
    got = load_config(None, ['bridge.profile="px4"',
                             *bridge_overrides(px4, external_vehicles(px4))]).bridge
    assert got.end_action == "none"  # PX4's offboard-loss failsafe decides


def test_a_sitl_listing_gives_the_urls_and_homes(tmp_path: Path) -> None:
    rows = [{"agent": "f1", "url": "tcp:127.0.0.1:5960", "start_enu_m": [1, 2, 10],
             "origin_enu_m": [1.5, 2.5, 0.0]},
            {"agent": "f2", "url": "tcp:127.0.0.1:5970", "start_enu_m": [-1, -2, 10]}]
    (tmp_path / "sitl.json").write_text(json.dumps({"instances": rows}))
    cfg = _cfg(f'external.sitl_json="{tmp_path / "sitl.json"}"')
    fleet = external_vehicles(cfg)
    assert fleet.urls == ["tcp:127.0.0.1:5960", "tcp:127.0.0.1:5970"]
    assert np.allclose(fleet.origins, [[1.5, 2.5, -3.0], [-1, -2, -3.0]])
    got = load_config(None, ['bridge.profile="ardupilot"',
                             *bridge_overrides(cfg, fleet)]).bridge
    assert got.urls(2) == fleet.urls
    (tmp_path / "sitl.json").write_text(json.dumps({"instances": rows[:1]}))
    with pytest.raises(ConfigError, match="no instance for f2"):
        external_vehicles(cfg)


def test_config_rules_of_the_external_plant() -> None:
    with pytest.raises(ConfigError, match=r"runtime\.clock"):
        _cfg('runtime.clock="lockstep"')
    with pytest.raises(ConfigError, match=r"bridge\.profile"):
        _cfg('bridge.profile="emulator"')
    with pytest.raises(ConfigError, match=r"1 homes"):
        _cfg("external.origins_m=[[0, 0]]")
    with pytest.raises(ConfigError, match=r"origins_m\[0\]"):
        _cfg("external.origins_m=[[0, 0, 0], [1, 1, 1]]")
    with pytest.raises(ConfigError, match=r"bridge.start_enu_m\[0\]"):
        _cfg("bridge.start_enu_m=[[0, 0]]")
    with pytest.raises(ConfigError, match="end_action"):
        load_config(None, ['bridge.profile="px4"', 'bridge.end_action="land"'])
    assert load_config().external.deck_height_m == 5.0  # the section's defaults elsewhere


# ---------------------------------------------------------------- riding the deck


class _Agent:
    name = "f1"


def _landed_decision(ride: bool, cfg) -> tuple[FollowerPolicy, Decision]:
    pol = FollowerPolicy(_Agent(), cfg, attitude_from_plan=True, ride_deck=ride)  # type: ignore[arg-type]
    pol.att_plan = np.array([0.0, 0.0, 0.4])
    plan = np.zeros((21, 9))
    plan[:, 0] = 1.0 + 0.2 * np.arange(21)  # the deck moving east at 1 m/s
    plan[:, 3] = 1.0
    out = StepOutput(MODE_LANDED, None, plan)
    return pol, Decision(out, np.zeros(4), np.zeros((1, 4)), True, False, ride)


def test_a_landed_follower_rides_a_virtual_deck_only() -> None:
    cfg = _cfg()
    pol, d = _landed_decision(True, cfg)
    assert d.sends_setpoint
    pos, vel, acc, yaw = pol.setpoint(d)
    assert np.allclose(pos, [1.2, 0, 0]) and np.allclose(vel, [1, 0, 0])
    assert np.allclose(acc, 0.0) and yaw == pytest.approx(0.4)
    _, d = _landed_decision(False, cfg)
    assert not d.sends_setpoint  # the other plants: the deck carries it


# ---------------------------------------------------------------- launcher and record


def test_the_launcher_starts_the_bridge_on_the_listing_with_frames_and_starts(
        tmp_path: Path) -> None:
    from sim.runtime.launch import _external_bridge_cmd

    rows = [{"agent": f"f{i}", "url": f"tcp:127.0.0.1:{5960 + 10 * i}",
             "start_enu_m": [0, 0, 10], "origin_enu_m": [i, -i, 0]} for i in (1, 2)]
    (tmp_path / "sitl.json").write_text(json.dumps({"instances": rows}))
    sets = ["--set", "scenario.followers=2", "--set",
            f'external.sitl_json="{tmp_path / "sitl.json"}"']
    cfg = load_config(EXTERNAL, [s for s in sets if s != "--set"])
    cmd = _external_bridge_cmd(cfg, [str(EXTERNAL), *sets], "r1", 7447, tmp_path)
    assert cmd[cmd.index("-m") + 2] == "bridge" and cmd[-1] == str(tmp_path / "bridge.json")
    overrides = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"]
    got = load_config(EXTERNAL, overrides).bridge  # what the bridge process will load
    assert got.profile == "ardupilot" and got.urls(2) == [r["url"] for r in rows]
    assert np.allclose(got.origins_enu_m, [[1, -1, -3], [2, -2, -3]])
    assert np.allclose(got.start_enu_m, start_positions(cfg), atol=1e-4)
    assert (got.end_action, got.lead_s) == ("land", cfg.external.setpoint_lead_s)


def test_metrics_report_each_outside_vehicle(tmp_path: Path) -> None:
    from sim.runtime.merge import _external_report

    (tmp_path / "bridge.json").write_text(json.dumps({"vehicles": {"f1": {
        "url": "tcp:127.0.0.1:5960", "state": "STREAMING", "streaming_s": 49.3,
        "start_reached_s": 50.2, "start_error_m": 0.17, "ended_s": 66.0,
        "setpoints_forwarded": 700}}}))
    (tmp_path / "external.json").write_text(json.dumps({
        "vehicles": {"f1": {"samples": 1500}}, "sample_age_ms": {"median": 30.0}}))
    rep = _external_report(_cfg(), tmp_path)
    v = rep["vehicles"]["f1"]
    assert (v["streaming_s"], v["start_reached_s"], v["ended_s"]) == (49.3, 50.2, 66.0)
    assert v["telemetry_samples"] == 1500 and rep["sample_age_ms"] == {"median": 30.0}
    assert rep["deck_height_m"] == 3.0 and rep["end_action"] == "land"
    assert _external_report(_cfg(), tmp_path / "none")["vehicles"] == {}  # nothing left
