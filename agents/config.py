"""Scenario configuration: one frozen dataclass tree, loaded from TOML and validated.

Every field carries its allowed range or choices; a broken file is refused with the dotted
key and what was allowed. Values marked [choice] in the docs are ours, not the paper's.
"""

from __future__ import annotations

import codecs
import dataclasses
import hashlib
import json
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.fields import Checked, ConfigError, build, rule_text, section_type, setting

__all__ = ["BRIDGE_PROFILES", "DEFAULT_SCENARIO", "MAVLINK_SCHEMES", "SETPOINT_CONTENTS",
           "STALE_ACTIONS",
           "AutopilotCfg", "BridgeCfg", "CommCfg", "Config", "DisturbanceCfg", "ExternalCfg",
           "FollowerCfg", "LeaderCfg", "PlantCfg", "PlatformCfg", "PredictorCfg", "RuntimeCfg",
           "SafetyCfg", "ScenarioCfg", "SolverCfg", "iter_fields", "load_config",
           "parse_override", "read_scenario_text", "validate"]

_f = setting  # every section's field helper: default, rule and meaning together

#: the scenario file a command loads when it is given none (the paper's)
DEFAULT_SCENARIO = Path(__file__).resolve().parents[1] / "config" / "paper.toml"



@dataclass(frozen=True)
class ScenarioCfg:
    name: str = _f("paper", doc="scenario name written into the results")
    followers: int = _f(6, lo=1, hi=64, doc="number of follower quadrotors M")
    dt: float = _f(0.2, lo=0.01, hi=1.0, doc="control step, s")
    horizon: int = _f(20, lo=2, hi=100, doc="prediction horizon N, steps")
    max_steps: int = _f(60, lo=1, hi=10000,
                         doc="steps to run at most (stops early when all landed)")
    seed: int = _f(0, lo=0, doc="seed of every random draw of a run")


@dataclass(frozen=True)
class PlatformCfg:
    radius: float = _f(2.5, lo=0.1, doc="landing platform radius r, m (paper: 5 r_safe)")
    r_safe: float = _f(0.5, lo=0.01, doc="radius needed for a safe landing, m")
    spot_radius: float = _f(1.5, lo=0.0, doc="radius of the circle of landing spots, m (3 r_safe)")
    h_s: float = _f(2.0, lo=0.0, doc="funnel safety height h_s, m")
    beta: float = _f(1.0, lo=1e-3, hi=100.0, doc="funnel slope beta")
    assignment: str = _f("opposite", choices=("opposite", "nearest", "optimal"),
                         doc="spot assignment: diagonally opposite the start (paper), nearest "
                             "by angle, or optimal (least total squared horizontal distance)")
    rings: list = _f([], doc="[choice] landing spots on rings: [{radius, count, phase?}], "
                             "inner first; empty: the paper's single circle of spot_radius")
    landing_order: str = _f("none", choices=("none", "inner_first"),
                            doc="[choice] priorities: inner_first starts followers bound for "
                                "inner rings lower (start_height_step per ring) so that "
                                "followers do not reach the deck together")


@dataclass(frozen=True)
class FollowerCfg:
    start_radius: float = _f(5.0, lo=0.0, doc="initial circle radius, m")
    start_height: float = _f(10.0, lo=0.0, doc="initial height, m")
    q: list = _f([10.0, 10.0, 5.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], doc="diagonal of Q_f (9)")
    input_rate_weight: float = _f(0.0, lo=0.0, doc="[choice] weight of ||u_k - u_{k-1}||^2, off")
    eps: float = _f(0.1, lo=1e-3, hi=1.0, doc="landing tolerance epsilon, m")
    eps_sigmas: float = _f(2.5, lo=0.0, hi=5.0,
                           doc="[choice] std devs of the platform estimate kept inside eps")
    thrust_min_g: float = _f(0.5, lo=0.0, hi=1.0, doc="minimum thrust, multiples of g")
    thrust_max_g: float = _f(1.5, lo=1.0, hi=4.0, doc="maximum thrust, multiples of g")
    tilt_max: float = _f(0.5, lo=0.05, hi=1.2, doc="|phi|,|theta| and their references, rad")
    yaw_rate_max: float = _f(1.0, lo=0.0, hi=10.0, doc="|psi_dot_ref|, rad/s")
    vxy_max: float = _f(3.0, lo=0.1, hi=30.0, doc="|v_x|, |v_y| bound, m/s")
    vz_min: float = _f(-3.0, lo=-30.0, hi=0.0, doc="lowest vertical speed, m/s")
    vz_max: float = _f(2.0, lo=0.0, hi=30.0, doc="highest vertical speed, m/s")
    reference_velocity: str = _f("leader", choices=("leader", "zero"),
                                 doc="[choice] velocity part of the follower reference")
    start_height_step: float = _f(0.0, lo=0.0, hi=10.0,
                                  doc="[choice] with platform.landing_order, extra start "
                                      "height per priority rank (ring), m")


@dataclass(frozen=True)
class LeaderCfg:
    speed: float = _f(0.0, lo=0.0, hi=3.0, doc="[choice] reference surge speed, m/s")
    heading: float = _f(0.0, lo=-3.15, hi=3.15, doc="reference heading, rad")
    turn_rate: float = _f(0.0, lo=-0.35, hi=0.35, doc="reference yaw rate (gentle arc), rad/s")
    q: list = _f([10.0, 10.0, 10.0, 1.0, 1.0, 1.0], doc="diagonal of Q_l (6)")
    tau_x_max: float = _f(130.0, lo=0.0, doc="|tau_X| bound, N")
    tau_n_max: float = _f(70.0, lo=0.0, doc="|tau_N| bound, N m")
    r_rate: list = _f([1.0, 1.0],
                      doc="[choice] weights of each input's change per step, in units of its "
                          "bound (2): keeps the boat's thrust from chattering between its "
                          "bounds (the paper's cost has none)")


