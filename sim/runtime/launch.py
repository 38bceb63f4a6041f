"""The launcher (`rdv run`, the default): sim, shaper and every agent as separate processes
on loopback, one Zenoh router (inside the sim process) and every other process its client.
It waits for the run, stops everything by PID, and merges the per-process records into the
same record, metrics and plots as the one-process runner."""

from __future__ import annotations

import compileall
import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from agents import codegen, wire
from agents.bus import free_port
from agents.config import Config, ConfigError
from agents.follower import LEADER
from agents.rendezvous import follower_names
from sim.analysis.records import RunResult
from sim.runtime.merge import merge_run
from sim.runtime.sim_record import CHECKPOINT

log = logging.getLogger(__name__)

__all__ = ["END_GRACE_S", "LaunchError", "RunInterruptedError", "Supervisor", "exits",
           "free_udp_base", "last_wait", "launch", "launch_in_thread", "stop_group",
           "waited_for"]


END_GRACE_S = 15.0  # after the sim has ended the run, how long the others have to stop


class LaunchError(RuntimeError):
    """A process of the run failed or did not finish in time. ``result``: the record of the
    steps flown, None when none was left; ``ending``: the run's outcome and reason."""

    def __init__(self, msg: str, result: RunResult | None = None,
                 ending: dict[str, str] | None = None) -> None:
        super().__init__(msg)
        self.result = result
        self.ending = ending or {"outcome": "aborted", "reason": msg}


class RunInterruptedError(LaunchError):
    """The run was stopped by Ctrl-C (SIGINT to the launcher); ``result`` as for LaunchError."""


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
    return _bridge_argv(cfg, config_args, [f"bridge.{k}={v}" for k, v in plant.items()],
                        run, port, work)


def _bridge_argv(cfg: Config, config_args: list[str], sets: list[str], run: str, port: int,
                 work: Path) -> list[str]:
    """`rdv bridge` on the run's config with the plant's ``sets`` (bridge.KEY=VALUE)."""
    cmd = [sys.executable, "-m", "sim.cli", "bridge", *config_args,
           *(a for item in sets for a in ("--set", item)),
           "--run-id", run, "--router-port", str(port),
           "--followers", str(cfg.scenario.followers), "--stats", str(work / "bridge.json")]
    if cfg.runtime.secure:
        cmd += ["--pki", str(work / "pki")]
    return cmd


def _external_bridge_cmd(cfg: Config, config_args: list[str], run: str, port: int,
                         work: Path) -> list[str]:
    """`rdv bridge` for the external plant: the run's config (its bridge section names the
    profile and the vehicles, or `external.sitl_json` does), with each vehicle's frame map,
    its start (the start phase) and the run's end action."""
    from sim.runtime.external import bridge_overrides, external_vehicles

    return _bridge_argv(cfg, config_args, bridge_overrides(cfg, external_vehicles(cfg)), run,
                        port, work)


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


def exits(failed: dict[str, int]) -> str:
    """Who exited how, in words: "leader killed by SIGKILL, sim exited with 4"."""
    def how(rc: int) -> str:
        if rc < 0:
            try:
                return f"killed by {signal.Signals(-rc).name}"
            except ValueError:
                return f"killed by signal {-rc}"
        return f"exited with {rc}"

    return ", ".join(f"{k} {how(rc)}" for k, rc in failed.items())


def stop_group(p: subprocess.Popen, timeout_s: float, signal_first: bool = True) -> bool:
    """Stop a process group started by us: SIGTERM (unless told already), SIGKILL after
    ``timeout_s``; reaped either way. True when it ended on the SIGTERM."""
    if signal_first and p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)
    try:
        p.wait(timeout=timeout_s)
        return True
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        return False


