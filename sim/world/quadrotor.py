"""JSBSim adapter for the project quadrotor: rotor forces in, ENU state out, ground and deck.

JSBSim integrates the rigid body (geodetic position, NED velocities, FRD body axes); this
module is the one place where those are converted to the project's local ENU frame about a
home point (x east, y north, z up, FLU body, ZYX Euler angles as in `agents.models`).

Local frame: east/north are arc lengths on the ellipsoid at the home point's radii of
curvature, z is the height above the home altitude. This keeps gravity along -z everywhere,
which matches the flat world of the simulator (a tangent-plane ENU would put a vehicle 1 km
away 8 cm "below" a constant-altitude flight).

Ground and deck contact are handled here rather than by JSBSim gear: JSBSim's contact model
cannot carry a vehicle on a moving platform. A vehicle that reaches a surface is held on it
kinematically (moving with the deck velocity) until its rotors lift it off, at which point
JSBSim is re-initialised at the current state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import jsbsim
import numpy as np

from agents.layout import Q_PSI, Q_Z, QATT, QPOS, QVEL

FT = 0.3048  # m per ft
LBF = 4.4482216152605  # N per lbf
LBFFT = LBF * FT  # N m per lbf ft
WGS84_A = 6378137.0
WGS84_E2 = 6.69437999014e-3

AIRCRAFT_ROOT = Path(__file__).resolve().parent
AIRCRAFT_NAME = "quad_f450"



@dataclass(frozen=True)
class Home:
    """Geodetic origin of the local ENU frame (deg, deg, m above the ellipsoid)."""

    lat_deg: float = 43.0
    lon_deg: float = 10.0
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not (-85.0 <= self.lat_deg <= 85.0 and -180.0 <= self.lon_deg <= 180.0):
            raise ValueError(f"home lat/lon out of range: {self.lat_deg}, {self.lon_deg}")
        if not (-500.0 <= self.alt_m <= 9000.0):
            raise ValueError(f"home alt_m={self.alt_m} outside [-500, 9000]")

    def radii(self) -> tuple[float, float]:
        """Metres per radian of latitude and of longitude at the home point."""
        s = math.sin(math.radians(self.lat_deg))
        w = math.sqrt(1.0 - WGS84_E2 * s * s)
        m = WGS84_A * (1.0 - WGS84_E2) / w**3 + self.alt_m
        n = (WGS84_A / w + self.alt_m) * math.cos(math.radians(self.lat_deg))
        return m, n

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        """Geodetic point -> local ENU (3,) m."""
        m, n = self.radii()
        return np.array([math.radians(lon_deg - self.lon_deg) * n,
                         math.radians(lat_deg - self.lat_deg) * m,
                         alt_m - self.alt_m])

    def to_geodetic(self, p_enu: np.ndarray) -> tuple[float, float, float]:
        """Local ENU (3,) m -> (lat_deg, lon_deg, alt_m); exact inverse of `to_enu`."""
        m, n = self.radii()
        return (self.lat_deg + math.degrees(float(p_enu[1]) / m),
                self.lon_deg + math.degrees(float(p_enu[0]) / n),
                self.alt_m + float(p_enu[2]))


@dataclass(frozen=True)
class AirframeParams:
    """Physical numbers of the F450-class airframe; `mass_kg` must match the aircraft XML."""

    mass_kg: float = 1.4
    inertia_kg_m2: tuple[float, float, float] = (0.0190, 0.0190, 0.0252)
    arm_m: float = 0.225  # hub distance from the centre (X layout, 45 deg)
    rotor_max_n: float = 7.5  # per rotor; thrust/weight about 2.2
    rotor_min_n: float = 0.0
    yaw_coeff_m: float = 0.016  # reaction torque per newton of thrust
    motor_tau_s: float = 0.02  # first-order lag from command to thrust
    drag_n_per_mps: float = 0.15  # linear airframe drag

    @property
    def arm_xy(self) -> float:
        return self.arm_m / math.sqrt(2.0)


# Rotor layout (ArduCopter X order) in FLU body axes and their yaw-torque sign (+ = CCW from
# above). As in ArduCopter, rotors 1 and 2 spin counter-clockwise, so their drag torque yaws
# the body clockwise; rotors 3 and 4 spin clockwise.
ROTOR_XY_SIGN = np.array([[1.0, -1.0], [-1.0, 1.0], [1.0, 1.0], [-1.0, -1.0]])
ROTOR_YAW_SIGN = np.array([-1.0, -1.0, 1.0, 1.0])


@dataclass(frozen=True)
class Deck:
    """A horizontal circular platform: top at `height_m` (ENU z), moving at `vel_enu` (m/s)."""

    height_m: float
    vel_enu: tuple[float, float, float] = (0.0, 0.0, 0.0)
    centre_enu: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 1.0

    def __post_init__(self) -> None:
        vals = (self.height_m, *self.vel_enu, *self.centre_enu[:2], self.radius_m)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError("deck values must be finite")
        if self.radius_m < 0.0:
            raise ValueError(f"deck radius_m={self.radius_m} must be >= 0")

    def covers(self, x: float, y: float) -> bool:
        return math.hypot(x - self.centre_enu[0], y - self.centre_enu[1]) <= self.radius_m


def euler_enu_to_rot(phi: float, theta: float, psi: float) -> np.ndarray:
    """R (3,3) mapping FLU body vectors to ENU for ZYX angles (rad), as in `agents.models`."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return np.array([
        [cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf],
        [sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf],
        [-st, ct * sf, ct * cf],
    ])