@dataclass(frozen=True)
class SafetyCfg:
    R: float = _f(1.0, lo=0.0, doc="minimum inter-agent distance R, m (paper: 2 r_safe)")
    c_z: float = _f(1.0, lo=1.0, hi=10.0, doc="C = diag(1, 1, c_z): downwash shape")
    p: float = _f(0.95, lo=0.5, hi=0.9999, doc="probabilistic confidence p; s = -2 ln(1-p)")
    margin: float = _f(0.0, lo=0.0, hi=1.0,
                       doc="[choice] added on top of the separation budget's radius (which "
                           "is derived from the disturbance and model bounds), m")
    hc_margin: float = _f(0.1, lo=0.0, hi=1.0,
                          doc="[choice] the OCP's funnel is h_s + hc_margin high, m")
    intersample: int = _f(2, lo=1, hi=8, doc="constraint points per step (2: mid-step and end)")
    predicted_steps: int = _f(1, lo=1, hi=100,
                              doc="[choice] horizon steps over which EKF-predicted neighbour "
                                  "points are constrained: where the calibrated prediction "
                                  "sets hold p (the paper's remark: the sets grow; a "
                                  "manoeuvring quadrotor's are meters wide 0.8 s ahead)")
    cell_steps: int = _f(4, lo=1, hi=100,
                         doc="[choice] horizon steps over which a neighbour known only from "
                             "measurements is kept to its side of the buffered cell")
    intersample_order: int = _f(3, lo=1, hi=3,
                                doc="the intermediate points: Taylor expansions from the step's "
                                    "start of order 1 (p + h v) or 2, or 3: the cubic Hermite "
                                    "point of the step's end points (the points the "
                                    "neighbours interpolate)")
    compat: bool = _f(True, doc="[choice] compatibility: a follower's new plan stays within its "
                               "budget of the plan it broadcast last, and a neighbour's plan is "
                               "avoided by what its replanning may change (false: the paper's "
                               "constraints, with safety.margin)")
    compat_weight: float = _f(1.0, lo=0.0, hi=10.0,
                              doc="[choice] the compatibility slack's penalty relative to "
                                  "soft_penalty")
    cell_weight: float = _f(1.0, lo=0.0, hi=10.0,
                            doc="[choice] the penalty of the cells' slack relative to "
                                "soft_penalty")
    compat_steps: int = _f(4, lo=0, hi=100,
                           doc="[choice] lookahead steps over which a neighbour's plan is "
                               "inflated by every replanning still to come before the point "
                               "is flown (the avoided sets only shrink as they come closer); "
                               "beyond, by as many as at this step")
    tighten: bool = _f(True, doc="tighten by sqrt(s lambda_max(P)) against EKF predictions")
    soft_penalty: float = _f(1e4, lo=0.0, doc="L1 exact-penalty weight of constraint slacks")
    unheard: str = _f("cell", choices=("cell", "predict"),
                      doc="[choice] against a neighbour known only from measurements: stay in "
                          "a buffered Voronoi half-space (cell) or avoid its EKF prediction")
    keep_right: float = _f(0.35, lo=0.0, hi=1.2,
                           doc="[choice] the cell's boundary turned clockwise by this angle, "
                               "rad, so two unheard followers pass each other on the right")
    neighbour_slots: int = _f(5, lo=0, hi=63,
                              doc="[choice] neighbour slots K of the compiled OCP; only "
                                  "neighbours whose constraints can bind fill them; with more "
                                  "such, the K nearest the previous plan, the plan checked "
                                  "against the rest (the full-size OCP when one would bind)")
    selection_margin: float = _f(0.2, lo=0.0, hi=10.0,
                                 doc="[choice] slack added to the reachable box when deciding "
                                     "which neighbours can bind, and the clearance a plan must "
                                     "keep from the neighbours left out (RK4 and Taylor-point "
                                     "errors), m")


@dataclass(frozen=True)
class SolverCfg:
    name: str = _f("fatrop", choices=("fatrop", "ipopt"),
                   doc="NLP solver: fatrop (structure-exploiting) or ipopt (reference)")
    max_iter: int = _f(60, lo=1, hi=10000, doc="iteration limit per solve")
    tol: float = _f(1e-3, lo=1e-10, hi=1e-1, doc="solver tolerance")
    max_shift_steps: int = _f(20, lo=0, hi=1000,
                              doc="failed solves in a row flown on the shifted previous plan "
                                  "before braking to a hover")
    max_fallback_steps: int = _f(10, lo=0, hi=1000,
                                 doc="after this many steps in a row on the fallback ladder "
                                     "a follower stops publishing setpoints, so that its "
                                     "autopilot's setpoint-loss failsafe takes over (0: "
                                     "never)")
    resumes: int = _f(2, lo=0, hi=100,
                      doc="[choice] a solve that ran out of iterations is solved on from "
                          "where it stopped up to this many times, before and after its cold "
                          "retry (on the realtime clock while the time left allows)")
    first_resumes: int = _f(4, lo=0, hi=100,
                            doc="[choice] in the sequential first iteration, a solve that ran "
                                "out of iterations is solved on from where it stopped up to "
                                "this many more times (no deadline before the fleet moves)")
    codegen: bool = _f(False, doc="compile the NLP functions to C (cached on disk; "
                                 "the first build of a problem takes ~20 s)")
    mu_init: float = _f(1e-1, lo=1e-9, hi=10.0, doc="initial barrier parameter (warm starts)")
    accept_violation: float = _f(1e-3, lo=0.0, hi=1.0,
                                 doc="largest constraint violation of an accepted iterate")
    inject_failures: float = _f(0.0, lo=0.0, hi=1.0,
                                doc="[test] fraction of follower solves made to fail (fault "
                                    "injection; seeded per follower)")
    inject_timeouts: float = _f(0.0, lo=0.0, hi=1.0,
                                doc="[test] fraction of follower solves that overrun their "
                                    "time (fail; on the realtime clock they also miss the "
                                    "deadline)")


