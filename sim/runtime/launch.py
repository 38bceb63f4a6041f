"""The launcher (`rdv run`, the default): sim, shaper and every agent as separate processes
on loopback, one Zenoh router (inside the sim process) and every other process its client.
It waits for the run, stops everything by PID, and merges the per-process records into the
same record, metrics and plots as the one-process runner."""

from __future__ import annotations

import compileall
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from agents import codegen, wire
from agents.bus import free_port
from agents.config import Config
from agents.follower import LEADER
from agents.rendezvous import follower_names, landing_spots, theorem2
from agents.steplog import read_steps
from sim.runtime.shaperd import merge_accounts
from sim.runtime.simd import CHECKPOINT

log = logging.getLogger(__name__)


END_GRACE_S = 15.0  # after the sim has ended the run, how long the others have to stop


class LaunchError(RuntimeError):
    """A process of the run failed or did not finish in time."""


@dataclass
class _Totals:
    """Stands in for the runner's CommModel in write_results."""

    report: dict

    def totals(self) -> dict[str, int]:
        return self.report["totals"]

    def link_report(self) -> dict[str, dict]:
        return self.report["links"]


@dataclass
class LaunchResult:
    record: dict[str, np.ndarray]
    comm: _Totals
    config: Config
    rejects: dict[str, dict[str, int]]
    dead: dict[str, int]  # follower -> step its process was seen gone
    runtime: dict  # the clock's account: deadlines, latencies, process events


def _cmd(role: list[str], config_args: list[str], run: str, port: int, out: Path) -> list[str]:
    return [sys.executable, "-m", "sim.cli", *role, *config_args, "--run-id", run,
            "--router-port", str(port), "--work", str(out)]


def free_udp_base(n: int, spacing: int = 10, tries: int = 50) -> int:
    """A base port with base + spacing·i free for UDP on 127.0.0.1, i < n."""
    for _ in range(tries):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s0:
            s0.bind(("127.0.0.1", 0))
            base = s0.getsockname()[1]
        if base + spacing * (n - 1) > 65535:
            continue
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + spacing * i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise LaunchError(f"no free UDP ports for {n} vehicles")


def _bridge_cmd(cfg: Config, config_args: list[str], run: str, port: int, base: int,
                work: Path, key_file: Path | None) -> list[str]:
    """`rdv bridge` for the autopilot plant: the run's config (its bridge section) with the
    emulator profile, the vehicles already flying on the fleet's ports."""
    plant = {"profile": '"emulator"', "base_port": base, "takeoff": "false",
             # the emulated autopilots fly each step in one slice after its tick, on either
             # clock: a setpoint carries the step it is due at, and the sim waits for it
             # (lockstep) or until the step's deadline (realtime) before flying the step
             "lockstep": "true", "telemetry_hz": cfg.autopilot.telemetry_hz}
    if key_file is not None:
        plant["signing_key_file"] = json.dumps(str(key_file))
    cmd = [sys.executable, "-m", "sim.cli", "bridge", *config_args,
           *(a for k, v in plant.items() for a in ("--set", f"bridge.{k}={v}")),
           "--run-id", run, "--router-port", str(port),
           "--followers", str(cfg.scenario.followers), "--stats", str(work / "bridge.json")]
    if cfg.runtime.secure:
        cmd += ["--pki", str(work / "pki")]
    return cmd


_PACKAGES = ("agents", "sim", "bridge")  # what every process of a run imports


def _precompile() -> None:
    """Write the project's bytecode once before a run starts its processes.

    Every process would otherwise compile every module it imports when bytecode is not
    written (PYTHONDONTWRITEBYTECODE, read-only installs): 0.3 s of a paper run's 2.8 s on two
    cores. Up-to-date files are only stat'ed; a tree that cannot be written is left as is.
    """
    root = Path(__file__).resolve().parents[2]
    for pkg in _PACKAGES:  # failures (an unwritable tree) are reported by the return value
        compileall.compile_dir(root / pkg, quiet=2)


