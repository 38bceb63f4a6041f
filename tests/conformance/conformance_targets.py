"""The two autopilots a conformance session talks to, behind one recording relay.

- the emulator: ``python -m sim.runtime.autopilotd`` (one vehicle, udp, facing north at the
  same geodetic home as the SITL's);
- a real ArduCopter SITL when ``RDV_ARDUCOPTER`` names its binary (instance 7 of it, booted in
  a temporary directory, tcp 5830; it can arm about 41 s after its first client connects).

Every client (pymavlink, MAVSDK, MAVProxy) connects to the relay (:class:`Tap`) with
``udpout:127.0.0.1:<tap.port>``; the relay forwards to the vehicle and records every message
both ways, so a session measures positions and answers the same way on either autopilot. Each
target also sends to a ground station that only listens (``Target.listener``, bound before the
vehicle starts): the emulator's ``--out``, the SITL's SERIAL1 as a UDP client.
Every process is started here and stopped by its PID; every loop is bounded.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.mavlink.connection import open_mavlink2
from sim.runtime.launch import stop_group

HOME = (43.0, 10.0, 0.0)  # both autopilots' home: lat, lon (deg), alt (m)
TAP_SYSID, TAP_COMPID = 254, 191  # the relay's own requests (stream rates for the record)
SITL_INSTANCE = 7
#: what the relay asks the vehicle to stream for the record (id, interval us): ArduCopter
#: streams little until asked
RECORDED = ((mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000),
            (mav.MAVLINK_MSG_ID_ATTITUDE, 200_000),
            (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 200_000),
            (mav.MAVLINK_MSG_ID_MISSION_CURRENT, 1_000_000),
            (mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1_000_000))
REPO = Path(__file__).resolve().parents[2]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Record:
    """One message through the relay: when, which way (``up``: client to vehicle)."""

    t: float
    up: bool
    msg: Any


@dataclass
class Tap:
    """A MAVLink relay: a UDP port for one client at a time, and the vehicle upstream."""

    upstream: tuple[str, str, int]  # ("udp" | "tcp", host, port)
    port: int = field(default_factory=free_udp_port)
    records: list[Record] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._client.bind(("127.0.0.1", self.port))
        self._peer: tuple[str, int] | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._parsers = {True: mav.MAVLink(None), False: mav.MAVLink(None)}
        for p in self._parsers.values():
            p.robust_parsing = True
        self._own = mav.MAVLink(None, srcSystem=TAP_SYSID, srcComponent=TAP_COMPID)
        kind, host, port = self.upstream
        try:
            if kind == "tcp":
                self._up = socket.create_connection((host, port), timeout=10.0)
                self._up.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            else:
                self._up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._up.connect((host, port))
        except OSError:  # the SITL is not listening yet: the caller tries again
            self._client.close()
            raise
        self._up.setblocking(False)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _upload(self, data: bytes) -> None:
        with contextlib.suppress(OSError):
            self._up.send(data)

    def _run(self) -> None:
        next_request = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_request:  # the record's own telemetry, whatever the client asks
                next_request = now + (20.0 if self.records else 1.0)  # until it answers
                for mid, us in RECORDED:
                    m = self._own.command_long_encode(0, 0, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                      mid, us, 0, 0, 0, 0, 0)
                    self._upload(m.pack(self._own))
            try:
                ready, _, _ = select.select([self._client, self._up], [], [], 0.05)
            except (OSError, ValueError):
                return
            for sock in ready:
                try:
                    if sock is self._client:
                        data, addr = self._client.recvfrom(65535)
                        self._peer = addr
                        self._upload(data)
                        self._note(True, data)
                    else:
                        data = self._up.recv(65535)
                        if not data:
                            return
                        for m in self._note(False, data):
                            # the answers to the relay's own requests stay here
                            if self._peer is not None and \
                                    getattr(m, "target_system", 0) != TAP_SYSID:
                                self._client.sendto(bytes(m.get_msgbuf()), self._peer)
                except (BlockingIOError, ConnectionRefusedError, InterruptedError):
                    continue
                except OSError:
                    return

    def _note(self, up: bool, data: bytes) -> list[Any]:
        """Record the messages in ``data``; returns them (bad bytes dropped)."""
        try:
            msgs = [m for m in self._parsers[up].parse_buffer(data) or []
                    if m.get_type() != "BAD_DATA"]
        except mav.MAVError:
            return []
        now = time.monotonic()
        with self._lock:
            self.records += [Record(now, up, m) for m in msgs]
        return msgs

    def command(self, cmd: int, *params: float) -> None:
        """A COMMAND_LONG of the relay's own (its answer is not passed to the client)."""
        p = [*params, *([0.0] * (7 - len(params)))]
        m = self._own.command_long_encode(0, 0, cmd, 0, *p)
        self._upload(m.pack(self._own))

    def clear_mission(self) -> None:
        m = self._own.mission_clear_all_encode(0, 0, 0)
        self._upload(m.pack(self._own))

    # ------------------------------------------------------------------ reading the record
    def mark(self) -> int:
        with self._lock:
            return len(self.records)

    def since(self, mark: int) -> list[Record]:
        with self._lock:
            return self.records[mark:]

    def last(self, kind: str, up: bool = False) -> Any:
        with self._lock:
            for r in reversed(self.records):
                if r.up == up and r.msg.get_type() == kind and (
                        up or r.msg.get_srcComponent() == 1):
                    return r.msg
        return None

    def wait(self, cond: Callable[[], bool], timeout_s: float, what: str) -> float:
        """Seconds until ``cond()`` held (polled every 50 ms); AssertionError after the
        timeout."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            if cond():
                return time.monotonic() - t0
            time.sleep(0.05)
        raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        for s in (self._client, self._up):
            with contextlib.suppress(OSError):
                s.close()


@dataclass
class Target:
    """One autopilot behind its relay: ``name`` (emulator | arducopter), its process."""

    name: str
    tap: Tap
    proc: subprocess.Popen
    workdir: Path
    listener: Any = None  # a ground station listening where the vehicle sends unasked
    speedup: float = 1.0  # vehicle seconds per wall-clock second

    def sleep(self, vehicle_s: float) -> None:
        """Let ``vehicle_s`` of the vehicle's time pass (a timed command lasts as long)."""
        time.sleep(vehicle_s / self.speedup)

    @property
    def url(self) -> str:
        return f"udpout:127.0.0.1:{self.tap.port}"

    def close(self) -> None:
        self.tap.close()
        stop_group(self.proc, 10.0)
        if self.listener is not None:
            self.listener.close()