@dataclass(frozen=True)
class PredictorCfg:
    use_ekf: bool = _f(True, doc="false: naive baseline, last received plan used unshifted")
    ekf: str = _f("native", choices=("native", "filterpy"),
                  doc="EKF implementation: native (filterpy's equations, fast: the "
                      "quadrotor filter runs per axis on floats) or filterpy's "
                      "ExtendedKalmanFilter itself (reference; equal to 1e-9)")
    meas_rate: float = _f(25.0, lo=1.0, hi=1000.0, doc="measurement rate, Hz")
    sigma_p: float = _f(0.1, lo=0.0, hi=10.0, doc="position measurement noise, m")
    sigma_psi: float = _f(0.05, lo=0.0, hi=3.0, doc="heading measurement noise, rad")
    q_u: float = _f(1e-4, lo=0.0, doc="boat surge process noise of the hull's own "
                                      "manoeuvres, m^2/s^3 (the boat filter adds the "
                                      "current's, disturbance.boat_sigma^2)")
    q_v: float = _f(1e-4, lo=0.0, doc="boat sway process noise of the hull's own "
                                      "manoeuvres, m^2/s^3 (plus disturbance.boat_sigma^2)")
    q_r: float = _f(5e-5, lo=0.0, doc="boat yaw process noise, rad^2/s^3")
    q_acc: float = _f(2.0, lo=0.0,
                      doc="[choice] quadrotor white-acceleration density, m^2/s^3 (a "
                          "manoeuvring quadrotor's: the filter follows it without the lag of "
                          "a smooth one; the prediction sets are calibrated on top)")
    calibrate: bool = _f(False, doc="[choice] scale the quadrotor filter's prediction sets by "
                                    "the factors its own measured errors call for "
                                    "(agents/calibration.py; off: the sets it makes against "
                                    "unheard followers block the fleet, docs/CONCEPTS.md); "
                                    "false: the filter's own claim")
    q_acc_min: float = _f(0.1, lo=0.0, doc="[choice] least adapted white-acceleration density")
    q_acc_max: float = _f(20.0, lo=0.0, doc="[choice] largest adapted white-acceleration density")
    q_adapt: float = _f(0.2, lo=0.0, hi=10.0,
                        doc="[choice] rate at which the quadrotor filter's density follows its "
                            "innovations (per sample; 0: fixed at q_acc)")
    warmup: float = _f(2.0, lo=0.0, hi=60.0,
                       doc="[choice] seconds of measurements the filters get before t = 0, s")
    max_age: int = _f(19, lo=0, hi=1000, doc="plans older than this (steps) are not used")


@dataclass(frozen=True)
class DisturbanceCfg:
    enabled: bool = _f(True, doc="plant disturbances on")
    boat_sigma: float = _f(0.02, lo=0.0, doc="boat body-velocity OU intensity, m/s/sqrt(s)")
    boat_tau: float = _f(2.0, lo=0.01, doc="boat OU time constant, s")
    boat_bound: float = _f(0.2, lo=0.0, doc="bound of the boat velocity disturbance, m/s")
    quad_sigma: float = _f(0.1, lo=0.0, doc="quadrotor acceleration OU intensity, m/s^2/sqrt(s)")
    quad_tau: float = _f(1.0, lo=0.01, doc="quadrotor OU time constant, s")
    quad_bound: float = _f(0.15, lo=0.0, doc="bound of the quadrotor acceleration disturbance")


@dataclass(frozen=True)
class CommCfg:
    leader_heard: bool = _f(False, doc="whether the followers receive the leader's plans")
    silent: list = _f([{"agent": "f1", "from_step": 10}],
                      doc="agents that lose every link: [{agent, from_step, until_step?}]")
    loss: float = _f(0.0, lo=0.0, hi=1.0, doc="Bernoulli loss probability on every link")
    network: dict = _f({}, doc="link model of the shaper: {default, links, blackouts} "
                               "(docs/NETWORK.md)")
    network_changes: list = _f([], doc="[{at_step, network}]: model changes during the run")
    sequential_first: bool = _f(True, doc="first iteration solved sequentially (paper's remark)")


@dataclass(frozen=True)
class PlantCfg:
    substeps: int = _f(10, lo=10, hi=1000, doc="integration substeps per control step")
    kind: str = _f("direct", choices=("direct", "autopilot", "external"),
                   doc="direct: the plant applies u*(0|t) (the paper); autopilot: the setpoint "
                       "x̂*(1|t) flies through the bridge, MAVLink and emulated autopilots "
                       "(JSBSim); external: through the bridge to vehicles the project does "
                       "not simulate (SITL or real autopilots; the [external] section)")


END_ACTIONS = ("none", "land", "hold")  # asked of every vehicle when the run ends