def launch(cfg: Config, config_args: list[str], out: Path, timeout_s: float = 600.0,
           step_timeout_s: float = 60.0, run: str | None = None,
           port: int | None = None, announce: bool = False) -> LaunchResult:
    """Run the scenario with every role in its own process; raise LaunchError on failure.

    `run` (the key prefix) and `port` (the router's, on 127.0.0.1) default to fresh ones.
    """
    _precompile()
    work = out / "procs"
    work.mkdir(parents=True, exist_ok=True)
    (work / CHECKPOINT).unlink(missing_ok=True)  # a fresh run resumes nothing
    run = run or f"r{os.getpid()}"
    port = port or free_port()
    roles = [["sim"], *([["shaper"]] if cfg.runtime.shaper else []), ["agent", LEADER]] + \
        [["agent", n] for n in follower_names(cfg.scenario.followers)]
    procs: dict[str, subprocess.Popen] = {}
    lives: dict[str, list[int]] = {}  # role -> exit codes of its earlier, restarted lives
    logs = []
    extra = ["--step-timeout", str(step_timeout_s)]
    if cfg.runtime.secure:  # the run's own CA and one certificate per process
        from agents.security import make_pki, process_names

        pki = make_pki(work / "pki", process_names(cfg.scenario.followers))
        extra += ["--pki", str(pki)]
    autopilot = cfg.plant.kind == "autopilot"
    cmds = {role[-1]: role for role in roles}
    base, key_file = 0, None
    if autopilot:  # the fleet's ports and signing key, shared by the sim and the bridge
        from bridge.mavlink.signing import KEY_FILE, write_signing_key

        base = cfg.autopilot.base_port or free_udp_base(cfg.scenario.followers)
        config_args = [*config_args, "--set", f"autopilot.base_port={base}"]
        if cfg.autopilot.signing:
            key_file = write_signing_key(work / KEY_FILE)
        (work / "bridge.json").unlink(missing_ok=True)
        cmds[wire.BRIDGE] = ["bridge"]
    try:
        for label, role in cmds.items():
            logf = open(work / f"{label}.log", "w")  # noqa: SIM115 (closed below)
            logs.append(logf)
            cmd = (_bridge_cmd(cfg, config_args, run, port, base, work, key_file)
                   if label == wire.BRIDGE
                   else _cmd(role, config_args + extra, run, port, work))
            procs[label] = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT,
                                            start_new_session=True)
            if label == "sim":
                time.sleep(0.1)  # a head start for the router (its clients retry)
        (work / "pids.json").write_text(json.dumps({k: p.pid for k, p in procs.items()}))
        if announce:
            scheme = "tls" if cfg.runtime.secure else "tcp"
            print(f"rdv: run {run} on {scheme}/127.0.0.1:{port}; watch it with: rdv status "
                  f"--run-id {run} --connect {scheme}/127.0.0.1:{port}"
                  + (f" (with the operator's certificate in {work / 'pki'})"
                     if cfg.runtime.secure else ""), file=sys.stderr)
        end = time.monotonic() + timeout_s
        notice = _CompileNotice([work / f"{k}.log" for k in procs]) if announce else None
        # a follower or the bridge that dies is the fleet's problem (the others treat the
        # follower as silent; the autopilots' failsafes handle a dead bridge), not the run's
        followers = set(follower_names(cfg.scenario.followers)) | {wire.BRIDGE}
        # the bridge serves until stopped: the run is over when every other process is
        # the sim resumes from its checkpoint (direct plant: the autopilots' JSBSim state is
        # not checkpointed)
        restarts = dict.fromkeys([*follower_names(cfg.scenario.followers),
                                  *([wire.SHAPER] if cfg.runtime.shaper else []),
                                  *([] if autopilot else ["sim"])], 0)
        sim_done: float | None = None
        while any(p.poll() is None for k, p in procs.items() if k != wire.BRIDGE):
            failed = {k: p.returncode for k, p in procs.items()
                      if p.poll() is not None and p.returncode != 0}
            sim_up = procs["sim"].poll() is None  # no restart once the run is over
            for k in [k for k in failed if (sim_up or k == "sim") and restarts.get(k, -1) in
                      range(cfg.runtime.restarts)]:
                restarts[k] += 1  # a supervisor's restart: it rejoins the run under way
                log.warning("%s exited with %s: restarting it (%d of %d)", k,
                            failed.pop(k), restarts[k], cfg.runtime.restarts)
                logf = open(work / f"{k}.log", "a")  # noqa: SIM115 (closed below)
                logs.append(logf)
                lives.setdefault(k, []).append(procs[k].returncode)
                procs[k] = subprocess.Popen(_cmd(cmds[k], config_args + extra, run, port, work),
                                            stdout=logf, stderr=subprocess.STDOUT,
                                            start_new_session=True)
                (work / "pids.json").write_text(json.dumps({n: p.pid for n, p in
                                                            procs.items()}))
            # the sim, the leader or the shaper (beyond its restarts) dying ends the run
            if set(failed) - followers:
                raise LaunchError(f"process failed: {failed}; logs in {work}")
            if time.monotonic() > end:
                raise LaunchError(f"run did not finish within {timeout_s} s; logs in {work}")
            if procs["sim"].poll() is not None:  # the run is over: the rest stop soon
                sim_done = sim_done or time.monotonic()
                if time.monotonic() - sim_done > END_GRACE_S:
                    late = [k for k, p in procs.items() if p.poll() is None
                            and k != wire.BRIDGE]
                    log.warning("still running %.0f s after the sim ended: %s; stopping "
                                "them", END_GRACE_S, ", ".join(late))
                    for k in late:
                        os.killpg(procs[k].pid, signal.SIGTERM)
                        procs[k].wait(timeout=5)
                        if k in lives:  # a restart that came too late: not a failure
                            procs[k].returncode = 0
            if notice is not None:
                notice.poll(time.monotonic())
            time.sleep(0.05)
        bridge = procs.get(wire.BRIDGE)
        if bridge is not None and bridge.poll() is None:  # stop it so it writes its stats
            os.killpg(bridge.pid, signal.SIGTERM)
            try:
                bridge.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(bridge.pid, signal.SIGKILL)
                bridge.wait()
            else:
                if bridge.returncode in (0, -signal.SIGTERM):
                    bridge.returncode = 0
        failed = {k: p.returncode for k, p in procs.items() if p.returncode != 0}
        if set(failed) - followers:
            raise LaunchError(f"process failed: {failed}; logs in {work}")
        for k, rc in failed.items():
            what = "the bridge" if k == wire.BRIDGE else f"follower {k}"
            log.warning("%s exited with %s during the run", what, rc)
            print(f"rdv: {what} exited with code {rc} during the run", file=sys.stderr)
        for k, rcs in lives.items():
            print(f"rdv: {k} was restarted {len(rcs)} time(s) (exit codes "
                  f"{', '.join(map(str, rcs))}) and rejoined", file=sys.stderr)
        (work / "restarts.json").write_text(json.dumps(lives))
    finally:
        for p in procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs.values():
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for f in logs:
            f.close()
    return _merge(cfg, work)


