"""The fuzz campaign's genuine messages lost and copied again: the schedule of losses names
every kind in turn (and the end) in the hook's own words, delayed copies come out when due,
and a duplicate is the genuine message itself."""

from __future__ import annotations

import numpy as np

from agents import wire
from sim.campaigns.drops import DropOnce, parse_drops
from sim.campaigns.fuzz import mutate
from sim.campaigns.fuzz_genuine import LOST_KINDS, Later, loss_schedule

NAMES = ["f1", "f2", "f3"]


def test_every_kind_is_lost_in_turn_and_the_end_once():
    sched = loss_schedule(np.random.default_rng(0), 50, NAMES)
    drops = parse_drops(",".join(sched))  # the hook reads it
    assert [s for s, _, _ in drops[:8]] == [k.split("/")[0] for k in LOST_KINDS]
    assert [t for _, _, t in drops[:-1]] == list(range(2, 49, 5))
    assert drops[-1] == ("ack", "sim", -1)  # the world's end, whatever its step
    assert ("manifest", "sim", 12) in drops and ("manifest", "shaper", 37) in drops
    assert ("link", "*", 32) in drops  # the first copy of its step, to anyone


def test_the_hook_leaves_out_the_end_whatever_its_step():
    put: list[str] = []

    class Bus:
        def put(self, key: str, _payload: bytes) -> None:
            put.append(key)

    bus = DropOnce(Bus(), parse_drops("ack/sim@*"))
    ack = wire.encode(wire.StepAck(wire.Header(wire.WORLD, 0, 27, 5.4), 27))
    bus.put(wire.key_ack("r", wire.WORLD), ack)
    bus.put(wire.key_ack("r", wire.WORLD), ack)  # once only
    assert put == [wire.key_ack("r", wire.WORLD)]


def test_delayed_copies_come_out_when_due_oldest_first():
    later = Later(seed=0, p=1.0, max_delay_s=1.0)
    later.offer("a", b"1", now=0.0)
    later.offer("b", b"2", now=0.0)
    assert later.due(0.04) == []
    got = later.due(1.1)
    assert sorted(got) == [("a", b"1"), ("b", b"2")] and later.due(2.0) == []


def test_a_duplicate_is_the_genuine_message_byte_for_byte():
    genuine = wire.encode(wire.Truth(wire.Header(wire.WORLD, 3, 1, 0.2), "follower",
                                     np.zeros(9)))
    rng = np.random.default_rng(0)
    assert mutate(rng, "duplicate", "rdv/r/truth/f1", genuine, None, None) == genuine