class Supervisor:
    """The processes of a run: started with their logs, restarted when one of the roles that
    may be dies (it rejoins the run under way), watched until the run is over, and stopped
    by process group on every exit path."""

    def __init__(self, cfg: Config, work: Path, cmds: dict[str, list[str]]) -> None:
        """`cmds`: each process's command line, by label (sim, shaper, leader, f1.., bridge);
        a restarted one is started with the same."""
        self.cfg, self.work, self.cmds = cfg, work, cmds
        self.procs: dict[str, subprocess.Popen] = {}
        self.lives: dict[str, list[int]] = {}  # role -> exit codes of its earlier lives
        self._logs: list[Any] = []
        names = follower_names(cfg.scenario.followers)
        # a follower or the bridge that dies is the fleet's problem (the others treat the
        # follower as silent; the autopilots' failsafes handle a dead bridge), not the run's
        self.tolerated = set(names) | {wire.BRIDGE}
        # the sim resumes from its checkpoint (direct plant: the autopilots' JSBSim state is
        # not checkpointed)
        self.restarts = dict.fromkeys([*names, *([wire.SHAPER] if cfg.runtime.shaper else []),
                                       *([] if cfg.plant.kind != "direct" else ["sim"])], 0)

    def _popen(self, label: str, cmd: list[str], mode: str) -> None:
        logf = open(self.work / f"{label}.log", mode)  # noqa: SIM115 (closed by close())
        self._logs.append(logf)
        self.procs[label] = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT,
                                             start_new_session=True)

    def _pids(self) -> None:
        (self.work / "pids.json").write_text(json.dumps({k: p.pid for k, p in
                                                         self.procs.items()}))

    def start(self) -> None:
        for label, cmd in self.cmds.items():
            self._popen(label, cmd, "w")
            if label == "sim":
                time.sleep(0.1)  # a head start for the router (its clients retry)
        self._pids()

    def _failed(self) -> dict[str, int]:
        return {k: p.returncode for k, p in self.procs.items()
                if p.poll() is not None and p.returncode != 0}

    def _restart_failed(self, failed: dict[str, int]) -> None:
        sim_up = self.procs["sim"].poll() is None  # no restart once the run is over
        for k in [k for k in failed if (sim_up or k == "sim")
                  and self.restarts.get(k, -1) in range(self.cfg.runtime.restarts)]:
            self.restarts[k] += 1  # a supervisor's restart: it rejoins the run under way
            log.warning("%s exited with %s: restarting it (%d of %d)", k, failed.pop(k),
                        self.restarts[k], self.cfg.runtime.restarts)
            self.lives.setdefault(k, []).append(self.procs[k].returncode)
            self._popen(k, self.cmds[k], "a")
            self._pids()

    def _stop_late(self, sim_done: float) -> None:
        """The sim ended the run: those still running after a grace are stopped."""
        if time.monotonic() - sim_done <= END_GRACE_S:
            return
        late = [k for k, p in self.procs.items() if p.poll() is None and k != wire.BRIDGE]
        log.warning("still running %.0f s after the sim ended: %s; stopping them",
                    END_GRACE_S, ", ".join(late))
        for k in late:  # SIGKILL for one that does not end on SIGTERM (a frozen one)
            stop_group(self.procs[k], 5.0)
            if k in self.lives:  # a restart that came too late: not a failure
                self.procs[k].returncode = 0

    def watch(self, timeout_s: float, notice: _CompileNotice | None) -> None:
        """Until every process but the bridge (which serves until stopped) has ended; raise
        LaunchError when the sim, the leader or the shaper (beyond its restarts) dies, or
        the run takes longer than ``timeout_s``."""
        end = time.monotonic() + timeout_s
        sim_done: float | None = None
        while any(p.poll() is None for k, p in self.procs.items() if k != wire.BRIDGE):
            failed = self._failed()
            self._restart_failed(failed)
            if set(failed) - self.tolerated:
                raise LaunchError(f"process failed: {exits(failed)}; logs in {self.work}")
            if time.monotonic() > end:
                raise LaunchError(f"run did not finish within {timeout_s} s; logs in "
                                  f"{self.work}")
            if self.procs["sim"].poll() is not None:  # the run is over: the rest stop soon
                sim_done = sim_done or time.monotonic()
                self._stop_late(sim_done)
            if notice is not None:
                notice.poll(time.monotonic())
            time.sleep(0.05)

    def stop_bridge(self) -> None:
        """SIGTERM the bridge so that it writes its stats (its normal end)."""
        bridge = self.procs.get(wire.BRIDGE)
        if bridge is None or bridge.poll() is not None:
            return
        if stop_group(bridge, 5.0) and bridge.returncode in (0, -signal.SIGTERM):
            bridge.returncode = 0

    def report(self) -> None:
        """Raise LaunchError if a process the run cannot lose failed; tell the user of the
        followers (and the bridge) that died and of the restarts."""
        failed = {k: p.returncode for k, p in self.procs.items() if p.returncode != 0}
        if set(failed) - self.tolerated:
            raise LaunchError(f"process failed: {exits(failed)}; logs in {self.work}")
        for k, rc in failed.items():
            what = "the bridge" if k == wire.BRIDGE else f"follower {k}"
            log.warning("%s exited with %s during the run", what, rc)
            print(f"rdv: {what} exited with code {rc} during the run", file=sys.stderr)
        for k, rcs in self.lives.items():
            print(f"rdv: {k} was restarted {len(rcs)} time(s) (exit codes "
                  f"{', '.join(map(str, rcs))}) and rejoined", file=sys.stderr)
        (self.work / "restarts.json").write_text(json.dumps(self.lives))

    def close(self) -> None:
        for p in self.procs.values():  # every one told first, then each waited for
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs.values():
            stop_group(p, 5.0, signal_first=False)
        for f in self._logs:
            f.close()


