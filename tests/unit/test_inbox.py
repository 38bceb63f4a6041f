"""The daemons' inbox: what only a receiver of this run can check is checked too."""

from __future__ import annotations

import numpy as np

from agents import wire
from agents.runtime.inbox import Inbox


def _meas(seq: int, step: int, stamp: float, target: str = "f2", span: float = 0.0) -> bytes:
    """Samples of target from stamp - span to stamp (two when span > 0)."""
    st = np.array([stamp - span, stamp]) if span else np.array([stamp])
    return wire.encode(wire.Measurement(wire.Header("sim", seq, step, stamp), (target,),
                                        [float(st.size)], np.zeros((st.size, 3)), st))


def _multi(seq: int, step: int, groups: dict[str, list[float]]) -> bytes:
    """One message of every target's samples at the given stamps."""
    gs = [(g, np.zeros((len(st), 3)), st) for g, st in groups.items()]
    newest = max(max(st) for st in groups.values())
    return wire.encode(wire.Measurement.of_groups(wire.Header("sim", seq, step, newest), gs))


def test_measurements_of_unknown_agents_or_outside_their_step_are_refused():
    box = Inbox(0.2, 2.0, {"sim": 7, "shaper": 6}, targets={"leader", "f2", "f3"})
    key = "rdv/r/meas/f1"
    box(key, _meas(0, 0, -1.5))           # warm-up measurement of step 0: fine
    box(key, _meas(1, 5, 0.9))            # taken during step 4 -> 5: fine
    box(key, _meas(2, 5, 1e9))            # a stamp far in the future
    box(key, _meas(3, 5, 0.3))            # long before its step
    box(key, _meas(4, 5, 1.0, target="x"))  # nobody called x
    box(key, _meas(5, 6, 1.2, span=0.15))  # the step's samples, 1.05..1.2 s: fine
    box(key, _meas(6, 6, 1.2, span=0.3))   # its first sample belongs to step 5
    assert box.q.qsize() == 3
    assert box.rejects.count("range") == 4


def test_a_manifest_must_count_every_agent():
    box = Inbox(0.2, 2.0, {"sim": 7, "shaper": 6})
    good = wire.Manifest(wire.Header("sim", 0, 1, 0.2), -1, np.zeros(7))
    bad = wire.Manifest(wire.Header("sim", 1, 2, 0.4), -1, np.zeros(9))
    box("rdv/r/manifest/sim", wire.encode(good))
    box("rdv/r/manifest/sim", wire.encode(bad))
    assert box.q.qsize() == 1 and box.rejects.count("shape") == 1


def test_plans_from_agents_outside_the_run_are_refused():
    box = Inbox(targets={"leader", "f2"})
    plan = wire.Trajectory(wire.Header("zz", 0, 1, 0.2), "follower", np.zeros((21, 9)))
    box("rdv/r/link/f1/zz/traj", wire.encode(plan))
    ok = wire.Trajectory(wire.Header("f2", 0, 1, 0.2), "follower", np.zeros((21, 9)))
    box("rdv/r/link/f1/f2/traj", wire.encode(ok))
    assert box.q.qsize() == 1 and box.rejects.count("sender") == 1


def test_every_target_of_a_message_is_checked():
    box = Inbox(0.2, 2.0, {"sim": 7, "shaper": 6}, targets={"leader", "f2", "f3"})
    key = wire.key_meas("r", "f1")
    box(key, _multi(0, 5, {"leader": [0.85, 0.9], "f2": [0.9], "f3": [0.82, 1.0]}))  # fine
    box(key, _multi(1, 5, {"leader": [0.9], "x": [0.9]}))        # the second is nobody
    box(key, _multi(2, 5, {"leader": [0.9], "f1": [0.9]}))       # nor myself
    box(key, _multi(3, 5, {"leader": [0.9], "f2": [0.5, 0.9]}))  # f2's first in step 3
    box(key, _multi(4, 5, {"f3": [0.9], "f2": [0.9, 1.3]}))      # f2's last in step 6
    assert box.q.qsize() == 1
    assert box.rejects.count("range") == 4
