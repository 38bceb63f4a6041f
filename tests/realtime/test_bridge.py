"""Integration tests of the MAVLink bridge: real Zenoh sessions on loopback (multicast scouting
off) and fake ArduCopter-like vehicles written here with pymavlink on 127.0.0.1."""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import msgpack
import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("pymavlink")

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from support import RecordingBus

from agents import wire
from agents.bus import ZenohBus, free_port, key_matches, loopback_peer
from agents.config import BridgeCfg
from agents.layout import QATT, QPOS, QVEL
from agents.runtime.security import access_control, may_put
from bridge.daemon import run_bridge
from bridge.link import VehicleLink
from bridge.mavlink.modes import arducopter_mode_number

RUN = "tb"
KEY = bytes(range(32))
POISON_X = 777.0  # a setpoint x that must never reach a vehicle


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class FakeVehicle:
    """An ArduCopter-like MAVLink endpoint on ``udpin:127.0.0.1:port`` (its own thread):
    HEARTBEAT at 10 Hz with ArduCopter custom modes, LOCAL_POSITION_NED and ATTITUDE at 20 Hz,
    COMMAND_LONG (DO_SET_MODE, ARM, TAKEOFF) answered with COMMAND_ACK, SET_MODE obeyed, every
    SET_POSITION_TARGET_LOCAL_NED recorded with its arrival time."""

    POS_NED = (4.0, 3.0, -2.0)
    VEL_NED = (0.5, -0.25, 0.1)
    ATT = (0.1, -0.05, 0.4)

    SCHEME = "udpin"

    def __init__(self, sysid: int, key: bytes | None = None) -> None:
        self.port = self._free_port()
        self.sysid = sysid
        self.key = key
        self.conn: Any = self._listen()
        self.custom_mode = arducopter_mode_number("STABILIZE")
        self.armed = False
        self.z = 0.0
        self.lock = threading.Lock()
        self.targets: list[tuple[float, Any]] = []
        self.commands: list[int] = []
        self.gcs_heartbeats = 0
        self.signed: list[bool] = []
        self.sending = threading.Event()
        self.sending.set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    @staticmethod
    def _free_port() -> int:
        return _free_udp_port()

    def _listen(self) -> Any:
        conn = mavutil.mavlink_connection(f"{self.SCHEME}:127.0.0.1:{self.port}",
                                          source_system=self.sysid, source_component=1)
        mav = mavlink2.MAVLink(conn, srcSystem=self.sysid, srcComponent=1)
        mav.robust_parsing = True
        conn.mav = mav
        conn.WIRE_PROTOCOL_VERSION = "2.0"
        conn.first_byte = False
        if self.key is not None:  # sign outgoing; accept unsigned so the test can see them
            conn.setup_signing(self.key, sign_outgoing=True,
                               allow_unsigned_callback=lambda *_: True, link_id=7)
        return conn

    @property
    def url(self) -> str:
        return f"udpout:127.0.0.1:{self.port}"

    def bridge_addr(self) -> Any:
        clients = list(getattr(self.conn, "clients", ()))
        return clients[0] if clients else None

    def _ack(self, cmd: int, result: int = mavlink2.MAV_RESULT_ACCEPTED) -> None:
        self.conn.mav.command_ack_send(cmd, result)

    def _on(self, msg: Any, now: float) -> None:
        t = msg.get_type()
        if t == "BAD_DATA":
            return
        with self.lock:
            self.signed.append(msg.get_signed())
        if t == "HEARTBEAT" and msg.get_srcSystem() == 255 and msg.type == 6:
            with self.lock:
                self.gcs_heartbeats += 1
        elif t == "SET_POSITION_TARGET_LOCAL_NED":
            with self.lock:
                self.targets.append((now, msg))
        elif t == "COMMAND_LONG":
            with self.lock:
                self.commands.append(int(msg.command))
            if msg.command == mavlink2.MAV_CMD_DO_SET_MODE:
                self.custom_mode = int(msg.param2)
                self._ack(msg.command)
            elif msg.command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = msg.param1 == 1.0
                self._ack(msg.command)
            elif msg.command == mavlink2.MAV_CMD_NAV_TAKEOFF:
                self.z = -float(msg.param7)  # climbs at once
                self._ack(msg.command)
            else:
                self._ack(msg.command, mavlink2.MAV_RESULT_UNSUPPORTED)
        elif t == "SET_MODE":
            self.custom_mode = int(msg.custom_mode)

    def _serve(self) -> None:
        t0 = time.monotonic()
        next_hb = next_tel = t0
        while not self._stop.is_set():
            now = time.monotonic()
            if not self._link_up(now):
                self._stop.wait(0.002)
                continue
            while (msg := self.conn.recv_msg()) is not None:
                self._on(msg, time.monotonic())
            if self.sending.is_set() and self.bridge_addr() is not None:
                ms = int((now - t0) * 1000)
                if now >= next_hb:
                    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                        mavlink2.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                    self.conn.mav.heartbeat_send(
                        mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                        base, self.custom_mode, mavlink2.MAV_STATE_ACTIVE)
                    self.conn.mav.sys_status_send(0, 0, 0, 500, 12000, -1, 90, 0, 0, 0, 0,
                                                  0, 0)
                    next_hb += 0.1
                if now >= next_tel:
                    x, y, _ = self.POS_NED
                    self.conn.mav.local_position_ned_send(ms, x, y, self.z, *self.VEL_NED)
                    self.conn.mav.attitude_send(ms, *self.ATT, 0.0, 0.0, 0.0)
                    next_tel += 0.05
            self._stop.wait(0.002)

    def _link_up(self, _now: float) -> bool:
        """Whether the link is up (this thread's own: a subclass may take it down)."""
        return True

    def targets_between(self, t0: float, t1: float) -> list[Any]:
        with self.lock:
            return [m for t, m in self.targets if t0 <= t < t1]

    def last_target_time(self) -> float | None:
        with self.lock:
            return self.targets[-1][0] if self.targets else None

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.conn.close()