def ned_euler_to_enu(phi: float, theta: float, psi: float) -> tuple[float, float, float]:
    """FRD/NED Euler angles -> FLU/ENU Euler angles (roll kept, pitch negated, yaw pi/2 - psi)."""
    return phi, -theta, wrap_pi(math.pi / 2.0 - psi)


def wrap_pi(a: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@dataclass
class _Contact:
    landed: bool = True
    on_deck: bool = False
    since_s: float = 0.0


class JSBSimQuad:
    """One quadrotor in its own JSBSim instance, with motor lag, drag and surface contact.

    Inputs are rotor thrusts (N, ArduCopter X order) and optionally an explicit yaw moment
    (N m, + = CCW seen from above); outputs are ENU states. Time advances only in `run`.
    JSBSim applies an external force from the step after it is set (one 2.5 ms step of
    transport delay at 400 Hz, on top of the motor lag).
    """

    def __init__(self, home: Home | None = None, dt: float = 1.0 / 400.0,
                 params: AirframeParams | None = None, root: str | Path | None = None,
                 ground_z_m: float = 0.0, start_enu: np.ndarray | None = None) -> None:
        if not (1e-4 <= dt <= 0.02):
            raise ValueError(f"dt={dt} outside [1e-4, 0.02] s")
        self.home = home or Home()
        self.params = params or AirframeParams()
        self.dt = float(dt)
        self.ground_z_m = float(ground_z_m)
        self.deck: Deck | None = None
        jsbsim.FGJSBBase().debug_lvl = 0
        self._fdm = jsbsim.FGFDMExec(str(Path(root) if root else AIRCRAFT_ROOT))
        self._fdm.set_debug_level(0)
        if not self._fdm.load_model(AIRCRAFT_NAME):
            raise RuntimeError(f"JSBSim could not load {AIRCRAFT_NAME}")
        self._fdm.set_dt(self.dt)
        pm = self._fdm.get_property_manager()
        self._nodes = [pm.get_node(f"external_reactions/rotor{i + 1}/magnitude") for i in range(4)]
        self._nodes += [pm.get_node(n) for n in (
            "external_reactions/yaw/magnitude-lbsft", "external_reactions/drag/x",
            "external_reactions/drag/y", "external_reactions/drag/z",
            "external_reactions/drag/magnitude")]
        self._rotor_nodes = tuple(self._nodes[:4])
        # the per-step reads as bound getters of cached nodes: no name lookup per call
        self._getters = tuple(pm.get_node(n).get_double_value for n in (
            "position/long-gc-deg", "position/lat-geod-deg", "position/h-sl-meters",
            "velocities/v-east-fps", "velocities/v-north-fps", "velocities/v-down-fps",
            "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
            "velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec"))
        self._alpha = min(1.0, self.dt / self.params.motor_tau_s)  # motor lag per step
        self._radii = self.home.radii()
        xml_mass = self._fdm["inertia/mass-slugs"] * 14.593903
        if abs(xml_mass - self.params.mass_kg) > 1e-3:
            raise ValueError(f"params.mass_kg={self.params.mass_kg} != aircraft mass {xml_mass}")
        self._cmd = np.zeros(4)
        self._thrust = np.zeros(4)
        self._yaw_moment_cmd: float | None = None
        self._wind = np.zeros(3)
        self._wind_l = [0.0, 0.0, 0.0]
        self._x = np.zeros(9)
        self._rates = np.zeros(3)
        self._t = 0.0
        self._contact = _Contact()
        self._gravity = 9.81
        self._init_fdm(np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), np.zeros(3))
        self.teleport(np.zeros(9) if start_enu is None else start_enu)

    # ------------------------------------------------------------------ inputs
    def set_inputs(self, thrusts_n: np.ndarray, yaw_moment_nm: float | None = None) -> None:
        """Command rotor thrusts (4,) N (clipped to the rotor range); a yaw moment of None
        means the propellers' reaction torque `yaw_coeff_m * sum(sign_i T_i)`."""
        t = np.asarray(thrusts_n, dtype=float).reshape(4).tolist()
        if not all(map(math.isfinite, t)):
            raise ValueError("rotor thrusts must be finite")
        if yaw_moment_nm is not None and not math.isfinite(yaw_moment_nm):
            raise ValueError("yaw moment must be finite")
        lo, hi = self.params.rotor_min_n, self.params.rotor_max_n
        self._cmd = np.array([min(max(v, lo), hi) for v in t])  # np.clip, without its overhead
        self._yaw_moment_cmd = yaw_moment_nm

    def spin_up(self, thrusts_n: np.ndarray) -> None:
        """Rotors already at these thrusts (4,) N, no lag: a vehicle that starts in flight."""
        self.set_inputs(thrusts_n)
        self._thrust = self._cmd.copy()

    def set_wind(self, wind_enu: np.ndarray) -> None:
        """Air velocity (3,) m/s ENU that the linear drag acts against."""
        w = np.asarray(wind_enu, dtype=float).reshape(3)
        if not np.all(np.isfinite(w)):
            raise ValueError("wind must be finite")
        self._wind = w
        self._wind_l = w.tolist()

    def set_deck(self, deck: Deck | None) -> None:
        """The moving platform for the next steps (None: only the ground at `ground_z_m`)."""
        self.deck = deck

    # ------------------------------------------------------------------ state
    @property
    def time_s(self) -> float:
        return self._t

    @property
    def landed(self) -> bool:
        """True while resting on the ground or the deck."""
        return self._contact.landed

    @property
    def on_deck(self) -> bool:
        return self._contact.landed and self._contact.on_deck

    @property
    def rotor_thrusts(self) -> np.ndarray:
        """Actual (lagged) rotor thrusts (4,) N."""
        return self._thrust.copy()

    def state_enu(self) -> np.ndarray:
        """[p (3) m, v (3) m/s, phi, theta, psi (rad)] in the local ENU frame, shape (9,)."""
        return self._x.copy()

    def rates_flu(self) -> np.ndarray:
        """Body angular rates (3,) rad/s about FLU axes."""
        return self._rates.copy()

    def rotation(self) -> np.ndarray:
        """Body FLU -> ENU rotation matrix (3,3)."""
        return euler_enu_to_rot(*self._x[QATT])

    def surface_height(self, x: float, y: float) -> tuple[float, bool]:
        """Height of whatever is below (x, y) and whether it is the deck."""
        d = self.deck
        if d is not None and d.height_m > self.ground_z_m and d.covers(x, y):
            return d.height_m, True
        return self.ground_z_m, False

    # ------------------------------------------------------------------ stepping
    def teleport(self, x_enu: np.ndarray, rates_flu: np.ndarray | None = None) -> None:
        """Put the vehicle at an ENU state (9,); it is landed if at or below the surface."""
        x = np.asarray(x_enu, dtype=float).reshape(9).copy()
        w = np.zeros(3) if rates_flu is None else np.asarray(rates_flu, dtype=float).reshape(3)
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(w))):
            raise ValueError("teleport state must be finite")
        h, deck = self.surface_height(x[0], x[1])
        if x[Q_Z] <= h + 1e-6:
            self._land_on(x, h, deck)
        else:
            self._contact = _Contact(landed=False, since_s=self._t)
            self._init_fdm(x, w)

    def run(self, n: int = 1) -> None:
        """Advance n steps of `dt`."""
        alpha = self._alpha
        for _ in range(n):
            # motor lag on floats (four numpy ufunc calls cost more than the arithmetic)
            t0, t1, t2, t3 = self._thrust.tolist()
            c0, c1, c2, c3 = self._cmd.tolist()
            thrust = [t0 + alpha * (c0 - t0), t1 + alpha * (c1 - t1),
                      t2 + alpha * (c2 - t2), t3 + alpha * (c3 - t3)]
            self._thrust[:] = thrust
            if self._contact.landed:
                self._step_landed()
            else:
                self._step_airborne(thrust)
            self._t += self.dt

    def _yaw_moment(self, thrust: list[float]) -> float:
        if self._yaw_moment_cmd is not None:
            return self._yaw_moment_cmd
        # ROTOR_YAW_SIGN @ thrust, written out
        return self.params.yaw_coeff_m * (thrust[2] + thrust[3] - thrust[0] - thrust[1])

    def _apply_forces(self, thrust: list[float] | None = None) -> None:
        """Rotor, yaw and drag forces into JSBSim; `thrust` is `self._thrust` as floats."""
        nodes = self._nodes
        if thrust is None:
            thrust = self._thrust.tolist()
        for node, t in zip(self._rotor_nodes, thrust, strict=True):
            node.set_double_value(t / LBF)
        nodes[4].set_double_value(self._yaw_moment(thrust) / LBFFT)
        c = self.params.drag_n_per_mps
        ve, vn, vu = self._x[QVEL].tolist()
        we, wn, wu = self._wind_l
        de = -c * (ve - we)
        dn = -c * (vn - wn)
        du = -c * (vu - wu)
        mag = math.sqrt(de * de + dn * dn + du * du)
        if mag > 1e-9:
            nodes[5].set_double_value(dn / mag)  # NED north
            nodes[6].set_double_value(de / mag)
            nodes[7].set_double_value(-du / mag)
        nodes[8].set_double_value(mag / LBF)

    def _step_airborne(self, thrust: list[float] | None = None) -> None:
        self._apply_forces(thrust)
        self._fdm.run()
        xe, yn, zu, vu = self._read_fdm()
        if self.deck is None:  # the common case, without surface_height's tuple
            h, deck = self.ground_z_m, False
        else:
            h, deck = self.surface_height(xe, yn)
        surf_vz = self.deck.vel_enu[2] if (deck and self.deck is not None) else 0.0
        if zu <= h and vu <= surf_vz + 1e-9:
            self._land_on(self._x, h, deck)

    def _step_landed(self) -> None:
        x = self._x
        h, deck = self.surface_height(x[0], x[1])
        v = np.array(self.deck.vel_enu if (deck and self.deck is not None) else (0.0, 0.0, 0.0))
        x[0] += v[0] * self.dt
        x[1] += v[1] * self.dt
        h, deck = self.surface_height(x[0], x[1])
        x[Q_Z] = h
        x[QVEL] = v if deck else 0.0
        x[6] = x[7] = 0.0
        self._rates[:] = 0.0
        self._contact.on_deck = deck
        weight = self.params.mass_kg * self._gravity
        if float(np.sum(self._thrust)) > 1.005 * weight:
            self._contact = _Contact(landed=False, since_s=self._t)
            lift = x.copy()
            lift[2] = h + 1e-3
            self._init_fdm(lift, np.zeros(3))

    def _land_on(self, x: np.ndarray, h: float, deck: bool) -> None:
        x = x.copy()
        x[Q_Z] = h
        x[QVEL] = np.array(self.deck.vel_enu) if (deck and self.deck is not None) else 0.0
        x[6] = x[7] = 0.0
        self._x = x
        self._rates = np.zeros(3)
        self._contact = _Contact(landed=True, on_deck=deck, since_s=self._t)

    def _init_fdm(self, x: np.ndarray, w: np.ndarray) -> None:
        f = self._fdm
        lat, lon, alt = self.home.to_geodetic(x[QPOS])
        f["ic/lat-geod-deg"] = lat
        f["ic/long-gc-deg"] = lon
        f["ic/h-sl-ft"] = alt / FT
        f["ic/terrain-elevation-ft"] = (self.home.alt_m - 1000.0) / FT
        f["ic/vn-fps"] = x[4] / FT
        f["ic/ve-fps"] = x[3] / FT
        f["ic/vd-fps"] = -x[5] / FT
        f["ic/phi-rad"] = x[6]
        f["ic/theta-rad"] = -x[7]
        f["ic/psi-true-rad"] = (math.pi / 2.0 - x[Q_PSI]) % (2.0 * math.pi)
        f["ic/p-rad_sec"] = w[0]
        f["ic/q-rad_sec"] = -w[1]
        f["ic/r-rad_sec"] = -w[2]
        self._x = x.copy()
        self._apply_forces()
        if not f.run_ic():
            raise RuntimeError("JSBSim run_ic failed")
        self._gravity = f["accelerations/gravity-ft_sec2"] * FT
        self._read_fdm()

    def _read_fdm(self) -> tuple[float, float, float, float]:
        """JSBSim's state into `_x` and `_rates`; returns (x, y, z, vz) ENU for the contact
        check."""
        (lon, lat, alt, ve, vn, vd, phi, theta, psi, p, q, r) = [g() for g in self._getters]
        m, n = self._radii
        h = self.home
        xe = math.radians(lon - h.lon_deg) * n
        yn = math.radians(lat - h.lat_deg) * m
        zu = alt - h.alt_m
        vu = -vd * FT
        # ned_euler_to_enu, inline
        self._x = np.array([xe, yn, zu, ve * FT, vn * FT, vu, phi, -theta,
                            (math.pi / 2.0 - psi + math.pi) % (2.0 * math.pi) - math.pi])
        self._rates = np.array([p, -q, -r])
        return xe, yn, zu, vu

    @property
    def fdm(self) -> jsbsim.FGFDMExec:
        """The underlying JSBSim instance (for tests and diagnostics; do not step it directly)."""
        return self._fdm

    @property
    def gravity(self) -> float:
        """Local gravity (m/s^2) at the last JSBSim initialisation."""
        return self._gravity


__all__ = [
    "AirframeParams",
    "Deck",
    "Home",
    "JSBSimQuad",
    "euler_enu_to_rot",
    "ned_euler_to_enu",
    "wrap_pi",
]
