"""MAVProxy 1.8.75 driven through a pseudo-terminal, as a user types at it: GUIDED moves
(``position``, ``velocity``, ``guided``), then ``wp load`` of a 4-item mission and
``mode auto``. What it prints is kept; positions come from the relay's record.

Its modules that would reach the network (terrain) or need a display are not loaded.
"""

from __future__ import annotations

import contextlib
import math
import os
import pty
import re
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from conformance_pymavlink import offset_latlon
from conformance_targets import Target, ned, rel, settle

MODULES = "log,wp,fence,ftp,param,arm,mode,misc,cmdlong,rally,rc,battery,relay,output"
_ACK = re.compile(r"Got COMMAND_ACK: (\w+): (\w+)")


class MavProxy:
    """One MAVProxy process on a pty: :meth:`send` a command line, :meth:`expect` output."""

    def __init__(self, target: Target, workdir: Path) -> None:
        exe = str(Path(sys.executable).with_name("mavproxy.py"))
        if not Path(exe).exists():
            exe = shutil.which("mavproxy.py") or exe
        workdir.mkdir(parents=True, exist_ok=True)
        self.master, slave = pty.openpty()
        self.proc = subprocess.Popen(
            [sys.executable, exe, f"--master={target.url}", "--source-system=255",
             "--target-system=1", f"--default-modules={MODULES}",
             f"--state-basedir={workdir}", f"--logfile={workdir / 'mav.tlog'}", "--nodtr"],
            stdin=slave, stdout=slave, stderr=slave, cwd=workdir, start_new_session=True,
            env={**os.environ, "TERM": "dumb", "COLUMNS": "200"})
        os.close(slave)
        self.workdir = workdir
        self.text = ""
        self.t0 = time.monotonic()
        self.lines: list[tuple[float, str]] = []

    def read(self, seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while True:
            left = t_end - time.monotonic()
            if left <= 0:
                return
            ready, _, _ = select.select([self.master], [], [], min(left, 0.1))
            if ready:
                try:
                    data = os.read(self.master, 65536).decode("utf-8", "replace")
                except OSError:
                    return
                self.text += data
                now = time.monotonic() - self.t0
                self.lines += [(now, ln.strip()) for ln in data.splitlines() if ln.strip()]

    def send(self, line: str) -> None:
        os.write(self.master, (line + "\n").encode())
        self.read(0.3)

    def expect(self, pattern: str, timeout_s: float) -> re.Match | None:
        rx = re.compile(pattern)
        t_end = time.monotonic() + timeout_s
        start = len(self.text)
        while time.monotonic() < t_end:
            m = rx.search(self.text, max(0, start - 200))
            if m:
                return m
            self.read(0.2)
        return None

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.write(self.master, b"exit\n")
        try:
            self.proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=5)
        with contextlib.suppress(OSError):
            os.close(self.master)


def _until(mp: MavProxy, cond: Any, timeout_s: float, what: str) -> None:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        mp.read(0.1)
        if cond():
            return
    raise AssertionError(f"MAVProxy: {what} not within {timeout_s} s")


def write_mission(path: Path, lat: float, lon: float) -> None:
    """QGC WPL 110: home, then TAKEOFF 5 m, WAYPOINT 10 m north, LOITER_TIME 3 s 8 m east of
    it, LAND there."""
    wp = offset_latlon(lat, lon, 10.0, 0.0)
    lo = offset_latlon(lat, lon, 10.0, 8.0)
    rows = [(0, 1, 0, 16, 0, lat, lon, 0.0), (1, 0, 3, 22, 0, 0.0, 0.0, 5.0),
            (2, 0, 3, 16, 0, wp[0] / 1e7, wp[1] / 1e7, 6.0),
            (3, 0, 3, 19, 3, lo[0] / 1e7, lo[1] / 1e7, 6.0),
            (4, 0, 3, 21, 0, lo[0] / 1e7, lo[1] / 1e7, 0.0)]
    lines = ["QGC WPL 110"] + [
        f"{i}\t{cur}\t{frame}\t{cmd}\t{p1}\t0\t0\t0\t{x:.8f}\t{y:.8f}\t{z:.3f}\t1"
        for i, cur, frame, cmd, p1, x, y, z in rows]
    path.write_text("\n".join(lines) + "\n")


def _open(target: Target, obs: dict[str, Any]) -> tuple[MavProxy, tuple, float, float]:
    """MAVProxy started on the target, its parameter download done (by MAVFTP or, after the
    emulator's NAK, the parameter protocol); where the vehicle stands (NED, lat, lon)."""
    start = ned(target)
    gp = target.tap.last("GLOBAL_POSITION_INT")
    mp = MavProxy(target, target.workdir / f"mavproxy-{time.monotonic_ns()}")
    got = mp.expect(r"Received (\d+) parameters(?: \((ftp)\))?", 60.0)
    obs["mavproxy.params_received"] = got is not None
    obs["mavproxy.params_received_by"] = None if got is None else (got.group(2) or "list")
    mp.read(1.0)
    return mp, start, gp.lat / 1e7, gp.lon / 1e7