@contextmanager
def _buses() -> Iterator[tuple[ZenohBus, ZenohBus]]:
    """(agents' bus, bridge's bus): two peer sessions on loopback."""
    port = free_port()
    a = ZenohBus(loopback_peer(port))
    try:
        b = ZenohBus(loopback_peer(None, [port]))
        try:
            yield a, b
        finally:
            b.close()
    finally:
        a.close()


class Bridge:
    """run_bridge in a thread; ``stop()`` returns its stats."""

    def __init__(self, settings: BridgeCfg, bus: ZenohBus, agents: list[str]) -> None:
        self.stop_ev = threading.Event()
        self.stats: dict[str, Any] = {}
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(settings, bus, agents),
                                       daemon=True)
        self.thread.start()

    def _run(self, settings: BridgeCfg, bus: ZenohBus, agents: list[str]) -> None:
        try:
            self.stats = run_bridge(settings, bus, RUN, agents, self.stop_ev)
        except BaseException as err:
            self.error = err

    def stop(self) -> dict[str, Any]:
        self.stop_ev.set()
        self.thread.join(10.0)
        assert not self.thread.is_alive(), "bridge did not stop"
        assert self.error is None, repr(self.error)
        return self.stats


class Follower:
    """Publishes a follower's setpoints at 5 Hz (its own thread) and records put times."""

    def __init__(self, bus: ZenohBus, name: str, z: float = 2.0) -> None:
        self.bus, self.name, self.z = bus, name, z
        self.key = wire.key_setpoint(RUN, name)
        self.seq = 0
        self.put_times: dict[float, float] = {}  # pos x -> put time
        self.last_put = 0.0
        self.on = threading.Event()
        self.on.set()
        self._stop = threading.Event()
        self.lock = threading.Lock()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def setpoint(self, step: int) -> wire.Setpoint:
        x = round(10.0 + 0.01 * step, 6)
        h = wire.Header(self.name, self.seq, step, step * 0.2)
        return wire.Setpoint(h, np.array([x, -2.0, self.z]), np.array([0.5, 0.25, -0.1]),
                             np.array([0.01, 0.02, 0.03]), 0.3)

    def put(self, payload: bytes) -> None:
        with self.lock:
            self.bus.put(self.key, payload)

    def put_old_step(self) -> None:
        """A well-formed setpoint with the next seq but step 0: dropped as stale."""
        with self.lock:
            self.bus.put(self.key, _raw_setpoint(self.name, self.seq, 0, [POISON_X, 0, 0]))
            self.seq += 1

    def _serve(self) -> None:
        step = 0
        while not self._stop.is_set():
            if self.on.is_set():
                with self.lock:
                    sp = self.setpoint(step)
                    t = time.monotonic()
                    self.bus.put(self.key, wire.encode(sp))
                    self.put_times[float(sp.pos_m[0])] = t
                    self.last_put = t
                    self.seq += 1
                step += 1
            self._stop.wait(0.2)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


