"""Campaigns: one scenario over seeds, fault rows and parameter sweeps, in parallel processes.

Each case is a one-process run (`sim.runtime.runner.run_inproc`, lockstep-equivalent to the
multi-process run) summarised by the numbers a reader compares: outcome, landing steps,
minimum distance and funnel margin, fallbacks, and the fault rows' verdict.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from sim.campaigns.faults import violations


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
    from sim.analysis.metrics import compute_metrics
    from sim.runtime.runner import run_inproc

    t0 = time.perf_counter()
    cfg = load_config(Path(case.config), case.overrides, seed=case.seed)
    res = run_inproc(cfg)
    m = compute_metrics(res.record, cfg.to_dict(), res.messages, res.links)
    return {"label": case.label, "seed": case.seed, "tags": case.tags,
            "outcome": m["outcome"], "all_landed": m["all_landed"],
            "last_landing_step": m["last_landing_step"],
            "min_pair_distance_m": m["min_pair_distance_m"], "min_pair": m["min_pair"],
            "min_hc": m["min_hc"], "fallbacks": m["solver_failures"], "R": m["R"],
            "first_landing_step": min((a["landing_step"] for a in m["agents"].values()
                                       if a["landed"]), default=None),
            "max_landing_error_m": max((a["landing_error_m"] for a in m["agents"].values()
                                        if a["landed"]), default=None),
            "lambda_max_P": m["lambda_max_P"],
            "separation_ok": m["separation_ok"], "funnel_ok": m["funnel_ok"],
            "separation_violations": m["separation_violations"],
            "funnel_violations": m["funnel_violations"], "consistency": m["consistency"],
            "hold_reason": m["hold_reason"], "eps": cfg.follower.eps,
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
    from sim.campaigns.faults import ROWS

    return [Case(row, config, (*ROWS[row], *extra), s) for row in ROWS for s in seeds]


def save(results: list[dict], out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "campaign.json").write_text(json.dumps(results, indent=1))
    (out / "campaign.md").write_text(table(results) + "\n")


def default_jobs() -> int:
    return max(1, (os.cpu_count() or 2))


def parse_seeds(text: str) -> list[int]:
    """'0-9' or '0,3,5' or '4'."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    if not out or min(out) < 0:
        raise ValueError(f"--seeds {text!r}: expected e.g. 0-9 or 0,3,5")
    return out


def sweep_cases(config: str, key: str, values: list[str], seeds: list[int],
                extra: tuple[str, ...] = ()) -> list[Case]:
    return [Case(f"{key}={v}", config, (*extra, f"{key}={v}"), s, {"value": v})
            for v in values for s in seeds]


def sweep_summary(results: list[dict]) -> list[dict]:
    """Per swept value: success rate, landing step (mean of the landed), min distance."""
    rows = []
    for lab in dict.fromkeys(r["label"] for r in results):
        rs = [r for r in results if r["label"] == lab]
        landed = [r["last_landing_step"] for r in rs if r["all_landed"]]
        rows.append({"label": lab, "value": rs[0]["tags"].get("value"), "runs": len(rs),
                     "success": sum(not r["violations"] for r in rs) / len(rs),
                     "landed": sum(r["all_landed"] for r in rs) / len(rs),
                     "landing_step_mean": float(sum(landed) / len(landed)) if landed else None,
                     "min_distance_m": min(r["min_pair_distance_m"] for r in rs)})
    return rows


def plot_sweep(rows: list[dict], key: str, R: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = [float(r["value"]) for r in rows]
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.4))
    ax[0].plot(x, [100 * r["success"] for r in rows], "o-")
    ax[0].set_ylabel("runs passing (%)")
    ax[0].set_ylim(-5, 105)
    ax[1].plot(x, [r["landing_step_mean"] if r["landing_step_mean"] is not None else float("nan")
                   for r in rows], "o-")
    ax[1].set_ylabel("last landing step (mean)")
    ax[2].plot(x, [r["min_distance_m"] for r in rows], "o-")
    ax[2].axhline(R, color="r", ls="--", lw=1, label="R")
    ax[2].set_ylabel("min pair distance (m)")
    ax[2].legend()
    for a in ax:
        a.set_xlabel(key)
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args) -> int:
    """`rdv campaign`: the fault rows, or a parameter sweep, over seeds, in parallel."""
    from agents.config import DEFAULT_SCENARIO as DEFAULT_CONFIG

    config = str(args.config or DEFAULT_CONFIG)
    seeds = parse_seeds(args.seeds)
    extra = tuple(args.overrides)
    if args.sweep:
        key, _, vals = args.sweep.partition("=")
        values = [v.strip() for v in vals.split(",") if v.strip()]
        if not key or not values:
            print("rdv: --sweep expects KEY=V1,V2,...", file=sys.stderr)
            return 2
        cases = sweep_cases(config, key, values, seeds, extra)
    else:
        cases = fault_cases(config, seeds, extra)
    from agents.config import load_config

    for c in {c.label: c for c in cases}.values():  # a broken case is refused before any run
        load_config(Path(c.config), c.overrides, seed=c.seed)
    t0 = time.perf_counter()
    results = run_cases(cases, jobs=args.jobs or default_jobs(), progress=not args.quiet)
    out = Path(args.out)
    save(results, out)
    print(table(results))
    if args.sweep:
        rows = sweep_summary(results)
        (out / "sweep.json").write_text(json.dumps(rows, indent=1))
        with contextlib.suppress(ValueError):  # non-numeric values: the table says it all
            plot_sweep(rows, key, results[0]["R"], out / "sweep.png")
    bad = [r for r in results if r["violations"]]
    for r in bad:
        print(f"  {r['label']} seed {r['seed']}: {'; '.join(r['violations'])}")
    print(f"{len(results)} runs in {time.perf_counter() - t0:.0f} s, {len(bad)} failing; "
          f"results in {out}/")
    return 0 if not bad else 3
