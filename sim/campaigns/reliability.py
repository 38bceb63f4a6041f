"""The reliability campaign: every fault and input class the system is meant to survive, run
from one command, summarised in one table (`rdv reliability`, docs/RELIABILITY.md).

Each class is a function `(ctx) -> ClassResult | list[ClassResult]` in `REGISTRY`; it says
how many faults or attacks it tried, how many were caught (rejected or handled as designed)
and how each flight run ended: landed, safe hold, collision (true separation below
MIN_DISTANCE_R R or funnel margin below MIN_HC_M, the fault rows' acceptance) or crash (an
exception, its traceback kept in the notes). Process faults have their own registry,
`PROCESS_FAULTS`: one entry per kind of process fault, each run at the profile's kill steps.
The markdown is rendered from the JSON by `render`, a pure function, so a document can be
redrawn from an old result without running anything.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from agents import wire
from sim.campaigns.faults import LIVE, MIN_DISTANCE_R, MIN_HC_M, ROWS, run_row_processes, violations

__all__ = [
    "DOC", "GROUPS", "KNOWN_LIMITS", "OUTCOMES", "PROCESS_FAULTS", "PROFILES", "REGISTRY",
    "ClassResult", "Context", "Entry", "ProcessFault", "classify", "failures", "fault_rows_inproc",
    "fault_rows_processes", "fuzz_class", "git_commit", "main", "mavlink_signing", "render", "run",
    "run_class", "solver_faults", "zenoh_security",
]

# workers start fresh: this process may hold Zenoh sessions and their threads
_SPAWN = get_context("spawn")
DOC = Path(__file__).resolve().parents[2] / "docs" / "RELIABILITY.md"  # --profile full
OUTCOMES = ("landed", "safe_hold", "collision", "crash")
GROUPS = ("input", "network", "solver", "process", "security", "mavlink")

# What each profile runs. `quick` is CI's; `full` is the campaign behind docs/RELIABILITY.md.
PROFILES: dict[str, dict[str, Any]] = {
    "quick": {"fuzz_messages": 5_000, "fuzz_seed": 1, "rows": tuple(ROWS),
              "inproc_seeds": (0, 1), "process_seeds": (), "solver_seeds": (3,),
              "solver_overrides": ("solver.inject_failures=0.05", "solver.inject_timeouts=0.02"),
              "kill_steps": (14,), "kill_seed": 2, "mavlink_repeats": 5},
    "full": {"fuzz_messages": 100_000, "fuzz_seed": 1, "rows": tuple(ROWS),
             "inproc_seeds": tuple(range(10)), "process_seeds": (0, 1),
             "solver_seeds": (3, 4, 5),
             "solver_overrides": ("solver.inject_failures=0.05", "solver.inject_timeouts=0.02"),
             "kill_steps": (14, 17, 20), "kill_seed": 2, "mavlink_repeats": 20},
}


@dataclass
class ClassResult:
    """One class's account (a row of the table)."""

    name: str
    group: str
    tried: int = 0
    caught: int = 0
    runs: list[str] = field(default_factory=list)  # one outcome per flight run
    min_distance_R: float | None = None  # noqa: N815 (R: the safety radius, as in the paper)
    min_hc_m: float | None = None
    notes: str = ""
    seconds: float = 0.0
    must_catch_all: bool = False  # the design is to catch every one (fuzz, attacks)
    details: dict = field(default_factory=dict)


@dataclass
class Context:
    """What a class needs: the scenario, the profile's knobs and a directory of its own."""

    config: Path
    out: Path
    profile: str
    params: dict[str, Any]
    overrides: tuple[str, ...] = ()
    jobs: int = 2
    log: Callable[[str], None] = lambda s: print(s, file=sys.stderr, flush=True)

    def work(self, name: str) -> Path:
        d = self.out / "work" / name
        d.mkdir(parents=True, exist_ok=True)
        return d


# ------------------------------------------------------------------ run outcomes
def classify(m: dict) -> str:
    """A flight run's outcome from its metrics: a broken separation or funnel margin is a
    collision whatever the end state; otherwise how it ended (landed, safe_hold, in_flight)."""
    if m["min_pair_distance_m"] is not None and \
            m["min_pair_distance_m"] < MIN_DISTANCE_R * m["R"]:
        return "collision"
    if m["min_hc"] < MIN_HC_M:
        return "collision"
    return str(m["outcome"])


def _fold(res: ClassResult, m: dict) -> None:
    """Add one run's minimum distance (in R) and h_C to the class's minima."""
    if m.get("min_pair_distance_m") is not None:
        d = m["min_pair_distance_m"] / m["R"]
        res.min_distance_R = d if res.min_distance_R is None else min(res.min_distance_R, d)
    if m.get("min_hc") is not None:
        res.min_hc_m = m["min_hc"] if res.min_hc_m is None else min(res.min_hc_m, m["min_hc"])


