"""Lockstep that recovers by asking, part by part: the publisher's kept messages and their
answer, the asker and what it hands its inbox, hostile requests and answers, and what the
step gate and the relay say to ask for."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from agents import wire
from agents.bus import MemoryBus, MemoryHub
from agents.config import load_config
from agents.runtime.gate import StepGate
from agents.runtime.inbox import Inbox
from agents.runtime.liveness import Liveness
from agents.runtime.recovery import Asker, Kept, add_recovery
from sim.runtime.relay import LockstepRelay

RUN = "r"


def _truth(step: int, seq: int = 0) -> bytes:
    return wire.encode(wire.Truth(wire.Header(wire.WORLD, seq, step, step * 0.2), "follower",
                                  np.zeros(9)))


def _kept_world() -> Kept:
    kept = Kept(steps=3)
    for t in range(5):
        kept.add(t, wire.key_truth(RUN, "f1"), _truth(t, seq=t))
        kept.add(t, wire.key_truth(RUN, "f2"), _truth(t, seq=100 + t))
    return kept


def test_a_publisher_keeps_its_last_steps_and_answers_only_what_is_asked():
    kept = _kept_world()
    got = wire.decode_answer(kept.answer("", wire.encode_ask(3, [wire.key_truth(RUN, "f1")])))
    assert [k for k, _ in got] == [wire.key_truth(RUN, "f1")] * 2  # steps 3 and 4
    assert [wire.decode(d).header.step for _, d in got] == [3, 4]
    old = wire.decode_answer(kept.answer("", wire.encode_ask(0, ["rdv/r/truth/*"])))
    assert sorted({wire.decode(d).header.step for _, d in old}) == [2, 3, 4]  # 3 steps kept
    assert kept.answered == 2 + 6


@pytest.mark.parametrize("request_", [None, b"", b"\xc1", msgpack.packb([1, 2]),
                                      msgpack.packb({"since": -1, "keys": ["a"]}),
                                      msgpack.packb({"since": 0, "keys": []}),
                                      msgpack.packb({"since": 0, "keys": ["x"] * 65}),
                                      msgpack.packb({"since": 0, "keys": ["a//b"]}),
                                      msgpack.packb({"since": True, "keys": ["a"]})])
def test_a_request_that_is_not_one_gets_an_empty_answer(request_):
    assert wire.decode_answer(_kept_world().answer("", request_)) == []


def test_an_asker_hands_its_inbox_only_the_keys_it_asked_for_and_counts_what_it_lacked():
    hub = MemoryHub()
    pub, me = MemoryBus(hub), MemoryBus(hub)
    kept = _kept_world()
    kept.serve(pub, RUN, wire.WORLD)
    inbox = Inbox()
    asker = Asker(me, RUN, inbox.recover)
    key = wire.key_truth(RUN, "f1")
    inbox(key, _truth(4, seq=4))  # step 4 came; step 3 was lost
    assert asker.ask(wire.WORLD, 3, [key]) == 1
    assert asker.ask(wire.WORLD, 3, [key]) == 0  # asked twice: nothing more to take
    assert inbox.q.qsize() == 2 and inbox.rejects.total == 0  # copies are not refusals
    assert asker.counts() == {"asked": 2, "recovered": {"truth": 1}, "bad_answers": 0}
    assert asker.ask("nobody", 0, [key]) == 0  # no such publisher: nothing, at once


def test_a_forged_answer_is_checked_like_any_sample():
    hub = MemoryHub()
    forger, me = MemoryBus(hub), MemoryBus(hub)
    genuine = wire.key_truth(RUN, "f1")
    forged = [(wire.key_truth(RUN, "f2"), _truth(3)),  # a key not asked for
              (genuine, b"garbage"),                     # not a message
              (genuine, wire.encode(wire.Truth(wire.Header("f9", 0, 3, 0.6), "follower",
                                               np.zeros(9))))]  # not the world's
    forger.declare_queryable(wire.key_kept(RUN, wire.WORLD),
                             lambda _k, _p: wire.encode_answer(forged))
    forger.declare_queryable(wire.key_kept(RUN, wire.WORLD), lambda _k, _p: b"\xc1")
    inbox = Inbox()
    asker = Asker(me, RUN, inbox.recover)
    assert asker.ask(wire.WORLD, 0, [genuine]) == 0
    assert inbox.q.qsize() == 0 and asker.bad_answers == 1
    assert inbox.refused() == {"truth": {"malformed": 1, "sender": 1}}


def test_two_lives_counts_add_up():
    assert add_recovery({"asked": 1, "recovered": {"truth": 1}},
                        {"asked": 2, "recovered": {"link": 3}, "answered": 4}) == {
        "answered": 4, "asked": 3, "recovered": {"link": 3, "truth": 1}}


def _gate(name: str, overrides: list[str] = ()) -> StepGate:
    cfg = load_config(overrides=["scenario.followers=3", *overrides])
    live = Liveness(name, wire.Ledger())
    for p in (wire.WORLD, wire.SHAPER, "leader", "f1", "f2", "f3"):
        live.on_alive(wire.key_alive(RUN, p), True)
    return StepGate(cfg, name, live, use_telemetry=False)


def test_the_gate_asks_for_the_next_tick_and_the_end_between_steps_and_for_what_a_step_lacks():
    g = _gate("f2")
    g.last_step = 6
    (who, since, keys), = g.asks(RUN)
    assert (who, since) == (wire.WORLD, 7)
    assert set(keys) == {wire.key_manifest(RUN, wire.WORLD), wire.key_truth(RUN, "f2"),
                         wire.key_meas(RUN, "f2"), wire.key_ack(RUN, wire.WORLD)}
    g.tick, g.tick_meas = 7, 3  # the tick came; its truth, measurements and copies did not
    asks = {w: (s, set(k)) for w, s, k in g.asks(RUN)}
    assert asks[wire.WORLD] == (7, {wire.key_truth(RUN, "f2"), wire.key_meas(RUN, "f2")})
    assert asks[wire.SHAPER] == (7, {wire.key_manifest(RUN, wire.SHAPER),
                                     wire.links_to(RUN, "f2")})
    g.truth[7], g.n_meas, g.ready[7] = np.zeros(9), 3, 0  # all in: nothing to ask
    assert g.asks(RUN) == []


def test_without_a_shaper_the_gate_asks_the_agents_whose_plans_it_waits_for():
    g = _gate("f2", ["runtime.shaper=false"])
    g.tick, g.truth[4] = 4, np.zeros(9)
    g.heard = {"leader": 3, "f1": 2}
    assert g.asks(RUN) == [("f1", 3, [wire.key_traj(RUN, "f1")]),
                           ("f3", 3, [wire.key_traj(RUN, "f3")])]


class _Out:
    def __init__(self) -> None:
        self.manifests: list[int] = []

    def new_batch(self, step: int) -> None:
        pass

    def manifest(self, step: int, handshake: int) -> None:
        self.manifests.append(step)


def test_the_relay_awaits_the_plans_of_its_open_steps_and_of_the_latest_tick():
    alive = {"leader", "f1", "f2"}
    relay = LockstepRelay(None, None, _Out(), ["f1", "f2"], alive, sequential_first=False)
    relay.on_tick(3)
    assert relay.awaited() == {"leader": 3, "f1": 3, "f2": 3}
    relay.got[3] = {"leader", "f1"}
    assert relay.awaited() == {"f2": 3}
    alive.discard("f2")  # gone: not waited for, not asked
    assert relay.awaited() == {}
    alive.add("f2")
    relay.got[3].add("f2")
    relay.complete(3)
    assert relay.awaited() == {}  # the tick's step went out: nothing awaited until the next