_STEP_KEYS = ("step", "plan", "u", "mode", "solve_ms", "solve_cpu_ms", "iterations",
              "max_slack", "lam_P", "lam_P0", "landing_error_est", "sources")


def _agent_record(work: Path, name: str) -> dict[str, np.ndarray] | None:
    """A follower's record: its clean exit's .npz, completed by the step logs of any of its
    lives that were killed (a restarted follower's first life); None if there is neither."""
    f = work / f"agent_{name}.npz"
    a = dict(np.load(f)) if f.exists() else None
    logged = read_steps(sorted(work.glob(f"agent_{name}.*.steps")))
    if not logged:
        return a
    if a is None:
        a = {"rejects": np.zeros(len(wire.REASONS), int)}
        have = np.zeros(0, int)
    else:
        have = a["step"]
    extra = ~np.isin(logged["step"], have)
    if not extra.any():
        return a
    for k in _STEP_KEYS:
        new = logged[k][extra]
        a[k] = new if k not in a else np.concatenate([new, a[k]]).astype(
            np.result_type(new, a[k]))
    order = np.argsort(a["step"], kind="stable")
    for k in _STEP_KEYS:
        a[k] = a[k][order]
    return a


class _CompileNotice:
    """Tells the user once that the agents are compiling their NLPs: the first run of a
    problem structure waits for that (about 20 s a problem), every later one loads the
    cached library. The processes log it; their logs are read as they grow."""

    WATCH_S = 300.0  # builds happen at start-up: stop looking after this

    def __init__(self, logs: list[Path]) -> None:
        self._logs = logs
        self._read: dict[Path, int] = {}
        self._until = time.monotonic() + self.WATCH_S
        self._next = 0.0
        self.told = False

    def poll(self, now: float) -> None:
        if self.told or now < self._next or now > self._until:
            return
        self._next = now + 0.5
        mark = codegen.COMPILING.encode()
        for path in self._logs:
            try:
                size = path.stat().st_size
            except OSError:
                continue
            last = self._read.get(path, 0)
            if size <= last:  # nothing new
                continue
            # from a little before the last end: a mark split by the last read is found
            start = max(last - len(mark) + 1, 0)
            with path.open("rb") as f:
                f.seek(start)
                chunk = f.read(size - start)
            self._read[path] = size
            if mark in chunk:
                print(f"rdv: compiling the optimal control problems to C (the first run of "
                      f"this problem structure: about 20 s each; then cached in "
                      f"{codegen.cache_dir()})", file=sys.stderr)
                self.told = True
                return