def start_emulator(workdir: Path, out_port: int, speedup: float = 1.0) -> Target:
    """One vehicle sending to a listening ground station at ``out_port`` too (``--out``)."""
    port = free_udp_port()
    log = (workdir / "autopilotd.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "sim.runtime.autopilotd", "--vehicles", "1", "--base-port",
         str(port), "--origin", ",".join(map(str, HOME)), "--heading", "0",
         "--speedup", str(speedup), "--out", f"127.0.0.1:{out_port}"],
        cwd=REPO, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
        start_new_session=True)
    log.close()
    try:
        tap = Tap(("udp", "127.0.0.1", port))
        target = Target("emulator", tap, proc, workdir, speedup=speedup)
        wait_heartbeat(target, 20.0)
    except BaseException:
        stop_group(proc, 10.0)
        raise
    return target


def start_arducopter(binary: str, workdir: Path, out_port: int) -> Target:
    """Boot instance `SITL_INSTANCE` of the SITL in ``workdir``, its SERIAL1 a UDP client of
    ``out_port`` (what sim_vehicle's --out gives); returns once it can arm."""
    exe = Path(binary).resolve()
    defaults = exe.parent / "copter.parm"
    args = [str(exe), "--model", "+", "--speedup", "1", "-I", str(SITL_INSTANCE),
            "--sysid", "1", "--home", ",".join(map(str, (*HOME, 0))),
            "--serial1", f"udpclient:127.0.0.1:{out_port}"]
    if defaults.exists():
        args[1:1] = ["--defaults", str(defaults)]
    log = (workdir / "arducopter.log").open("w")
    proc = subprocess.Popen(args, cwd=workdir, stdin=subprocess.DEVNULL, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    log.close()
    try:
        port = 5760 + 10 * SITL_INSTANCE
        t0 = time.monotonic()
        while True:
            try:
                tap = Tap(("tcp", "127.0.0.1", port))
                break
            except OSError:
                if time.monotonic() - t0 > 20 or proc.poll() is not None:
                    raise
                time.sleep(0.2)
        target = Target("arducopter", tap, proc, workdir)
        wait_heartbeat(target, 60.0)
        # the EKF uses GPS about 41 s after the first connection: until then it cannot arm
        tap.wait(lambda: any(r.msg.get_type() == "STATUSTEXT" and "using GPS" in r.msg.text
                             for r in tap.since(0)), 150.0, "the SITL's EKF to use GPS")
    except BaseException:
        stop_group(proc, 10.0)
        raise
    return target


def ned(target: Target) -> tuple[float, float, float]:
    """The vehicle's last LOCAL_POSITION_NED position, m."""
    m = target.tap.last("LOCAL_POSITION_NED")
    return (m.x, m.y, m.z)


def rel(start: tuple[float, ...], p: tuple[float, ...]) -> list[float]:
    """``p - start``, to the millimetre."""
    return [round(p[i] - start[i], 3) for i in range(3)]


def settle(target: Target, min_s: float, max_s: float,
           wait: Callable[[float], None] = time.sleep) -> None:
    """Wait ``min_s``, then until the vehicle is slower than 5 cm/s for a second of its own
    time (its time_boot_ms: a vehicle held up by a loaded machine does not look still);
    ``max_s`` at most; ``wait(seconds)`` lets a client keep reading meanwhile."""
    wait(min_s)
    t0, still_ms = time.monotonic(), None
    while time.monotonic() - t0 < max_s:
        wait(0.1)
        m = target.tap.last("LOCAL_POSITION_NED")
        if math.sqrt(m.vx ** 2 + m.vy ** 2 + m.vz ** 2) < 0.05:
            still_ms = m.time_boot_ms if still_ms is None else still_ms
            if m.time_boot_ms - still_ms >= 1000:
                return
        else:
            still_ms = None
    raise AssertionError(f"{target.name} still moving after {min_s + max_s} s")


def prepare(target: Target) -> None:
    """Every session starts alike: disarmed, on the ground, in STABILIZE, no mission (a SITL
    keeps what its last session left)."""
    tap = target.tap
    tap.clear_mission()
    tap.wait(lambda: not tap.last("HEARTBEAT").base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED,
             90.0, f"{target.name} disarmed")
    t0 = time.monotonic()
    while tap.last("HEARTBEAT").custom_mode != 0 and time.monotonic() - t0 < 20.0:
        tap.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0)
        time.sleep(1.0)
    assert tap.last("HEARTBEAT").custom_mode == 0, f"{target.name} not in STABILIZE"


def wait_heartbeat(target: Target, timeout_s: float) -> None:
    target.tap.wait(lambda: target.tap.last("HEARTBEAT") is not None, timeout_s,
                    f"{target.name}'s heartbeat")


@contextlib.contextmanager
def started(kind: str, workdir: Path, **kw: Any) -> Iterator[Target]:
    workdir.mkdir(parents=True, exist_ok=True)
    out_port = free_udp_port()
    listener = open_mavlink2(f"udpin:127.0.0.1:{out_port}", 255, 190,  # before it sends
                             robust=True)  # (a SITL writes text there too)
    try:
        if kind == "emulator":
            target = start_emulator(workdir, out_port, **kw)
        else:
            target = start_arducopter(os.environ["RDV_ARDUCOPTER"], workdir, out_port)
    except BaseException:
        listener.close()
        raise
    target.listener = listener
    try:
        yield target
    finally:
        target.close()
