"""Unit tests of the in-memory bus and the key-expression matcher (agents.bus)."""

from __future__ import annotations

import logging

import pytest

from agents.bus import (
    BusClosedError,
    BusConfig,
    MemoryBus,
    MemoryHub,
    key_matches,
    loopback_peer,
    validate_key,
)


@pytest.mark.parametrize(
    ("expr", "key", "expected"),
    [
        ("a/b/c", "a/b/c", True),
        ("a/b/c", "a/b", False),
        ("a/b", "a/b/c", False),
        ("a/*/c", "a/b/c", True),
        ("a/*/c", "a/b/x/c", False),
        ("a/*", "a", False),
        ("*", "a", True),
        ("*", "a/b", False),
        ("a/**", "a", True),
        ("a/**", "a/b", True),
        ("a/**", "a/b/c/d", True),
        ("a/**", "ab/c", False),
        ("**", "a/b/c", True),
        ("a/**/d", "a/d", True),
        ("a/**/d", "a/b/c/d", True),
        ("a/**/d", "a/b/c/e", False),
        ("**/d", "a/b/d", True),
        ("**/d", "a/b/dd", False),
        ("a/**/*/e", "a/e", False),
        ("a/**/*/e", "a/x/e", True),
        ("rdv/*/traj/*", "rdv/run1/traj/f1", True),
        ("rdv/*/traj/*", "rdv/run1/traj", False),
        # no partial-chunk matches
        ("a/b*", "a/bc", False),
        ("a/*c", "a/bc", False),
        ("a/b", "a/bc", False),
        ("a/bc", "a/b", False),
    ],
)
def test_key_matches(expr: str, key: str, expected: bool) -> None:
    assert key_matches(expr, key) is expected


@pytest.mark.parametrize("bad", ["", "/a", "a/", "a//b"])
def test_invalid_expressions(bad: str) -> None:
    with pytest.raises(ValueError):
        key_matches(bad, "a")


@pytest.mark.parametrize("bad", ["a/*", "a/**", "a/$*", "", "a//b"])
def test_validate_key_rejects_wildcards(bad: str) -> None:
    with pytest.raises(ValueError):
        validate_key(bad)


def test_put_subscribe_order_and_own_puts() -> None:
    hub = MemoryHub()
    a, b = MemoryBus(hub), MemoryBus(hub)
    got_a: list[tuple[str, bytes]] = []
    got_b: list[tuple[str, bytes]] = []
    a.subscribe("rdv/t/**", lambda k, v: got_a.append((k, v)))
    b.subscribe("rdv/t/*/x", lambda k, v: got_b.append((k, v)))
    for i in range(50):
        a.put(f"rdv/t/{i}/x", bytes([i]))
    a.put("rdv/t/other", b"o")
    a.put("rdv/u/1/x", b"no")
    assert got_b == [(f"rdv/t/{i}/x", bytes([i])) for i in range(50)]
    assert got_a == [*got_b, ("rdv/t/other", b"o")]  # own puts are delivered


def test_receive_own_false() -> None:
    hub = MemoryHub()
    a, b = MemoryBus(hub, receive_own=False), MemoryBus(hub)
    got: list[str] = []
    a.subscribe("k/**", lambda k, v: got.append(k))
    a.put("k/a", b"")
    b.put("k/b", b"")
    assert got == ["k/b"]


def test_put_rejects_wildcard_key() -> None:
    bus = MemoryBus(MemoryHub())
    with pytest.raises(ValueError):
        bus.put("a/*", b"")


def test_undeclare_stops_delivery() -> None:
    hub = MemoryHub()
    a, b = MemoryBus(hub), MemoryBus(hub)
    got: list[bytes] = []
    sub = b.subscribe("k", lambda k, v: got.append(v))
    a.put("k", b"1")
    sub.undeclare()
    sub.undeclare()  # idempotent
    a.put("k", b"2")
    assert got == [b"1"]