def launch_in_thread(cfg: Config, config_args: list[str], out: Path, run: str, port: int,
                     timeout_s: float = 300.0):
    """`launch` on a thread, for a caller that watches or disturbs the run while it goes
    (tests, campaigns): (the thread, a dict that gets "res" the result or "err" the
    exception)."""
    import threading

    box: dict = {}

    def target() -> None:
        try:
            box["res"] = launch(cfg, config_args, out, run=run, port=port, timeout_s=timeout_s)
        except Exception as exc:  # the caller reports it
            box["err"] = exc

    th = threading.Thread(target=target, name=f"launch-{run}")
    th.start()
    return th, box


def _merge(cfg: Config, work: Path) -> LaunchResult:
    """The one-process runner's record, assembled from the processes' own records."""
    sc, sf, pc = cfg.scenario, cfg.safety, cfg.platform
    names = follower_names(sc.followers)
    sim = dict(np.load(work / "sim.npz"))
    steps, sub = int(sim["steps"]), int(sim["substeps"])
    M, N = len(names), sc.horizon
    rec: dict[str, np.ndarray] = {
        "x": sim["x"], "xl": sim["xl"], "fine_p": sim["fine_p"], "fine_pl": sim["fine_pl"],
        "landed": sim["landed"],
        "plans": np.full((steps, M, N + 1, 9), np.nan), "u": np.full((steps, M, 4), np.nan),
        "solve_ms": np.full((steps, M), np.nan), "solve_cpu_ms": np.full((steps, M), np.nan),
        "iterations": np.zeros((steps, M), int),
        "max_slack": np.zeros((steps, M)), "lam_P": np.full((steps, M), np.nan),
        "lam_P0": np.full((steps, M), np.nan), "landing_error_est": np.full((steps, M), np.nan),
        "modes": np.full((steps, M), "", dtype="<U20"),
        "sources": np.full((steps, M, M + 1), "", dtype="<U6"),
    }
    rejects = {"sim": _rejects(sim["rejects"])}
    dead = {s.split(":")[0]: int(s.split(":")[1]) for s in sim["dead"]}
    gone_at: dict[str, list[tuple[int, int]]] = {}  # follower -> [(gone, back or end)]
    for ev in sim["events"]:
        who, what, at = str(ev).split(":")
        if what == "gone":
            gone_at.setdefault(who, []).append((int(at), steps))
        elif what == "back" and gone_at.get(who):
            gone_at[who][-1] = (gone_at[who][-1][0], int(at))
    for i, n in enumerate(names):
        for lo, hi in gone_at.get(n, []):  # no decision while its process was gone
            rec["modes"][lo:hi, i] = "dead"
        a = _agent_record(work, n)
        if a is None:  # the process died before it decided anything
            rec["modes"][:, i] = "dead"
            continue
        rejects[n] = _rejects(a["rejects"])
        k = a["step"][a["step"] < steps]
        landed = a["mode"][: len(k)] == "landed"
        for j, t in enumerate(k):
            rec["plans"][t, i] = np.nan if landed[j] else a["plan"][j]
            rec["u"][t, i] = np.nan if landed[j] else a["u"][j]
        for key in ("solve_ms", "solve_cpu_ms", "iterations", "max_slack", "lam_P", "lam_P0",
                    "landing_error_est"):
            rec[key][k, i] = a[key][: len(k)]
        rec["modes"][k, i] = a["mode"][: len(k)]
        rec["sources"][k, i] = a["sources"][: len(k)]
    lead = dict(np.load(work / f"agent_{LEADER}.npz"))
    k = lead["step"] < steps
    rec["leader_plans"], rec["ul"] = lead["plan"][k], lead["u"][k]
    rec["leader_solve_ms"] = lead["solve_ms"][k]
    rejects[LEADER] = _rejects(lead["rejects"])
    # the shaper's account: its last life's, plus those of lives that were killed
    lives = [work / "shaper.json", *sorted(work.glob("shaper.*.partial.json"))]
    accounts = [json.loads(f.read_text()) for f in lives if f.exists()]
    shaper = merge_accounts(accounts) if accounts else {
        "totals": {"sent": 0, "delivered": 0, "dropped": 0}, "links": {}, "rejects": {}}
    if accounts:
        rejects["shaper"] = shaper["rejects"]
    _, bound, _ = theorem2(cfg, 0.0)
    rec.update({
        "dt": np.array(sc.dt), "substeps": np.array(sub), "horizon": np.array(N),
        "R": np.array(sf.R), "c_z": np.array(sf.c_z), "r_platform": np.array(pc.radius),
        "r_safe": np.array(pc.r_safe), "h_s": np.array(pc.h_s), "beta": np.array(pc.beta),
        "theorem2_bound": np.array(bound), "eps": np.array(cfg.follower.eps),
        "names": np.array(names), "spots": landing_spots(cfg),
        "t": sc.dt * np.arange(steps + 1), "fine_t": sc.dt / sub * np.arange(steps * sub + 1),
    })
    return LaunchResult(rec, _Totals(shaper), cfg, rejects, dead,
                        _runtime_report(cfg, sim, work, shaper))


