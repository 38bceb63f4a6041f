"""Message bus: a thin layer over Zenoh sessions, plus an in-memory fake for tests.

Every agent is its own process; agents exchange msgpack payloads (``agents.wire``) over
Zenoh keys (key space in ``docs``/ARCHITECTURE: ``rdv/<run>/traj/<agent>``,
``rdv/<run>/alive/<process>`` for liveliness, ...). The layers above only see the
:class:`Bus` protocol, so unit tests run them on :class:`MemoryBus` (synchronous,
deterministic) and integration tests on :class:`ZenohBus` (real sessions on loopback).

Semantics shared by both implementations:

- ``put(key, payload)``: ``key`` is a concrete key (no wildcards); ``payload`` is bytes.
- ``subscribe(key_expr, cb)``: ``cb(key, payload)``; ``key_expr`` may use ``*`` (exactly one
  chunk) and ``**`` (zero or more chunks). **A bus's subscribers also receive that bus's own
  puts** (Zenoh's default); set ``BusConfig.receive_own=False`` (or ``MemoryBus(...,
  receive_own=False)``) to subscribe with ``allowed_origin=Locality.REMOTE`` instead, or filter
  by the sender field of the message header.
- ``declare_token(key)``: a liveliness token; it vanishes on ``undeclare()``, on ``close()``,
  when the process dies (socket closed, ~ms) or after the lease (frozen / partitioned process).
- ``watch_liveliness(key_expr, cb)``: ``cb(key, alive)``; tokens already alive are reported
  (``True``) at declaration (history), then appear (``True``) / vanish (``False``) events.
  A bus's own tokens are reported to its own watchers too.
- Exceptions raised by user callbacks are logged (``logging``) and swallowed.
- ``close()`` is idempotent and undeclares everything the bus declared. After ``close()``,
  ``put`` / ``subscribe`` / ``declare_token`` / ``watch_liveliness`` raise
  :class:`BusClosedError` (a ``RuntimeError``); ``undeclare()`` of an old handle is a no-op.

:class:`ZenohBus` callbacks run on Zenoh's threads; :class:`MemoryBus` callbacks run
synchronously in the thread that called ``put`` / ``declare_token`` / ``undeclare`` / ``close``.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import socket
import threading
import time
import weakref
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

log = logging.getLogger(__name__)

DataCallback = Callable[[str, bytes], None]
LivelinessCallback = Callable[[str, bool], None]
QueryHandler = Callable[[str, bytes | None], bytes]


class BusClosedError(RuntimeError):
    """Raised when a closed bus is used."""


class Subscription(Protocol):
    """Handle of a declared entity (subscriber, token, liveliness watcher)."""

    def undeclare(self) -> None: ...


class Bus(Protocol):
    """What the agents need from a message bus."""

    def put(self, key: str, payload: bytes) -> None: ...

    def prepare(self, keys: Iterable[str]) -> None: ...

    def subscribe(self, key_expr: str, callback: DataCallback) -> Subscription: ...

    def declare_token(self, key: str) -> Subscription: ...

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription: ...

    def declare_queryable(self, key: str, handler: QueryHandler) -> Subscription: ...

    def get(self, key: str, payload: bytes | None = None, timeout_s: float = 2.0) -> list[bytes]:
        ...

    def close(self) -> None: ...

    def __enter__(self) -> Bus: ...

    def __exit__(self, *exc: object) -> None: ...


# --------------------------------------------------------------------------- key expressions


def _chunks(expr: str) -> list[str]:
    if not expr or expr.startswith("/") or expr.endswith("/") or "//" in expr:
        raise ValueError(f"invalid key expression {expr!r}")
    return expr.split("/")


def validate_key(key: str) -> str:
    """Check that ``key`` is a concrete key (non-empty chunks, no wildcards); return it."""
    for c in _chunks(key):
        if "*" in c or "$" in c or "?" in c or "#" in c:
            raise ValueError(f"invalid key {key!r}: wildcards/special characters not allowed")
    return key


def key_matches(expr: str, key: str) -> bool:
    """True if the concrete ``key`` is matched by ``expr``.

    ``*`` matches exactly one chunk, ``**`` zero or more chunks (so ``a/**`` matches ``a``);
    any other chunk must be equal (no partial-chunk wildcards: ``a*`` matches only ``a*``).
    """
    e = _chunks(expr)
    k = _chunks(key)
    memo: dict[tuple[int, int], bool] = {}

    def m(i: int, j: int) -> bool:
        if (i, j) in memo:
            return memo[(i, j)]
        if i == len(e):
            r = j == len(k)
        elif e[i] == "**":
            r = m(i + 1, j) or (j < len(k) and m(i, j + 1))
        elif j == len(k):
            r = False
        else:
            r = (e[i] == "*" or e[i] == k[j]) and m(i + 1, j + 1)
        memo[(i, j)] = r
        return r

    return m(0, 0)


def _safe_call(cb: Callable[..., None], *args: Any) -> None:
    try:
        cb(*args)
    except Exception:
        log.exception("bus callback %r raised on %r", cb, args[0] if args else None)


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class BusConfig:
    """Zenoh session settings (see REFERENCE §6)."""

    mode: Literal["peer", "client", "router"] = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    lease_ms: int = 1000
    multicast_scouting: bool = False
    gossip: bool = True
    #: False: subscribers ignore this session's own puts (Locality.REMOTE, per subscriber).
    receive_own: bool = True
    #: raw insertions, dotted/slashed json5 path -> value (e.g. TLS, access_control).
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"mode must be peer|client|router, got {self.mode!r}")
        if self.lease_ms <= 0:
            raise ValueError("lease_ms must be > 0")
        object.__setattr__(self, "listen", tuple(self.listen))
        object.__setattr__(self, "connect", tuple(self.connect))

    def insertions(self) -> list[tuple[str, Any]]:
        """The (config key, value) pairs given to ``zenoh.Config.insert_json5``."""
        items: list[tuple[str, Any]] = [("mode", self.mode)]
        if self.listen:
            items.append(("listen/endpoints", list(self.listen)))
        if self.connect:
            items.append(("connect/endpoints", list(self.connect)))
        items += [
            ("scouting/multicast/enabled", self.multicast_scouting),
            ("scouting/gossip/enabled", self.gossip),
            ("transport/link/tx/lease", int(self.lease_ms)),
        ]
        if self.mode == "router" and not self.multicast_scouting:
            # with nothing to scout, a router's open would still wait out the scouting
            # delay (500 ms): half a second off every run's start
            items.append(("scouting/delay", 0))
        items += [(k.replace(".", "/"), v) for k, v in self.extra.items()]
        return items

    def to_zenoh(self) -> Any:
        """Build a ``zenoh.Config``."""
        import zenoh

        conf = zenoh.Config()
        for k, v in self.insertions():
            conf.insert_json5(k, json.dumps(v))
        return conf


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_peer(
    listen_port: int | None = None, connect_ports: tuple[int, ...] | list[int] = (), **kw: Any
) -> BusConfig:
    """Peer-mode config on loopback: listen on ``listen_port`` (if given), connect to others."""
    return BusConfig(
        mode="peer",
        listen=(f"tcp/127.0.0.1:{listen_port}",) if listen_port is not None else (),
        connect=tuple(f"tcp/127.0.0.1:{p}" for p in connect_ports),
        **kw,
    )


# --------------------------------------------------------------------------- Zenoh


class _Handle:
    """Subscription handle of a bus; undeclare() is idempotent and thread-safe."""

    def __init__(self, release: Callable[[_Handle], None], entity: Any) -> None:
        self._release = release
        self.entity = entity
        self._done = False
        self._lock = threading.Lock()

    def undeclare(self) -> None:
        with self._lock:
            if self._done:
                return
            self._done = True
        self._release(self)


# Open buses, closed at interpreter shutdown. Zenoh's callback subscribers run on a
# *non-daemon* Python thread ("pyo3-closure"): at exit, ``threading._shutdown`` joins it
# forever, and that happens BEFORE ``atexit`` handlers run. So the closing hook is registered
# with ``threading._register_atexit`` (run before non-daemon threads are joined; the hook that
# concurrent.futures uses), with plain ``atexit`` as a fallback.
_LIVE_BUSES: weakref.WeakSet[ZenohBus] = weakref.WeakSet()
_shutdown_hook_installed = False
_hook_lock = threading.Lock()


def _close_all_buses() -> None:
    for bus in list(_LIVE_BUSES):
        with contextlib.suppress(Exception):
            bus.close()


def _register_for_shutdown(bus: ZenohBus) -> None:
    global _shutdown_hook_installed
    with _hook_lock:
        _LIVE_BUSES.add(bus)
        if _shutdown_hook_installed:
            return
        _shutdown_hook_installed = True
        atexit.register(_close_all_buses)
        reg = getattr(threading, "_register_atexit", None)
        if reg is not None:
            try:
                reg(_close_all_buses)
            except RuntimeError:  # already shutting down
                log.warning("could not install the threading shutdown hook")


class ZenohBus:
    """A :class:`Bus` over one Zenoh session (opened here, closed by :meth:`close`).

    ``put`` goes through one cached publisher per key (congestion control BLOCK, reliability
    RELIABLE: with DROP a fast burst loses samples). Open buses are also closed at interpreter
    shutdown (see ``_register_for_shutdown``) and by ``__del__``. Do not call ``close()`` from
    inside one of the bus's own callbacks.
    """

    def __init__(self, cfg: BusConfig) -> None:
        import zenoh

        self._z = zenoh
        self.cfg = cfg
        self._lock = threading.RLock()
        self._closed = False
        self._handles: list[_Handle] = []
        self._publishers: dict[str, Any] = {}
        self._session: Any = None
        try:
            self._session = zenoh.open(cfg.to_zenoh())
        except Exception:
            self._closed = True  # nothing to close: a refused connection is not a session
            raise
        _register_for_shutdown(self)

    # -- helpers
    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def zid(self) -> str:
        return str(self._session.zid())

    def _check(self) -> None:
        if self._closed:
            raise BusClosedError("bus is closed")

    def _add(self, entity: Any) -> _Handle:
        h = _Handle(self._release, entity)
        with self._lock:
            if self._closed:  # closed concurrently
                with contextlib.suppress(Exception):
                    entity.undeclare()
                raise BusClosedError("bus is closed")
            self._handles.append(h)
        return h

    def _release(self, h: _Handle) -> None:
        with self._lock:
            try:
                self._handles.remove(h)
            except ValueError:
                return  # already released by close()
            if self._closed:
                return
        try:
            h.entity.undeclare()
        except Exception:
            log.exception("undeclare failed")

    # -- Bus API
    def _publisher(self, key: str) -> Any:
        z = self._z
        with self._lock:
            self._check()
            pub = self._publishers.get(key)
            if pub is None:
                pub = self._session.declare_publisher(
                    key,
                    congestion_control=z.CongestionControl.BLOCK,
                    reliability=z.Reliability.RELIABLE,
                )
                self._publishers[key] = pub
        return pub

    def prepare(self, keys: Iterable[str]) -> None:
        """Declare the publishers of `keys` now. A publisher's first samples can be overtaken
        by those of older publishers while its routes are set up, so a process that relies on
        the order of its messages across keys declares them all before it starts."""
        for key in keys:
            self._publisher(key)

    def put(self, key: str, payload: bytes) -> None:
        pub = self._publisher(key)
        try:
            pub.put(bytes(payload))
        except Exception as e:
            if self._closed:  # closed by another thread between lookup and put
                raise BusClosedError("bus is closed") from e
            raise

    def subscribe(self, key_expr: str, callback: DataCallback) -> Subscription:
        self._check()

        def on_sample(sample: Any) -> None:
            _safe_call(callback, str(sample.key_expr), sample.payload.to_bytes())

        kw = {} if self.cfg.receive_own else {"allowed_origin": self._z.Locality.REMOTE}
        return self._add(self._session.declare_subscriber(key_expr, on_sample, **kw))

    def declare_token(self, key: str) -> Subscription:
        self._check()
        return self._add(self._session.liveliness().declare_token(validate_key(key)))

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        self._check()
        put_kind = self._z.SampleKind.PUT

        def on_sample(sample: Any) -> None:
            _safe_call(callback, str(sample.key_expr), sample.kind == put_kind)

        sub = self._session.liveliness().declare_subscriber(key_expr, on_sample, history=True)
        return self._add(sub)

    def declare_queryable(self, key: str, handler: QueryHandler) -> Subscription:
        """Answer gets on `key` with ``handler(key, payload or None) -> reply bytes``."""
        self._check()
        validate_key(key)

        def on_query(query: Any) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else None
            try:
                reply = handler(str(query.key_expr), payload)
            except Exception:
                log.exception("queryable %s failed", key)
                return
            with contextlib.suppress(Exception):
                query.reply(key, reply)

        return self._add(self._session.declare_queryable(key, on_query))

    def get(self, key: str, payload: bytes | None = None, timeout_s: float = 2.0) -> list[bytes]:
        """Every reply to a query on `key` (with `payload`), waiting at most `timeout_s`: not
        consolidated, so that a second queryable on the key (a forger's, where the profile
        lets anyone declare one) cannot hide the genuine answer."""
        self._check()
        replies = self._session.get(validate_key(key), payload=payload, timeout=timeout_s,
                                    consolidation=self._z.ConsolidationMode.NONE)
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles, self._handles = self._handles, []
            pubs, self._publishers = list(self._publishers.values()), {}
        for ent in [h.entity for h in reversed(handles)] + pubs:
            try:
                ent.undeclare()
            except Exception:
                log.exception("undeclare failed during close")
        try:
            self._session.close()
        except Exception:
            log.exception("session close failed")
        _LIVE_BUSES.discard(self)

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()


def open_retrying(cfg: BusConfig, timeout_s: float = 60.0, retry_s: float = 0.05) -> ZenohBus:
    """A session on `cfg`, retried until it opens: a client's router may still be starting
    (inside the sim process, whose imports take a second or more on a busy machine), and a
    Zenoh client tries its endpoints once. Raises the last error after `timeout_s`."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            return ZenohBus(cfg)
        except Exception:
            if time.monotonic() > end:
                raise
            time.sleep(retry_s)


def open_client(endpoint: str, timeout_s: float = 60.0, retry_s: float = 0.05) -> ZenohBus:
    """A client session on the router at `endpoint` (e.g. "tcp/127.0.0.1:7447"), retried
    as `open_retrying` does."""
    return open_retrying(BusConfig(mode="client", connect=(endpoint,)), timeout_s, retry_s)


# --------------------------------------------------------------------------- in memory


class MemoryHub:
    """The shared 'network' of in-process :class:`MemoryBus` instances."""

    def __init__(self) -> None:
        self.lock = threading.RLock()
        # (bus, key_expr, callback, handle)
        self.subs: list[tuple[MemoryBus, str, DataCallback, _Handle]] = []
        self.tokens: list[tuple[str, _Handle]] = []
        self.watchers: list[tuple[str, LivelinessCallback, _Handle]] = []
        self.queryables: list[tuple[str, QueryHandler, _Handle]] = []

    def alive_keys(self) -> list[str]:
        with self.lock:
            return sorted({k for k, _ in self.tokens})


class MemoryBus:
    """In-process :class:`Bus`: synchronous delivery in the caller's thread."""

    def __init__(self, hub: MemoryHub, *, receive_own: bool = True) -> None:
        self.hub = hub
        self.receive_own = receive_own
        self._closed = False
        self._handles: list[_Handle] = []

    @property
    def closed(self) -> bool:
        return self._closed

    def _check(self) -> None:
        if self._closed:
            raise BusClosedError("bus is closed")

    def prepare(self, keys: Iterable[str]) -> None:
        """Nothing to declare in memory (delivery is synchronous and ordered)."""
        for key in keys:
            validate_key(key)

    def put(self, key: str, payload: bytes) -> None:
        self._check()
        validate_key(key)
        data = bytes(payload)
        with self.hub.lock:
            targets = [
                cb
                for bus, expr, cb, _ in self.hub.subs
                if key_matches(expr, key) and (bus is not self or self.receive_own)
            ]
        for cb in targets:
            _safe_call(cb, key, data)

    def subscribe(self, key_expr: str, callback: DataCallback) -> Subscription:
        self._check()
        _chunks(key_expr)
        h = _Handle(self._release_sub, None)
        with self.hub.lock:
            self.hub.subs.append((self, key_expr, callback, h))
            self._handles.append(h)
        return h

    def declare_token(self, key: str) -> Subscription:
        self._check()
        validate_key(key)
        h = _Handle(self._release_token, key)
        with self.hub.lock:
            self.hub.tokens.append((key, h))
            self._handles.append(h)
            targets = [cb for expr, cb, _ in self.hub.watchers if key_matches(expr, key)]
        for cb in targets:
            _safe_call(cb, key, True)
        return h

    def watch_liveliness(self, key_expr: str, callback: LivelinessCallback) -> Subscription:
        self._check()
        _chunks(key_expr)
        h = _Handle(self._release_watcher, None)
        with self.hub.lock:
            self.hub.watchers.append((key_expr, callback, h))
            self._handles.append(h)
            history = [k for k in self.hub.alive_keys() if key_matches(key_expr, k)]
        for k in history:
            _safe_call(callback, k, True)
        return h

    def declare_queryable(self, key: str, handler: QueryHandler) -> Subscription:
        self._check()
        validate_key(key)
        h = _Handle(self._release_queryable, None)
        with self.hub.lock:
            self.hub.queryables.append((key, handler, h))
            self._handles.append(h)
        return h

    def get(self, key: str, payload: bytes | None = None, timeout_s: float = 2.0) -> list[bytes]:
        self._check()
        validate_key(key)
        with self.hub.lock:
            handlers = [hd for k, hd, _ in self.hub.queryables if key_matches(k, key)]
        return [hd(key, payload) for hd in handlers]

    # -- release
    def _release_queryable(self, h: _Handle) -> None:
        with self.hub.lock:
            self.hub.queryables = [q for q in self.hub.queryables if q[2] is not h]
            self._forget(h)

    def _forget(self, h: _Handle) -> None:
        with contextlib.suppress(ValueError):
            self._handles.remove(h)

    def _release_sub(self, h: _Handle) -> None:
        with self.hub.lock:
            self.hub.subs = [s for s in self.hub.subs if s[3] is not h]
            self._forget(h)

    def _release_watcher(self, h: _Handle) -> None:
        with self.hub.lock:
            self.hub.watchers = [w for w in self.hub.watchers if w[2] is not h]
            self._forget(h)

    def _release_token(self, h: _Handle) -> None:
        key = h.entity
        with self.hub.lock:
            before = len(self.hub.tokens)
            self.hub.tokens = [t for t in self.hub.tokens if t[1] is not h]
            self._forget(h)
            if len(self.hub.tokens) == before:
                return
            targets = [cb for expr, cb, _ in self.hub.watchers if key_matches(expr, key)]
        for cb in targets:
            _safe_call(cb, key, False)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self.hub.lock:
            handles = list(self._handles)
        # watchers and subscriptions first (a closing bus does not hear itself), then tokens
        for h in sorted(handles, key=lambda h: h._release == self._release_token):
            h.undeclare()

    def __enter__(self) -> MemoryBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


__all__ = [
    "Bus",
    "BusClosedError",
    "BusConfig",
    "MemoryBus",
    "MemoryHub",
    "Subscription",
    "ZenohBus",
    "free_port",
    "key_matches",
    "loopback_peer",
    "open_client",
    "open_retrying",
    "validate_key",
]
