"""The ledger of lockstep data (agents/wire/guards.py): each message held once by what it is,
a second copy ignored, a second content never replacing the first, and only what no genuine
sender of the run can put refused, so that no forged copy can make the genuine stream be
refused."""

from __future__ import annotations

import numpy as np
import pytest

from agents import wire
from agents.bus import MemoryBus, MemoryHub
from agents.config import load_config
from agents.runtime.inbox import Inbox, run_window
from sim.runtime.relay import Deliveries

KEY = "rdv/r/truth/f1"
DT = 0.2
WINDOW = wire.Window(max_steps=60, puts_per_step=20, dt=DT, warmup_s=2.0)


def truth(seq: int, step: int, x: float = 0.0, stamp: float | None = None) -> wire.Truth:
    state = np.zeros(9)
    state[0] = x
    return wire.Truth(wire.Header("sim", seq, step, step * DT if stamp is None else stamp),
                      "follower", state)


def refused(ledger: wire.Ledger, msg: wire.Message, key: str = KEY) -> str | None:
    try:
        ledger.check(key, msg)
    except wire.WireError as exc:
        return exc.reason
    return None


def test_a_copy_is_a_duplicate_and_another_content_a_conflict_that_never_replaces():
    led = wire.Ledger(WINDOW)
    assert refused(led, truth(100, 3)) is None
    assert refused(led, truth(101, 3)) == "duplicate"  # seq apart, the same message
    assert refused(led, truth(102, 3, x=1.0)) == "conflict"
    assert refused(led, truth(103, 3)) == "duplicate"  # the first is still the one held
    assert refused(led, truth(104, 4)) is None


def test_header_jumps_are_refused_and_move_nothing():
    led = wire.Ledger(WINDOW)
    assert refused(led, truth(100, 3)) is None
    assert refused(led, truth(100 + 10**6, 4)) == "seq_jump"
    assert refused(led, truth(101, 4 + 10**6)) == "step_jump"
    assert refused(led, truth(101, 61)) == "step_jump"  # past the run's last step
    assert refused(led, truth(101, 4, stamp=4 * DT + 3600.0)) == "stamp"
    assert refused(led, truth(101, 4, stamp=-1e9)) == "stamp"
    # none of them was held, nor moved the fence: the genuine message of step 4 is taken
    assert refused(led, truth(101, 4)) is None
    assert led.held() == 2


def test_a_forged_high_seq_taken_first_cannot_get_the_genuine_stream_refused():
    """Without a baseline the ledger takes the forger's raised seq; the genuine copy is then
    a duplicate, and every later genuine message (a lower seq) is still taken."""
    led = wire.Ledger(WINDOW)
    assert refused(led, truth(100 + 10**6, 3)) is None
    assert refused(led, truth(100, 3)) == "duplicate"
    for k, step in enumerate(range(4, 20)):
        assert refused(led, truth(101 + k, step)) is None, step


def test_a_senders_other_kinds_are_the_baseline_of_its_first_message_of_a_kind():
    """One process numbers all its puts from one counter: once any kind of a sender is
    heard, a moved copy of its first message of another kind is refused (it once came
    first, was held, and the genuine copy behind it was refused as a duplicate)."""
    led = wire.Ledger(WINDOW)
    assert refused(led, truth(100, 3)) is None
    clock = wire.Clock(wire.Header("sim", 101 + 10**6, 3, 3 * DT), DT)
    assert refused(led, clock, "rdv/r/clock") == "seq_jump"
    genuine = wire.Clock(wire.Header("sim", 101, 3, 3 * DT), DT)
    assert refused(led, genuine, "rdv/r/clock") is None
    # a sender heard in nothing yet has no baseline (its first seq is its wall clock)
    other = wire.Truth(wire.Header("f2", 7 * 10**12, 3, 3 * DT), "follower", np.zeros(9))
    assert refused(led, other, "rdv/r/truth/f2") is None


