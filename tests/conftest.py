"""Shared fixtures of the tests, and each test's marker from its folder: unit (one process, no
sockets), processes (real processes, Zenoh and MAVLink on loopback, lockstep), realtime (the
wall clock: rates, deadlines, a SITL-paced autopilot), runs (whole scenarios, in one process
and through processes), sitl (a real ArduCopter SITL from RDV_ARDUCOPTER; skipped without it),
conformance (ground-station sessions against the emulated autopilot and ArduCopter). `slow`
marks the long campaigns; the default run leaves them out."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agents.config import Config, load_config

PAPER = Path(__file__).resolve().parents[1] / "config" / "paper.toml"
_PREBUILD = pytest.StashKey[subprocess.Popen]()
FOLDERS = ("unit", "processes", "realtime", "runs", "sitl", "conformance")  # each a marker too


def pytest_sessionstart(session: pytest.Session) -> None:
    """The paper scenario's problems compiled on the second core (`rdv compile`) while the
    first runs the tests that need none: on a fresh machine the first run compiles them
    once (about a minute), and the runs that load them wait for it (agents/codegen.py's
    lock) instead of compiling it themselves. RDV_TEST_PREBUILD=0 turns it off."""
    if os.environ.get("RDV_TEST_PREBUILD", "1") == "0":
        return
    session.config.stash[_PREBUILD] = subprocess.Popen(
        [sys.executable, "-m", "sim.cli", "compile", str(PAPER)], cwd=PAPER.parents[1],
        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        start_new_session=True)


def pytest_sessionfinish(session: pytest.Session) -> None:
    proc = session.config.stash.get(_PREBUILD, None)
    if proc is not None and proc.poll() is None:  # a session that ended before it did:
        os.killpg(proc.pid, signal.SIGTERM)      # it and its compiler, by their group
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        folder = Path(str(item.fspath)).parent.name
        if folder in FOLDERS:
            item.add_marker(getattr(pytest.mark, folder))


@pytest.fixture(scope="session")
def default_cfg() -> Config:
    """The default configuration (the paper's scenario). Do not mutate its lists."""
    return load_config()


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The paper scenario run once per session (it lands in about 27 steps), without plots.
    The directory is shared by the records, report, replay and MCAP tests."""
    from sim.analysis.records import write_results
    from sim.runtime.runner import run_inproc

    out = tmp_path_factory.getbasetemp() / "rdv_paper_run"
    if not (out / "record.npz").exists():
        t0 = time.perf_counter()
        res = run_inproc(load_config(PAPER, ["scenario.max_steps=30"], seed=0))
        write_results(res, out, time.perf_counter() - t0, plots=False)
    return out