# ------------------------------------------------------------------ input: fuzzing
def fuzz_class(ctx: Context) -> ClassResult:
    """Hostile messages on every key during a multi-process run (sim/fuzz.py); caught: the
    messages refused, all of them by design (the trajectories then equal the clean run's)."""
    from agents.config import load_config
    from sim.analysis.metrics import compute_metrics
    from sim.campaigns.fuzz import campaign, run_overrides
    from sim.runtime.runner import run_inproc

    n, seed = int(ctx.params["fuzz_messages"]), int(ctx.params["fuzz_seed"])
    over = [*ctx.overrides, *run_overrides(n)]
    cfg = load_config(ctx.config, over, seed)
    argv = [str(ctx.config), "--seed", str(seed)] + [a for o in over for a in ("--set", o)]
    rep, retries = None, []
    for attempt in range(3):  # a fuzzer missing the run's router is the harness, not a fault
        try:
            rep = campaign(cfg, argv, ctx.work(f"fuzz{attempt or ''}"), n, seed=seed)
            break
        except Exception as exc:
            if "Unable to connect" not in str(exc) or attempt == 2:
                raise
            retries.append(str(exc).split(" at ")[0])
            ctx.log(f"    fuzz: the fuzzer missed the router ({retries[-1]}), once more")
    assert rep is not None
    res = ClassResult("fuzz", "input", must_catch_all=True, details=rep)
    sent, rejected = rep["messages_sent"], rep["rejections_total"]
    res.tried = sent
    res.caught = min(sent, rejected)  # one message can reach several subscribers
    clean = (rep["trajectories_equal_clean_run"] and rep["links_equal_clean_run"]
             and not rep["dead_processes"] and not rep["tracebacks"])
    if not clean:
        res.caught = min(res.caught, sent - 1)  # something got through or killed a daemon
    if rep["dead_processes"]:
        res.runs = ["crash"]
    else:
        ref = run_inproc(cfg)  # the run under fire is this one, bit for bit (checked above)
        m = compute_metrics(ref.record, cfg.to_dict(), ref.messages)
        res.runs = [classify(m)]
        _fold(res, m)
    growth = rep.get("rss_growth_second_half_kb") or {}
    res.notes = (f"{sent} messages of {len(rep['by_class'])} classes, {rejected} rejections "
                 f"({', '.join(f'{k} {v}' for k, v in sorted(rep['rejections_by_reason'].items()))}"
                 f"); trajectories equal the clean run: {rep['trajectories_equal_clean_run']} "
                 f"(max difference {rep['max_abs_difference']:g}); dead processes: "
                 f"{rep['dead_processes'] or 'none'}; memory growth in the second half of the "
                 f"fire at most {max(growth.values(), default=0)} kB; {_losses_note(rep)}")
    if retries:
        res.notes += (f"; the fuzzer's client missed the run's router {len(retries)} time(s) "
                      "and the run was started again")
    return res


def _losses_note(rep: dict) -> str:
    """The genuine messages lost and copied again under fire, and what became of them."""
    got = rep.get("recovered_by_family") or {}
    lt = rep.get("link_totals") or {}
    step = rep.get("step_ms_max")
    return (f"{rep.get('lost', 0)} of {rep.get('lost_scheduled', 0)} scheduled genuine messages "
            f"lost (every kind in turn every 5 steps, the end included), {rep.get('asked', 0)} "
            f"requests, recovered {', '.join(f'{k} {v}' for k, v in got.items()) or 'none'}, "
            f"sent again on a timer {sum((rep.get('resent') or {}).values())}; "
            f"{rep['by_class'].get('delayed', 0)} delayed and "
            f"{rep['by_class'].get('duplicate', 0)} duplicated genuine copies; outcome "
            f"{rep.get('outcome')}, link counts equal the clean run's: "
            f"{rep.get('links_equal_clean_run')} (sent {lt.get('sent')}, delivered "
            f"{lt.get('delivered')}, dropped {lt.get('dropped')}); longest step "
            f"{(step or 0) / 1e3:.1f} s (deadline 60 s); tracebacks {rep.get('tracebacks')}")


# ------------------------------------------------------------------ network: fault rows
def _row_results(name: str, group: str, runs: list[dict], note: str) -> ClassResult:
    res = ClassResult(name, group, must_catch_all=True)
    bad = []
    for r in runs:
        res.tried += 1
        if "error" in r:
            res.runs.append("crash")
            bad.append(f"seed {r['seed']}: crash\n{r['error']}")
            continue
        res.runs.append(classify(r))
        _fold(res, r)
        if r["violations"]:
            bad.append(f"seed {r['seed']}: {'; '.join(r['violations'])}")
        else:
            res.caught += 1
    fallbacks = sum(r.get("fallbacks", 0) for r in runs if "error" not in r)
    res.notes = f"{note}; {fallbacks} fallback plans flown" + \
        ("".join(f"\n- {b}" for b in bad) if bad else "")
    return res


