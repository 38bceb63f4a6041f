"""A follower daemon on the in-memory bus, with the sim and the shaper played by the test:
plan copies the shaper counted but that never came hold a lockstep step for good, unless the
shaper's (or the router's) life changed in the run; then the step goes on without them."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from agents import wire
from agents.bus import MemoryBus, MemoryHub
from agents.config import load_config
from agents.follower import LEADER
from agents.rendezvous import follower_names, start_positions
from agents.runtime.daemon import run_agent
from agents.runtime.gate import COPIES_STALL_S
from agents.wallclock import first_seq

RUN = "copies"


class _World:
    """The sim's and the shaper's side of the protocol for follower f1."""

    def __init__(self, hub: MemoryHub, cfg) -> None:
        self.bus, self.cfg = MemoryBus(hub), cfg
        self.names = follower_names(cfg.scenario.followers)
        self.seq = first_seq()
        self.meas_sent, self.copies_sent = 0, 0
        self.inputs: list[int] = []
        self.bus.subscribe(wire.key_input(RUN, "f1"),
                           lambda k, p: self.inputs.append(wire.decode(p).header.step))
        self.tokens = {who: self.bus.declare_token(wire.key_alive(RUN, who))
                       for who in [wire.WORLD, wire.SHAPER, LEADER, *self.names[1:]]}
        self.x = np.zeros((len(self.names), 9))
        self.x[:, :3] = start_positions(cfg)

    def _h(self, sender: str, step: int) -> wire.Header:
        self.seq += 1
        return wire.Header(sender, self.seq, step, step * self.cfg.scenario.dt)

    def _put(self, key: str, msg) -> None:
        self.bus.put(key, wire.encode(msg))

    def tick(self, t: int) -> None:
        """Step t's measurement, f1's true state and the world's tick."""
        dt = self.cfg.scenario.dt
        stamp = t * dt
        groups = [(LEADER, np.array([[0.0, 0.0, 0.0]]), np.array([stamp]))] + [
            (n, self.x[i, :3][None, :], np.array([stamp])) for i, n in enumerate(self.names)
            if n != "f1"]
        self._put(wire.key_meas(RUN, "f1"), wire.Measurement.of_groups(self._h(wire.WORLD, t),
                                                                       groups))
        self.meas_sent += 1
        self._put(wire.key_truth(RUN, "f1"), wire.Truth(self._h(wire.WORLD, t), "follower",
                                                        self.x[0]))
        totals = np.zeros(len(self.names) + 1)
        totals[1] = self.meas_sent
        self._put(wire.key_manifest(RUN, wire.WORLD), wire.Manifest(self._h(wire.WORLD, t),
                                                                    -1, totals))

    def relay(self, t: int, delivered: int, counted: int) -> None:
        """The shaper's copies of the step t-1 plans to f1: `delivered` of them arrive, its
        manifest of step t counts `counted`."""
        for n in self.names[1:1 + delivered]:
            i = self.names.index(n)
            states = np.zeros((self.cfg.scenario.horizon + 1, 9))
            states[:, :3] = self.x[i, :3]
            self._put(wire.key_link(RUN, "f1", n), wire.Trajectory(self._h(n, t - 1),
                                                                   "follower", states))
        self.copies_sent += counted
        totals = np.zeros(len(self.names))
        totals[0] = self.copies_sent
        self._put(wire.key_manifest(RUN, wire.SHAPER), wire.Manifest(self._h(wire.SHAPER, t), -1,
                                                                totals))

    def wait_input(self, t: int, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while t not in self.inputs and time.monotonic() < end:
            time.sleep(0.01)
        return t in self.inputs


@pytest.fixture()
def world(tmp_path):
    cfg = load_config(overrides=["solver.codegen=false"])
    hub = MemoryHub()
    w = _World(hub, cfg)
    agent_bus = MemoryBus(hub)
    box: dict = {}
    th = threading.Thread(target=lambda: box.setdefault(
        "rc", run_agent(cfg, "f1", agent_bus, RUN, tmp_path, timeout_s=30.0)), daemon=True)
    th.start()
    # as the real sim does, tick only once the agent is up (its liveliness token)
    end = time.monotonic() + 60.0
    while wire.key_alive(RUN, "f1") not in hub.alive_keys() and time.monotonic() < end:
        time.sleep(0.01)
    yield w
    w._put(wire.key_ack(RUN, wire.WORLD), wire.StepAck(w._h(wire.WORLD, 2), 2))
    th.join(30.0)
    assert not th.is_alive(), "the agent did not stop"


def test_counted_copies_that_never_come_hold_the_step_until_a_restart_is_seen(world):
    world.tick(0)
    world.relay(0, delivered=0, counted=0)  # nothing is due at step 0
    assert world.wait_input(0, 60.0), "no input of step 0"
    world.tick(1)
    world.relay(1, delivered=3, counted=5)  # two copies lost on the way
    # no process's life changed: the step waits for the copies (they may still come)
    assert not world.wait_input(1, COPIES_STALL_S + 1.5)
    # the shaper's token goes and comes back (as when the router inside the sim restarts)
    # after its manifest was handed over: that manifest stays the count to reach
    world.tokens[wire.SHAPER].undeclare()
    time.sleep(0.05)
    world.tokens[wire.SHAPER] = world.bus.declare_token(wire.key_alive(RUN, wire.SHAPER))
    t0 = time.monotonic()
    assert world.wait_input(1, COPIES_STALL_S + 5.0), "the step never went on"
    assert time.monotonic() - t0 >= COPIES_STALL_S - 0.1  # not before the silence
