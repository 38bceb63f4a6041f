"""ArduCopter SITL instances started from a binary the user built (the project ships none).

Each instance runs in its own fresh directory (it writes eeprom.bin, logs/ and terrain/ there),
listens on tcp 5760 + 10 N (SERIAL0; boot waits for a client), has sysid N+1, and exits when
its parent dies: it is kept as a child of the process that started it and stopped by its PID.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_HOME", "SitlInstance", "free_instances", "homes_at", "instance_ports",
           "instances_free",
           "sitl_port", "start_sitl", "stop_sitl", "wait_listening"]

BASE_PORT = 5760
SPACING = 10
#: ArduPilot's own default SITL home (CMAC): lat, lon (deg), alt (m AMSL), heading (deg)
DEFAULT_HOME = (-35.363261, 149.165230, 584.0, 353.0)
EARTH_RADIUS_M = 6378137.0  # WGS-84 equatorial


def homes_at(offsets_en_m: list[tuple[float, float]],
             ref: tuple[float, float, float, float] = DEFAULT_HOME,
             ) -> list[tuple[float, float, float, float]]:
    """Each (east, north) offset in m from ``ref`` as a SITL home (lat, lon, alt, heading):
    a flat-earth step, exact to mm over the tens of metres of a start circle."""
    lat0, lon0, alt, hdg = ref
    if not (-89.0 <= lat0 <= 89.0 and -180.0 <= lon0 <= 180.0):
        raise ValueError(f"sitl: home {lat0}, {lon0} outside lat [-89, 89], lon [-180, 180]")
    k_lat = math.degrees(1.0 / EARTH_RADIUS_M)
    k_lon = k_lat / math.cos(math.radians(lat0))
    return [(lat0 + n * k_lat, lon0 + e * k_lon, alt, hdg) for e, n in offsets_en_m]


def sitl_port(instance: int) -> int:
    """SERIAL0's TCP port of instance N."""
    return BASE_PORT + SPACING * instance


