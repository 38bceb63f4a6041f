"""The sim process's record: the true states at every step and substep, who landed, the
clock's account (input latencies, late ticks, step times), written as ``sim.npz``; and the
checkpoint a restarted sim resumes from (the world and the record so far, after every step of
the direct plant)."""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from agents import wire
from agents.layout import QPOS
from agents.runtime.recorder import save_npz

__all__ = ["CHECKPOINT", "SimRecord", "load_checkpoint", "save_checkpoint"]

CHECKPOINT = "sim.ckpt"  # in the run's process directory

# the record's per-step lists of equal-shaped arrays: pickled stacked, one array each (a
# list of some thousand small arrays took milliseconds of every step, growing with the run)
_STACKED = ("xs", "xls", "fps", "fpls", "landed_rec", "latency")
_LISTS = (*_STACKED, "tick_late", "step_s")


class SimRecord:
    """What the sim keeps of a run, step by step."""

    def __init__(self, x: np.ndarray, xl: np.ndarray, platform: np.ndarray) -> None:
        self.xs, self.xls = [x.copy()], [xl.copy()]
        self.fps, self.fpls = [x[:, QPOS].copy()], [platform]
        self.landed_rec: list[np.ndarray] = []
        # realtime accounting: per step and agent, the input's latency after its tick (NaN
        # when it missed the deadline), and how late each tick went out
        self.latency: list[np.ndarray] = []
        self.tick_late: list[float] = []
        self.step_s: list[float] = []  # wall time from a tick to the world advanced
        self.steps = 0

    def add_step(self, x: np.ndarray, xl: np.ndarray, fine_p: np.ndarray,
                 fine_pl: np.ndarray) -> None:
        self.xs.append(x.copy())
        self.xls.append(xl.copy())
        self.fps.extend(fine_p)
        self.fpls.extend(fine_pl)
        self.steps += 1

    def state(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in _LISTS}

    def restore(self, state: dict[str, Any], steps: int) -> None:
        for k in _LISTS:
            getattr(self, k)[:] = state[k]
        self.steps = steps

    def write(self, path: Path, n_agents: int, substeps: int, clock: str, dead: dict[str, int],
              events: list[str], late: list[int], rejects: wire.RejectCounter,
              ended: str = "", refused: dict[str, dict[str, int]] | None = None,
              resent: int = 0, recovery: dict | None = None) -> None:
        """``sim.npz`` (docs/RECORDS.md); ``ended``: why the run was ended before its end
        ("" when it ran to it)."""
        landed = [*self.landed_rec, self.landed_rec[-1] if self.landed_rec
                  else np.zeros(self.xs[0].shape[0], bool)]
        path.parent.mkdir(parents=True, exist_ok=True)
        save_npz(path, x=np.array(self.xs), xl=np.array(self.xls), fine_p=np.array(self.fps),
                 fine_pl=np.array(self.fpls), landed=np.array(landed),
                 steps=np.array(self.steps), substeps=np.array(substeps),
                 dead=np.array([f"{k}:{v}" for k, v in sorted(dead.items())], dtype=str),
                 events=np.array(events, dtype=str), clock=np.array(clock),
                 latency_s=np.array(self.latency).reshape(-1, n_agents),
                 tick_late_s=np.array(self.tick_late), step_s=np.array(self.step_s),
                 late=np.array(late), rejects=np.array(rejects.as_array()),
                 ended=np.array(ended), refused=np.array(json.dumps(refused or {})),
                 resent=np.array(resent), recovery=np.array(json.dumps(recovery or {})))


def save_checkpoint(path: Path, state: dict) -> None:
    """Replace the checkpoint whole (a kill never leaves half of one)."""
    state = {k: np.asarray(v) if k in _STACKED and v else v for k, v in state.items()}
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(state, protocol=pickle.HIGHEST_PROTOCOL))
    tmp.replace(path)


def load_checkpoint(path: Path, run: str | None) -> dict | None:
    """The checkpoint a killed sim of this run (None: of any) left (the run's own file:
    pickle is trusted here as the process's own memory is), or None."""
    if not path.exists():
        return None
    state = pickle.loads(path.read_bytes())
    if not (isinstance(state, dict) and (run is None or state.get("run") == run)):
        return None
    return {k: list(v) if k in _STACKED else v for k, v in state.items()}