@dataclass(frozen=True)
class ExternalCfg(Checked):
    """The external plant (`plant.kind = "external"`): vehicles the project does not simulate,
    flown by the bridge on the realtime clock. The sim keeps the boat and a virtual deck
    (world z = 0) ``deck_height_m`` above the vehicles' home ground; each vehicle's local
    frame is its home, placed in the world frame by ``sitl_json`` or ``origins_m``."""

    SECTION = "external"

    sitl_json: str = _f("", doc="the listing `rdv sitl` wrote (sitl.json): each follower's "
                                "vehicle URL and home; empty: bridge.vehicles or "
                                "bridge.base_port, homes from origins_m")
    origins_m: list = _f([], doc="each follower's home (local origin) in the world frame, "
                                 "[[east, north], ...] m; empty: from sitl_json, else the "
                                 "followers' start positions (where rdv sitl puts them)")
    deck_height_m: float = _f(5.0, lo=0.0, hi=100.0,
                              doc="the virtual deck's height above the vehicles' home ground, "
                                  "m (world z = 0 is this high in each local frame)")
    start_tol_m: float = _f(0.3, lo=0.01, hi=10.0,
                            doc="a vehicle is at its start within this distance; the clock "
                                "starts once every vehicle is, m")
    end_action: str = _f("land", choices=("land", "hold"),
                         doc="when the run ends (every follower riding the deck, or the "
                             "steps out): LAND, or hold where they are (BRAKE); px4: its "
                             "offboard-loss failsafe decides")
    setpoint_lead_s: float = _f(0.17, lo=0.0, hi=0.5,
                                doc="the bridge's lead_s: a follower's x̂*(1|t) is due at "
                                    "(t+1) dt and reaches the bridge a solve after the tick, "
                                    "about this long before, s")
    telemetry_max_age_s: float = _f(0.5, lo=0.05, hi=10.0,
                                    doc="the newest telemetry sample is flown on (by its "
                                        "velocity) for at most this long, then held, s")

    def check(self) -> None:
        for i, o in enumerate(self.origins_m):
            if not isinstance(o, list | tuple) or len(o) != 2 or not all(
                    isinstance(v, int | float) and not isinstance(v, bool) for v in o):
                raise ConfigError(f"external.origins_m[{i}]: {o!r} must be [east, north] m")


# the MAVLink edge's vocabulary, as the bridge and autopilot sections allow it
BRIDGE_PROFILES = ("emulator", "ardupilot", "px4")  # which autopilot the bridge talks to
SETPOINT_CONTENTS = ("pos", "pos_vel", "pos_vel_acc")  # what a position target carries
STALE_ACTIONS = ("auto", "none", "brake", "loiter")  # asked of a vehicle whose setpoints stop
MAVLINK_SCHEMES = ("udpout", "udpin", "tcp", "tcpin")  # pymavlink URL schemes of a vehicle


@dataclass(frozen=True)
class AutopilotCfg(Checked):
    """The emulated ArduCopter-like autopilots (sim/world/autopilot.py) and how the followers
    use them. Their timeouts are ArduCopter's parameters (GUID_TIMEOUT, FS_GCS_TIMEOUT, ...)."""

    SECTION = "autopilot"

    base_port: int = _f(0, lo=0, hi=65000,
                        doc="UDP port of vehicle 1's MAVLink endpoint (vehicle i: +10 (i-1)); "
                            "0: free ports picked by the launcher")
    rate_hz: float = _f(400.0, lo=100.0, hi=2000.0, doc="flight dynamics rate (JSBSim), Hz")
    control_decimation: int = _f(2, lo=1, hi=8,
                                 doc="the controller runs every n-th flight-dynamics step")
    telemetry_hz: float = _f(20.0, lo=1.0, hi=50.0,
                             doc="SYS_STATUS, ATTITUDE, LOCAL_POSITION_NED etc. rate, Hz")
    heartbeat_hz: float = _f(1.0, lo=0.2, hi=10.0, doc="HEARTBEAT rate, Hz")
    setpoint_timeout_s: float = _f(1.0, lo=0.0, hi=60.0,
                                   doc="setpoint loss in GUIDED before the failsafe (BRAKE, "
                                       "then LAND), s; 0: off")
    brake_hold_s: float = _f(2.0, lo=0.0, hi=60.0,
                             doc="the setpoint-loss failsafe's BRAKE before LAND, s")
    gcs_timeout_s: float = _f(5.0, lo=0.0, hi=600.0,
                              doc="GCS heartbeat loss before LAND, s; 0: off")
    fence_radius_m: float = _f(500.0, lo=0.0, hi=100000.0,
                               doc="horizontal geofence about home, m; 0: off")
    fence_alt_max_m: float = _f(120.0, lo=0.0, hi=10000.0,
                                doc="geofence height above home, m; 0: off")
    land_speed_mps: float = _f(0.5, lo=0.1, hi=3.0, doc="LAND descent speed, m/s")
    rtl_alt_m: float = _f(15.0, lo=1.0, hi=500.0, doc="RTL height above home, m")
    auto_disarm_s: float = _f(10.0, lo=0.0, hi=600.0,
                              doc="armed on the ground without taking off, then disarmed, s; "
                                  "0: off")
    max_target_distance_m: float = _f(5000.0, lo=1.0, hi=1e6,
                                      doc="a position target farther than this is invalid, m")
    max_target_speed_mps: float = _f(20.0, lo=0.1, hi=100.0,
                                     doc="a velocity target faster than this is invalid, m/s")
    max_target_accel_mps2: float = _f(20.0, lo=0.1, hi=100.0,
                                      doc="an acceleration target above this is invalid, m/s^2")
    signing: bool = _f(False, doc="MAVLink 2 signing on every bridge-autopilot link")
    tracking_m: float = _f(0.13, lo=0.0, hi=10.0,
                           doc="bound on how far an autopilot's vehicle is from the MPC's plan "
                               "while it flies it, at rest, m (measured: docs/AUTOPILOT.md, "
                               "the autopilot plant): with safety.compat the followers plan "
                               "from the plan's own state, the separation budget carries "
                               "the bound and the funnel is kept by it across the ground")
    tracking_per_acc_s2: float = _f(0.02, lo=0.0, hi=10.0,
                                    doc="what the tracking bound grows by per m/s^2 of the "
                                        "acceleration the plan asks for, s^2")
    gcs_out: str = _f("", doc="HOST:PORT of a ground station every vehicle sends its stream to "
                              "from the start, as SITL's --out (a GCS listening on udp 14550 "
                              "finds them); empty: only to whoever sent to it")
    state_from: str = _f("telemetry", choices=("telemetry", "truth"),
                         doc="a follower's own state: its autopilot's telemetry, or the sim")

    def check(self) -> None:
        if self.gcs_out:
            host, _, port = self.gcs_out.rpartition(":")
            if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
                raise ConfigError(f"autopilot.gcs_out: {self.gcs_out!r} must be HOST:PORT "
                                  f"(port 1-65535) or empty")
        if self.rate_hz / self.control_decimation < 100.0:
            raise ConfigError(f"autopilot.control_decimation: {self.control_decimation} leaves "
                              f"the controller below 100 Hz at autopilot.rate_hz "
                              f"{self.rate_hz}")