def fault_rows_inproc(ctx: Context) -> list[ClassResult]:
    """The 10 network fault rows (sim/faults.py), one process per run, in parallel; caught:
    the runs that pass the rows' acceptance (outcome, separation, funnel)."""
    from sim.campaigns.campaign import fault_cases, run_case

    rows = [r for r in ctx.params["rows"] if r in ROWS]
    seeds = list(ctx.params["inproc_seeds"])
    cases = [c for c in fault_cases(str(ctx.config), seeds, ctx.overrides) if c.label in rows]
    t0 = time.perf_counter()
    results: list[dict] = []
    with ProcessPoolExecutor(max_workers=max(1, ctx.jobs), mp_context=_SPAWN) as pool:
        futs = [(c, pool.submit(run_case, c)) for c in cases]
        for c, fut in futs:
            try:
                results.append(fut.result())
            except Exception:
                results.append({"label": c.label, "seed": c.seed,
                                "error": traceback.format_exc()})
    per = (time.perf_counter() - t0) / max(1, len(rows))
    out = []
    for row in rows:
        rs = [r for r in results if r["label"] == row]
        res = _row_results(f"{row} (1 process)", "network", rs,
                           f"seeds {','.join(map(str, seeds))}, lockstep in one process")
        res.seconds = per
        out.append(res)
    return out


def _router_client(port: int):
    """A client of the run's router on 127.0.0.1 (retried while the sim starts)."""
    from agents.bus import open_client

    return open_client(f"tcp/127.0.0.1:{port}")


def _process_row(ctx: Context, row: str, seed: int, out: Path) -> dict:
    """One fault row through real processes (as tests/runs/test_faults_runtime.py)."""
    m, res, replies = run_row_processes(ctx.config, row, seed, out, tuple(ctx.overrides),
                                        run=f"rel{row.split('_')[0]}s{seed}p{os.getpid()}")
    live = row == LIVE
    v = violations(m)
    if live and len(replies) != 2:
        v.append(f"the shaper acknowledged {len(replies)} of 2 live changes")
    return {"label": row, "seed": seed, "outcome": m["outcome"], "R": m["R"],
            "min_pair_distance_m": m["min_pair_distance_m"], "min_hc": m["min_hc"],
            "fallbacks": m["solver_failures"], "violations": v, "dead": res.dead}


def fault_rows_processes(ctx: Context) -> list[ClassResult]:
    """The same rows through real processes over Zenoh (sim, shaper, seven agents), one
    run at a time (nine processes already fill this machine)."""
    rows = [r for r in ctx.params["rows"] if r in ROWS]
    seeds = list(ctx.params["process_seeds"])
    out = []
    for row in rows:
        t0 = time.perf_counter()
        runs = []
        for s in seeds:
            ctx.log(f"    {row} seed {s} through processes")
            try:
                runs.append(_process_row(ctx, row, s, ctx.work(f"proc_{row}_s{s}")))
            except Exception:
                runs.append({"label": row, "seed": s, "error": traceback.format_exc()})
        res = _row_results(f"{row} (processes)", "network", runs,
                           f"seeds {','.join(map(str, seeds))}, one process per role")
        res.seconds = time.perf_counter() - t0
        out.append(res)
    return out


# ------------------------------------------------------------------ solver faults
def _solver_run(config: str, overrides: tuple[str, ...], seed: int) -> dict:
    """One run with injected solver faults (in a worker): metrics and the faults injected
    per follower, from the followers themselves."""
    from agents.config import load_config
    from agents.follower import FALLBACK_MODES, FollowerAgent
    from sim.analysis.metrics import compute_metrics
    from sim.runtime.runner import run_inproc

    made: list[FollowerAgent] = []

    def make(*a: Any, **k: Any) -> FollowerAgent:
        f = FollowerAgent(*a, **k)
        made.append(f)
        return f

    cfg = load_config(Path(config), overrides, seed=seed)
    res = run_inproc(cfg, make_follower=make)
    m = compute_metrics(res.record, cfg.to_dict(), res.messages)
    names = [str(n) for n in res.record["names"]]
    modes = res.record["modes"]
    injected, caught = 0, 0
    for f in made:
        n_inj = sum(f.injected.values())
        fb = int(sum(modes[:, names.index(f.name)] == mo for mo in FALLBACK_MODES).sum())
        injected += n_inj
        caught += min(n_inj, fb)  # each injected failure must send the follower down a rung
    return {"seed": seed, "metrics": m, "injected": injected, "caught": caught,
            "by_kind": {k: sum(f.injected[k] for f in made) for k in ("failure", "timeout")},
            "modes": m["modes"]}


def solver_faults(ctx: Context) -> ClassResult:
    """Solver failures and overruns injected into follower solves; caught: the injected
    faults met by a fallback plan (shifted, brake or iterate) instead of a bad input."""
    over = (*ctx.overrides, *ctx.params["solver_overrides"])
    seeds = list(ctx.params["solver_seeds"])
    res = ClassResult("solver failures + timeouts", "solver")
    kinds = {"failure": 0, "timeout": 0}
    ladder = {"fallback_shifted": 0, "fallback_brake": 0, "fallback_iterate": 0}
    errs = []
    with ProcessPoolExecutor(max_workers=max(1, min(ctx.jobs, len(seeds))),
                             mp_context=_SPAWN) as pool:
        futs = [(s, pool.submit(_solver_run, str(ctx.config), over, s)) for s in seeds]
        for s, fut in futs:
            try:
                r = fut.result()
            except Exception:
                res.runs.append("crash")
                errs.append(f"seed {s}: crash\n{traceback.format_exc()}")
                continue
            res.tried += r["injected"]
            res.caught += r["caught"]
            for k in kinds:
                kinds[k] += r["by_kind"][k]
            for k in ladder:
                ladder[k] += r["modes"].get(k, 0)
            res.runs.append(classify(r["metrics"]))
            _fold(res, r["metrics"])
    res.notes = (f"{', '.join(over)}; seeds {','.join(map(str, seeds))}; injected "
                 f"{kinds['failure']} failures and {kinds['timeout']} timeouts; fallback "
                 f"plans flown: {', '.join(f'{k[9:]} {v}' for k, v in ladder.items())}") + \
        "".join(f"\n- {e}" for e in errs)
    return res


