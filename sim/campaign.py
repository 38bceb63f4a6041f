"""Campaigns: one scenario over seeds, fault rows and parameter sweeps, in parallel processes.

Each case is a one-process run (`sim.runner.run_inproc`, lockstep-equivalent to the
multi-process run) summarised by the numbers a reader compares: outcome, landing steps,
minimum distance and funnel margin, fallbacks, and the fault rows' verdict.
"""

from __future__ import annotations

import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from sim.faults import violations


@dataclass(frozen=True)
class Case:
    label: str
    config: str
    overrides: tuple[str, ...] = ()
    seed: int = 0
    tags: dict = field(default_factory=dict, hash=False, compare=False)


def run_case(case: Case) -> dict:
    """One run, summarised (in a worker process)."""
    from agents.config import load_config
    from sim.metrics import compute_metrics
    from sim.runner import run_inproc

    t0 = time.perf_counter()
    cfg = load_config(Path(case.config), case.overrides, seed=case.seed)
    res = run_inproc(cfg)
    m = compute_metrics(res.record, cfg.to_dict(), res.comm.totals(), res.comm.link_report())
    return {"label": case.label, "seed": case.seed, "tags": case.tags,
            "outcome": m["outcome"], "all_landed": m["all_landed"],
            "last_landing_step": m["last_landing_step"],
            "min_pair_distance_m": m["min_pair_distance_m"], "min_pair": m["min_pair"],
            "min_hc": m["min_hc"], "fallbacks": m["solver_failures"], "R": m["R"],
            "violations": violations(m), "wall_s": time.perf_counter() - t0}


def run_cases(cases: list[Case], jobs: int = 2, progress: bool = True) -> list[dict]:
    """Every case, `jobs` at a time; results in the cases' order."""
    out: dict[int, dict] = {}
    with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
        futs = {pool.submit(run_case, c): i for i, c in enumerate(cases)}
        for n, fut in enumerate(as_completed(futs), start=1):
            out[futs[fut]] = fut.result()
            if progress:
                r = out[futs[fut]]
                print(f"\r  [{n}/{len(cases)}] {r['label']} seed {r['seed']}: {r['outcome']}, "
                      f"min d {r['min_pair_distance_m']:.3f} m" + " " * 10, end="",
                      file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    return [out[i] for i in range(len(cases))]


def table(results: list[dict]) -> str:
    """Per label: runs, passed, landed, min distance, min h_C, fallbacks (markdown)."""
    rows = ["| case | runs | passed | landed | min distance (m) | min h_C (m) | fallbacks |",
            "|---|---|---|---|---|---|---|"]
    labels = list(dict.fromkeys(r["label"] for r in results))
    for lab in labels:
        rs = [r for r in results if r["label"] == lab]
        ok = sum(not r["violations"] for r in rs)
        land = sum(r["all_landed"] for r in rs)
        rows.append(f"| {lab} | {len(rs)} | {ok} | {land} | "
                    f"{min(r['min_pair_distance_m'] for r in rs):.3f} | "
                    f"{min(r['min_hc'] for r in rs):+.3f} | "
                    f"{sum(r['fallbacks'] for r in rs)} |")
    return "\n".join(rows)


def fault_cases(config: str, seeds: list[int], extra: tuple[str, ...] = ()) -> list[Case]:
    from sim.faults import ROWS

    return [Case(row, config, (*ROWS[row], *extra), s) for row in ROWS for s in seeds]


def save(results: list[dict], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "campaign.json").write_text(json.dumps(results, indent=1))
    (out / "campaign.md").write_text(table(results) + "\n")


def default_jobs() -> int:
    return max(1, (os.cpu_count() or 2))
