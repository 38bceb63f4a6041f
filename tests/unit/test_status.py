"""The live view's board: built from the wire messages it sees; bad ones counted."""

from __future__ import annotations

import numpy as np

from agents import wire
from sim.analysis.status import StatusBoard


def _h(sender: str, seq: int, step: int) -> wire.Header:
    return wire.Header(sender, seq, step, step * 0.2)


def test_the_board_shows_modes_positions_plan_ages_and_link_delivery():
    b = StatusBoard("r1")
    for a in ("leader", "f1", "f2"):
        b.on_alive(f"rdv/r1/alive/{a}", True)
    plan = np.zeros((21, 9))
    plan[:, :3] = [1.0, 2.0, 3.0]
    for t in range(10):
        b.on_sample("rdv/r1/manifest/sim", wire.encode(wire.Manifest(
            _h("sim", t, t), -1, np.zeros(3))))
        b.on_sample("rdv/r1/traj/f1", wire.encode(wire.Trajectory(
            _h("f1", t, t), "follower", plan)))
        if t % 2 == 0:  # half of f1's plans reach f2
            b.on_sample("rdv/r1/link/f2/f1/traj", wire.encode(wire.Trajectory(
                _h("f1", t, t), "follower", plan)))
    b.on_sample("rdv/r1/status/f1", wire.encode(wire.Status(
        _h("f1", 0, 9), "fallback_shifted", 12.5, 33, 1.25)))
    b.on_sample("rdv/r1/status/f2", b"\x00garbage")
    b.on_sample("rdv/r1/status/f2", wire.encode(wire.Status(  # spoofed sender
        _h("f1", 1, 9), "optimal", 1.0, 1, 0.0)))
    assert b.step == 9
    assert abs(b.link_delivery()["f1->f2"] - 0.5) < 1e-9
    text = b.render()
    row = next(line for line in text.splitlines() if line.startswith("f1 "))
    assert "fallback_shifted" in row and "12.5" in row and "1.25" in row and "33" in row
    assert "1.00   2.00   3.00" in row and row.split()[-3] == "0"  # plan age 0 steps
    assert "f1->f2  50%" in text
    assert b.rejects.as_dict()["malformed"] == 1 and b.rejects.as_dict()["sender"] == 1
    assert "rejected: 2" in text
