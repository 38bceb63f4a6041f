"""`rdv report DIR`: a run's numbers as plain-text tables, for reading in a terminal and for
comparing runs side by side. Everything comes from metrics.json (written by the run), so the
report never disagrees with it; a section whose data the run did not record is left out.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sim.analysis.records import RunDirError, load_run

__all__ = ["format_table", "main", "report", "violation_lines"]


def _fmt(v: Any, spec: str = "") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float) and v != v:  # NaN
        return "-"
    return format(v, spec) if spec else str(v)


def format_table(headers: Sequence[str], rows: Sequence[Sequence[str]], indent: str = "  ") -> str:
    """Columns padded to their widest cell; the first column left-aligned, the rest right."""
    cells = [list(headers), *[list(r) for r in rows]]
    widths = [max(len(r[c]) for r in cells) for c in range(len(headers))]

    def line(r: list[str]) -> str:
        parts = [r[0].ljust(widths[0]), *(r[c].rjust(widths[c]) for c in range(1, len(r)))]
        return indent + "  ".join(parts).rstrip()

    rule = indent + "  ".join("-" * w for w in widths)
    return "\n".join([line(cells[0]), rule, *(line(r) for r in cells[1:])])


def _agents(m: dict) -> str:
    rows = []
    for n, a in m.get("agents", {}).items():
        s, c = a.get("solve_ms", {}), a.get("solve_cpu_ms", {})
        rows.append([n, _fmt(a.get("landing_step")), _fmt(a.get("landing_time_s"), ".1f"),
                     _fmt(a.get("landing_error_m"), ".3f"), _fmt(a.get("min_hc"), "+.3f"),
                     _fmt(a.get("min_distance_m"), ".3f"), _fmt(a.get("fallbacks")),
                     _fmt(a.get("softened_steps")), _fmt(s.get("median"), ".1f"),
                     _fmt(s.get("p99"), ".1f"), _fmt(c.get("median"), ".1f"),
                     _fmt(s.get("count"))])
    head = ["agent", "landing step", "t [s]", "error [m]", "min h_C [m]", "min dist [m]",
            "fallbacks", "softened", "solve median", "p99", "CPU median", "solves"]
    return "followers (solve times in ms)\n" + format_table(head, rows)


def violation_lines(m: dict) -> list[str]:
    """Every loss of separation and every funnel breach, one line each (none: no line)."""
    lines = []
    for v in m.get("separation_violations", []):
        src = ", ".join(f"{a} used {s or '-'}" for a, s in v["sources"].items())
        lines.append(f"  SEPARATION LOST: {' and '.join(v['pair'])} at "
                     f"{v['min_distance_m']:.3f} m, {v['below_R_m']:.3f} m below R, "
                     f"t = {v['t_s']:.2f} s (step {v['step']}, below R from step "
                     f"{v['first_step']}; {src})")
    for v in m.get("funnel_violations", []):
        lines.append(f"  FUNNEL BREACHED: {v['agent']} at h_C {v['min_hc']:+.3f} m "
                     f"(tolerance -{m.get('funnel_tol_m', 0.05)} m), t = {v['t_s']:.2f} s "
                     f"(step {v['step']})")
    return lines


def _fleet(m: dict) -> str:
    lines = ["fleet"]
    d = m.get("min_pair_distance_m")
    if d is not None:
        pair = m.get("min_pair") or []
        lines.append(f"  min pair distance {d:.3f} m between {' and '.join(pair) or '-'} "
                     f"at t = {_fmt(m.get('min_pair_distance_at_s'), '.2f')} s "
                     f"(R = {_fmt(m.get('R'))} m)")
    if m.get("min_hc") is not None:
        lines.append(f"  min h_C {m['min_hc']:+.3f} m (funnel margin, every plant substep)")
    if "separation_ok" in m:
        lines.append(f"  separation >= R: {m['separation_ok']}   funnel >= "
                     f"-{m.get('funnel_tol_m', 0.05)} m: {m['funnel_ok']}")
        lines += violation_lines(m)
    if "lambda_max_P" in m:
        lam = m["lambda_max_P"]
        verdict = "holds" if m.get("theorem2_holds") else (
            f"fails at {m.get('theorem2_failed_steps')} steps")
        lines.append(f"  Theorem 2: lambda_max(P) = {_fmt(lam, '.4f')} m^2 vs bound "
                     f"{_fmt(m.get('theorem2_bound'), '.3f')} m^2: {verdict}")
    s, w, ls = m.get("solve_ms", {}), m.get("solve_ms_steady", {}), m.get("leader_solve_ms", {})
    if s.get("count"):
        lines.append(f"  follower solves: median {s['median']:.1f} ms, p95 {s['p95']:.1f}, "
                     f"p99 {s['p99']:.1f}, max {s['max']:.1f} (n = {s['count']})")
    if w.get("count"):
        lines.append(f"    after the cold first step: median {w['median']:.1f} ms, "
                     f"p99 {w['p99']:.1f}, max {w['max']:.1f}")
    c = m.get("solve_cpu_ms", {})
    if c.get("count"):
        lines.append(f"    CPU time (without the waits for a core): median {c['median']:.1f} ms, "
                     f"p99 {c['p99']:.1f}, max {c['max']:.1f}")
    if ls.get("count"):
        lines.append(f"  leader solves: median {ls['median']:.1f} ms, max {ls['max']:.1f}")
    modes = m.get("modes")
    if modes:
        lines.append("  modes: " + ", ".join(f"{k} {v}" for k, v in modes.items()))
    if "softened_solves" in m:
        lines.append(f"  softened solves {m['softened_solves']}, fallbacks "
                     f"{_fmt(m.get('solver_failures'))}")
    return "\n".join(lines)


def _links(m: dict) -> str | None:
    links = m.get("links") or {}
    msg = m.get("messages") or {}
    if not links and not msg:
        return None
    lines = ["links"]
    if msg:
        lines.append(f"  all messages: sent {_fmt(msg.get('sent'))}, delivered "
                     f"{_fmt(msg.get('delivered'))}, dropped {_fmt(msg.get('dropped'))}")
    if links:
        rows = []
        for name, lk in links.items():
            sent, dl = lk.get("sent"), lk.get("delivered")
            rate = f"{100.0 * dl / sent:.0f}%" if sent and dl is not None else "-"
            rows.append([name, _fmt(sent), _fmt(dl), _fmt(lk.get("dropped")), rate,
                         _fmt(lk.get("dropped_loss")), _fmt(lk.get("dropped_blackout")),
                         _fmt(lk.get("delay_mean_s"), ".3f")])
        lines.append(format_table(["link", "sent", "delivered", "dropped", "delivery",
                                   "lost", "blackout", "delay [s]"], rows))
    return "\n".join(lines)


def _rejects(m: dict) -> str | None:
    rej = m.get("rejected_messages")
    if not rej:
        return None
    bad = {who: {r: c for r, c in reasons.items() if c} for who, reasons in rej.items()}
    bad = {who: r for who, r in bad.items() if r}
    if not bad:
        return "rejected messages: none"
    lines = ["rejected messages"]
    for who, reasons in bad.items():
        lines.append(f"  {who}: " + ", ".join(f"{r} {c}" for r, c in reasons.items()))
    return "\n".join(lines)


def _refused(m: dict) -> str | None:
    """What each process refused, per key family: copies of a message it held (duplicate),
    another content for one (conflict) and the rest, by reason. None of them is in the link
    counts, which count genuine plans only."""
    by = (m.get("runtime") or {}).get("refused_by_family")
    if by is None:
        return None
    if not by:
        return "refused copies (per process and key family): none"
    rows = []
    for who, fams in by.items():
        for fam, reasons in sorted(fams.items()):
            other = {r: c for r, c in sorted(reasons.items())
                     if r not in ("duplicate", "conflict") and c}
            rows.append([who, fam, _fmt(reasons.get("duplicate", 0)),
                         _fmt(reasons.get("conflict", 0)), _fmt(sum(other.values())),
                         ", ".join(f"{r} {c}" for r, c in other.items()) or "-"])
    return ("refused copies (per process and key family; not in the link counts)\n"
            + format_table(["process", "family", "duplicate", "conflict", "refused", "why"],
                           rows))


def _recovery(m: dict) -> str | None:
    """Per process: the late messages it asked for and recovered (by key family), the kept
    ones it answered with, and what it sent again on a timer."""
    rt = m.get("runtime") or {}
    rec, resent = rt.get("recovery") or {}, rt.get("resent") or {}
    if not rec and not resent:
        return None
    rows = []
    for who in [*rec, *(w for w in resent if w not in rec)]:
        r = rec.get(who, {})
        got = r.get("recovered") or {}
        rows.append([who, _fmt(r.get("asked", 0)), _fmt(sum(got.values())),
                     ", ".join(f"{f} {n}" for f, n in got.items()) or "-",
                     _fmt(r.get("answered", 0)), _fmt(resent.get(who, 0))])
    return ("recovery (lockstep: late messages asked for, or sent again on a timer)\n"
            + format_table(["process", "asked", "recovered", "of", "answered", "resent"],
                           rows))


def _runtime(m: dict) -> str | None:
    rt = m.get("runtime")
    if not rt:
        return None
    lines = [f"runtime: clock {rt.get('clock', '-')}"]
    if "deadline_s" in rt:
        lines.append(f"  deadline {rt['deadline_s'] * 1e3:.0f} ms, missed deadlines "
                     f"{_fmt(rt.get('missed_deadlines'))}, worst tick late "
                     f"{_fmt(rt.get('tick_late_ms_max'), '.1f')} ms")
    if "step_ms_median" in rt:
        lines.append(f"  clock step median {rt['step_ms_median']:.1f} ms, max "
                     f"{_fmt(rt.get('step_ms_max'), '.1f')} ms")
    agents = rt.get("agents") or {}
    if agents:
        rows = [[n, _fmt(a.get("missed")), _fmt(a.get("late_inputs")),
                 _fmt(a.get("skipped_steps")), _fmt(a.get("input_latency_ms_p50"), ".1f"),
                 _fmt(a.get("input_latency_ms_max"), ".1f"), _fmt(a.get("busy_ms_p50"), ".1f"),
                 _fmt(a.get("busy_ms_max"), ".1f")] for n, a in agents.items()]
        lines.append(format_table(["agent", "missed", "late", "skipped", "latency p50 [ms]",
                                   "latency max [ms]", "busy p50 [ms]", "busy max [ms]"], rows))
    for e in rt.get("events") or []:
        lines.append(f"  event: {e}")
    return "\n".join(lines)


def report(run_dir: str | Path) -> str:
    """The summary of the run in `run_dir`; RunDirError if it is not a run."""
    run = load_run(run_dir)
    m = run.metrics
    outcome = m.get("outcome", "landed" if m.get("all_landed") else "not all landed")
    head = (f"run {run.path.name}: scenario {m.get('scenario', '-')} seed {m.get('seed', '-')}, "
            f"{m.get('followers', len(run.names))} followers, {m.get('steps', run.steps)} steps "
            f"of {m.get('dt', '-')} s, outcome {outcome}"
            + (f", last landing at step {m['last_landing_step']}"
               if m.get("last_landing_step") is not None else ""))
    sub = [f"config digest {run.digest or m.get('config_digest', '-')}"
           + (" (multi-process)" if run.multi_process else " (in-process)")]
    dead = m.get("dead_processes") or {}
    if dead:
        sub.append("dead processes: " + ", ".join(f"{n} at step {k}" for n, k in dead.items()))
    sections = [head + "\n  " + "\n  ".join(sub), _agents(m), _fleet(m), _links(m),
                _rejects(m), _refused(m), _recovery(m), _runtime(m)]
    return "\n\n".join(s for s in sections if s)


def main(args) -> int:
    """`rdv report DIR`: print the report (args.dir); 2 if DIR is not a run."""
    try:
        print(report(args.dir))
    except RunDirError as exc:
        print(f"rdv: {exc}", file=sys.stderr)
        return 2
    return 0
