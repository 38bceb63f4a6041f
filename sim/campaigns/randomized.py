"""`rdv campaign --random N --seed S`: scenarios nobody tuned for, drawn from the documented
distribution (sim/campaigns/draws.py), run in parallel in one process each, and judged by
the safety acceptance: every draw keeps the true distance >= R and h_C >= -0.05 m, and
lands every follower within eps or ends in a safe hold whose reason is named. Writes the
table, the JSON, the plots against every drawn parameter and the predictor's consistency
figure; every failing draw is printed with the command that replays it.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from sim.campaigns.campaign import Case, run_cases
from sim.campaigns.draws import BASE_CONFIG, Draw, draws

__all__ = ["FAILURE_KINDS", "LAND_SHARE", "PARAMS", "cases", "consistency", "failure_kinds",
           "main", "summary", "table", "verdict"]

LAND_SHARE = 0.97  # the share of draws that must land every follower within eps
# the drawn parameters the plots are drawn against: key in Draw.params, axis label
PARAMS = (("followers", "followers"), ("boat_speed", "boat speed (m/s)"),
          ("turn_rate", "turn rate (rad/s)"), ("start_radius", "start radius (m)"),
          ("start_height", "start height (m)"), ("loss", "mean loss"),
          ("silent", "silent followers"), ("disturbance_scale", "disturbance bound factor"))


def cases(ds: list[Draw], extra: tuple[str, ...] = ()) -> list[Case]:
    """One case per draw, its replay command among its tags."""
    return [Case(d.label, BASE_CONFIG, (*d.overrides, *extra), d.seed,
                 {**d.params, "command": d.command() + "".join(f" --set '{o}'" for o in extra)})
            for d in ds]


def verdict(r: dict) -> list[str]:
    """What a draw breaks of the acceptance (empty: it passed). A draw that did not land but
    holds clear of everything is not a failure; its reason is reported apart."""
    out = []
    for v in r["separation_violations"]:
        out.append(f"{' and '.join(v['pair'])} at {v['min_distance_m']:.3f} m < R at step "
                   f"{v['step']} (sources: "
                   + ", ".join(f"{a} {s or '-'}" for a, s in v["sources"].items()) + ")")
    for v in r["funnel_violations"]:
        out.append(f"{v['agent']} h_C {v['min_hc']:+.3f} m at step {v['step']}")
    if r["outcome"] not in ("landed", "safe_hold"):
        out.append(f"outcome {r['outcome']}")
    if r["all_landed"] and r["max_landing_error_m"] is not None \
            and r["max_landing_error_m"] > r["eps"]:
        out.append(f"landing error {r['max_landing_error_m']:.3f} m > eps {r['eps']}")
    return out


def consistency(results: list[dict]) -> dict:
    """The campaign's consistency figure: per lookahead, the share of the constraining
    claims that held the truth, over every draw (weighted by the claims' counts)."""
    rows = [r["consistency"] for r in results if r.get("consistency")]
    if not rows:
        return {"p": None, "share_inside": [], "count": []}
    K1 = max(len(c["count"]) for c in rows)
    inside, count = np.zeros(K1), np.zeros(K1, int)
    for c in rows:
        for k, (sh, n) in enumerate(zip(c["share_inside"], c["count"], strict=True)):
            if sh is not None:
                inside[k] += sh * n
                count[k] += n
    share = [float(inside[k] / count[k]) if count[k] else None for k in range(K1)]
    p = rows[0]["p"]
    return {"p": p, "share_inside": share, "count": count.tolist(),
            "ok": all(v is None or v >= p for v in share)}


#: what a failing draw broke, in the order a reader weighs it (a draw may break several)
FAILURE_KINDS = ("separation", "funnel", "outcome", "landing")


def failure_kinds(r: dict) -> list[str]:
    """The kinds of `FAILURE_KINDS` a judged draw broke (empty: it passed)."""
    broke = {"separation": bool(r["separation_violations"]),
             "funnel": bool(r["funnel_violations"]),
             "outcome": r["outcome"] not in ("landed", "safe_hold"),
             "landing": any(f.startswith("landing error") for f in r.get("failures", ()))}
    return [k for k in FAILURE_KINDS if broke[k]]


def summary(results: list[dict]) -> dict:
    """The campaign's verdict against the acceptance."""
    n = len(results)
    failing = [r for r in results if r["failures"]]
    kinds = {k: [r["label"] for r in failing if k in failure_kinds(r)] for k in FAILURE_KINDS}
    landed = sum(r["all_landed"] and not r["failures"] for r in results)
    holds = [r for r in results if r["outcome"] == "safe_hold" and not r["failures"]]
    cons = consistency(results)
    return {"draws": n, "failing": len(failing), "failing_by_kind": kinds,
            "all_safe": not failing,
            "landed_within_eps": landed, "landed_share": landed / n if n else None,
            "land_share_required": LAND_SHARE,
            "safe_holds": [{"label": r["label"], "reason": r["hold_reason"]} for r in holds],
            "min_pair_distance_m": min(r["min_pair_distance_m"] for r in results),
            "min_hc": min(r["min_hc"] for r in results),
            "consistency": cons,
            "passed": not failing and n > 0 and landed / n >= LAND_SHARE
            and cons.get("ok", True)}


def table(results: list[dict]) -> str:
    """One row per draw (markdown): its parameters and what it gave."""
    rows = ["| draw | M | boat m/s | turn rad/s | radius | height | loss | bursts | silent | "
            "dist x | outcome | last landing | min distance (m) | min h_C (m) | verdict |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        p = r["tags"]
        last = r["last_landing_step"]
        cells = [r["label"], p["followers"], f"{p['boat_speed']:.2f}", f"{p['turn_rate']:+.3f}",
                 f"{p['start_radius']:.1f}", f"{p['start_height']:.1f}", f"{p['loss']:.2f}",
                 "GE" if p["bursts"] else "-", p["silent"], f"{p['disturbance_scale']:.2f}",
                 r["outcome"], "-" if last is None else last,
                 f"{r['min_pair_distance_m']:.3f}", f"{r['min_hc']:+.3f}",
                 "; ".join(r["failures"]) or "ok"]
        rows.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(rows)


def plot(results: list[dict], R: float, path: Path) -> None:
    """Separation and the last landing step against each drawn parameter; failing draws red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, len(PARAMS), figsize=(2.6 * len(PARAMS), 5.6), sharey="row")
    bad = np.array([bool(r["failures"]) for r in results])
    dmin = np.array([r["min_pair_distance_m"] for r in results])
    last = np.array([r["last_landing_step"] if r["last_landing_step"] is not None
                     and r["all_landed"] else np.nan for r in results], float)
    for c, (key, label) in enumerate(PARAMS):
        x = np.array([float(r["tags"][key]) for r in results])
        for row, y in enumerate((dmin, last)):
            a = ax[row, c]
            a.scatter(x[~bad], y[~bad], s=9, color="tab:blue")
            a.scatter(x[bad], y[bad], s=14, color="tab:red", label="failing")
            a.grid(alpha=0.3)
            if row:
                a.set_xlabel(label)
        ax[0, c].axhline(R, color="r", ls="--", lw=1)
    ax[0, 0].set_ylabel("min pair distance (m); R dashed")
    ax[1, 0].set_ylabel("last landing step (landed)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_consistency(cons: dict, path: Path) -> None:
    """The share inside the claimed sets per lookahead, against p."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    share = [np.nan if v is None else v for v in cons["share_inside"]]
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    ax.bar(range(len(share)), share, color="tab:blue")
    if cons["p"] is not None:
        ax.axhline(cons["p"], color="r", ls="--", lw=1, label=f"p = {cons['p']}")
        ax.legend(loc="lower right")
    ax.set_ylim(0.8, 1.0)
    ax.set_xlabel("lookahead k (steps)")
    ax.set_ylabel("truth inside the claimed set")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(n: int, seed: int, extra: tuple[str, ...], jobs: int, out: Path,
         quiet: bool = False) -> int:
    """Run the campaign; 0 when it meets the acceptance, 4 when a draw lost separation or the
    funnel, 3 when too few landed (or the predictor's claims were not honest)."""
    t0 = time.perf_counter()
    results = run_cases(cases(draws(n, seed), extra), jobs=jobs, progress=not quiet)
    for r in results:
        r["failures"] = verdict(r)
    s = summary(results)
    out.mkdir(parents=True, exist_ok=True)
    (out / "campaign.json").write_text(json.dumps({"seed": seed, "summary": s,
                                                   "draws": results}, indent=1))
    (out / "campaign.md").write_text(table(results) + "\n")
    plot(results, results[0]["R"], out / "random.png")
    plot_consistency(s["consistency"], out / "consistency.png")
    print(table(results))
    for r in results:
        if r["failures"]:
            print(f"  FAILED {r['label']}: {'; '.join(r['failures'])}\n    replay: "
                  f"{r['tags']['command']}")
    for h in s["safe_holds"]:
        print(f"  safe hold {h['label']}: {h['reason']}")
    c = s["consistency"]
    shares = ", ".join("-" if v is None else f"{v:.3f}" for v in c["share_inside"])
    if s["failing"]:
        print("failing draws by what they broke: " + ", ".join(
            f"{k} {len(v)}" for k, v in s["failing_by_kind"].items()))
    print(f"{n} draws (seed {seed}) in {time.perf_counter() - t0:.0f} s: {s['failing']} "
          f"failing, {s['landed_within_eps']} landed within eps "
          f"({100 * (s['landed_share'] or 0):.1f} %, {100 * LAND_SHARE:.0f} % required), "
          f"min distance {s['min_pair_distance_m']:.3f} m, min h_C {s['min_hc']:+.3f} m; "
          f"truth inside the claimed sets per lookahead: {shares} (p = {c['p']}); "
          f"results in {out}/")
    if any(r["separation_violations"] or r["funnel_violations"] for r in results):
        return 4
    return 0 if s["passed"] else 3