def _close(mp: MavProxy, obs: dict[str, Any]) -> None:
    acks: dict[str, str] = {}
    for m in _ACK.finditer(mp.text):
        acks.setdefault(m.group(1), m.group(2))
    for name in ("DO_SET_MODE", "COMPONENT_ARM_DISARM", "NAV_TAKEOFF", "CONDITION_YAW",
                 "DO_REPOSITION"):
        obs[f"mavproxy.ack.{name}"] = acks.get(name)
    obs["mavproxy.fence_breach_printed"] = "fence breach" in mp.text
    mp.close()
    (mp.workdir / "mavproxy.out").write_text(mp.text)


def _take_off(mp: MavProxy, target: Target, start: tuple) -> None:
    mp.send("mode guided")
    _until(mp, lambda: target.tap.last("HEARTBEAT").custom_mode == 4, 10.0, "GUIDED")
    for _ in range(20):  # the SITL refuses to arm until its EKF is ready
        mp.send("arm throttle")
        if mp.expect(r"COMMAND_ACK: COMPONENT_ARM_DISARM: ACCEPTED", 3.0):
            break
        mp.read(2.0)
    mp.send("takeoff 5")
    _until(mp, lambda: -(ned(target)[2] - start[2]) > 4.7, 30.0, "5 m")
    settle(target, 1.0, 20.0, mp.read)


def guided_session(target: Target) -> dict[str, Any]:
    """`takeoff`, `setyaw`, `position`, `velocity`, `guided` as typed at MAVProxy."""
    obs: dict[str, Any] = {}
    mp, start, lat, lon = _open(target, obs)
    try:
        _take_off(mp, target, start)
        obs["pos.mavproxy.takeoff_5"] = rel(start, ned(target))
        mp.send("setyaw 0 30 0")  # face north: `position` and `velocity` are body-frame
        _until(mp, lambda: abs(math.degrees(target.tap.last("ATTITUDE").yaw)) < 2.0, 15.0,
               "facing north")
        settle(target, 0.5, 10.0, mp.read)
        for cmd, key in (("position 3 2 0", "position_3_2_0"),
                         ("velocity 1 0 0", "velocity_1_0_0")):
            mp.send(cmd)
            settle(target, 2.0, 25.0, mp.read)
            obs[f"pos.mavproxy.{key}"] = rel(start, ned(target))
            obs[f"yaw.mavproxy.{key}"] = round(math.degrees(target.tap.last("ATTITUDE").yaw), 1)
        x, y = offset_latlon(lat, lon, -3.0, 4.0)
        mp.send(f"guided {x / 1e7:.8f} {y / 1e7:.8f} 6")
        settle(target, 2.0, 30.0, mp.read)
        obs["pos.mavproxy.guided_3S_4E_6m"] = rel(start, ned(target))
        mp.send("mode land")
        _until(mp, lambda: not target.tap.last("HEARTBEAT").base_mode & 128, 60.0, "landed")
    finally:
        _close(mp, obs)
    return obs


def mission_session(target: Target) -> dict[str, Any]:
    """`wp load` of a 4-item mission, then `mode auto` from the air, until it has landed."""
    obs: dict[str, Any] = {}
    mp, start, lat, lon = _open(target, obs)
    try:
        mission = mp.workdir / "mission.txt"
        write_mission(mission, lat, lon)
        mp.send(f"wp load {mission}")
        obs["mavproxy.wp_load"] = mp.expect(r"Sent all (\d+) waypoints", 20.0) is not None
        _take_off(mp, target, start)
        mp.send("mode auto")
        _until(mp, lambda: target.tap.last("HEARTBEAT").custom_mode == 3, 10.0, "AUTO")
        reached: list[int] = []
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120.0:
            mp.read(0.2)
            reached = [r.msg.seq for r in target.tap.since(0)
                       if not r.up and r.msg.get_type() == "MISSION_ITEM_REACHED"]
            if not target.tap.last("HEARTBEAT").base_mode & 128:
                break
        obs["mavproxy.auto.reached"] = sorted(set(reached))
        obs["mavproxy.auto.disarmed"] = not target.tap.last("HEARTBEAT").base_mode & 128
        mp.read(1.5)
        mc = target.tap.last("MISSION_CURRENT")
        obs["mavproxy.auto.mission_current_after"] = [mc.seq, mc.total, mc.mission_state,
                                                      mc.mission_mode]
        obs["pos.mavproxy.auto_landed"] = rel(start, ned(target))
    finally:
        _close(mp, obs)
    return obs
