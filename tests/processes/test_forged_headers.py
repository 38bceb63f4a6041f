"""One genuine message re-sent with its header moved (seq + 10^6, step + 10^6, stamp an hour
ahead), on every key family the processes of a run put, during a multi-process run of the
paper scenario (plain profile): every copy is refused and counted, the genuine stream is
never refused, and the run lands with the clean run's trajectories, bit for bit. (A seq raised
by 10^6 once latched a receiver's replay guard and stalled the fleet.)"""

from __future__ import annotations

import queue
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from agents import wire
from agents.bus import free_port, open_client
from agents.config import load_config
from sim.runtime.launch import launch_in_thread
from sim.runtime.runner import run_inproc

PAPER = Path(__file__).resolve().parents[2] / "config" / "paper.toml"
# every family of the key space the processes of a run put on (docs/WIRE.md); the shaper's
# manifests and the world's tick are one family each
FAMILIES = ("truth", "meas", "manifest/sim", "manifest/shaper", "input", "traj", "link",
            "clock", "status", "ack")
MUTATIONS = {"seq": (2, 10**6), "step": (3, 10**6), "stamp": (4, 3600.0)}  # header index, +
FROM_STEP = 3  # a genuine message of this step or later is the one re-sent (mid-run; the
# world's end, once: copies of it reach those still running; nobody reads a clock or a status)
REFUSED = ("seq_jump", "step_jump", "stamp")


def family(key: str) -> str:
    section = wire.section_of(key)
    return f"manifest/{wire.agent_of_key(key)}" if section == "manifest" else section


def moved(payload: bytes, mutation: str) -> bytes:
    """The genuine payload with one header field moved (pure)."""
    obj = msgpack.unpackb(payload, raw=False)
    i, by = MUTATIONS[mutation]
    obj["h"][i] += by
    return msgpack.packb(obj, use_bin_type=True)


class Forger:
    """A client of the run's router that re-sends, once per (family, mutation) asked for, the
    first genuine message of that family from FROM_STEP on with its header moved."""

    def __init__(self, cases: list[tuple[str, str]]) -> None:
        self.todo = set(cases)
        self.out: queue.Queue = queue.Queue()
        self.sent: list[tuple[str, str, str]] = []  # (family, mutation, key)

    def capture(self, key: str, payload: bytes) -> None:
        try:
            msg = wire.decode_for_key(key, payload)
        except wire.WireError:
            return  # our own copies come back to us refused by nobody but the decoder
        if msg.header.step < FROM_STEP:
            return
        fam = family(key)
        for case in [c for c in self.todo if c[0] == fam]:
            self.todo.discard(case)
            self.out.put((case, key, moved(payload, case[1])))

    def serve(self, bus, alive, budget_s: float) -> None:
        """Put the moved copies as they are made, until the run ends or the budget is out."""
        end = time.monotonic() + budget_s
        while alive() and time.monotonic() < end:
            try:
                case, key, data = self.out.get(timeout=0.05)
            except queue.Empty:
                continue
            bus.put(key, data)
            self.sent.append((*case, key))


def _run(tmp_path: Path, cases: list[tuple[str, str]]):
    over = ["scenario.max_steps=40"]
    cfg = load_config(PAPER, over, seed=0)
    args = [str(PAPER), "--seed", "0"] + [a for o in over for a in ("--set", o)]
    port, run = free_port(), "forged"
    forger = Forger(cases)
    th, box = launch_in_thread(cfg, args, tmp_path / "run", run, port, timeout_s=300)
    with open_client(f"tcp/127.0.0.1:{port}") as bus:
        sub = bus.subscribe(wire.run_keys(run), forger.capture)
        forger.serve(bus, th.is_alive, 300.0)
        sub.undeclare()
    th.join(timeout=60)
    assert not th.is_alive(), "the run did not end"
    assert "err" not in box, box.get("err")
    return cfg, box["res"], forger


def _check(cfg, res, forger: Forger, cases: list[tuple[str, str]]) -> None:
    assert {(f, m) for f, m, _ in forger.sent} == set(cases), forger.todo
    clean = run_inproc(cfg)
    ref = clean.record
    for name in ("x", "xl", "fine_p", "plans", "landed", "modes"):
        np.testing.assert_array_equal(res.record[name], ref[name], err_msg=name)
    assert res.messages == clean.messages  # the link counts: genuine plans only
    by_family = res.runtime["refused_by_family"]
    refused_families = {fam for who in by_family.values() for fam in who}
    assert refused_families <= {family(k).split("/")[0] for _f, _m, k in forger.sent}
    assert res.record["landed"][-1].all(), "not every follower landed"
    rejected = {r: sum(c.get(r, 0) for c in res.rejects.values()) for r in wire.REASONS}
    print(f"sent {len(forger.sent)} moved copies; refused "
          f"{ {r: n for r, n in rejected.items() if n} }")
    # nothing genuine was refused: only the moved copies (each reaches 0..n subscribers)
    for reason in set(wire.REASONS) - set(REFUSED):
        assert rejected[reason] == 0, (reason, res.rejects)
    # every moved copy a process reads was refused for its header (the world's end may come
    # to nobody still running; nobody reads a clock or a status)
    for mutation in {m for f, m, _k in forger.sent if f not in ("clock", "status", "ack")}:
        reason = {"seq": "seq_jump", "step": "step_jump", "stamp": "stamp"}[mutation]
        assert rejected[reason] > 0, (mutation, res.rejects)


def test_every_family_moved_three_ways_in_one_run(tmp_path):
    """Every (family, mutation) pair in one run: 30 moved copies, the clean run's flight."""
    cases = [(f, m) for f in FAMILIES for m in MUTATIONS]
    cfg, res, forger = _run(tmp_path, cases)
    _check(cfg, res, forger, cases)


@pytest.mark.slow
@pytest.mark.parametrize("mutation", list(MUTATIONS))
@pytest.mark.parametrize("fam", FAMILIES)
def test_one_moved_copy_per_run(tmp_path, fam, mutation):
    """One family, one mutation, one run each (the full matrix)."""
    cfg, res, forger = _run(tmp_path, [(fam, mutation)])
    _check(cfg, res, forger, [(fam, mutation)])