# ------------------------------------------------------------------ process faults
@dataclass(frozen=True)
class ProcessFault:
    """A kind of process fault: a signal to one follower's process at the profile's steps.

    `overrides` configure the run (e.g. a restart policy); `caught(result, victim)` says
    whether the runtime handled it as designed (default: the launcher saw the process go).
    """

    victim: str = "f3"
    sig: int = signal.SIGKILL
    overrides: tuple[str, ...] = ()
    description: str = ""
    caught: Callable[[Any, str], bool] = lambda res, victim: victim in res.dead


# THE process-fault registry: one entry per kind, each its own row of the table, run at every
# kill step of the profile. E.g. kill, restart and rejoin, once the launcher restarts dead
# followers: "SIGKILL follower + restart": ProcessFault(overrides=("runtime.restarts=1",),
# caught=<the follower came back and flew to the end>).
def _rejoined(res: Any, victim: str) -> bool:
    """The follower came back: it decided steps again after it was seen gone, and landed."""
    names = [str(n) for n in res.record["names"]]
    i = names.index(victim)
    gone = res.dead.get(victim)
    modes = [str(m) for m in res.record["modes"][:, i]]
    return gone is not None and any(m not in ("", "dead") for m in modes[gone + 1:]) \
        and bool(res.record["landed"][-1, i])


def _all_landed(res: Any, _victim: str) -> bool:
    return bool(res.record["landed"][-1].all())


# restarts are paced at real time, so that the new process (a second or two of start-up)
# comes back while the others are still flying, and given the steps to land after
_RESTART = ("runtime.restarts=1", "runtime.min_step_s=0.2", "scenario.max_steps=80")
PROCESS_FAULTS: dict[str, ProcessFault] = {
    "SIGKILL follower": ProcessFault(
        description="f3's process killed mid-run; the others treat it as silent and predict "
                    "its vehicle braking, the sim holds its vehicle"),
    "SIGKILL follower + restart": ProcessFault(
        overrides=_RESTART, caught=_rejoined,
        description="f3's process killed and started again by the launcher "
                    "(runtime.restarts): it joins the run under way, waits for fresh plans, "
                    "plans and lands; caught = it decided again and landed"),
    "SIGKILL sim + restart": ProcessFault(
        victim="sim", overrides=_RESTART, caught=_all_landed,
        description="the sim (world, clock and the run's router) killed and started again: "
                    "it resumes from the checkpoint of its last step, the others reconnect "
                    "and send their last inputs again; caught = every follower landed"),
    "SIGKILL shaper + restart": ProcessFault(
        victim="shaper", overrides=_RESTART, caught=_all_landed,
        description="the shaper killed and started again: every agent sends its last two "
                    "plans again to the new shaper; caught = every follower landed"),
}

# What the campaign does not show and is known (kept with the document, not only in notes).
KNOWN_LIMITS = (
    "A killed follower's vehicle (direct plant) flies its last plan out to its spot and "
    "the others keep R beside it (one process, `runtime.frozen` for good: seeds 1-3 "
    "killed at step 8, seed 2 at steps 5-18, every pair at least 1.068 m; with the brake "
    "at once, as before, at least 0.917 R), but nobody declares it landed and the world "
    "has no contact with the deck: it stays at deck height over its spot while the deck "
    "drifts under it, its own h_C down to -0.081 m by step 45. The kills here are at "
    "steps 14-20.",
    "The sim resumes from its checkpoint with the direct plant only: under the autopilot "
    "plant (JSBSim state not checkpointed) a killed sim ends the run with an error.",
    "Scenarios drawn at random (`rdv campaign --random 300 --seed 0`, the distribution of "
    "the README's \"Scenarios nobody tuned for\"): 288 of 300 draws pass the safety "
    "acceptance (numpy 2.4.6); 8 lose R (0.592-0.999 R, every one beside a neighbour not "
    "heard: silent, or its plans lost in a burst), 2 the funnel (h_C -0.063 and -0.087 m), "
    "3 land outside eps (0.100-0.107 m), so 96.0 % land within eps against 97 % required; "
    "the predictor's sets hold the truth 0.900 / 0.908 of the time against p = 0.95. Before "
    "a neighbour resting on the deck was judged over a second and avoided over the whole "
    "horizon, 286 passed on the same machine (95.3 %).",
    "Through the emulated autopilots (config/autopilot.toml) the paper's scenario lands "
    "every seed but does not keep R: 0.73-0.96 R over seeds 0-9 in lockstep, min h_C down "
    "to -0.40 m.",
)