def _raw_setpoint(sender: str, seq: int, step: int, pos: list[float]) -> bytes:
    """A setpoint payload built without wire.encode's validation (to send bad values)."""
    arr = lambda v: {"shape": [3], "data": np.asarray(v, "<f8").tobytes()}  # noqa: E731
    return msgpack.packb({"k": "setpoint", "h": [wire.SCHEMA_VERSION, sender, seq, step, 0.0],
                          "pos_m": arr(pos), "vel_mps": arr([0, 0, 0]), "acc_mps2": arr([0, 0, 0]),
                          "yaw_rad": 0.0}, use_bin_type=True)


def _wait(cond, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.01)


def _put_bad_setpoints(abus: ZenohBus, f1: Follower) -> None:
    """Bad setpoints on f1's key: each must be dropped and counted by its reason."""
    f1.put(b"\x93not msgpack")
    f1.put(_raw_setpoint("f2", 10**6, 10**6, [POISON_X, 0, 0]))   # wrong sender
    f1.put(_raw_setpoint("f1", 10**6, 10**6, [POISON_X, math.nan, 0]))  # non-finite
    f1.put(_raw_setpoint("f1", 10**6, 10**6, [POISON_X, math.inf, 0]))
    f1.put(_raw_setpoint("f1", 0, 0, [POISON_X, 0, 0]))  # replayed seq
    f1.put_old_step()  # seq fine, step older than the last one
    abus.put(wire.key_setpoint(RUN, "f1"), wire.encode(wire.Trajectory(
        wire.Header("f1", 10**6, 0, 0.0), "follower", np.zeros((3, 9)))))  # wrong kind


def _check_stream(v: FakeVehicle, f: Follower, rate_hz: float, t0: float, t1: float) -> None:
    """The rate over [t0, t1] and the conversion of the last target of that window."""
    window = v.targets_between(t0, t1)
    rate = len(window) / (t1 - t0)
    assert 0.8 * rate_hz <= rate <= 1.2 * rate_hz, f"sysid {v.sysid}: {rate:.1f} Hz"
    m = window[-1]
    assert m.coordinate_frame == 1 and m.type_mask == 0x0800
    assert m.target_system == v.sysid
    assert 10.0 <= m.y < 11.0  # x_enu -> y_ned
    assert (m.x, m.z) == pytest.approx((-2.0, -f.z))
    assert (m.vx, m.vy, m.vz) == pytest.approx((0.25, 0.5, 0.1))
    assert (m.afx, m.afy, m.afz) == pytest.approx((0.02, 0.01, -0.03))
    assert m.yaw == pytest.approx(math.pi / 2 - 0.3, abs=1e-6)


def _latencies(v: FakeVehicle, f: Follower, t0: float) -> list[float]:
    """Zenoh put -> MAVLink arrival of each new setpoint put after t0 (its first arrival)."""
    lat = []
    with v.lock:
        seen: set[float] = set()
        for t, m in v.targets:
            y = round(float(m.y), 4)
            if y not in seen and f.put_times.get(y, -1.0) >= t0:  # while streaming
                seen.add(y)
                lat.append(t - f.put_times[y])
    return lat


def _check_telemetry(telem: list[tuple[str, Any]]) -> None:
    """f1's latest telemetry: the fake vehicle's NED state in the project's ENU layout."""
    msg = next(m for k, m in reversed(telem) if k.endswith("/f1"))
    assert isinstance(msg, wire.Telemetry) and msg.header.sender == wire.BRIDGE
    x, y, _ = FakeVehicle.POS_NED
    assert np.allclose(msg.state[QPOS], [y, x, 2.0])  # took off to the setpoint height
    vx, vy, vz = FakeVehicle.VEL_NED
    assert np.allclose(msg.state[QVEL], [vy, vx, -vz])
    roll, pitch, yaw = FakeVehicle.ATT
    assert np.allclose(msg.state[QATT], [roll, -pitch, math.pi / 2 - yaw])
    assert msg.armed == 1 and msg.mode == "GUIDED" and msg.vehicle_time_s > 0


