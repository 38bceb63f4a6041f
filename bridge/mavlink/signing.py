"""MAVLink 2 signing as both ends of a link do it, and the key files it needs.

pymavlink 2.4.50's ``check_signature`` stores a stream's timestamp *before* comparing the
signature, so one forged packet with a huge timestamp makes every later real packet of that
stream "old" (REFERENCE §5). :class:`Verifier` replaces it, per connection, with a check that
verifies the signature first and only then compares and stores the timestamp.

Clock skew: a link's signing clock starts at ``agents.wallclock.wallclock()`` (so
``$RDV_CLOCK_OFFSET_S`` skews it) and advances with ``time.monotonic()`` (:class:`SigningClock`).
The first validly signed packet of a new stream gives the peer's apparent clock offset (its
timestamp minus ours, s), kept per stream and logged as a warning above 0.25 s
(docs/SECURITY.md).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import struct
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from agents.wallclock import wallclock

log = logging.getLogger(__name__)

__all__ = [
    "KEY_FILE",
    "MAVLINK_EPOCH_S",
    "NEW_STREAM_WINDOW",
    "SKEW_WARN_S",
    "SigningClock",
    "Verifier",
    "check_stream_timestamp",
    "install_signing",
    "load_signing_key",
    "signing_timestamp_now",
    "write_signing_key",
]

#: MAVLink 2 signing timestamps count 10 us units from 2015-01-01 00:00:00 UTC
MAVLINK_EPOCH_S = 1420070400
#: a new stream more than 1 min (in 10 us units) behind our timestamp is rejected
NEW_STREAM_WINDOW = 6_000_000
#: a peer clock offset above this (s) is logged as a warning
SKEW_WARN_S = 0.25
#: a run's signing key, in its process directory (written by the launcher, read by both ends)
KEY_FILE = "mavlink_signing.key"
_SIG_LEN = 13  # link id (1), timestamp (6), signature (6)
_STAMP = struct.Struct("<IH")

Stream = tuple[int, int, int]  # (link id, system, component)


def signing_timestamp_now() -> int:
    """The wall clock as a MAVLink 2 signing timestamp (10 us units since 2015-01-01 UTC), so a
    process's ``$RDV_CLOCK_OFFSET_S`` skews its signing clock too."""
    return max(0, int((wallclock() - MAVLINK_EPOCH_S) * 100_000))


class SigningClock:
    """The signing clock of one link: :func:`signing_timestamp_now` when the link is made,
    then advanced by ``time.monotonic()`` (never backwards, whatever the wall clock does).

    pymavlink's link timestamp only moves by +1 per packet sent and to the largest accepted
    peer timestamp, so after minutes it lags the clock and a peer's "offset" against it would
    be meaningless. :meth:`advance` applies the MAVLink rule "the link timestamp is the larger
    of the stored one and the clock" before every send and every timestamp check.
    """

    def __init__(self) -> None:
        self.start = signing_timestamp_now()
        self._mono0 = time.monotonic()

    def now(self) -> int:
        return self.start + int((time.monotonic() - self._mono0) * 100_000)

    def advance(self, signing: Any) -> int:
        """``signing.timestamp = max(signing.timestamp, now())``; returns it."""
        signing.timestamp = max(int(signing.timestamp), self.now())
        return int(signing.timestamp)

    def install(self, mav: Any) -> None:
        """Advance ``mav``'s link timestamp before each packet it sends (``mav.send``)."""
        send = mav.send

        def _send(*args: Any, **kw: Any) -> None:
            self.advance(mav.signing)
            send(*args, **kw)

        mav.send = _send