def _kill_run(ctx: Context, fault: ProcessFault, step: int, out: Path) -> tuple[Any, dict, int]:
    """One run through processes with `fault` applied at `step` (as
    tests/processes/test_runtime.py); returns the launch result, the metrics and the
    step the signal was sent at."""
    from agents.bus import free_port
    from agents.config import load_config
    from sim.analysis.metrics import compute_metrics
    from sim.runtime.launch import launch

    seed = int(ctx.params["kill_seed"])
    over = (*ctx.overrides, "scenario.max_steps=45", *fault.overrides)
    cfg = load_config(ctx.config, over, seed=seed)
    argv = [str(ctx.config), "--seed", str(seed)] + [a for o in over for a in ("--set", o)]
    port, run = free_port(), f"relkill{step}p{os.getpid()}"
    box: dict = {}

    def target() -> None:
        try:
            box["res"] = launch(cfg, argv, out, run=run, port=port, timeout_s=240)
        except Exception:
            box["err"] = traceback.format_exc()

    th = threading.Thread(target=target)
    th.start()
    steps: list[int] = []
    killed_at = -1
    try:
        with _router_client(port) as bus:
            bus.subscribe(wire.key_clock(run),
                          lambda k, p: steps.append(wire.decode(p).header.step))
            end = time.monotonic() + 120
            while (not steps or steps[-1] < step) and time.monotonic() < end and th.is_alive():
                time.sleep(0.02)
            pids_file = out / "procs" / "pids.json"
            if th.is_alive() and steps and pids_file.exists():
                pids = json.loads(pids_file.read_text())
                os.kill(pids[fault.victim], fault.sig)
                killed_at = steps[-1]
    finally:
        th.join(timeout=300)
    if "err" in box:
        raise RuntimeError(box["err"])
    if "res" not in box:
        raise RuntimeError("the run did not finish within 300 s")
    res = box["res"]
    m = compute_metrics(res.record, cfg.to_dict(), res.messages)
    return res, m, killed_at


def _process_fault_class(name: str, fault: ProcessFault) -> Callable[[Context], ClassResult]:
    def run(ctx: Context) -> ClassResult:
        res = ClassResult(name, "process")
        lines = []
        for k in ctx.params["kill_steps"]:
            ctx.log(f"    {name} at step {k}")
            try:
                lr, m, at = _kill_run(ctx, fault, int(k), ctx.work(f"kill_{k}"))
            except Exception:
                res.runs.append("crash")
                lines.append(f"step {k}: crash\n{traceback.format_exc()}")
                continue
            if at < 0:
                lines.append(f"step {k}: the run ended before the fault could be applied")
                continue
            res.tried += 1
            ok = fault.caught(lr, fault.victim)
            res.caught += int(ok)
            res.runs.append(classify(m))
            _fold(res, m)
            lines.append(f"signal at step {at}: seen gone at step "
                         f"{lr.dead.get(fault.victim)}, outcome {m['outcome']}")
        res.notes = fault.description + "".join(f"\n- {s}" for s in lines)
        return res

    run.__doc__ = fault.description
    return run


# ------------------------------------------------------------------ security: Zenoh
def _client(ep: str, pki: Path | None, name: str):
    from agents.bus import BusConfig, ZenohBus
    from agents.runtime.security import tls_extra

    extra = tls_extra(pki, name, listen=False) if pki is not None else {}
    return ZenohBus(BusConfig(mode="client", connect=(ep,), extra=extra))


def zenoh_security(ctx: Context) -> list[ClassResult]:
    """The secure profile on loopback: peers without a certificate of the run's CA are
    refused (mTLS), and the router's access control refuses publications on another
    process's keys. Caught: every attack refused (by design, all of them)."""
    from agents.bus import BusConfig, ZenohBus, free_port
    from agents.runtime.security import access_control, make_pki, tls_extra

    t0 = time.perf_counter()
    work = ctx.work("pki")
    pki = make_pki(work / "run", ["router", "sim", "shaper", "f1", "f2"])
    rogue = make_pki(work / "rogue", ["f1"], ca_name="someone-else")
    ep = f"tls/127.0.0.1:{free_port()}"
    extra = {**tls_extra(pki, "router", listen=True), "access_control": access_control(2)}
    mtls = ClassResult("mTLS: peer without a valid certificate", "security",
                       must_catch_all=True)
    acl = ClassResult("ACL: publishing on another's keys", "security", must_catch_all=True)
    with ZenohBus(BusConfig(mode="router", listen=(ep,), extra=extra)):
        lines = []
        for label, pki_dir in (("no certificate", None), ("certificate of another CA", rogue)):
            mtls.tried += 1
            try:
                _client(ep, pki_dir, "f1").close()
                lines.append(f"{label}: CONNECTED")
            except Exception as exc:
                mtls.caught += 1
                lines.append(f"{label}: refused ({type(exc).__name__})")
        mtls.notes = "; ".join(lines)
        attacks = {"f1": [wire.key_traj("r1", "f2"), wire.key_truth("r1", "f2"),
                          wire.key_link("r1", "f2", "f1"), wire.key_manifest("r1", wire.WORLD),
                          wire.key_input("r1", "f2")],
                   "shaper": [wire.key_traj("r1", "f1"), wire.key_truth("r1", "f2")]}
        controls = {"f1": [wire.key_traj("r1", "f1")],
                    "shaper": [wire.key_link("r1", "f2", "f1")]}
        seen: set[str] = set()
        lock = threading.Lock()

        def got(key: str, _payload: bytes) -> None:
            with lock:
                seen.add(key)

        passed, missing = [], []
        with _client(ep, pki, "f2") as f2:
            f2.subscribe(wire.run_keys("r1"), got)
            for who, keys in attacks.items():  # one publisher at a time: keys overlap
                with lock:
                    seen.clear()
                with _client(ep, pki, who) as bus:
                    time.sleep(0.5)
                    for _ in range(20):
                        for k in keys + controls[who]:
                            bus.put(k, b"x")
                        time.sleep(0.02)
                    time.sleep(0.4)
                with lock:
                    passed += [f"{who} on {k}" for k in keys if k in seen]
                    missing += [f"{who} on {k}" for k in controls[who] if k not in seen]
        acl.tried = sum(len(v) for v in attacks.values())
        acl.caught = acl.tried - len(passed)
        acl.notes = (f"f1 on {', '.join(attacks['f1'])}; shaper on "
                     f"{', '.join(attacks['shaper'])}; passed: {passed or 'none'}")
        if missing:  # the harness itself is broken: an allowed publication did not arrive
            acl.runs.append("crash")
            acl.notes += f"; allowed publications not delivered: {missing}"
    mtls.seconds = acl.seconds = (time.perf_counter() - t0) / 2
    return [mtls, acl]