def _runtime_report(cfg: Config, sim: dict, work: Path, shaper: dict) -> dict:
    """Deadlines and latencies of the clock, per agent, and what happened to processes."""
    agents = [LEADER, *follower_names(cfg.scenario.followers)]
    lat = np.asarray(sim["latency_s"], float).reshape(-1, len(agents))
    out: dict = {"clock": str(sim["clock"]), "shaper": cfg.runtime.shaper,
                 "events": [str(e) for e in sim["events"]], "agents": {}}
    st = np.asarray(sim["step_s"], float)
    if st.size:  # the clock's own pace, start-up left out
        out["step_ms_median"] = float(np.median(st) * 1e3)
        out["step_ms_max"] = float(st.max() * 1e3)
    if out["clock"] == "realtime":
        tl = np.asarray(sim["tick_late_s"], float)
        out["tick_late_ms_max"] = float(tl.max() * 1e3) if tl.size else 0.0
        out["deadline_s"] = cfg.runtime.deadline_frac * cfg.scenario.dt
        out["missed_deadlines"] = int(np.isnan(lat).sum())
    for j, a in enumerate(agents):
        col = lat[:, j]
        ok = col[np.isfinite(col)]
        f = work / f"agent_{a}.npz"
        ag = dict(np.load(f)) if f.exists() else {}
        busy = np.asarray(ag.get("busy_ms", []), float)
        out["agents"][a] = {
            "missed": int(np.isnan(col).sum()) if out["clock"] == "realtime" else 0,
            "late_inputs": int(sim["late"][j]),
            "skipped_steps": int(ag.get("skipped", 0)),
            "setpoints_withheld": int(ag.get("setpoints_withheld", 0)),
            "input_latency_ms_p50": float(np.median(ok) * 1e3) if ok.size else float("nan"),
            "input_latency_ms_max": float(ok.max() * 1e3) if ok.size else float("nan"),
            "busy_ms_p50": float(np.median(busy)) if busy.size else float("nan"),
            "busy_ms_max": float(busy.max()) if busy.size else float("nan"),
        }
    out["changes"] = shaper.get("changes", [])
    if cfg.plant.kind == "autopilot":
        out["autopilot"] = _autopilot_report(cfg, work)
    return out


