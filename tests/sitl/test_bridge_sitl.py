"""The bridge against a real ArduCopter SITL (the binary in ``RDV_ARDUCOPTER``; skipped without
it). Each test boots a fresh instance in its own directory on a free instance number, starts
the bridge as its own process (tests/sitl/sitl_bridge.py) at the same moment, and watches the
vehicle on its second serial port (SERIAL1, no heartbeat of its own: the GCS failsafe only
counts the bridge's). Wall-clock, speedup 1: the EKF alone takes ≈ 41 s.

The default run keeps the fresh start (≈ 50 s); the late setpoints, the two kills and the
dead follower are ``slow`` too.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from support import arducopter_binary as _binary

from bridge.mavlink.connection import mavlink2, open_mavlink2
from bridge.sitl import SitlInstance, free_instances, start_sitl, stop_sitl, wait_listening

HELPER = Path(__file__).with_name("sitl_bridge.py")
TARGET_ENU = (0.0, 0.0, 3.0)
#: the failsafe parameters docs/BRIDGE.md gives: GCS failsafe RTL, also from BRAKE
FAILSAFE = {"FS_GCS_ENABLE": 1, "FS_OPTIONS": 0}
GCS_TIMEOUT_S = 5.0  # FS_GCS_TIMEOUT's default
RTL, LAND, BRAKE, GUIDED = 6, 9, 17, 4
_TRANSITION = re.compile(r"^(\d+\.\d+) bridge\.startup f1/sysid1: (\w+) -> (\w+)")


@dataclass
class Watch:
    """The vehicle as SERIAL1 shows it: (wall time, mode, armed) per heartbeat, altitude."""

    conn: Any
    beats: list[tuple[float, int, bool]] = field(default_factory=list)
    texts: list[tuple[float, str]] = field(default_factory=list)
    alt_m: float | None = None

    def poll(self, seconds: float) -> None:
        end = time.time() + seconds
        for _ in range(100_000):
            left = end - time.time()
            if left <= 0:
                return
            msg = self.conn.recv_match(blocking=True, timeout=min(left, 0.1))
            if msg is None or msg.get_srcSystem() != 1:
                continue
            mtype = msg.get_type()
            if mtype == "HEARTBEAT" and msg.type != mavlink2.MAV_TYPE_GCS:
                armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
                self.beats.append((time.time(), int(msg.custom_mode), armed))
            elif mtype == "LOCAL_POSITION_NED":
                self.alt_m = -float(msg.z)
            elif mtype == "STATUSTEXT":
                self.texts.append((time.time(), str(msg.text)))

    @property
    def mode(self) -> int | None:
        return self.beats[-1][1] if self.beats else None


@dataclass
class Rig:
    sitl: SitlInstance
    bridge: subprocess.Popen
    log: Path
    started: float
    watch: Watch

    def transitions(self) -> list[tuple[float, str]]:
        """(seconds after the bridge started, state entered), from the bridge's log."""
        text = self.log.read_text(encoding="utf-8", errors="replace")
        return [(float(m.group(1)) - self.started, m.group(3))
                for m in map(_TRANSITION.match, text.splitlines()) if m]

    def wait_state(self, state: str, timeout_s: float, skip: int = 0) -> float:
        """Seconds after start at which the bridge entered ``state`` (fails on FAILED), the
        first ``skip`` transitions left out."""
        end = time.time() + timeout_s
        for _ in range(10_000):
            seen = self.transitions()[skip:]
            assert "FAILED" not in [s for _, s in seen], seen
            hit = [t for t, s in seen if s == state]
            if hit:
                return hit[0]
            if time.time() > end or self.bridge.poll() is not None:
                break
            self.watch.poll(0.2)
        raise AssertionError(f"no {state} in {timeout_s} s: {self.transitions()}")

    def wait_alt(self, alt_m: float, timeout_s: float) -> None:
        end = time.time() + timeout_s
        for _ in range(10_000):
            if self.watch.alt_m is not None and self.watch.alt_m >= alt_m:
                return
            assert time.time() < end, f"altitude {self.watch.alt_m} < {alt_m}"
            self.watch.poll(0.2)


def _monitor(sitl: SitlInstance) -> Watch:
    """SERIAL1 (opens once SERIAL0 has a client), asked for LOCAL_POSITION_NED at 5 Hz."""
    conn = open_mavlink2(f"tcp:127.0.0.1:{sitl.port + 2}", 250, 191, robust=True,
                         retries=50)
    for mid in (mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,):
        conn.mav.command_long_send(1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mid,
                                   200_000, 0, 0, 0, 0, 0)
    return Watch(conn)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5.0)


