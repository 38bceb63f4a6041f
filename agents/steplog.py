"""An agent's per-step record, appended as it goes, so that a process killed mid-run still
leaves its decisions behind (its `.npz` is written only on a clean exit).

One msgpack map per step, flushed at once; numpy arrays as nested lists. Pure file I/O.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

__all__ = ["StepLog", "read_steps"]


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


class StepLog:
    """Append-only per-step records at `path` (created, or appended to)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "ab")  # noqa: SIM115 (closed by close())

    def append(self, step: dict[str, Any]) -> None:
        self._f.write(msgpack.packb({k: _plain(v) for k, v in step.items()}))
        self._f.flush()

    def close(self, remove: bool = False) -> None:
        """Close; `remove` once the same record has been written whole elsewhere."""
        self._f.close()
        if remove:
            self.path.unlink(missing_ok=True)


def read_steps(paths: Iterable[Path]) -> dict[str, np.ndarray]:
    """Every step record in `paths`, as arrays per key (the `.npz` layout), in step order.

    A frame cut short by the kill that ended its writer is ignored; so is a step recorded
    twice (the first one is kept).
    """
    rows: dict[int, dict[str, Any]] = {}
    for p in paths:
        unpacker = msgpack.Unpacker(raw=False)
        unpacker.feed(Path(p).read_bytes())
        try:
            for row in unpacker:
                if isinstance(row, dict) and isinstance(row.get("step"), int):
                    rows.setdefault(row["step"], row)
        except (msgpack.ExtraData, msgpack.FormatError, ValueError):
            continue  # a torn last frame
    if not rows:
        return {}
    keys = [k for k in next(iter(rows.values())) if all(k in r for r in rows.values())]
    ordered = [rows[t] for t in sorted(rows)]
    return {k: np.asarray([r[k] for r in ordered]) for k in keys}
