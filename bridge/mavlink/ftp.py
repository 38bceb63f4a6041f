"""MAVLink FTP (FILE_TRANSFER_PROTOCOL, id 110): the 12-byte request header and the NAK an
end answers with when it serves no files. Pure.

A payload is ``seq (u16) session (u8) opcode (u8) size (u8) req_opcode (u8) burst_complete
(u8) padding (u8) offset (u32)`` then ``size`` data bytes, 251 bytes in all. A reply carries
the request's ``seq + 1`` and its opcode in ``req_opcode``; a NAK's first data byte is the
error. A ground station that gets a NAK to its first request falls back at once (MAVProxy to
PARAM_REQUEST_LIST) instead of waiting for its FTP timeout.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

__all__ = ["ERR_FAIL", "ERR_FILE_NOT_FOUND", "ERR_UNKNOWN_COMMAND", "OP_ACK", "OP_NAK",
           "OP_OPEN_FILE_RO", "PAYLOAD_LEN", "FtpHeader", "nak_payload", "parse_header"]

PAYLOAD_LEN = 251
OP_TERMINATE_SESSION, OP_RESET_SESSIONS, OP_LIST_DIRECTORY, OP_OPEN_FILE_RO = 1, 2, 3, 4
OP_ACK, OP_NAK = 128, 129
ERR_FAIL, ERR_UNKNOWN_COMMAND, ERR_FILE_NOT_FOUND = 1, 7, 10
_HEADER = struct.Struct("<HBBBBBBI")


@dataclass(frozen=True)
class FtpHeader:
    """The header fields of an FTP payload."""

    seq: int
    session: int
    opcode: int
    size: int
    req_opcode: int
    offset: int


def parse_header(payload: bytes | bytearray | list[int]) -> FtpHeader:
    """The header of an FTP payload (ValueError if it is shorter than a header)."""
    raw = bytes(payload)
    if len(raw) < _HEADER.size:
        raise ValueError(f"FTP payload of {len(raw)} bytes is shorter than its header")
    seq, session, opcode, size, req_opcode, _burst, _pad, offset = _HEADER.unpack_from(raw)
    return FtpHeader(seq, session, opcode, size, req_opcode, offset)


def nak_payload(request: FtpHeader, error: int) -> bytes:
    """The 251-byte NAK answering ``request`` with ``error`` (one data byte)."""
    head = _HEADER.pack((request.seq + 1) & 0xFFFF, request.session, OP_NAK, 1,
                        request.opcode, 0, 0, 0)
    return (head + bytes([error & 0xFF])).ljust(PAYLOAD_LEN, b"\0")
