"""Fixtures the unit tests of the follower share (a module's own fixture of the same name
takes precedence)."""

from __future__ import annotations

import pytest

from agents.config import Config, load_config
from agents.follower import FollowerAgent
from agents.rendezvous import landing_spots


@pytest.fixture(scope="module")
def cfg() -> Config:
    """The paper's scenario with the interpreted solver (a unit test compiles nothing)."""
    return load_config(overrides=["solver.codegen=false"])


@pytest.fixture()
def agent(cfg: Config) -> FollowerAgent:
    """f1 of the paper's fleet on its spot, f2 ... fM its neighbours."""
    names = [f"f{i + 1}" for i in range(cfg.scenario.followers)]
    return FollowerAgent(cfg, "f1", landing_spots(cfg)[0], names[1:])