def _check_stats(stats: dict[str, Any]) -> None:
    s1, s2 = stats["vehicles"]["f1"], stats["vehicles"]["f2"]
    r = s1["rejects"]
    assert r["malformed"] >= 1 and r["sender"] == 1 and r["nonfinite"] == 2
    assert r["replay"] == 1 and r["kind"] == 1 and r["stale"] == 1
    assert s1["stale_dropped"] == 1
    assert s1["state"] == s2["state"] == "STREAMING"
    assert s1["transitions"] == ["SET_MODE", "ARM", "TAKEOFF", "CLIMB", "STREAMING"]
    assert s2["stale_events"] == 1 and s1["stale_events"] == 0
    assert s1["setpoints_forwarded"] > s1["setpoints_received"]
    assert s1["mavlink_sent"]["HEARTBEAT"] >= 3
    # the fake vehicle streams at 20 Hz: its newest sample is a few periods old at most
    assert s1["telemetry_published"] > 10 and s1["last_telemetry_age_s"] < 20 / 20.0


def test_stream_staleness_rejects_and_telemetry() -> None:
    vehicles = [FakeVehicle(1), FakeVehicle(2)]
    followers: list[Follower] = []
    telem: list[tuple[str, Any]] = []
    info: list[str] = []
    try:
        with _buses() as (abus, bbus):
            def on_tel(key: str, payload: bytes) -> None:
                telem.append((key, wire.decode_for_key(key, payload)))

            abus.subscribe(f"rdv/{RUN}/telemetry/*", on_tel)
            abus.subscribe(wire.key_mavlink(RUN, "f1", "COMMAND_ACK"), lambda k, p: info.append(k))
            settings = BridgeCfg(vehicles=[v.url for v in vehicles], rate_hz=20.0,
                                 stale_s=0.5, ack_timeout_s=0.5)
            bridge = Bridge(settings, bbus, ["f1", "f2"])
            followers = [Follower(abus, "f1"), Follower(abus, "f2", z=3.0)]
            for v in vehicles:
                _wait(lambda v=v: len(v.targets) >= 5, 8.0, f"setpoints at sysid {v.sysid}")
            f1 = followers[0]
            _put_bad_setpoints(abus, f1)
            # -- rate and conversion over a 1.5 s window, both vehicles
            t0 = time.monotonic()
            time.sleep(1.5)
            t1 = time.monotonic()
            for v, f in zip(vehicles, followers, strict=True):
                _check_stream(v, f, settings.rate_hz, t0, t1)
            lat = _latencies(vehicles[0], f1, t0)
            assert lat and float(np.median(lat)) < 0.02, lat
            # -- stop f2: its vehicle stops getting setpoints within stale_s + 0.2 s
            followers[1].on.clear()
            time.sleep(0.25)  # let a put in flight land
            last_put = followers[1].last_put
            time.sleep(1.2)
            t_last = vehicles[1].last_target_time()
            assert t_last is not None and t_last <= last_put + 0.5 + 0.2, t_last - last_put
            cutoff = t_last - last_put
            t2 = time.monotonic()
            assert len(vehicles[0].targets_between(t2 - 0.5, t2)) >= 8  # f1 keeps flowing
            # -- telemetry on Zenoh
            _wait(lambda: any(k.endswith("/f2") for k, _ in telem), 3.0, "f2 telemetry")
            _check_telemetry(telem)
            assert info, "COMMAND_ACK not republished"
            stats = bridge.stop()
    finally:
        for f in followers:
            f.close()
        for v in vehicles:
            v.close()
    for v in vehicles:
        assert v.gcs_heartbeats >= 3  # 1 Hz GCS heartbeat, sysid 255, MAV_TYPE_GCS
        assert all(m.y != POISON_X and all(math.isfinite(getattr(m, a)) for a in "xyz")
                   for _, m in v.targets)
    _check_stats(stats)
    s1 = stats["vehicles"]["f1"]
    ms = 1e3 * np.asarray(lat)
    print(f"\nlatency put->vehicle ms: median {np.median(ms):.2f} "
          f"p99 {np.percentile(ms, 99):.2f} max {ms.max():.2f} (n={len(ms)})")
    print(f"last setpoint sent {cutoff:.3f} s after the follower's last put (stale_s 0.5)")
    print("bridge arrival->send ms:", s1["latency_ms"])
    print("send interval ms:", s1["send_interval_ms"])


def _signed_packet(key: bytes, msg: Any, sysid: int, link_id: int, stamp: int) -> bytes:
    """``msg`` packed by sysid/comp 1, signed with ``key`` at ``stamp`` (10 us units)."""
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = stamp
    return bytes(msg.pack(mav))