@dataclass(frozen=True)
class BridgeCfg(Checked):
    """The MAVLink bridge (`rdv bridge`): which vehicles, what it streams, how it starts them.

    Vehicles: either ``vehicles`` (one MAVLink URL per follower, in follower order), or
    ``base_port`` with vehicle i at ``<base_scheme>:<base_host>:<base_port + port_spacing*i>``
    (ArduPilot SITL instance N: ``tcp`` on 5760 + 10 N).
    """

    SECTION = "bridge"

    profile: str = _f("emulator", choices=BRIDGE_PROFILES,
                      doc="the autopilot: our emulator, ArduPilot (GUIDED) or PX4 (OFFBOARD)")
    vehicles: list = _f([], doc="one MAVLink URL per follower (udpout:H:P, udpin:H:P, tcp:H:P, "
                                "tcpin:H:P); empty: base_port")
    base_port: int = _f(0, lo=0, hi=65535,
                        doc="vehicle 1's port (vehicle i: + port_spacing (i-1)); 0: none")
    base_scheme: str = _f("udpout", choices=MAVLINK_SCHEMES, doc="with base_port")
    base_host: str = _f("127.0.0.1", doc="with base_port: the vehicles' host")
    port_spacing: int = _f(10, lo=1, hi=1000, doc="with base_port: ports between vehicles")
    rate_hz: float = _f(20.0, lo=1.0, hi=100.0, doc="setpoint stream rate, Hz")
    stale_s: float = _f(0.5, lo=0.0, hi=10.0, lo_open=True,
                        doc="a setpoint that arrived longer ago than this is dead (not "
                            "forwarded), s")
    telemetry_hz: float = _f(10.0, lo=0.5, hi=100.0,
                             doc="Telemetry published per vehicle at most, Hz (lockstep: "
                                 "every sample)")
    heartbeat_hz: float = _f(1.0, lo=0.2, hi=10.0, doc="GCS heartbeat rate, Hz")
    signing_key_file: str = _f("", doc="MAVLink 2 signing key (32 bytes or 64 hex digits); "
                                       "empty: unsigned")
    component: int = _f(190, lo=1, hi=255,
                        doc="our MAVLink component id (190: MAV_COMP_ID_MISSIONPLANNER)")
    content: str = _f("pos_vel_acc", choices=SETPOINT_CONTENTS,
                      doc="what each SET_POSITION_TARGET_LOCAL_NED carries")
    use_yaw: bool = _f(True, doc="send the setpoints' yaw")
    frame: int = _f(1, choices=(1,), doc="MAV_FRAME of the targets: LOCAL_NED only")
    stale_action: str = _f("auto", choices=STALE_ACTIONS,
                           doc="asked of a vehicle whose setpoints go stale (auto: brake on "
                               "ardupilot, none otherwise; px4 has its own failsafe)")
    stale_land_s: float = _f(0.0, lo=0.0, hi=3600.0,
                             doc="emulator/ardupilot: still stale this long after the stale "
                                 "action, ask for LAND (a dead follower lands; 0: never), s")
    takeoff: bool = _f(True, doc="emulator/ardupilot: NAV_TAKEOFF before streaming")
    takeoff_min_m: float = _f(1.0, lo=0.0, hi=100.0, doc="lowest takeoff height, m")
    takeoff_timeout_s: float = _f(20.0, lo=1.0, hi=300.0, doc="climb confirmed within, s")
    ack_timeout_s: float = _f(1.0, lo=0.05, hi=30.0, doc="a command is re-sent after, s")
    retries: int = _f(3, lo=0, hi=20, doc="re-sends of an unconfirmed command (then backoff)")
    heartbeat_timeout_s: float = _f(30.0, lo=0.5, hi=600.0,
                                    doc="ardupilot/px4: no vehicle heartbeat this long is a "
                                        "lost link (start again); all: warn while waiting, s")
    backoff_s: float = _f(1.0, lo=0.05, hi=60.0,
                          doc="pause after a refused or unconfirmed command before the "
                              "start-up begins again; doubled each time, s")
    backoff_max_s: float = _f(10.0, lo=0.05, hi=600.0, doc="longest backoff pause, s")
    give_up_s: float = _f(0.0, lo=0.0, hi=86400.0,
                          doc="FAILED (for good) after this long without reaching STREAMING; "
                              "0: retry for ever, s")
    position_max_age_s: float = _f(2.0, lo=0.1, hi=60.0,
                                   doc="ardupilot/px4: a LOCAL_POSITION_NED older than this "
                                       "is no position estimate (no arming), s")
    prestream_s: float = _f(1.2, lo=1.0, hi=10.0, lo_open=True,
                            doc="px4: stream setpoints this long before OFFBOARD, s")
    lockstep: bool = _f(False, doc="a lockstep simulator: every telemetry sample published, the "
                                   "setpoint's stamp in time_boot_ms, alive once every link "
                                   "streams (docs/BRIDGE.md)")
    origins_enu_m: list = _f([], doc="each vehicle's local origin in the followers' world "
                                     "frame, [[x, y, z], ...] ENU m: setpoints are sent minus "
                                     "it, telemetry published plus it; empty: the same frame")
    start_enu_m: list = _f([], doc="each vehicle's start, [[x, y, z], ...] ENU m (world "
                                   "frame): flown to and held until its follower's setpoints "
                                   "come; alive once every vehicle is there; empty: none")
    start_tol_m: float = _f(0.3, lo=0.01, hi=10.0, doc="at its start within this distance, m")
    lead_s: float = _f(0.0, lo=0.0, hi=0.5,
                       doc="a setpoint's state is due this long after it arrives: each send "
                           "moves it along its velocity and acceleration to the moment it is "
                           "sent (an autopilot that propagates its target, as ArduCopter's "
                           "GUIDED does, flies the plan on time); 0: sent as it came, s")
    end_action: str = _f("none", choices=END_ACTIONS,
                         doc="ardupilot/emulator: when the run ends (the world's last "
                             "message, or the bridge stopped): LAND, hold (BRAKE) or nothing")

    def check(self) -> None:
        schemes = tuple(f"{s}:" for s in MAVLINK_SCHEMES)
        for url in self.vehicles:
            if not isinstance(url, str) or not url.startswith(schemes):
                raise ConfigError(f"bridge.vehicles: {url!r} must start with one of {schemes}")
        if not self.base_host or ":" in self.base_host:
            raise ConfigError(f"bridge.base_host: {self.base_host!r} must be a host name")
        if self.backoff_max_s < self.backoff_s:
            raise ConfigError(f"bridge.backoff_max_s {self.backoff_max_s} must be >= "
                              f"bridge.backoff_s {self.backoff_s}")
        if self.profile == "px4" and self.rate_hz <= 2.0:
            raise ConfigError(f"bridge.rate_hz {self.rate_hz} must be > 2 for px4 (PX4 leaves "
                              "OFFBOARD when setpoints come at 2 Hz or less)")
        if self.profile == "px4" and self.stale_land_s > 0:
            raise ConfigError("bridge.stale_land_s must be 0 for px4 (COM_OBL_RC_ACT decides)")
        for key in ("origins_enu_m", "start_enu_m"):
            for i, v in enumerate(getattr(self, key)):
                if not isinstance(v, list | tuple) or len(v) != 3 or not all(
                        isinstance(c, int | float) and not isinstance(c, bool) for c in v):
                    raise ConfigError(f"bridge.{key}[{i}]: {v!r} must be [x, y, z] m")
        if self.profile == "px4" and self.end_action != "none":
            raise ConfigError("bridge.end_action must be 'none' for px4 (its modes are "
                              "PX4's to choose)")
        if self.profile == "px4" and self.stale_action in ("brake", "loiter"):
            raise ConfigError("bridge.stale_action must be 'auto' or 'none' for px4 (PX4's own "
                              "offboard-loss failsafe COM_OF_LOSS_T acts)")

    def resolved_stale_action(self) -> str:
        """none, brake or loiter: "auto" is brake on ArduPilot, none on the others."""
        if self.stale_action != "auto":
            return self.stale_action
        return "brake" if self.profile == "ardupilot" else "none"

    def urls(self, n: int) -> list[str]:
        """The MAVLink URL of each of ``n`` vehicles."""
        if self.vehicles:
            if len(self.vehicles) != n:
                raise ConfigError(f"bridge.vehicles has {len(self.vehicles)} URLs for {n} "
                                  "followers")
            return list(self.vehicles)
        if not self.base_port:
            raise ConfigError("bridge: give vehicles (URLs) or base_port")
        last = self.base_port + self.port_spacing * (n - 1)
        if last > 65535:
            raise ConfigError(f"bridge.base_port {self.base_port} + {self.port_spacing}"
                              f"*{n - 1} = {last} > 65535")
        return [f"{self.base_scheme}:{self.base_host}:{self.base_port + self.port_spacing * i}"
                for i in range(n)]


