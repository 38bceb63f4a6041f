"""A TCP link the vehicle closes is connected again (a SITL or a companion computer that
restarted): real sockets on 127.0.0.1, a fake ArduCopter-like vehicle listening on TCP (from
tests/realtime/test_bridge.py) that hangs up and listens again later, the bridge's link and
its worker through Zenoh peers on loopback (multicast scouting off)."""

from __future__ import annotations

import socket
import threading
import time
from typing import Any

import pytest

pytest.importorskip("zenoh")
pytest.importorskip("pymavlink")

from test_bridge import Bridge, FakeVehicle, Follower, _buses, _wait

from agents.config import BridgeCfg
from bridge.link import VehicleLink


class TcpVehicle(FakeVehicle):
    """The fake vehicle on ``tcpin``: ``hang_up(down_s)`` closes the connection and the
    listening socket; it listens again on the same port ``down_s`` later."""

    SCHEME = "tcpin"

    def __init__(self, sysid: int) -> None:
        self._down_until: float | None = None
        self._hangups = threading.Event()
        self.hung_up = 0
        super().__init__(sysid)

    @staticmethod
    def _free_port() -> int:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            return int(s.getsockname()[1])

    @property
    def url(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    def bridge_addr(self) -> Any:
        return self.conn.port  # the accepted connection, None until one is

    def hang_up(self, down_s: float) -> None:
        self._down_s = down_s
        self._hangups.set()

    def _link_up(self, now: float) -> bool:
        if self._hangups.is_set():
            self._hangups.clear()
            self.conn.close()
            self.hung_up += 1
            self._down_until = now + self._down_s
        if self._down_until is None:
            return True
        if now < self._down_until:
            return False
        self._down_until = None
        self.conn = self._listen()
        return True

    def heartbeats_seen(self) -> int:
        with self.lock:
            return self.gcs_heartbeats


def test_a_closed_tcp_link_is_connected_again_with_its_counters() -> None:
    vehicle = TcpVehicle(1)
    link = None
    try:
        link = VehicleLink(vehicle.url, 1, name="f1")
        got: list[str] = []
        end = time.monotonic() + 5.0
        while "HEARTBEAT" not in got and time.monotonic() < end:
            link.send_heartbeat()
            got += [m.get_type() for m in link.recv_all()]
            time.sleep(0.02)
        assert "HEARTBEAT" in got
        vehicle.hang_up(1.0)
        end = time.monotonic() + 3.0
        while not link.dead and time.monotonic() < end:
            link.recv_all()
            time.sleep(0.01)
        assert link.dead and link.recv_all() == []
        assert not link.reopen()  # nobody listens yet: refused, at once, still dead
        assert link.dead and link.reconnects == 0
        end = time.monotonic() + 5.0
        while not link.reopen() and time.monotonic() < end:
            time.sleep(0.05)
        assert not link.dead and link.reconnects == 1
        seen = vehicle.heartbeats_seen()
        got = []
        end = time.monotonic() + 5.0
        while ("HEARTBEAT" not in got or vehicle.heartbeats_seen() <= seen) \
                and time.monotonic() < end:
            link.send_heartbeat()
            got += [m.get_type() for m in link.recv_all()]
            time.sleep(0.02)
        assert "HEARTBEAT" in got and vehicle.heartbeats_seen() > seen
        assert link.sent["HEARTBEAT"] >= 2  # counted across both connections
    finally:
        if link is not None:
            link.close()
        vehicle.close()


def test_the_bridge_streams_again_after_the_vehicle_hangs_up() -> None:
    """Streaming to the vehicle, the connection drops for 1.5 s: the worker connects again
    within its backoff (0.2 s doubled, at most 1 s) and streams the follower's setpoints."""
    vehicle = TcpVehicle(1)
    follower = None
    try:
        with _buses() as (abus, bbus):
            settings = BridgeCfg(vehicles=[vehicle.url], rate_hz=20.0, stale_s=0.5,
                                 ack_timeout_s=0.5, backoff_s=0.2, backoff_max_s=1.0)
            bridge = Bridge(settings, bbus, ["f1"])
            follower = Follower(abus, "f1")
            _wait(lambda: len(vehicle.targets) >= 5, 10.0, "setpoints before the hang-up")
            vehicle.hang_up(1.5)
            _wait(lambda: vehicle.hung_up == 1, 2.0, "the hang-up")
            down = time.monotonic()
            _wait(lambda: vehicle.last_target_time() is not None
                  and vehicle.last_target_time() > down + 1.5, 6.0, "setpoints after it")
            back = vehicle.last_target_time() - down
            time.sleep(0.5)
            t1 = time.monotonic()
            recent = len(vehicle.targets_between(t1 - 0.5, t1))
            stats = bridge.stop()
    finally:
        if follower is not None:
            follower.close()
        vehicle.close()
    v = stats["vehicles"]["f1"]
    print(f"setpoints again {back:.2f} s after a 1.5 s hang-up; {recent} in the last 0.5 s")
    assert v["link_reconnects"] == 1 and not v["link_dead"]
    # the new connection began from the vehicle's first heartbeat (it may have rebooted)
    states = v["transitions"]
    assert states.count("WAIT_HEARTBEAT") == 1 and states[-1] == "STREAMING", states
    # connected again within a backoff step or two of the vehicle listening (at most 1 s)
    assert 1.5 < back <= 1.5 + 2 * settings.backoff_max_s + 1.0
    assert recent >= 5  # 20 Hz again
