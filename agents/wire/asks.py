"""Asking a publisher for what it kept: the request (from which step on, which keys) and the
answer (the kept messages, byte for byte, with the keys they were put on).

A lockstep receiver that misses a message asks its publisher on ``rdv/<run>/kept/<process>``
rather than wait for a timed resend. Both ends may meet a hostile peer (the plain profile
lets anyone query and answer), so both are bounded and checked here, and what an answer holds
is still only bytes: each message goes through the receiver's inbox like any sample. Pure.
"""

from __future__ import annotations

from typing import Any

import msgpack

from agents.wire.errors import WireError
from agents.wire.messages import Limits, is_int

__all__ = ["MAX_ANSWER_MESSAGES", "MAX_ASKED_KEYS", "decode_answer", "decode_ask",
           "encode_answer", "encode_ask"]

MAX_ASKED_KEYS = 64  # key expressions in one request
MAX_ANSWER_MESSAGES = 4096  # messages in one answer (a few steps of a large fleet's world)
_MAX_KEY = 512  # characters of one key


def encode_ask(since: int, keys: list[str]) -> bytes:
    """The request: every kept message of a step from ``since`` on, put on a key that one of
    ``keys`` (key expressions) matches."""
    return msgpack.packb({"since": int(since), "keys": list(keys)}, use_bin_type=True)


def _unpack(data: Any, max_bytes: int) -> Any:
    if not isinstance(data, bytes | bytearray) or len(data) > max_bytes:
        raise WireError("oversized" if isinstance(data, bytes | bytearray) else "malformed",
                        "not a request or answer within its size")
    try:
        return msgpack.unpackb(bytes(data), raw=False, use_list=True, strict_map_key=True,
                               max_bin_len=Limits().max_bytes, max_str_len=_MAX_KEY,
                               max_array_len=2 * MAX_ANSWER_MESSAGES, max_map_len=4)
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise WireError("malformed", f"not msgpack: {exc}") from exc


def decode_ask(data: Any) -> tuple[int, list[str]]:
    """(since, keys) of a request; WireError("malformed") for anything else."""
    req = _unpack(data, 64 * 1024)
    if not isinstance(req, dict) or set(req) != {"since", "keys"}:
        raise WireError("malformed", "a request is {since, keys}")
    since, keys = req["since"], req["keys"]
    if not (is_int(since) and 0 <= since < 2**31):
        raise WireError("malformed", f"since {since!r} is not a step")
    if not (isinstance(keys, list) and 0 < len(keys) <= MAX_ASKED_KEYS
            and all(isinstance(k, str) and 0 < len(k) <= _MAX_KEY for k in keys)):
        raise WireError("malformed", "keys: 1 to 64 key expressions")
    return int(since), keys


def encode_answer(pairs: list[tuple[str, bytes]]) -> bytes:
    """The answer: the kept (key, payload) pairs asked for, oldest first."""
    return msgpack.packb([[k, d] for k, d in pairs[:MAX_ANSWER_MESSAGES]], use_bin_type=True)


def decode_answer(data: Any) -> list[tuple[str, bytes]]:
    """The (key, payload) pairs of an answer; WireError for anything else."""
    got = _unpack(data, MAX_ANSWER_MESSAGES * (Limits().max_bytes + _MAX_KEY))
    if not (isinstance(got, list) and len(got) <= MAX_ANSWER_MESSAGES and all(
            isinstance(p, list) and len(p) == 2 and isinstance(p[0], str)
            and isinstance(p[1], bytes) for p in got)):
        raise WireError("malformed", "an answer is a list of [key, payload]")
    return [(k, d) for k, d in got]