def test_liveliness_appear_vanish_history() -> None:
    hub = MemoryHub()
    a, b = MemoryBus(hub), MemoryBus(hub)
    ev: list[tuple[str, bool]] = []
    t1 = a.declare_token("rdv/r/alive/a1")
    a.declare_token("rdv/r/other/a1")
    b.watch_liveliness("rdv/r/alive/*", lambda k, al: ev.append((k, al)))
    assert ev == [("rdv/r/alive/a1", True)]  # history
    t2 = a.declare_token("rdv/r/alive/a2")
    assert ev[-1] == ("rdv/r/alive/a2", True)
    t1.undeclare()
    assert ev[-1] == ("rdv/r/alive/a1", False)
    t1.undeclare()
    assert len(ev) == 3
    t2.undeclare()
    assert ev == [
        ("rdv/r/alive/a1", True),
        ("rdv/r/alive/a2", True),
        ("rdv/r/alive/a1", False),
        ("rdv/r/alive/a2", False),
    ]
    assert hub.alive_keys() == ["rdv/r/other/a1"]


def test_watch_undeclare_stops_events() -> None:
    hub = MemoryHub()
    a = MemoryBus(hub)
    ev: list[tuple[str, bool]] = []
    w = a.watch_liveliness("**", lambda k, al: ev.append((k, al)))
    w.undeclare()
    a.declare_token("x")
    assert ev == []


def test_close_drops_tokens_and_subscriptions() -> None:
    hub = MemoryHub()
    a, b = MemoryBus(hub), MemoryBus(hub)
    ev: list[tuple[str, bool]] = []
    got: list[str] = []
    self_ev: list[tuple[str, bool]] = []
    b.watch_liveliness("alive/**", lambda k, al: ev.append((k, al)))
    a.watch_liveliness("alive/**", lambda k, al: self_ev.append((k, al)))
    a.declare_token("alive/a")
    a.subscribe("d/**", lambda k, v: got.append(k))
    with a:
        pass
    assert a.closed
    assert ev == [("alive/a", True), ("alive/a", False)]
    assert self_ev == [("alive/a", True)]  # a closed bus does not hear itself
    b.put("d/x", b"")
    assert got == []
    assert hub.subs == [] or all(s[0] is not a for s in hub.subs)
    a.close()  # idempotent
    for call in (
        lambda: a.put("d/x", b""),
        lambda: a.subscribe("d", lambda k, v: None),
        lambda: a.declare_token("alive/z"),
        lambda: a.watch_liveliness("alive/*", lambda k, al: None),
    ):
        with pytest.raises(BusClosedError):
            call()


def test_callback_exception_is_logged_and_isolated(caplog: pytest.LogCaptureFixture) -> None:
    hub = MemoryHub()
    a = MemoryBus(hub)
    got: list[bytes] = []

    def boom(k: str, v: bytes) -> None:
        raise RuntimeError("boom")

    a.subscribe("k", boom)
    a.subscribe("k", lambda k, v: got.append(v))
    a.watch_liveliness("t", lambda k, al: 1 / 0)
    with caplog.at_level(logging.ERROR, logger="agents.bus"):
        a.put("k", b"1")
        a.put("k", b"2")
        a.declare_token("t")
    assert got == [b"1", b"2"]
    assert sum("raised" in r.getMessage() for r in caplog.records) == 3


def test_reentrant_put_from_callback() -> None:
    hub = MemoryHub()
    a = MemoryBus(hub)
    got: list[str] = []
    a.subscribe("ping", lambda k, v: a.put("pong", v))
    a.subscribe("pong", lambda k, v: got.append(k))
    a.put("ping", b"")
    assert got == ["pong"]


def test_config_insertions() -> None:
    cfg = loopback_peer(7447, [7448], lease_ms=500, extra={"transport.link.tls.x": "y"})
    ins = dict(cfg.insertions())
    assert ins == {
        "mode": "peer",
        "listen/endpoints": ["tcp/127.0.0.1:7447"],
        "connect/endpoints": ["tcp/127.0.0.1:7448"],
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": True,
        "transport/link/tx/lease": 500,
        "transport/link/tls/x": "y",
    }
    with pytest.raises(ValueError):
        BusConfig(mode="broker")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        BusConfig(lease_ms=0)


def test_to_zenoh_builds_config() -> None:
    pytest.importorskip("zenoh")
    conf = BusConfig(mode="client", connect=("tcp/127.0.0.1:1",)).to_zenoh()
    assert conf is not None