def test_forged_timestamp_does_not_block_the_real_stream() -> None:
    """A packet with a huge timestamp and a wrong signature: stock pymavlink 2.4.50 stores the
    timestamp first (the real stream is then rejected as old); our link does not."""
    now = int((time.time() - 1420070400) * 1e5)
    hb = mavlink2.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)
    forged = _signed_packet(bytes(32), hb, 1, 7, now + 10**12)
    real = [_signed_packet(KEY, hb, 1, 7, now + i) for i in range(1, 4)]

    stock = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    stock.signing.secret_key = KEY
    stock.signing.timestamp = now
    stock.robust_parsing = True
    got = [m.get_type() for m in stock.parse_buffer(forged + b"".join(real)) or []]
    assert got.count("HEARTBEAT") == 0  # the weakness: the real packets are blocked

    link = VehicleLink(f"udpin:127.0.0.1:{_free_udp_port()}", 1, signing_key=KEY)
    try:
        link.conn.mav.signing.timestamp = now
        msgs = link.conn.mav.parse_buffer(forged + b"".join(real)) or []
        assert [m.get_type() for m in msgs].count("HEARTBEAT") == 3
        assert link.rejects["badsig"] == 1 and link.rejects["old_timestamp"] == 0
        replay = link.conn.mav.parse_buffer(real[0]) or []
        assert [m.get_type() for m in replay] == ["BAD_DATA"]
        assert link.rejects["old_timestamp"] == 1
    finally:
        link.close()


def test_signing_end_to_end(tmp_path) -> None:
    vehicle = FakeVehicle(1, key=KEY)
    follower = None
    telem: list[float] = []
    xs: list[float] = []

    def on_tel(key: str, payload: bytes) -> None:
        msg = wire.decode_for_key(key, payload)
        xs.append(float(msg.state[0]))
        telem.append(time.monotonic())

    try:
        with _buses() as (abus, bbus):
            abus.subscribe(wire.key_telemetry(RUN, "f1"), on_tel)
            key_file = tmp_path / "mav.key"
            key_file.write_bytes(KEY)
            settings = BridgeCfg(vehicles=[vehicle.url], signing_key_file=str(key_file),
                                      takeoff=False, ack_timeout_s=0.5)
            bridge = Bridge(settings, bbus, ["f1"])
            follower = Follower(abus, "f1")
            _wait(lambda: len(vehicle.targets) >= 5, 8.0, "signed setpoints")
            with vehicle.lock:
                assert vehicle.signed and all(vehicle.signed), "bridge sent unsigned packets"
            addr = vehicle.bridge_addr()
            assert addr is not None
            now = int((time.time() - 1420070400) * 1e5)
            lpn = mavlink2.MAVLink_local_position_ned_message(1, 99.0, 99.0, -99.0, 0, 0, 0)
            unsigned = bytes(lpn.pack(mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)))
            forged = _signed_packet(bytes(32), lpn, 1, 7, now + 10**12)
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as inj:
                for _ in range(3):
                    inj.sendto(unsigned, addr)
                    inj.sendto(forged, addr)
            t_inj = time.monotonic()
            _wait(lambda: sum(t > t_inj + 0.5 for t in telem) >= 3, 5.0,
                  "telemetry after the injection")
            stats = bridge.stop()
    finally:
        if follower is not None:
            follower.close()
        vehicle.close()
    lr = stats["vehicles"]["f1"]["link_rejects"]
    assert lr["unsigned"] == 3 and lr["badsig"] == 3 and lr["old_timestamp"] == 0, lr
    assert stats["signing"] and stats["vehicles"]["f1"]["state"] == "STREAMING"
    assert xs and all(x == FakeVehicle.POS_NED[1] for x in xs)  # no injected value published



def test_cli_daemon_stops_cleanly_on_sigterm(tmp_path) -> None:
    """`python -m bridge` (what `rdv bridge` runs) as a client of a router session here."""
    import json
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    from agents.bus import BusConfig

    port = free_port()
    vehicle = FakeVehicle(1)
    stats_file = tmp_path / "stats.json"
    proc = None
    follower = None
    telem: list[str] = []
    try:
        with ZenohBus(BusConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",))) as router:
            router.subscribe(wire.key_telemetry(RUN, "f1"), lambda k, p: telem.append(k))
            env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
            proc = subprocess.Popen(
                [sys.executable, "-m", "bridge", "--run-id", RUN, "--router-port", str(port),
                 "--vehicles", vehicle.url, "--no-takeoff", "--stats", str(stats_file)],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            follower = Follower(router, "f1")
            _wait(lambda: len(vehicle.targets) >= 5 and len(telem) >= 3, 15.0,
                  "setpoints and telemetry through the daemon")
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=10.0)
            err = proc.stderr.read().decode() if proc.stderr else ""
            assert rc == 0, err[-2000:]
            assert "signal 15: stopping" in err
    finally:
        if follower is not None:
            follower.close()
        if proc is not None and proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5.0)
        if proc is not None and proc.stderr:
            proc.stderr.close()
        vehicle.close()
    stats = json.loads(stats_file.read_text())
    s = stats["vehicles"]["f1"]
    assert s["state"] == "STREAMING" and s["setpoints_forwarded"] >= 5


