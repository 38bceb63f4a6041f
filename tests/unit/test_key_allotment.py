"""Every daemon puts only on the keys the key space allots it, and subscribes only within its
run: a short run of the sim, the shaper, the leader and two followers on the in-memory bus,
each bus recording what its daemon did, held against the router's access control (which is
derived from the same allotment)."""

from __future__ import annotations

import threading
import time

import pytest
from support import RecordingBus

from agents import wire
from agents.bus import MemoryBus, MemoryHub, key_matches
from agents.config import load_config
from agents.runtime.daemon import run_agent
from agents.runtime.security import access_control, may, may_put
from sim.runtime.shaperd import run_shaper
from sim.runtime.simd import run_sim

RUN = "acl"


@pytest.fixture(scope="module")
def used(tmp_path_factory) -> dict[str, dict[str, set[str]]]:
    """What each process of a 3-step, 2-follower run used, by process name."""
    cfg = load_config(overrides=["scenario.followers=2", "scenario.max_steps=3",
                                 "comm.silent=[]", "solver.codegen=false"])
    out = tmp_path_factory.mktemp("acl")
    hub = MemoryHub()
    buses = {who: RecordingBus(MemoryBus(hub)) for who in
             (wire.WORLD, wire.SHAPER, "leader", "f1", "f2")}
    runs = {wire.WORLD: lambda b: run_sim(cfg, b, RUN, out, 60.0),
            wire.SHAPER: lambda b: run_shaper(cfg, b, RUN, out, 60.0)}
    for a in ("leader", "f1", "f2"):
        runs[a] = lambda b, a=a: run_agent(cfg, a, b, RUN, out, 60.0)
    rcs: dict[str, object] = {}
    threads = [threading.Thread(target=lambda w=w: rcs.setdefault(w, runs[w](buses[w])),
                                daemon=True, name=f"acl-{w}") for w in runs]
    # the agents one after the other (each up before the next starts): their OCPs are
    # built in one process here, and CasADi's construction is not made for threads
    for who, th in reversed(list(zip(runs, threads, strict=True))):
        th.start()
        end = time.monotonic() + 60.0
        while wire.key_alive(RUN, who) not in hub.alive_keys() and time.monotonic() < end:
            time.sleep(0.01)
    for th in threads:
        th.join(120.0)
    assert not any(th.is_alive() for th in threads), "a daemon did not stop"
    assert rcs == dict.fromkeys(runs, 0)
    return {who: b.used for who, b in buses.items()}


def test_every_put_is_allotted_to_its_process(used):
    acl = access_control(2, RUN)
    for who, u in used.items():
        assert u["put"], f"{who} put nothing"
        refused = sorted(k for k in u["put"] | u["prepare"] if not may_put(acl, who, k))
        assert not refused, f"{who} puts on keys the access control refuses: {refused}"


def test_subscriptions_tokens_and_queryables_stay_in_the_run(used):
    run = wire.run_keys(RUN)
    for who, u in used.items():
        for what in ("subscribe", "watch", "token", "queryable", "get"):
            outside = sorted(k for k in u[what] if not key_matches(run, k))
            assert not outside, f"{who} {what} outside its run: {outside}"
        assert wire.key_alive(RUN, who) in u["token"]
    assert used[wire.SHAPER]["queryable"] == {wire.key_shaper_config(RUN),
                                              wire.key_kept(RUN, wire.SHAPER)}


def test_every_process_serves_its_own_kept_messages_and_only_those(used):
    """Each daemon answers queries for the messages it kept, on its own key, as the access
    control lets it; asking another process is what anyone of the run may do."""
    acl = access_control(2, RUN)
    for who, u in used.items():
        assert wire.key_kept(RUN, who) in u["queryable"], who
        refused = sorted(k for k in u["queryable"] if not may(acl, who, "declare_queryable", k)
                         or not may(acl, who, "reply", k))
        assert not refused, f"{who} serves keys the access control refuses: {refused}"
        asked = sorted(k for k in u["get"] if not may(acl, who, "query", k))
        assert not asked, f"{who} asks on keys the access control refuses: {asked}"
    assert not may(acl, "f1", "declare_queryable", wire.key_kept(RUN, "f2"))
    assert not may(acl, "f1", "reply", wire.key_kept(RUN, wire.WORLD))
    assert not may(acl, wire.SHAPER, "declare_queryable", wire.key_kept(RUN, wire.WORLD))
    assert may(acl, "f1", "query", wire.key_kept(RUN, wire.WORLD))
    assert not may(acl, "f1", "query", wire.key_shaper_config(RUN))


def test_the_allotment_refuses_what_belongs_to_another():
    acl = access_control(2, RUN)
    assert may_put(acl, "f1", wire.key_traj(RUN, "f1"))
    assert not may_put(acl, "f1", wire.key_traj(RUN, "f2"))
    assert not may_put(acl, "f1", wire.key_truth(RUN, "f1"))
    assert not may_put(acl, wire.SHAPER, wire.key_traj(RUN, "f1"))
    assert may_put(acl, wire.SHAPER, wire.key_link(RUN, "f2", "f1"))
    assert may_put(acl, wire.BRIDGE, wire.key_telemetry(RUN, "f1"))
    assert may_put(acl, wire.BRIDGE, wire.key_mavlink(RUN, "f1", "STATUSTEXT"))
    assert not may_put(acl, wire.BRIDGE, wire.key_setpoint(RUN, "f1"))
    assert may_put(acl, wire.OPERATOR, wire.key_shaper_config(RUN))
    assert not may_put(acl, "nobody", wire.key_traj(RUN, "f1"))