def check_stream_timestamp(signing: Any, clock: SigningClock, stream: Stream,
                           stamp: int) -> tuple[bool, float | None]:
    """The MAVLink 2 timestamp rules for a packet whose signature was verified: ``(accepted,
    offset_s)``; ``offset_s`` (the packet's timestamp minus our link timestamp, s: positive when
    the peer's clock is ahead of ours) is given for a stream not accepted before, else None.

    Rejected: a timestamp <= the stream's last, or a new stream > 1 min behind us. The stream
    then stays "new" (nothing stored), so once the peer has accepted one of our packets and
    adopted our larger timestamp (the rule below, on its side) its next packets are accepted:
    the protocol heals a skew in either direction after one accepted packet.
    """
    own = clock.advance(signing)
    last = signing.stream_timestamps.get(stream)
    if last is not None:
        if stamp <= last:
            return False, None
        offset = None
    else:
        offset = (stamp - own) / 100_000
        if stamp + NEW_STREAM_WINDOW < own:
            return False, offset
    signing.stream_timestamps[stream] = stamp
    signing.timestamp = max(own, stamp)
    return True, offset


class Verifier:
    """One end's signature check and what it learnt of its peers' clocks.

    :meth:`check` is the signature check (signature first, then the timestamp rules);
    ``offsets`` keeps each stream's first offset, ``first_offset`` the latest new stream's."""

    def __init__(self, who: str) -> None:
        self.who = who
        self.clock = SigningClock()
        self.offsets: dict[Stream, float] = {}
        self.first_offset: float | None = None
        self._rejected: set[Stream] = set()

    def check(self, signing: Any, msgbuf: bytes | bytearray, src_system: int,
              src_component: int) -> str | None:
        """None when the packet is accepted, else why not: "badsig" (no key, too short, or a
        signature that does not verify) or "old_timestamp" (a replay, or a peer's clock more
        than a minute behind on a new stream)."""
        key = signing.secret_key
        if key is None or len(msgbuf) < _SIG_LEN:
            return "badsig"
        expected = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return "badsig"
        tlow, thigh = _STAMP.unpack(bytes(msgbuf[-12:-6]))
        stream = (msgbuf[-13], src_system, src_component)
        ok, offset = check_stream_timestamp(signing, self.clock, stream, tlow + (thigh << 32))
        if offset is not None:
            self._note(stream, offset, ok)
        return None if ok else "old_timestamp"

    def _note(self, stream: Stream, offset: float, ok: bool) -> None:
        """A validly signed packet of a new stream: keep the peer's clock offset (once per
        stream: the first packet accepted after a rejection keeps the first value) and log
        the skew and the heal."""
        if stream not in self.offsets:
            self.offsets[stream] = offset
            self.first_offset = offset
            if ok and abs(offset) > SKEW_WARN_S:
                log.warning("%s: signed stream %s: peer clock offset %+.3f s (its signing "
                            "clock minus ours)", self.who, stream, offset)
        if not ok and stream not in self._rejected:
            self._rejected.add(stream)
            log.warning("%s: new signed stream %s rejected: its timestamp is %+.3f s from "
                        "ours (more than 60 s behind); accepted once it adopts our timestamp",
                        self.who, stream, offset)
        elif ok and stream in self._rejected:
            self._rejected.discard(stream)
            log.info("%s: signed stream %s accepted after adopting our timestamp (%+.3f s "
                     "from ours now)", self.who, stream, offset)


def install_signing(conn: Any, key: bytes, clock: SigningClock,
                    check: Callable[[bytearray, int, int], bool],
                    allow_unsigned: Callable[[Any, int], bool],
                    link_id: int | None = None) -> None:
    """Sign everything ``conn`` sends with ``key`` on ``clock``, and verify what it receives
    with ``check`` (``allow_unsigned`` decides unsigned packets and failed checks)."""
    if len(key) != 32:
        raise ValueError("signing key must be 32 bytes")
    conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=allow_unsigned,
                       initial_timestamp=clock.start,
                       link_id=None if link_id is None else link_id & 0xFF)
    conn.mav.check_signature = check
    clock.install(conn.mav)


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte MAVLink 2 signing key in ``path``: 32 raw bytes, or 64 hex digits (text)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as err:
        raise ValueError(f"signing key file {str(p)!r}: {err.strerror}") from None
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise ValueError(f"signing key file {str(p)!r} must hold 32 raw bytes or 64 hex digits, "
                     f"got {len(data)} bytes")


def write_signing_key(path: Path) -> Path:
    """A fresh random key at ``path`` as 64 hex digits, readable by its owner only."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(os.urandom(32).hex())
    return path