@dataclass
class SitlInstance:
    """One running ArduCopter SITL: its instance number, directory and process."""

    instance: int
    directory: Path
    proc: subprocess.Popen = field(repr=False)

    @property
    def port(self) -> int:
        return sitl_port(self.instance)

    @property
    def url(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    @property
    def pid(self) -> int:
        return int(self.proc.pid)


def _home_arg(home: tuple[float, float, float, float] | None) -> list[str]:
    if home is None:
        return []
    return ["--home", ",".join(f"{v:.7f}" for v in home)]


def start_sitl(binary: Path, instance: int, directory: Path, *,
               home: tuple[float, float, float, float] | None = None,
               params: dict[str, float] | None = None, speedup: int = 1,
               sysid: int | None = None) -> SitlInstance:
    """Start instance ``instance`` in ``directory`` (made empty first) with the binary's
    ``copter.parm`` beside it as defaults, plus ``params`` (an extra defaults file).
    ``sysid``: its MAVLink system id (default N+1; the bridge's follower i is sysid i+1)."""
    binary = Path(binary).resolve()
    if not (binary.is_file() and os.access(binary, os.X_OK)):
        raise ValueError(f"sitl: {binary} is not an executable file")
    if not 0 <= instance <= 99:
        raise ValueError(f"sitl: instance {instance} outside 0..99")
    sysid = instance + 1 if sysid is None else sysid
    if not 1 <= sysid <= 254:
        raise ValueError(f"sitl: sysid {sysid} outside 1..254")
    directory = Path(directory)
    if directory.exists():
        shutil.rmtree(directory)
    directory.mkdir(parents=True)
    defaults = [binary.parent / "copter.parm"]
    if not defaults[0].is_file():
        raise ValueError(f"sitl: no copter.parm beside {binary}")
    if params:
        extra = directory / "extra.parm"
        extra.write_text("".join(f"{k} {v}\n" for k, v in params.items()), encoding="utf-8")
        defaults.append(extra)
    cmd = [str(binary), "--model", "+", "--speedup", str(speedup), "--defaults",
           ",".join(str(d) for d in defaults), "-I", str(instance),
           "--sysid", str(sysid), *_home_arg(home)]
    out = (directory / "sitl.out").open("wb")
    try:
        proc = subprocess.Popen(cmd, cwd=directory, stdin=subprocess.DEVNULL, stdout=out,
                                stderr=subprocess.STDOUT)
    finally:
        out.close()
    log.info("sitl %d: pid %d on tcp %d in %s", instance, proc.pid, sitl_port(instance),
             directory)
    return SitlInstance(instance, directory, proc)


def stop_sitl(sitl: SitlInstance, timeout_s: float = 5.0) -> int | None:
    """SIGTERM, then SIGKILL after ``timeout_s``; returns the exit code."""
    if sitl.proc.poll() is None:
        sitl.proc.send_signal(signal.SIGTERM)
        try:
            sitl.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            sitl.proc.kill()
            sitl.proc.wait(timeout=timeout_s)
    return sitl.proc.returncode


def wait_listening(sitl: SitlInstance, timeout_s: float = 10.0) -> None:
    """Until the instance says it listens on its SERIAL0 port (bounded; raises TimeoutError,
    or RuntimeError if it exited or the port was taken). Its own output is read, not the
    port: connecting would start its boot, and another program may hold the port."""
    out = sitl.directory / "sitl.out"
    ok, taken = f"bind port {sitl.port} for SERIAL0", "bind failed"
    deadline = time.monotonic() + timeout_s
    for _ in range(int(timeout_s / 0.05) + 1):
        text = out.read_text(encoding="utf-8", errors="replace") if out.exists() else ""
        if taken in text:
            raise RuntimeError(f"sitl {sitl.instance}: port taken ({out})")
        if sitl.proc.poll() is not None:
            raise RuntimeError(f"sitl {sitl.instance} exited ({sitl.proc.returncode}); see {out}")
        if ok in text:
            return
        if time.monotonic() > deadline:
            break
        time.sleep(0.05)
    raise TimeoutError(f"sitl {sitl.instance}: tcp {sitl.port} not listening in {timeout_s} s")


def _bound_ports() -> set[int]:
    """Local ports bound on this machine (TCP and UDP, IPv4 and IPv6), from /proc/net."""
    ports: set[int] = set()
    for name in ("tcp", "udp", "tcp6", "udp6"):
        try:
            lines = Path(f"/proc/net/{name}").read_text(encoding="ascii").splitlines()[1:]
        except OSError:
            continue
        ports.update(int(ln.split()[1].rsplit(":", 1)[1], 16) for ln in lines if ln.strip())
    return ports


def instance_ports(instance: int) -> tuple[int, ...]:
    """The ports instance N binds: SERIAL0-2 (5760-5763 + 10 N), RC in (5501 + 10 N), the
    IR-lock (9005 + 10 N)."""
    off = SPACING * instance
    return (*(BASE_PORT + off + k for k in range(4)), 5501 + off, 9005 + off)


def instances_free(first: int, n: int) -> bool:
    """Are instances ``first .. first+n-1`` within 0..99 with none of their ports bound?"""
    if first < 0 or first + n - 1 > 99 or n < 1:
        return False
    bound = _bound_ports()
    return all(not bound.intersection(instance_ports(i)) for i in range(first, first + n))


def free_instances(n: int, first: int = 20, last: int = 99) -> list[int]:
    """``n`` consecutive instance numbers in ``first..last`` none of whose ports is bound now
    (ValueError if there are none)."""
    if not 1 <= n <= last - first + 1:
        raise ValueError(f"sitl: {n} instances outside 1..{last - first + 1}")
    bound = _bound_ports()
    for start in range(first, last - n + 2):
        if all(not bound.intersection(instance_ports(i)) for i in range(start, start + n)):
            return list(range(start, start + n))
    raise ValueError(f"sitl: no {n} free consecutive instances in {first}..{last}")