def _announce(cfg: Config, run: str, port: int, work: Path) -> None:
    scheme = "tls" if cfg.runtime.secure else "tcp"
    print(f"rdv: run {run} on {scheme}/127.0.0.1:{port}; watch it with: rdv status "
          f"--run-id {run} --connect {scheme}/127.0.0.1:{port}"
          + (f" (with the operator's certificate in {work / 'pki'})"
             if cfg.runtime.secure else ""), file=sys.stderr)


def launch(cfg: Config, config_args: list[str], out: Path, timeout_s: float = 600.0,
           step_timeout_s: float = 60.0, run: str | None = None,
           port: int | None = None, announce: bool = False) -> RunResult:
    """Run the scenario with every role in its own process; raise LaunchError on failure.

    `run` (the key prefix) and `port` (the router's, on 127.0.0.1) default to fresh ones.
    """
    if cfg.runtime.frozen:
        raise ConfigError("runtime.frozen: one process only (rdv run --inproc); through "
                          "processes a controller is frozen by stopping its process "
                          "(SIGSTOP, then SIGCONT)")
    _precompile()
    work = out / "procs"
    work.mkdir(parents=True, exist_ok=True)
    (work / CHECKPOINT).unlink(missing_ok=True)  # a fresh run resumes nothing
    run = run or f"r{os.getpid()}"
    port = port or free_port()
    roles = [["sim"], *([["shaper"]] if cfg.runtime.shaper else []), ["agent", LEADER]] + \
        [["agent", n] for n in follower_names(cfg.scenario.followers)]
    extra = ["--step-timeout", str(step_timeout_s)]
    if cfg.runtime.secure:  # the run's own CA and one certificate per process
        from agents.runtime.security import make_pki, process_names

        pki = make_pki(work / "pki", process_names(cfg.scenario.followers))
        extra += ["--pki", str(pki)]
    bridge: list[str] | None = None
    if cfg.plant.kind == "autopilot":  # the fleet's ports and signing key, sim and bridge
        from bridge.mavlink.signing import KEY_FILE, write_signing_key

        base = cfg.autopilot.base_port or free_udp_base(cfg.scenario.followers)
        config_args = [*config_args, "--set", f"autopilot.base_port={base}"]
        key_file = write_signing_key(work / KEY_FILE) if cfg.autopilot.signing else None
        (work / "bridge.json").unlink(missing_ok=True)
        bridge = _bridge_cmd(cfg, config_args, run, port, base, work, key_file)
    elif cfg.plant.kind == "external":  # the outside vehicles, flown by the bridge
        (work / "bridge.json").unlink(missing_ok=True)
        bridge = _external_bridge_cmd(cfg, config_args, run, port, work)
    cmds = {role[-1]: _cmd(role, config_args + extra, run, port, work) for role in roles}
    if bridge is not None:
        cmds[wire.BRIDGE] = bridge
    sup = Supervisor(cfg, work, cmds)
    failure: LaunchError | None = None
    try:
        sup.start()
        if announce:
            _announce(cfg, run, port, work)
        notice = _CompileNotice([work / f"{k}.log" for k in sup.procs]) if announce else None
        sup.watch(timeout_s, notice)
        sup.stop_bridge()
        sup.report()
    except LaunchError as exc:
        failure = exc
    except KeyboardInterrupt:
        failure = RunInterruptedError("stopped by Ctrl-C")
    finally:
        sup.close()  # every process stopped by PID; each writes its record as it goes
    if failure is None:
        return merge_run(cfg, work)
    raise _ended(cfg, work, failure) from failure