@dataclass(frozen=True)
class RuntimeCfg:
    clock: str = _f("lockstep", choices=("lockstep", "realtime"),
                    doc="lockstep: the sim steps when every agent is done (deterministic); "
                        "realtime: wall clock, deadlines counted")
    deadline_frac: float = _f(0.9, lo=0.1, hi=1.0,
                              doc="realtime: an input is due this fraction of dt after its tick")
    stop_when_landed: bool = _f(True, doc="end the run once every follower has landed")
    shaper: bool = _f(True, doc="false: no shaper process; agents hear each other's published "
                                "plans directly and comm.* link models are not applied")
    restarts: int = _f(0, lo=0, hi=100,
                       doc="the launcher starts a follower or the shaper whose process "
                           "died during the run again, up to this many times each; it "
                           "rejoins the run under way")
    secure: bool = _f(False, doc="the secure Zenoh profile: mutual TLS with the run's own "
                                 "certificate authority (made with openssl) and the router's "
                                 "access control, each process publishing on its own keys only")
    frozen: list = _f([], doc="one process (rdv run --inproc): followers whose controller "
                              "stops as a SIGSTOP stops its process, [{agent, from_step, "
                              "until_step}]: its vehicle flies its last plan through the "
                              "liveliness lease (1 s), then brakes; the others find it gone "
                              "when the lease runs out and back at until_step, when it plans "
                              "again from the state it finds")
    min_step_s: float = _f(0.0, lo=0.0, hi=10.0,
                           doc="lockstep: a step lasts at least this long, s (slow motion, to "
                               "watch a run live or to fit a fuzz campaign into it)")