# ------------------------------------------------------------------ MAVLink signing
class _Signer:
    """Packs SET_POSITION_TARGET_LOCAL_NED as a GCS (sysid 255) would, signed or not."""

    def __init__(self, key: bytes | None, link_id: int = 0) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink2

        self.m2 = mavlink2
        self.key, self.link_id = key, link_id
        self.stamp = int((time.time() - 1420070400) * 1e5) + 1000

    def packet(self, target: int, pos: tuple[float, float, float], key: bytes | None = None,
               stamp: int | None = None, signed: bool = True) -> bytes:
        m2 = self.m2
        mav = m2.MAVLink(None, srcSystem=255, srcComponent=190)
        if signed:
            mav.signing.secret_key = key if key is not None else self.key
            mav.signing.sign_outgoing = True
            mav.signing.link_id = self.link_id
            self.stamp += 1
            mav.signing.timestamp = self.stamp if stamp is None else stamp
        msg = m2.MAVLink_set_position_target_local_ned_message(
            0, target, 1, m2.MAV_FRAME_LOCAL_NED, 0x0DF8, pos[0], pos[1], pos[2],
            0, 0, 0, 0, 0, 0, 0, 0)
        return bytes(msg.pack(mav))


def _handled(ap: Any) -> int:
    c = ap.counters
    return (c.setpoints_accepted + c.setpoints_ignored_mode + c.setpoints_refused
            + c.setpoints_invalid)


def mavlink_signing(ctx: Context) -> ClassResult:
    """Setpoint attacks on emulated autopilots with MAVLink 2 signing: unsigned, wrongly
    signed, replayed, addressed to another vehicle (cross-link) and a forged far-future
    timestamp; caught: not acted upon (and, after a forged stamp, the genuine stream still
    goes through). A genuine setpoint after each attack proves the link alive."""
    from sim.runtime.launch import free_udp_base
    from sim.world.autopilot import AutopilotFleet

    key = os.urandom(32)
    reps = int(ctx.params["mavlink_repeats"])
    res = ClassResult("MAVLink setpoint attacks", "mavlink", must_catch_all=True)
    per: dict[str, list[int]] = {}
    fleet = AutopilotFleet(2, free_udp_base(2), signing_key=key,
                           start_enu=[[0.0, 0.0, 5.0], [3.0, 0.0, 5.0]], airborne=True)
    try:
        ap1, ap2 = fleet.vehicles
        sig = _Signer(key)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

        def deliver(pkt: bytes, port: int, want: Callable[[], bool] | None = None) -> None:
            sock.sendto(pkt, ("127.0.0.1", port))
            end = time.monotonic() + (1.0 if want else 0.15)
            while time.monotonic() < end:
                fleet.poll()
                if want is not None and want():
                    return
                time.sleep(0.005)

        def genuine() -> bool:
            before = _handled(ap1)
            deliver(sig.packet(1, (1.0, 1.0, -5.0)), ap1.port, lambda: _handled(ap1) > before)
            return _handled(ap1) > before

        if not genuine():
            raise RuntimeError("a genuine signed setpoint was not accepted: harness broken")
        last_genuine = sig.packet(1, (1.0, 1.0, -5.0))
        deliver(last_genuine, ap1.port, lambda: False)
        attacks: dict[str, Callable[[], bytes]] = {
            "unsigned": lambda: sig.packet(1, (2.0, 2.0, -5.0), signed=False),
            "wrong key": lambda: sig.packet(1, (2.0, 2.0, -5.0), key=os.urandom(32)),
            "replayed": lambda: last_genuine,
            "cross-link (addressed to vehicle 2)": lambda: sig.packet(2, (2.0, 2.0, -5.0)),
            "forged future timestamp": lambda: sig.packet(
                1, (2.0, 2.0, -5.0), key=os.urandom(32), stamp=sig.stamp + 10**12),
        }
        for name, make in attacks.items():
            ok = 0
            for _ in range(reps):
                before = _handled(ap1)
                deliver(make(), ap1.port)
                refused = _handled(ap1) == before
                alive = genuine()  # after a forged stamp: the real stream must still pass
                ok += int(refused and alive)
            per[name] = [reps, ok]
            res.tried += reps
            res.caught += ok
        sock.close()
        res.details = {"per_attack": per, "unsigned_rejected": ap1.counters.unsigned_rejected,
                       "vehicle2_setpoints": _handled(ap2)}
    finally:
        fleet.close()
    res.notes = "; ".join(f"{k}: {v[1]}/{v[0]} refused" for k, v in per.items()) + \
        " (emulated autopilots, signing on, each attack followed by a genuine setpoint)"
    return res