def test_lockstep_stamps_targets_and_a_dead_controller_is_cut_at_once() -> None:
    """--lockstep: the setpoint's stamp is the target's time_boot_ms (ms) and the bridge's
    token appears only once the link streams; a follower whose liveliness token vanishes
    has its stream stopped at once (well before stale_s)."""
    vehicle = FakeVehicle(1)
    follower: Follower | None = None
    alive: list[bool] = []
    try:
        with _buses() as (abus, bbus):
            abus.watch_liveliness(wire.key_alive(RUN, wire.BRIDGE),
                                  lambda k, up: alive.append(up))
            token = abus.declare_token(wire.key_alive(RUN, "f1"))
            settings = BridgeCfg(vehicles=[vehicle.url], rate_hz=20.0, stale_s=5.0,
                                      ack_timeout_s=0.5, takeoff=False, lockstep=True)
            bridge = Bridge(settings, bbus, ["f1"])
            follower = Follower(abus, "f1")
            _wait(lambda: len(vehicle.targets) >= 5, 8.0, "setpoints at sysid 1")
            assert alive and alive[-1]  # declared once the link streams
            with vehicle.lock:
                _, m = vehicle.targets[-1]
            step = round((float(m.y) - 10.0) / 0.01)  # x_enu -> y_ned encodes the step
            assert m.time_boot_ms == round(step * 0.2 * 1000)
            follower.close()  # no new setpoints; the last one stays fresh for 5 s
            time.sleep(0.3)
            token.undeclare()  # the controller's process is gone
            t_lost = time.monotonic()
            time.sleep(0.6)
            t_last = vehicle.last_target_time()
            stats = bridge.stop()["vehicles"]["f1"]
        assert stats["controller_lost"] == 1
        assert t_last is not None and t_last - t_lost <= 0.1  # two 50 ms stream periods
    finally:
        if follower is not None:
            follower.close()
        vehicle.close()


def test_the_bridge_puts_only_on_the_keys_the_key_space_allots_it() -> None:
    """Streaming to a vehicle, the bridge puts telemetry and the vehicle's republished
    messages, all of which the router's access control (derived from the allotment) lets the
    bridge's certificate put; everything it subscribes to, watches or declares is in its run."""
    vehicle = FakeVehicle(1)
    follower: Follower | None = None
    try:
        with _buses() as (abus, bbus):
            rec = RecordingBus(bbus)
            settings = BridgeCfg(vehicles=[vehicle.url], rate_hz=20.0, stale_s=5.0,
                                 ack_timeout_s=0.5, takeoff=False)
            bridge = Bridge(settings, rec, ["f1"])
            follower = Follower(abus, "f1")
            _wait(lambda: len(vehicle.targets) >= 3
                  and any(k.startswith(wire.key_telemetry(RUN, "f1")) for k in rec.used["put"]),
                  8.0, "setpoints at the vehicle and its telemetry back")
            bridge.stop()
        acl = access_control(1, RUN)
        puts = rec.used["put"] | rec.used["prepare"]
        assert wire.key_telemetry(RUN, "f1") in puts
        assert any(k.startswith(wire.key_mavlink(RUN, "f1", "X")[:-1]) for k in puts), puts
        refused = sorted(k for k in puts if not may_put(acl, wire.BRIDGE, k))
        assert not refused, f"the bridge puts on keys the access control refuses: {refused}"
        for what in ("subscribe", "watch", "token"):
            outside = sorted(k for k in rec.used[what] if not key_matches(wire.run_keys(RUN), k))
            assert not outside, f"the bridge's {what} outside its run: {outside}"
        assert wire.key_setpoint(RUN, "f1") in rec.used["subscribe"]
    finally:
        if follower is not None:
            follower.close()
        vehicle.close()
