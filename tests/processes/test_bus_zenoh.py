"""Integration tests of ZenohBus: real Zenoh sessions on loopback (no multicast scouting)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest

pytest.importorskip("zenoh")

from agents.bus import (
    BusClosedError,
    BusConfig,
    ZenohBus,
    free_port,
    loopback_peer,
    open_retrying,
)

LEASE_MS = 1000


def _retry_put(bus: ZenohBus, key: str, done: threading.Event, timeout: float = 5.0) -> None:
    """Put on ``key`` until ``done`` is set (the route to the subscriber is established)."""
    deadline = time.monotonic() + timeout
    while not done.is_set() and time.monotonic() < deadline:
        bus.put(key, b"probe")
        done.wait(0.02)
    assert done.is_set(), f"no route for {key} within {timeout} s"


class LiveRecorder:
    """Liveliness callback recording the first time each (key, alive) event is seen."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._events: dict[tuple[str, bool], threading.Event] = {}
        self.stamps: dict[tuple[str, bool], float] = {}

    def event(self, key: str, alive: bool) -> threading.Event:
        with self._lock:
            return self._events.setdefault((key, alive), threading.Event())

    def __call__(self, key: str, alive: bool) -> None:
        with self._lock:
            self.stamps.setdefault((key, alive), time.monotonic())
        self.event(key, alive).set()


def test_peer_burst_in_order() -> None:
    port = free_port()
    with ZenohBus(loopback_peer(port)) as a, ZenohBus(loopback_peer(None, [port])) as b:
        got: list[tuple[str, bytes]] = []
        probe = threading.Event()
        all_in = threading.Event()
        n = 200

        def on(key: str, payload: bytes) -> None:
            if payload == b"probe":
                probe.set()
                return
            got.append((key, payload))
            if len(got) == n:
                all_in.set()

        # the transports a opens and closes meanwhile: a reset would explain a gap
        events: list[str] = []
        a._session.info.declare_transport_events_listener(
            lambda e: events.append(f"{e.kind} {e.transport.zid}"), history=False)
        b.subscribe("rdv/t/**", on)
        # the route is probed through the data publisher itself: a publisher's first samples
        # can be lost while its own routes are set up, and those of another publisher on a
        # key the subscription also matches say nothing of it
        _retry_put(a, "rdv/t/data/a", probe)
        body = os.urandom(2000)
        for i in range(n):
            a.put("rdv/t/data/a", i.to_bytes(4, "big") + body)
        if not all_in.wait(15.0):
            have = {int.from_bytes(p[:4], "big") for _, p in got}
            raise AssertionError(f"received {len(got)}/{n}; missing "
                                 f"{sorted(set(range(n)) - have)[:10]}; transport events "
                                 f"during the test: {events}")
        seqs = [int.from_bytes(p[:4], "big") for _, p in got]
        assert seqs == list(range(n))
        assert all(k == "rdv/t/data/a" and p[4:] == body for k, p in got)


def test_receive_own_false_filters_own_puts() -> None:
    port = free_port()
    cfg_a = loopback_peer(port, receive_own=False)
    with ZenohBus(cfg_a) as a, ZenohBus(loopback_peer(None, [port])) as b:
        got: list[str] = []
        probe = threading.Event()

        def on(key: str, payload: bytes) -> None:
            got.append(key)
            if key == "rdv/t/from_b":
                probe.set()

        a.subscribe("rdv/t/**", on)
        a.put("rdv/t/from_a", b"x")
        _retry_put(b, "rdv/t/from_b", probe)
        assert "rdv/t/from_a" not in got


def test_liveliness_history_undeclare_and_close() -> None:
    port = free_port()
    rec = LiveRecorder()
    a = ZenohBus(loopback_peer(port, lease_ms=LEASE_MS))
    try:
        with ZenohBus(loopback_peer(None, [port], lease_ms=LEASE_MS)) as b:
            key = "rdv/t/alive/a"
            token = a.declare_token(key)
            time.sleep(0.1)
            b.watch_liveliness("rdv/t/alive/*", rec)  # token already alive: history
            assert rec.event(key, True).wait(2.0)
            token.undeclare()
            assert rec.event(key, False).wait(2.0)

            key2 = "rdv/t/alive/a2"
            a.declare_token(key2)
            assert rec.event(key2, True).wait(2.0)
            a.close()
            assert rec.event(key2, False).wait(2.0)
    finally:
        a.close()


CHILD = textwrap.dedent(
    """
    import sys, time
    from agents.bus import ZenohBus, loopback_peer
    port = int(sys.argv[1])
    bus = ZenohBus(loopback_peer(None, [port], lease_ms={lease}))
    bus.declare_token("rdv/t/alive/child")
    i = 0
    while True:  # publishes until killed
        bus.put("rdv/t/child/data", str(i).encode())
        i += 1
        time.sleep(0.05)
    """
)


