"""The external plant's two joints to the run: which vehicles the bridge flies, where each
one's local frame sits in the world frame and where it starts (the bridge's settings the
launcher passes on), and the sim's feed of their telemetry into the world.

The frame map: each vehicle's local origin is its home, (east, north) from ``external.sitl_json``
(the listing `rdv sitl` wrote, whose homes are on the scenario's start circle) or
``external.origins_m``, else the followers' start positions themselves (where `rdv sitl` puts
the homes); its height is ``-external.deck_height_m``, so that the deck's plane, world z = 0,
is that high above each vehicle's home ground. Pure apart from reading the listing and the
subscription.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents import wire
from agents.bus import Bus
from agents.config import Config, ConfigError
from agents.rendezvous import follower_names, start_positions
from sim.world.external_plant import ExternalWorld

log = logging.getLogger(__name__)

__all__ = ["ExternalVehicles", "TelemetryFeed", "bridge_overrides", "external_vehicles"]


@dataclass(frozen=True)
class ExternalVehicles:
    """The fleet the bridge flies: one URL per follower (None: the config's bridge section
    says), each local origin and start in the world frame (ENU m)."""

    urls: list[str] | None
    origins: np.ndarray  # (M, 3)
    starts: np.ndarray  # (M, 3)


def _listing(path: Path, m: int) -> tuple[list[str], np.ndarray]:
    """URLs and homes (east, north) of the first ``m`` instances of an `rdv sitl` listing."""
    try:
        rows = json.loads(path.read_text(encoding="utf-8"))["instances"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f"external.sitl_json: {path}: {exc}") from exc
    by_agent = {r.get("agent"): r for r in rows if isinstance(r, dict)}
    names = follower_names(m)
    lacking = [n for n in names if n not in by_agent]
    if lacking:
        raise ConfigError(f"external.sitl_json: {path} has no instance for "
                          f"{', '.join(lacking)}")
    urls = [str(by_agent[n]["url"]) for n in names]
    homes = np.array([by_agent[n].get("origin_enu_m", by_agent[n]["start_enu_m"])[:2]
                      for n in names], float)
    return urls, homes


def external_vehicles(cfg: Config, base: Path | None = None) -> ExternalVehicles:
    """The external fleet of ``cfg`` (``base``: the directory a relative ``sitl_json`` is
    read from; the working directory by default)."""
    ex, m = cfg.external, cfg.scenario.followers
    starts = np.asarray(start_positions(cfg), float)
    urls: list[str] | None = None
    homes = starts[:, :2].copy()
    if ex.sitl_json:
        path = Path(ex.sitl_json)
        urls, homes = _listing(path if path.is_absolute() or base is None else base / path, m)
    if ex.origins_m:
        homes = np.asarray(ex.origins_m, float)
    origins = np.column_stack([homes, np.full(m, -ex.deck_height_m)])
    return ExternalVehicles(urls, origins, starts)


def _toml_list(a: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(f"{v:.4f}" for v in row) + "]" for row in a) + "]"


def bridge_overrides(cfg: Config, fleet: ExternalVehicles) -> list[str]:
    """The bridge section's keys for an external run: the frame maps, the starts (the start
    phase), the end action (none for PX4, whose offboard-loss failsafe decides), and the URLs
    when a listing gives them."""
    end = "none" if cfg.bridge.profile == "px4" else cfg.external.end_action
    out = [f"bridge.origins_enu_m={_toml_list(fleet.origins)}",
           f"bridge.start_enu_m={_toml_list(fleet.starts)}",
           f"bridge.start_tol_m={cfg.external.start_tol_m}",
           f"bridge.lead_s={cfg.external.setpoint_lead_s}",
           f'bridge.end_action="{end}"']
    if fleet.urls is not None:
        out.append("bridge.vehicles=[" + ", ".join(json.dumps(u) for u in fleet.urls) + "]")
    return out


class TelemetryFeed:
    """The sim's subscription to every vehicle's telemetry (the bridge's, world frame): each
    sample into the world with its arrival time on the sim's clock."""

    def __init__(self, bus: Bus, run: str, world: ExternalWorld) -> None:
        self.world = world
        self.index = {n: i for i, n in enumerate(world.names)}
        self.rejects = wire.RejectCounter()
        self.subs: list[Any] = [bus.subscribe(wire.key_telemetry(run, n), self._on_sample)
                                for n in world.names]

    def _on_sample(self, key: str, payload: bytes) -> None:
        now = time.monotonic()
        try:
            msg = wire.decode_for_key(key, payload)
            if not isinstance(msg, wire.Telemetry):
                raise wire.WireError("kind", type(msg).__name__)
        except wire.WireError as err:
            self.rejects.record(err)
            return
        i = self.index.get(wire.process_of(key))
        if i is not None:
            self.world.on_telemetry(i, now, msg.state, msg.mode)

    def undeclare(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.subs.clear()
