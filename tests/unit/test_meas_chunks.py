"""The sim's measurement messages: one per observer and step, chunked only past the sample
limit, every chunk valid and each target's samples in time order across the chunks."""

from __future__ import annotations

import numpy as np

from agents import wire
from sim.runtime.simd import meas_chunks


def _groups(sizes: dict[str, int]) -> list:
    rng = np.random.default_rng(0)
    return [(g, rng.normal(size=(n, 3)), -2.0 + 0.04 * np.arange(n)) for g, n in sizes.items()]


def _fuse_order(chunks: list) -> dict[str, list[float]]:
    """What the daemon fuses, per target: groups sorted (stably) by their first stamp."""
    msgs = [wire.decode(wire.encode(wire.Measurement.of_groups(
        wire.Header("sim", i, 0, 0.0), c))) for i, c in enumerate(chunks)]
    out: dict[str, list[float]] = {}
    groups = [g for m in msgs for g in m.groups()]
    for target, _, st in sorted(groups, key=lambda g: g[2][0]):
        out.setdefault(target, []).extend(st.tolist())
    return out


def test_a_step_is_one_message_per_observer():
    gs = _groups({"leader": 5, "f2": 5, "f3": 5})
    chunks = meas_chunks(gs)
    assert len(chunks) == 1 and [g for g, _, _ in chunks[0]] == ["leader", "f2", "f3"]


def test_a_long_warm_up_is_chunked_and_keeps_each_target_in_time_order():
    # 24 followers' warm-up: 24 targets x 51 samples > 1024
    sizes = {"leader": 51, **{f"f{i}": 51 for i in range(2, 25)}}
    gs = _groups(sizes)
    for limit in (1024, 100, 51, 7, 1):
        chunks = meas_chunks(gs, limit)
        assert all(1 <= sum(len(st) for _, _, st in c) <= limit for c in chunks)
        assert sum(len(st) for c in chunks for _, _, st in c) == 51 * 24
        assert len(chunks) == -(-51 * 24 // limit)  # as few messages as fit
        fused = _fuse_order(chunks)
        assert set(fused) == set(sizes)
        for g, _, st in gs:
            assert fused[g] == st.tolist(), (limit, g)
        for c in chunks:  # no target twice in one message
            assert len({g for g, _, _ in c}) == len(c)