# ------------------------------------------------------------------ the registry
@dataclass(frozen=True)
class Entry:
    group: str
    run: Callable[[Context], ClassResult | list[ClassResult]]
    profiles: tuple[str, ...] = ("quick", "full")


REGISTRY: dict[str, Entry] = {
    "fuzz": Entry("input", fuzz_class),
    "rows_inproc": Entry("network", fault_rows_inproc),
    "rows_processes": Entry("network", fault_rows_processes, ("full",)),
    "solver": Entry("solver", solver_faults),
    **{f"process:{k}": Entry("process", _process_fault_class(k, f))
       for k, f in PROCESS_FAULTS.items()},
    "zenoh_security": Entry("security", zenoh_security),
    "mavlink_signing": Entry("mavlink", mavlink_signing),
}


def run_class(key: str, ctx: Context) -> list[ClassResult]:
    """One registry entry; an exception becomes a 'crash' with its traceback, never hidden."""
    entry = REGISTRY[key]
    t0 = time.perf_counter()
    try:
        got = entry.run(ctx)
    except Exception:
        return [ClassResult(key, entry.group, runs=["crash"], notes=traceback.format_exc(),
                            seconds=time.perf_counter() - t0)]
    out = got if isinstance(got, list) else [got]
    if not isinstance(got, list):
        out[0].seconds = time.perf_counter() - t0
    return out


def git_commit(cwd: Path | None = None) -> str | None:
    """The short commit of the tree, marked when tracked files differ from it (the result
    then belongs to no commit exactly); None without git or outside a repository."""
    def git(*a: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", *a], capture_output=True, text=True, timeout=10,
                              cwd=cwd or Path(__file__).parent)

    try:
        p = git("rev-parse", "--short", "HEAD")
        if p.returncode != 0 or not p.stdout.strip():
            return None
        dirty = git("status", "--porcelain", "--untracked-files=no").stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return p.stdout.strip() + (" (with uncommitted changes)" if dirty else "")


def failures(results: dict) -> list[str]:
    """Why the campaign fails (empty: it passed): a collision, a crash or another bad end of
    a run anywhere, or an uncaught fault where catching all is the design."""
    out = []
    for c in results["classes"]:
        bad = [o for o in c["runs"] if o not in ("landed", "safe_hold")]
        if bad:
            out.append(f"{c['name']}: runs {', '.join(bad)}")
        if c["must_catch_all"] and c["caught"] < c["tried"]:
            out.append(f"{c['name']}: caught {c['caught']} of {c['tried']}")
    return out


def run(config: Path, out: Path, profile: str = "quick", only: list[str] | None = None,
        params: dict[str, Any] | None = None, overrides: tuple[str, ...] = (),
        jobs: int | None = None, command: str | None = None) -> dict:
    """Run the profile's classes (or `only` those registry keys), write
    out/reliability.json and out/RELIABILITY.md, and return the results."""
    if profile not in PROFILES:
        raise ValueError(f"profile {profile!r}: expected one of {', '.join(PROFILES)}")
    keys = [k for k, e in REGISTRY.items() if profile in e.profiles] if only is None else only
    unknown = [k for k in keys if k not in REGISTRY]
    if unknown:
        raise ValueError(f"unknown classes {unknown}: expected some of {', '.join(REGISTRY)}")
    out.mkdir(parents=True, exist_ok=True)
    ctx = Context(Path(config), out, profile, {**PROFILES[profile], **(params or {})},
                  tuple(overrides), jobs or max(1, os.cpu_count() or 2))
    t0 = time.perf_counter()
    classes: list[ClassResult] = []
    for k in keys:
        ctx.log(f"  [{profile}] {k} ...")
        got = run_class(k, ctx)
        classes.extend(got)
        for c in got:
            ctx.log(f"  [{profile}] {c.name}: tried {c.tried}, caught {c.caught}, runs "
                    f"{c.runs}, {c.seconds:.0f} s")
    results = {
        "profile": profile, "config": str(config), "overrides": list(overrides),
        "only": only, "params": {k: list(v) if isinstance(v, tuple) else v
                                 for k, v in ctx.params.items()},
        "command": command or f"rdv reliability --profile {profile}",
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": git_commit(), "wall_s": time.perf_counter() - t0,
        "classes": [asdict(c) for c in classes],
    }
    results["failures"] = failures(results)
    (out / "reliability.json").write_text(json.dumps(results, indent=1, default=str))
    (out / "RELIABILITY.md").write_text(render(results))
    return results