def _autopilot_report(cfg: Config, work: Path) -> dict:
    """The MAVLink side of an autopilot-plant run: the fleet's and the bridge's counters."""
    ap = work / "autopilot.json"
    fleet = json.loads(ap.read_text()) if ap.exists() else {}
    bj = work / "bridge.json"
    bridge = json.loads(bj.read_text()) if bj.exists() else None
    out: dict = {"state_from": cfg.autopilot.state_from, "signing": cfg.autopilot.signing,
                 "target_wait_ms": fleet.get("target_wait_ms"),
                 "target_misses": fleet.get("target_misses", []),
                 "bridge_stats": bridge is not None, "vehicles": {}}
    for n, v in fleet.get("vehicles", {}).items():
        c = v["counters"]
        row = {"setpoints_accepted": c.get("setpoints_accepted", 0),
               "setpoints_refused": c.get("setpoints_refused", 0),
               "setpoints_invalid": c.get("setpoints_invalid", 0),
               "failsafes": c.get("failsafes", 0), "mode": v["mode"], "armed": v["armed"],
               "on_deck": v["on_deck"], "mode_log": v["mode_log"],
               "motors_cut_s": v["motors_cut_s"]}
        if bridge is not None and n in bridge.get("vehicles", {}):
            b = bridge["vehicles"][n]
            row.update({"bridge_forwarded": b["setpoints_forwarded"],
                        "bridge_mavlink_sent": b["mavlink_sent_total"],
                        "bridge_telemetry": b["telemetry_published"],
                        "bridge_latency_ms": b["latency_ms"],
                        "bridge_controller_lost": b.get("controller_lost", 0),
                        "bridge_lost_to_last_send_ms": b.get("lost_to_last_send_ms")})
        f = work / f"agent_{n}.npz"
        if f.exists():
            src = np.load(f).get("state_src")
            if src is not None:
                row["state_from_telemetry_steps"] = int((src == "telemetry").sum())
                row["state_from_truth_steps"] = int((src == "truth").sum())
        out["vehicles"][n] = row
    return out


def _rejects(counts: np.ndarray) -> dict[str, int]:
    return {r: int(c) for r, c in zip(wire.REASONS, counts, strict=True)}
