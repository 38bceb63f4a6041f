"""STATUSTEXT longer than one message: MAVLink 2 splits a text into 50-character chunks that
share a non-zero ``id`` and count ``chunk_seq`` from 0; a receiver (MAVProxy, QGroundControl)
joins them; a chunk shorter than 50 characters (NUL-padded) is the last, so a text whose
length is a multiple of 50 ends with an empty chunk. A text that fits one message goes with
id 0, as ArduPilot sends it. Pure."""

from __future__ import annotations

__all__ = ["CHUNK_LEN", "MAX_CHUNKS", "chunks"]

CHUNK_LEN = 50
MAX_CHUNKS = 8  # a text is cut after 400 characters (ours are far shorter)


def chunks(text: str, text_id: int) -> list[tuple[bytes, int, int]]:
    """``(chunk, id, chunk_seq)`` for each message of ``text`` (ASCII, unknown characters as
    '?'); ``text_id`` (1-65535) is used only when it takes more than one message."""
    raw = text.encode("ascii", "replace")[: CHUNK_LEN * MAX_CHUNKS]
    if len(raw) <= CHUNK_LEN:
        return [(raw, 0, 0)]
    if not 1 <= text_id <= 0xFFFF:
        raise ValueError(f"text_id {text_id} must be in [1, 65535] for a chunked text")
    parts = [raw[i:i + CHUNK_LEN] for i in range(0, len(raw), CHUNK_LEN)]
    if len(parts[-1]) == CHUNK_LEN and len(parts) < MAX_CHUNKS:
        parts.append(b"")
    return [(part, text_id, k) for k, part in enumerate(parts)]
