"""An agent process's record: one row per step it decided (plan, input, mode, solve times,
sources...), appended to a step log as it goes so that a killed process's decisions survive
it, and written whole as ``agent_<name>.npz`` on a clean exit (docs/RECORDS.md)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from agents import wire
from agents.steplog import StepLog

__all__ = ["STEP_KEYS", "AgentRecord", "save_npz"]

#: the per-step columns of an agent's record, in order (the follower's; the leader's are
#: step, plan, u and solve_ms)
STEP_KEYS = ("step", "plan", "u", "mode", "solve_ms", "solve_cpu_ms", "iterations",
             "max_slack", "compat_slack", "pred_pos", "pred_lam", "lam_P", "lam_P0",
             "landing_error_est", "sources", "busy_ms")


def save_npz(path: Path, **arrays: Any) -> None:
    """``np.savez`` replacing ``path`` whole: a write cut short (the launcher's SIGTERM at the
    end of a failed run) leaves no truncated record, only none (the step logs, the sim's
    checkpoint stand in)."""
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    with tmp.open("wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


class AgentRecord:
    """The rows of one agent's life. ``out_dir`` holds the record; a follower's rows also go
    to ``agent_<name>.<pid>.steps`` as they are decided."""

    def __init__(self, name: str, out_dir: Path, log_steps: bool) -> None:
        self.name, self.out_dir = name, out_dir
        self.rows: dict[str, list] = {k: [] for k in STEP_KEYS}
        self.state_src: list[str] = []  # autopilot plant: truth or telemetry, per step
        self.steplog = StepLog(out_dir / f"agent_{name}.{os.getpid()}.steps") \
            if log_steps else None

    def add(self, **row: Any) -> None:
        """One step's columns (any subset of STEP_KEYS, in any order)."""
        for k, v in row.items():
            self.rows[k].append(v)

    def commit(self) -> None:
        """The step is decided: log it before anything of it goes out, so that a process
        killed once the sim has its input still leaves the decision behind."""
        if self.steplog is not None:
            self.steplog.append({k: v[-1] for k, v in self.rows.items()})

    @property
    def steps(self) -> int:
        return len(self.rows["step"])

    def write(self, rejects: wire.RejectCounter, skipped: int, withheld: int,
              gone_seen: list[tuple[str, float]],
              refused: dict[str, dict[str, int]] | None = None, resent: int = 0,
              recovery: dict | None = None) -> Path:
        """``agent_<name>.npz``: the rows, the rejections by reason, steps skipped, setpoints
        withheld, the processes seen gone (name, CLOCK_MONOTONIC s), what it refused by key
        family, sent again and asked for (``recovery``)."""
        self.out_dir.mkdir(parents=True, exist_ok=True)
        # a signal can stop a step between its columns: only whole rows are the record
        whole = min((len(v) for v in self.rows.values() if v), default=0)
        arrays = {k: np.asarray(v[:whole]) for k, v in self.rows.items() if v}
        if self.state_src:
            arrays["state_src"] = np.array(self.state_src)
        if gone_seen:
            arrays["gone_names"] = np.array([n for n, _ in gone_seen])
            arrays["gone_mono_s"] = np.array([s for _, s in gone_seen])
        path = self.out_dir / f"agent_{self.name}.npz"
        save_npz(path, rejects=np.array(rejects.as_array()), skipped=np.array(skipped),
                 setpoints_withheld=np.array(withheld),
                 refused=np.array(json.dumps(refused or {})), resent=np.array(resent),
                 recovery=np.array(json.dumps(recovery or {})),
                 **arrays)
        if self.steplog is not None:
            self.steplog.close(remove=True)
        return path
