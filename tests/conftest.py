"""Shared fixtures of the unit tests."""

from __future__ import annotations

import pytest

from agents.config import Config, load_config


@pytest.fixture(scope="session")
def default_cfg() -> Config:
    """The default configuration (the paper's scenario). Do not mutate its lists."""
    return load_config()