_WAITED_RE = re.compile(r"no input from ([A-Za-z0-9_, -]+?) within")
_WAIT_LINE_RE = re.compile(r"WARNING (\S+: step \d+ still waiting: .*)$")


def waited_for(reason: str) -> list[str]:
    """The agents a sim's abort names as not having sent their input (pure)."""
    m = _WAITED_RE.search(reason)
    return [n.strip() for n in m.group(1).split(",")] if m else []


def last_wait(log_text: str) -> str | None:
    """An agent log's last line saying what its step still waits for, from whom (pure)."""
    for line in reversed(log_text.splitlines()):
        m = _WAIT_LINE_RE.search(line)
        if m:
            return m.group(1)
    return None


def _tail(path: Path, size: int = 65536) -> str:
    try:
        with path.open("rb") as f:
            f.seek(max(0, path.stat().st_size - size))
            return f.read().decode("utf-8", "replace")
    except OSError:
        return ""


def _ended(cfg: Config, work: Path, failure: LaunchError) -> LaunchError:
    """The failure with the record of the steps flown and why the run ended: the sim's own
    account when it has one (it names what a step lacked, from whom), else the launcher's."""
    try:
        result = merge_run(cfg, work)
    except Exception as exc:  # what a failed run left is merged if it can be, else none
        log.warning("no record of the run to merge: %s: %s", type(exc).__name__, exc)
        result = None
    interrupted = isinstance(failure, RunInterruptedError)
    reason = str(failure)
    if result is not None and result.ending.get("reason") and not interrupted:
        said = result.ending["reason"]
        logs = {n: _tail(work / f"{n}.log") for n in waited_for(said)}
        reason = "; ".join([said, *filter(None, (last_wait(t) for t in logs.values()))]) \
            + f" ({failure})"
    ending = {"outcome": "interrupted" if interrupted else "aborted", "reason": reason}
    if result is not None:
        result.ending = ending
    return type(failure)(reason, result, ending)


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
                     timeout_s: float = 300.0, step_timeout_s: float = 60.0):
    """`launch` on a thread, for a caller that watches or disturbs the run while it goes
    (tests, campaigns): (the thread, a dict that gets "res" the result or "err" the
    exception)."""
    import threading

    box: dict = {}

    def target() -> None:
        try:
            box["res"] = launch(cfg, config_args, out, run=run, port=port, timeout_s=timeout_s,
                                step_timeout_s=step_timeout_s)
        except Exception as exc:  # the caller reports it
            box["err"] = exc

    th = threading.Thread(target=target, name=f"launch-{run}")
    th.start()
    return th, box