def test_a_sender_long_unheard_is_within_the_window_of_its_steps():
    """A receiver that heard nothing for 30 steps (frozen, or a lossy link) takes the
    sender's seq moved by 30 steps of its puts, not one more step's worth beyond."""
    led = wire.Ledger(WINDOW)
    assert refused(led, truth(100, 3)) is None
    assert refused(led, truth(100 + 20 * 32, 33)) is None
    assert refused(led, truth(100 + 20 * 32 + 20 * 3 + 1, 34)) == "seq_jump"


def test_a_restarted_sender_is_forgotten_and_taken_anew():
    led = wire.Ledger(WINDOW)
    assert refused(led, truth(100, 3)) is None
    assert refused(led, truth(100 + 5 * 10**6, 3)) == "seq_jump"  # its new life, unannounced
    led.forget("sim")  # its liveliness token came back
    assert refused(led, truth(100 + 5 * 10**6, 3)) is None  # it sends its step again


def test_a_clock_refuses_what_is_ahead_of_it():
    led = wire.Ledger(WINDOW, ahead=0)
    led.advance(5)
    key = "rdv/r/input/f1"
    u = wire.Input(wire.Header("f1", 7, 6, 6 * DT), "follower", np.zeros(4), 0,
                   np.zeros((1, 4)))
    assert refused(led, u, key) == "step_jump"
    led.advance(6)
    assert refused(led, u, key) is None


def test_the_realtime_clock_holds_the_horizon_only():
    w = wire.Window(max_steps=600, puts_per_step=20, dt=DT, hold_steps=21)
    led = wire.Ledger(w)
    for step in range(40):
        assert refused(led, truth(100 + 20 * step, step)) is None
        led.advance(step)
    assert led.held() == 22  # steps 18..39


def test_manifests_and_measurement_chunks_of_one_step_are_each_their_own():
    led = wire.Ledger(WINDOW)
    key = "rdv/r/manifest/shaper"
    for seq, hs in enumerate((-1, 0, 1, 2)):
        assert refused(led, wire.Manifest(wire.Header("shaper", seq, 0, 0.0), hs,
                                          np.zeros(6)), key) is None
    mkey = "rdv/r/meas/f1"
    for seq, t0 in enumerate((-1.9, -0.5)):
        m = wire.Measurement(wire.Header("sim", 10 + seq, 0, t0), ("f2",), [1.0],
                             np.zeros((1, 3)), np.array([t0]))
        assert refused(led, m, mkey) is None
    assert refused(led, m, mkey) == "duplicate"


def test_the_inbox_refuses_moved_copies_and_counts_them_by_family():
    cfg = load_config(overrides=["solver.codegen=false"])
    box = Inbox(DT, 2.0, {"sim": 7, "shaper": 6}, window=run_window(cfg))
    box(KEY, wire.encode(truth(100, 3)))
    box(KEY, wire.encode(truth(100 + 10**6, 3)))
    box(KEY, wire.encode(truth(100, 3)))
    assert box.q.qsize() == 1
    assert box.refused() == {"truth": {"duplicate": 1, "seq_jump": 1}}


def test_the_shaper_counts_distinct_plans_not_copies():
    """A receiver holds a plan once, so the manifest counts what it can hold: the link
    model's duplicate is put, and not counted again."""
    bus = MemoryBus(MemoryHub())
    out = Deliveries(bus, "r", ["f1", "f2"], DT)
    for step in (3, 3, 4):
        out.copy("f1", "f2", step, b"x")
    assert out.copies == 3 and list(out.sent) == [2.0, 0.0]


@pytest.mark.parametrize("followers", [6, 24, 64])
def test_the_window_is_far_below_a_million(followers):
    cfg = load_config(overrides=[f"scenario.followers={followers}"])
    w = run_window(cfg)
    assert 0 < 2 * w.puts_per_step < 10**6 and w.max_steps < 10**6