@dataclass(frozen=True)
class Config:
    scenario: ScenarioCfg = field(default_factory=ScenarioCfg)
    platform: PlatformCfg = field(default_factory=PlatformCfg)
    follower: FollowerCfg = field(default_factory=FollowerCfg)
    leader: LeaderCfg = field(default_factory=LeaderCfg)
    safety: SafetyCfg = field(default_factory=SafetyCfg)
    solver: SolverCfg = field(default_factory=SolverCfg)
    predictor: PredictorCfg = field(default_factory=PredictorCfg)
    disturbance: DisturbanceCfg = field(default_factory=DisturbanceCfg)
    comm: CommCfg = field(default_factory=CommCfg)
    plant: PlantCfg = field(default_factory=PlantCfg)
    runtime: RuntimeCfg = field(default_factory=RuntimeCfg)
    autopilot: AutopilotCfg = field(default_factory=AutopilotCfg)
    bridge: BridgeCfg = field(default_factory=BridgeCfg)
    external: ExternalCfg = field(default_factory=ExternalCfg)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """Short stable hash of the resolved configuration."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def parse_override(item: str) -> tuple[list[str], Any]:
    """Parse `dotted.key=value`; the value is read as a TOML value, else as a bare string."""
    if "=" not in item:
        raise ConfigError(f"override {item!r}: expected dotted.key=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override {item!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def _apply(data: dict[str, Any], path: list[str], value: Any) -> None:
    node = data
    for part in path[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {'.'.join(path)}: {part} is not a table")
    node[path[-1]] = value


def read_scenario_text(p: Path) -> str:
    """A scenario file's text; ConfigError naming the path and what is wrong with it (a
    directory, unreadable, binary, UTF-16, not UTF-8) rather than a traceback."""
    try:
        raw = p.read_bytes()
    except FileNotFoundError as exc:
        raise ConfigError(f"config file {p} does not exist") from exc
    except IsADirectoryError as exc:
        raise ConfigError(f"config file {p} is a directory, not a scenario TOML file") from exc
    except OSError as exc:  # permission, a FIFO's error, an I/O error
        raise ConfigError(f"config file {p} cannot be read: {exc.strerror or exc}") from exc
    if raw.startswith((codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)):
        raise ConfigError(f"config file {p} is UTF-16 encoded; a scenario is UTF-8 TOML")
    if b"\x00" in raw:
        raise ConfigError(f"config file {p} is binary (or UTF-16 without a byte-order "
                          "mark), not a UTF-8 TOML text file")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {p} is not UTF-8 text (byte {exc.start} of "
                          f"{len(raw)})") from exc


def load_config(path: str | Path | None = None, overrides: typing.Sequence[str] = (),
                seed: int | None = None) -> Config:
    """Load a scenario: TOML file (or defaults), then `dotted.key=value` overrides, then seed."""
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            data = tomllib.loads(read_scenario_text(p))
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {p}: {exc}") from exc
    for item in overrides:
        _apply(data, *parse_override(item))
    if seed is not None:
        _apply(data, ["scenario", "seed"], seed)
    cfg = build(Config, data, "")
    validate(cfg)
    return cfg


def validate(cfg: Config) -> None:
    """Cross-field checks that single-field ranges cannot express."""
    if len(cfg.follower.q) != 9:
        raise ConfigError(f"follower.q: expected 9 weights, got {len(cfg.follower.q)}")
    if len(cfg.leader.q) != 6:
        raise ConfigError(f"leader.q: expected 6 weights, got {len(cfg.leader.q)}")
    if len(cfg.leader.r_rate) != 2:
        raise ConfigError(f"leader.r_rate: expected 2 weights, got {len(cfg.leader.r_rate)}")
    for key, q in (("follower.q", cfg.follower.q), ("leader.q", cfg.leader.q),
                   ("leader.r_rate", cfg.leader.r_rate)):
        if any(not isinstance(v, int | float) or isinstance(v, bool) or v < 0 for v in q):
            raise ConfigError(f"{key}: weights must be numbers >= 0, got {q}")
    if cfg.platform.spot_radius + cfg.platform.r_safe > cfg.platform.radius + 1e-9:
        raise ConfigError(
            f"platform.spot_radius: {cfg.platform.spot_radius} + r_safe must fit inside "
            f"platform.radius {cfg.platform.radius}")
    _validate_rings(cfg)
    if cfg.predictor.max_age > cfg.scenario.horizon:
        raise ConfigError(f"predictor.max_age: {cfg.predictor.max_age} is outside the allowed "
                          f"range [0, scenario.horizon={cfg.scenario.horizon}]")
    _validate_network(cfg)
    _validate_external(cfg)
    per_step = cfg.scenario.dt * cfg.predictor.meas_rate
    if abs(per_step - round(per_step)) > 1e-9 or round(per_step) < 1 \
            or cfg.plant.substeps % round(per_step):
        raise ConfigError(
            f"predictor.meas_rate: {cfg.predictor.meas_rate} Hz must give a whole number of "
            f"measurements per step (dt = {cfg.scenario.dt} s) that divides plant.substeps "
            f"= {cfg.plant.substeps}")
    names = {f"f{i}" for i in range(1, cfg.scenario.followers + 1)} | {"leader"}
    _validate_spans(cfg.comm.silent, "comm.silent", names, until=False)
    _validate_spans(cfg.runtime.frozen, "runtime.frozen", names - {"leader"}, until=True)


def _validate_spans(items: list, name: str, names: set[str], until: bool) -> None:
    """[{agent, from_step, until_step}] tables (until_step required when `until`)."""
    need = ("agent", "from_step", "until_step") if until else ("agent",)
    for i, item in enumerate(items):
        key = f"{name}[{i}]"
        if not isinstance(item, dict) or not set(need) <= set(item):
            raise ConfigError(f"{key}: expected a table with {', '.join(need)}"
                              + ("" if until else " and from_step"))
        extra = set(item) - {"agent", "from_step", "until_step"}
        if extra:
            raise ConfigError(f"{key}: unknown key {sorted(extra)[0]}; "
                              "allowed: agent, from_step, until_step")
        if item["agent"] not in names:
            raise ConfigError(f"{key}.agent: {item['agent']!r} is not one of {sorted(names)}")
        for k in ("from_step", "until_step"):
            v = item.get(k, 0)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"{key}.{k}: expected an integer >= 0, got {v!r}")
        if until and item["until_step"] <= item["from_step"]:
            raise ConfigError(f"{key}.until_step: {item['until_step']} is outside the allowed "
                              f"range [from_step + 1 = {item['from_step'] + 1}, inf]")


def _validate_external(cfg: Config) -> None:
    """The external plant flies real vehicles: on the wall clock, through a bridge profile
    that talks to a real autopilot, one home per follower."""
    if cfg.plant.kind != "external":
        return
    if cfg.runtime.clock != "realtime":
        raise ConfigError("plant.kind=external needs runtime.clock = \"realtime\" (the "
                          "vehicles do not wait for a lockstep clock)")
    if cfg.bridge.profile == "emulator":
        raise ConfigError("plant.kind=external: bridge.profile must be \"ardupilot\" or "
                          "\"px4\" (the emulator profile is the autopilot plant's)")
    n, m = len(cfg.external.origins_m), cfg.scenario.followers
    if n and n != m:
        raise ConfigError(f"external.origins_m: {n} homes for scenario.followers = {m}")


def _validate_rings(cfg: Config) -> None:
    pc = cfg.platform
    if not pc.rings:
        return
    total = 0
    for i, ring in enumerate(pc.rings):
        key = f"platform.rings[{i}]"
        if not isinstance(ring, dict) or not {"radius", "count"} <= set(ring) \
                or set(ring) - {"radius", "count", "phase"}:
            raise ConfigError(f"{key}: expected a table with radius, count and optional phase")
        r, n = ring["radius"], ring["count"]
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"{key}.count: expected an integer >= 1, got {n!r}")
        if isinstance(r, bool) or not isinstance(r, int | float) or r < 0 \
                or r + pc.r_safe > pc.radius + 1e-9:
            raise ConfigError(f"{key}.radius: {r!r} + r_safe must fit inside platform.radius "
                              f"{pc.radius}")
        total += n
    if total != cfg.scenario.followers:
        raise ConfigError(f"platform.rings: {total} spots for scenario.followers = "
                          f"{cfg.scenario.followers}")


def _validate_network(cfg: Config) -> None:
    from agents.shaper import ShaperModel  # the shaper's own checks, named by our key

    try:
        model = ShaperModel.from_dict(cfg.comm.network)
    except ValueError as exc:
        raise ConfigError(f"comm.network: {exc}") from exc
    for i, item in enumerate(cfg.comm.network_changes):
        key = f"comm.network_changes[{i}]"
        if not isinstance(item, dict) or set(item) != {"at_step", "network"}:
            raise ConfigError(f"{key}: expected a table with at_step and network")
        if isinstance(item["at_step"], bool) or not isinstance(item["at_step"], int) \
                or item["at_step"] < 0:
            raise ConfigError(f"{key}.at_step: expected an integer >= 0")
        try:
            model = model.updated(item["network"])
        except (ValueError, TypeError, AttributeError) as exc:
            raise ConfigError(f"{key}.network: {exc}") from exc


def iter_fields(cls: type = Config, prefix: str = ""):
    """Yield (dotted key, type name, default, rule, doc) for the config reference docs."""
    inst = cls()
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        sub = section_type(cls, f)
        if sub is not None:
            yield from iter_fields(sub, key)
            continue
        yield key, str(f.type), getattr(inst, f.name), rule_text(f), f.metadata.get("doc", "")
