"""The sim on the in-memory bus, the agents played by the test: a step whose input never comes
ends the run as aborted within the step deadline, naming who it waited for, with the record of
the steps flown written (never a traceback, never a run without results)."""

from __future__ import annotations

import threading
import time

import numpy as np

from agents import wire
from agents.bus import MemoryBus, MemoryHub
from agents.config import load_config
from agents.follower import LEADER
from agents.rendezvous import follower_names
from agents.runtime.inbox import EXIT_ABORTED
from sim.runtime.simd import SimDaemon

RUN = "abort"


def test_a_missing_input_aborts_the_run_naming_it_and_keeps_the_steps_flown(tmp_path,
                                                                          caplog):
    cfg = load_config(overrides=["scenario.followers=2", "scenario.max_steps=10",
                                 "runtime.shaper=false"])
    hub = MemoryHub()
    agents = [LEADER, *follower_names(2)]
    bus = MemoryBus(hub)
    tokens = [bus.declare_token(wire.key_alive(RUN, a)) for a in agents]
    seq = {a: 1000 for a in agents}
    dt = cfg.scenario.dt

    def on_tick(_key: str, payload: bytes) -> None:  # every agent answers, f2 only twice
        t = wire.decode(payload).header.step
        for a in agents:
            if a == "f2" and t >= 2:
                continue
            seq[a] += 1
            kind, u = ("leader", np.zeros(2)) if a == LEADER else ("follower",
                                                                   np.array([9.81, 0, 0, 0]))
            bus.put(wire.key_input(RUN, a), wire.encode(wire.Input(
                wire.Header(a, seq[a], t, t * dt), kind, u, 0, u[None, :])))

    bus.subscribe(wire.key_manifest(RUN, wire.WORLD), on_tick)
    sim = SimDaemon(cfg, MemoryBus(hub), RUN, tmp_path, timeout_s=1.0)
    box: dict = {}
    th = threading.Thread(target=lambda: box.setdefault("rc", sim.run()), daemon=True)
    t0 = time.monotonic()
    th.start()
    th.join(30.0)
    for tok in tokens:
        tok.undeclare()
    assert not th.is_alive() and box["rc"] == EXIT_ABORTED
    assert time.monotonic() - t0 < 10.0
    rec = np.load(tmp_path / "sim.npz")
    assert int(rec["steps"]) == 2
    assert str(rec["ended"]) == "sim: step 2: no input from f2 within 1.0 s"
    # before its deadline, it said whom it waited for (a third of the step timeout in)
    assert "sim: step 2 still waiting for the input of f2" in caplog.text


def test_the_world_sends_its_last_ticks_again_from_a_step_on():
    """What a stalled step puts again: every message of the ticks kept from ``since`` on, in
    order, byte for byte (a horizon's worth of ticks is kept)."""
    from sim.runtime.seeds import world_stream
    from sim.runtime.simd import WorldPublisher
    from sim.world.plant import World

    cfg = load_config(overrides=["scenario.followers=2", "scenario.horizon=2",
                                 "predictor.max_age=2"])
    names = follower_names(2)
    hub = MemoryHub()
    seen: list[tuple[str, bytes]] = []
    MemoryBus(hub).subscribe(wire.run_keys(RUN), lambda k, p: seen.append((k, p)))
    pub = WorldPublisher(MemoryBus(hub), RUN, cfg.scenario.dt, names, cfg.scenario.horizon)
    world = World(cfg, world_stream(0))
    per_tick = []
    for t in range(5):
        before = len(seen)
        pub.tick(t, world.measure(names), world)
        per_tick.append(seen[before:])
    before = len(seen)
    assert pub.again(3) == len(per_tick[3]) + len(per_tick[4])
    assert seen[before:] == per_tick[3] + per_tick[4]
    assert pub.again(0) == sum(len(p) for p in per_tick[2:])  # ticks 0 and 1 are let go
    assert pub.again(9) == 0