# ------------------------------------------------------------------ the document
def _fmt(v: float | None, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def _bold(n: int) -> str:
    """A count that should be zero, made to stand out when it is not."""
    return f"**{n}**" if n else "0"


def render(results: dict) -> str:
    """The markdown document of a campaign's results (pure: JSON in, text out)."""
    classes = results.get("classes", [])
    lines = ["# Reliability", "",
             "Every fault and input class the system is meant to survive, from one command. "
             "*Tried*: faults, attacks or hostile messages applied; *caught*: rejected or "
             "handled as designed. Flight runs end *landed*, in a *safe hold* (vehicles "
             "hovering clear of everything), in a *collision* (true separation below "
             f"{MIN_DISTANCE_R} R or funnel margin h_C below {MIN_HC_M} m, between steps "
             "included) or in a *crash* (an exception or a dead process); *other* is any "
             "other end (e.g. still flying at the last step).", "",
             "| group | class | tried | caught | landed | safe hold | collision | crash | "
             "other | min distance (R) | min h_C (m) |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    if not classes:
        lines.append("| – | (no class was run) | 0 | 0 | 0 | 0 | 0 | 0 | 0 | – | – |")
    tot = dict.fromkeys(("tried", "caught", *OUTCOMES, "other"), 0)
    for c in classes:
        runs = c.get("runs", [])
        n = {o: runs.count(o) for o in OUTCOMES}
        n["other"] = len(runs) - sum(n.values())
        tot["tried"] += c.get("tried", 0)
        tot["caught"] += c.get("caught", 0)
        for k, v in n.items():
            tot[k] += v
        caught = str(c.get("caught", 0))
        if c.get("must_catch_all") and c.get("caught", 0) < c.get("tried", 0):
            caught = f"**{caught}**"
        lines.append(f"| {c['group']} | {c['name']} | {c.get('tried', 0)} | {caught} | "
                     f"{n['landed']} | {n['safe_hold']} | {_bold(n['collision'])} | "
                     f"{_bold(n['crash'])} | {_bold(n['other'])} | "
                     f"{_fmt(c.get('min_distance_R'), '.3f')} | "
                     f"{_fmt(c.get('min_hc_m'), '+.3f')} |")
    if classes:
        lines.append(f"| | **total** | {tot['tried']} | {tot['caught']} | {tot['landed']} | "
                     f"{tot['safe_hold']} | {tot['collision']} | {tot['crash']} | "
                     f"{tot['other']} | | |")
    fails = results.get("failures")
    if fails is None:
        fails = failures({"classes": classes}) if classes else []
    lines += ["", "**Verdict:** " + ("passed: no collision, no crash, every attack and "
                                      "hostile message caught." if not fails else
                                      "FAILED: " + "; ".join(fails)), "",
              "## Known limits", "", *[f"- {k}" for k in KNOWN_LIMITS], "", "## Notes", ""]
    for c in classes:
        notes = (c.get("notes") or "").strip()
        body = notes.replace("\n", "\n  ") if notes else "(none)"
        if "Traceback" in notes:
            body = "\n\n  ```\n  " + notes.replace("\n", "\n  ") + "\n  ```"
        lines.append(f"- **{c['name']}** ({c.get('seconds', 0.0):.0f} s): {body}")
    commit = results.get("commit") or "unknown (no git)"
    lines += ["", f"Produced by `{results.get('command', 'rdv reliability')}` (profile "
              f"{results.get('profile', '?')}) on {results.get('date', '?')}, commit "
              f"{commit}, in {results.get('wall_s', 0.0) / 60:.1f} min.", ""]
    return "\n".join(lines)


def main(args) -> int:
    """`rdv reliability`: run the campaign, write the JSON and the document, exit non-zero
    on any collision, crash or uncaught fault."""
    from agents.config import DEFAULT_SCENARIO as DEFAULT_CONFIG

    only = [s.strip() for s in args.only.split(",") if s.strip()] if args.only else None
    params = {"fuzz_seed": args.seed} if args.seed is not None else {}
    cmd = "rdv " + " ".join(sys.argv[1:]) if sys.argv[1:2] == ["reliability"] else \
        f"rdv reliability --profile {args.profile}"
    try:
        results = run(Path(args.config or DEFAULT_CONFIG), Path(args.out), args.profile, only,
                      params, tuple(args.overrides), args.jobs or None, cmd)
    except ValueError as exc:
        print(f"rdv: {exc}", file=sys.stderr)
        return 2
    doc = args.doc if args.doc is not None else (DOC if args.profile == "full" else None)
    text = render(results)
    if doc:
        Path(doc).parent.mkdir(parents=True, exist_ok=True)
        Path(doc).write_text(text)
    print(text)
    print(f"results in {args.out}/reliability.json" + (f", document {doc}" if doc else ""))
    return 0 if not results["failures"] else 1
