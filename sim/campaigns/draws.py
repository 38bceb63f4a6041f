"""Random scenarios for the safety campaign: a documented distribution, drawn from one seed.

Each draw is the paper's scenario file plus `--set` overrides, so any draw is replayed with
one `rdv run` command (`Draw.command`). The distribution (also in the README, "Scenarios
nobody tuned for"):

| parameter | distribution |
|---|---|
| boat speed | uniform 0-2 m/s, heading uniform |
| boat turn rate | uniform -0.15..0.15 rad/s |
| followers | uniform 2..12 |
| start radius / height | uniform 4-9 m / 6-15 m |
| network | half the draws Bernoulli loss uniform 0-0.6, half Gilbert-Elliott bursts
|   | (mean loss 0-0.6, mean burst 2-8 steps) |
| silent followers | 0, 1 or 2 (equally likely), each silent from a step uniform 0..25 |
| disturbance bounds | the defaults times a factor uniform 1-2 (intensities with them) |

The landing spots follow the fleet's size so that the landing is possible at all with R:
up to six followers the paper's single ring (1.5 m, spots diagonally opposite the start),
more on two rings inside a 3.5 m platform (the 12-follower scenario's layout), optimally
assigned, inner ring first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agents.config import DisturbanceCfg
from agents.shaper import ge_from_loss_and_burst

__all__ = ["BASE_CONFIG", "MAX_STEPS", "Draw", "draw", "draws"]

BASE_CONFIG = "config/paper.toml"
MAX_STEPS = 100


@dataclass(frozen=True)
class Draw:
    """One random scenario: its parameters and the overrides that make it."""

    index: int
    seed: int  # the run's own seed (world, network, injection streams)
    params: dict = field(hash=False, compare=False)
    overrides: tuple[str, ...] = ()

    @property
    def label(self) -> str:
        return f"draw{self.index:03d}"

    def command(self, config: str = BASE_CONFIG) -> str:
        """The `rdv run` command that replays this draw."""
        sets = " ".join(f"--set '{o}'" for o in self.overrides)
        return (f"rdv run {config} --inproc --seed {self.seed} --out runs/{self.label} "
                f"{sets}")


def _toml(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(round(v, 6))
    return str(v)


def _platform(m: int) -> list[str]:
    """Spot layout overrides for a fleet of m followers (module docstring)."""
    if m <= 6:
        return []
    return ["platform.radius=3.5", "platform.spot_radius=2.6", 'platform.assignment="optimal"',
            f"platform.rings=[{{radius=1.2, count=4, phase=0.7854}}, "
            f"{{radius=2.6, count={m - 4}}}]",
            'platform.landing_order="inner_first"', "follower.start_height_step=2.0"]


def draw(index: int, rng: np.random.Generator) -> Draw:
    """Draw `index` of a campaign from its generator (a fixed number of draws per scenario)."""
    u = rng.random(16).tolist()
    m = 2 + int(u[0] * 11)  # 2..12
    speed = 2.0 * u[1]
    heading = -math.pi + 2 * math.pi * u[2]
    turn = -0.15 + 0.3 * u[3]
    radius = 4.0 + 5.0 * u[4]
    height = 6.0 + 9.0 * u[5]
    loss = 0.6 * u[6]
    bursts = u[7] < 0.5
    burst = 2.0 + 6.0 * u[8]
    n_silent = min(int(u[9] * 3), m)
    silent_pick = rng.permutation(m)[:n_silent] + 1
    silent_from = [int(v * 26) for v in u[10:12]][:n_silent]
    scale = 1.0 + u[12]
    seed = int(rng.integers(0, 2**31 - 1))
    if bursts:
        p, r = ge_from_loss_and_burst(max(loss, 1e-3), burst)
        network = f"comm.network={{default={{ge_p={_toml(p)}, ge_r={_toml(r)}}}}}"
    else:
        network = f"comm.network={{default={{loss={_toml(loss)}}}}}"
    silent = ", ".join(f'{{agent="f{a}", from_step={s}}}'
                       for a, s in zip(silent_pick.tolist(), silent_from, strict=True))
    dc = DisturbanceCfg()
    over = [
        f"scenario.followers={m}", f"scenario.max_steps={MAX_STEPS}",
        f'scenario.name="draw{index:03d}"',
        f"leader.speed={_toml(speed)}", f"leader.heading={_toml(heading)}",
        f"leader.turn_rate={_toml(turn)}",
        f"follower.start_radius={_toml(radius)}", f"follower.start_height={_toml(height)}",
        network, f"comm.silent=[{silent}]",
        *(f"disturbance.{k}={_toml(getattr(dc, k) * scale)}"
          for k in ("boat_sigma", "boat_bound", "quad_sigma", "quad_bound")),
        *_platform(m),
    ]
    params = {"followers": m, "boat_speed": speed, "heading": heading, "turn_rate": turn,
              "start_radius": radius, "start_height": height, "loss": loss,
              "bursts": bool(bursts), "burst": burst if bursts else None,
              "silent": n_silent, "silent_from": silent_from, "disturbance_scale": scale}
    return Draw(index, seed, params, tuple(over))


def draws(n: int, seed: int) -> list[Draw]:
    """The first n draws of campaign `seed` (draw k does not depend on n)."""
    rng = np.random.default_rng(seed)
    return [draw(k, rng) for k in range(n)]