@contextmanager
def rig(tmp_path: Path, params: dict[str, float] | None = None,
        start_after_s: float = 0.0, sets: tuple[str, ...] = ()) -> Iterator[Rig]:
    """A fresh SITL and the bridge started at the same moment; both stopped by PID."""
    binary = _binary()
    instance = free_instances(1, first=30)[0]
    sitl = start_sitl(binary, instance, tmp_path / f"sitl{instance}", params=params, sysid=1)
    bridge = None
    try:
        wait_listening(sitl)
        log = tmp_path / "bridge.log"
        with log.open("wb") as err:
            bridge = subprocess.Popen(
                [sys.executable, str(HELPER), sitl.url, "--target",
                 *map(str, TARGET_ENU), "--start-after", str(start_after_s),
                 *(a for kv in sets for a in ("--set", kv))],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
        started = time.time()
        r = Rig(sitl, bridge, log, started, _monitor(sitl))
        try:
            yield r
        finally:
            r.watch.conn.close()
            bridge, sitl = r.bridge, r.sitl  # a test may have started others
    finally:
        if bridge is not None:
            _stop(bridge)
        stop_sitl(sitl)


def test_fresh_sitl_streams_once_its_ekf_is_ready(tmp_path: Path) -> None:
    with rig(tmp_path) as r:
        t_stream = r.wait_state("STREAMING", 90.0)
        r.wait_alt(0.9 * TARGET_ENU[2], 20.0)
        seen = r.transitions()
        ready = next(t for t, s in seen if s == "WAIT_SETPOINT")
        print(f"fresh start: ready {ready:.1f} s, STREAMING {t_stream:.1f} s, "
              f"transitions {seen}")
        assert ready >= 35.0  # the EKF's GPS, not GPS_GLOBAL_ORIGIN (≈ 20 s)
        assert "BACKOFF" not in [s for _, s in seen]  # no ARM sent before it could arm
        texts = [t for _, t in r.watch.texts]
        assert not any("Need Position" in t for t in texts), texts


@pytest.mark.slow
def test_late_setpoints_wait_unarmed_then_fly(tmp_path: Path) -> None:
    late = 75.0  # ≈ 33 s after the EKF is ready
    with rig(tmp_path, start_after_s=late) as r:
        t_stream = r.wait_state("STREAMING", late + 40.0)
        r.wait_alt(0.9 * TARGET_ENU[2], 20.0)
        seen = r.transitions()
        arm = next(t for t, s in seen if s == "ARM")
        print(f"late setpoints: ARM {arm:.1f} s, STREAMING {t_stream:.1f} s, {seen}")
        assert arm >= late
        assert not any(a for t, _, a in r.watch.beats if t - r.started < late - 1.0)


def _wait_mode(r: Rig, modes: tuple[int, ...], since: float, timeout_s: float) -> float:
    """Wall time of the first heartbeat after ``since`` in one of ``modes`` (bounded)."""
    for _ in range(int(timeout_s / 0.1) + 1):
        hit = [t for t, mode, _ in r.watch.beats if t >= since and mode in modes]
        if hit:
            return hit[0]
        if time.time() - since > timeout_s:
            break
        r.watch.poll(0.1)
    raise AssertionError(f"no mode {modes} in {timeout_s} s: {r.watch.beats[-5:]}")


@pytest.mark.slow
def test_a_dead_follower_brakes_then_lands(tmp_path: Path) -> None:
    with rig(tmp_path, sets=("bridge.stale_land_s=5",)) as r:
        r.wait_state("STREAMING", 90.0)
        r.wait_alt(0.9 * TARGET_ENU[2], 20.0)
        r.bridge.send_signal(signal.SIGUSR1)  # the follower's setpoints stop
        silent = time.time()
        brake = _wait_mode(r, (BRAKE,), silent, 5.0)
        land = _wait_mode(r, (LAND,), brake, 10.0)
        print(f"dead follower: BRAKE {brake - silent:.2f} s after it was silenced, LAND "
              f"{land - brake:.2f} s after BRAKE")
        assert brake - silent <= 0.5 + 0.2 + 1.0  # stale_s, a poll, one heartbeat
        assert 4.0 <= land - brake <= 5.0 + 1.5


@pytest.mark.slow
def test_a_bridge_restarted_over_a_hovering_vehicle_streams_at_once(tmp_path: Path) -> None:
    with rig(tmp_path) as r:  # no GCS failsafe: the vehicle hovers in GUIDED meanwhile
        r.wait_state("STREAMING", 90.0)
        r.wait_alt(0.9 * TARGET_ENU[2], 20.0)
        r.bridge.send_signal(signal.SIGKILL)
        r.bridge.wait(timeout=5.0)
        before = len(r.transitions())
        with r.log.open("ab") as err:
            r.bridge = subprocess.Popen(
                [sys.executable, str(HELPER), r.sitl.url, "--target", *map(str, TARGET_ENU)],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err)
        restarted = time.time() - r.started
        t_stream = r.wait_state("STREAMING", 30.0, skip=before)
        again = [s for _, s in r.transitions()[before:]]
        print(f"restarted bridge: STREAMING {t_stream - restarted:.2f} s after, {again}")
        assert "ARM" not in again and "TAKEOFF" not in again


@pytest.mark.slow
def test_a_restarted_sitl_is_connected_again_and_flown_again(tmp_path: Path) -> None:
    """The vehicle closes the TCP link (its SITL stops) and the same instance boots again on
    the same port: the bridge connects again, sees the new vehicle disarmed, waits for its
    EKF as on a fresh start, arms on the fresh setpoints and streams; never FAILED."""
    with rig(tmp_path) as r:
        r.wait_state("STREAMING", 90.0)
        r.wait_alt(0.9 * TARGET_ENU[2], 20.0)
        r.watch.conn.close()
        stop_sitl(r.sitl)
        down = time.time() - r.started
        before = len(r.transitions())
        r.sitl = start_sitl(_binary(), r.sitl.instance, tmp_path / "sitl_again", sysid=1)
        wait_listening(r.sitl)
        r.watch = _monitor(r.sitl)
        t_stream = r.wait_state("STREAMING", 150.0, skip=before)
        r.wait_alt(0.9 * TARGET_ENU[2], 30.0)
        again = [s for _, s in r.transitions()[before:]]
        log = r.log.read_text(encoding="utf-8", errors="replace")
        print(f"SITL restarted: STREAMING again {t_stream - down:.1f} s after it stopped, "
              f"{again}")
        assert "connected again" in log
        # the new vehicle from its first heartbeat (its streams asked for again) and its EKF
        assert again[:2] == ["WAIT_HEARTBEAT", "WAIT_READY"] and "ARM" in again, again


def _kill_and_time_failsafe(r: Rig) -> float:
    """SIGKILL the bridge; seconds until the vehicle reports RTL or LAND (bounded)."""
    r.bridge.send_signal(signal.SIGKILL)
    killed = time.time()
    r.bridge.wait(timeout=5.0)
    for _ in range(200):
        r.watch.poll(0.1)
        hit = [t for t, mode, _ in r.watch.beats if t >= killed and mode in (RTL, LAND)]
        if hit:
            return hit[0] - killed
        if time.time() - killed > GCS_TIMEOUT_S + 5.0:
            break
    raise AssertionError(f"no RTL/LAND after the kill: modes {r.watch.beats[-5:]}")


@pytest.mark.slow
def test_bridge_killed_while_streaming_ends_in_rtl(tmp_path: Path) -> None:
    with rig(tmp_path, params=FAILSAFE) as r:
        r.wait_state("STREAMING", 90.0)
        r.wait_alt(0.9 * TARGET_ENU[2], 20.0)
        assert r.watch.mode == GUIDED
        delay = _kill_and_time_failsafe(r)
        print(f"killed while streaming: RTL/LAND after {delay:.2f} s")
        assert delay <= GCS_TIMEOUT_S + 1.0


@pytest.mark.slow
def test_bridge_killed_while_braking_ends_in_rtl(tmp_path: Path) -> None:
    with rig(tmp_path, params=FAILSAFE) as r:
        r.wait_state("STREAMING", 90.0)
        r.wait_alt(0.9 * TARGET_ENU[2], 20.0)
        r.bridge.send_signal(signal.SIGUSR1)  # the follower dies: stale -> BRAKE
        for _ in range(50):
            r.watch.poll(0.2)
            if r.watch.mode == BRAKE:
                break
        assert r.watch.mode == BRAKE, r.watch.beats[-3:]
        delay = _kill_and_time_failsafe(r)
        print(f"killed while braking: RTL/LAND after {delay:.2f} s")
        assert delay <= GCS_TIMEOUT_S + 1.0