def test_subprocess_sigkill_liveliness_loss() -> None:
    port = free_port()
    rec = LiveRecorder()
    key = "rdv/t/alive/child"
    got: list[int] = []
    three = threading.Event()

    def on(k: str, payload: bytes) -> None:
        got.append(int(payload))
        if len(got) >= 3:
            three.set()

    with ZenohBus(loopback_peer(port, lease_ms=LEASE_MS)) as bus:
        bus.watch_liveliness("rdv/t/alive/*", rec)
        bus.subscribe("rdv/t/child/**", on)
        child = subprocess.Popen(
            [sys.executable, "-c", CHILD.format(lease=LEASE_MS), str(port)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            assert rec.event(key, True).wait(10.0), "child token never seen"
            assert three.wait(5.0), f"child messages: {got}"
            assert got == sorted(got)
            t_kill = time.monotonic()
            os.kill(child.pid, signal.SIGKILL)
            budget = LEASE_MS / 1000 + 0.5
            assert rec.event(key, False).wait(budget), "liveliness loss not seen"
            latency = rec.stamps[(key, False)] - t_kill
            print(f"liveliness loss after SIGKILL: {latency * 1000:.1f} ms")
            assert latency <= budget
        finally:
            if child.poll() is None:
                child.kill()
            child.wait(5.0)
            if child.stderr is not None:
                child.stderr.close()
        assert child.returncode == -signal.SIGKILL


def test_clients_through_router() -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with ZenohBus(BusConfig(mode="router", listen=(ep,))) as _router:
        c1 = ZenohBus(BusConfig(mode="client", connect=(ep,)))
        try:
            with ZenohBus(BusConfig(mode="client", connect=(ep,))) as c2:
                at1, at2 = threading.Event(), threading.Event()
                c1.subscribe("rdv/t/to/c1", lambda k, v: at1.set() if v == b"probe" else None)
                c2.subscribe("rdv/t/to/c2", lambda k, v: at2.set() if v == b"probe" else None)
                _retry_put(c1, "rdv/t/to/c2", at2)
                _retry_put(c2, "rdv/t/to/c1", at1)
        finally:
            c1.close()


def test_a_client_started_before_its_router_connects_when_the_router_listens() -> None:
    """A plain client open fails at once with no router (what a daemon started a moment
    before the sim's router saw); the retrying open waits and then carries messages."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    with pytest.raises(Exception, match=r"(?i)connect"):
        ZenohBus(BusConfig(mode="client", connect=(ep,)))
    box: dict[str, ZenohBus] = {}
    t0 = time.monotonic()
    opener = threading.Thread(target=lambda: box.setdefault(
        "c", open_retrying(BusConfig(mode="client", connect=(ep,)), timeout_s=20.0)))
    opener.start()
    time.sleep(0.6)  # the client is retrying: no router yet
    assert "c" not in box
    with ZenohBus(BusConfig(mode="router", listen=(ep,))) as router:
        opener.join(20.0)
        assert "c" in box, "the retrying client did not connect within 20 s"
        assert time.monotonic() - t0 >= 0.6
        with box["c"] as c:
            got = threading.Event()
            router.subscribe("rdv/t/late", lambda k, v: got.set() if v == b"probe" else None)
            _retry_put(c, "rdv/t/late", got)


def test_the_retrying_open_gives_up_after_its_timeout() -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    with pytest.raises(Exception, match=r"(?i)connect"):
        open_retrying(BusConfig(mode="client", connect=(ep,)), timeout_s=0.5)
    assert 0.5 <= time.monotonic() - t0 < 10.0


def test_close_idempotent_and_closed_put_raises() -> None:
    bus = ZenohBus(loopback_peer(free_port()))
    sub = bus.subscribe("rdv/t/**", lambda k, v: None)
    bus.declare_token("rdv/t/alive/x")
    bus.put("rdv/t/x", b"1")
    bus.close()
    bus.close()
    assert bus.closed
    sub.undeclare()  # no-op after close
    with pytest.raises(BusClosedError):
        bus.put("rdv/t/x", b"2")
    with pytest.raises(BusClosedError):
        bus.subscribe("rdv/t/**", lambda k, v: None)
    with pytest.raises(BusClosedError):
        bus.declare_token("rdv/t/alive/y")
    with ZenohBus(loopback_peer(free_port())) as b2:
        pass
    assert b2.closed


EXIT_CHILD = textwrap.dedent(
    """
    import sys
    from agents.bus import ZenohBus, loopback_peer, free_port
    bus = ZenohBus(loopback_peer(free_port()))
    bus.subscribe("rdv/t/**", lambda k, v: None)
    bus.watch_liveliness("rdv/t/alive/*", lambda k, a: None)
    bus.declare_token("rdv/t/alive/exit")
    bus.put("rdv/t/x", b"1")
    if sys.argv[1] == "raise":
        raise RuntimeError("uncaught on purpose")
    """
)


@pytest.mark.parametrize(("how", "rc"), [("return", 0), ("raise", 1)])
def test_process_exits_without_explicit_close(how: str, rc: int) -> None:
    """Zenoh's callback thread is non-daemon: without our shutdown hook the child hangs."""
    child = subprocess.Popen(
        [sys.executable, "-c", EXIT_CHILD, how],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        assert child.wait(10.0) == rc
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(5.0)
