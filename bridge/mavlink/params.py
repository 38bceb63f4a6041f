"""The parameter protocol's encodings: parameter types, their integer ranges, ids on the wire
and how a value travels in PARAM_VALUE / PARAM_SET's float field. Pure.

ArduPilot sends every parameter's *numeric value* in the float ``param_value`` (an INT32 of 1500
goes as 1500.0: the "C cast" encoding MAVSDK and MAVProxy expect from ArduPilot), with the
parameter's own ``param_type`` (INT8, INT16, INT32 or REAL32). Names are at most 16 characters,
NUL-padded; an id of exactly 16 has no terminator.
"""

from __future__ import annotations

__all__ = ["INT8", "INT16", "INT32", "MAX_ID_LEN", "REAL32", "TYPE_NAMES", "UINT8",
           "decode_param_id", "integer_range"]

UINT8, INT8, UINT16, INT16, UINT32, INT32, REAL32 = 1, 2, 3, 4, 5, 6, 9
TYPE_NAMES = {UINT8: "UINT8", INT8: "INT8", UINT16: "UINT16", INT16: "INT16", UINT32: "UINT32",
              INT32: "INT32", REAL32: "REAL32"}
MAX_ID_LEN = 16
_INT_RANGES = {UINT8: (0, 255), INT8: (-128, 127), UINT16: (0, 65535),
               INT16: (-32768, 32767), UINT32: (0, 2**32 - 1), INT32: (-(2**31), 2**31 - 1)}


def integer_range(param_type: int) -> tuple[int, int] | None:
    """(lowest, highest) value of an integer parameter type; None for REAL32."""
    if param_type == REAL32:
        return None
    try:
        return _INT_RANGES[param_type]
    except KeyError:
        raise ValueError(f"unknown MAV_PARAM_TYPE {param_type}") from None


def decode_param_id(raw: str | bytes) -> str:
    """A received ``param_id`` as text: NUL padding dropped, at most 16 characters; raises
    ValueError for anything but printable ASCII (a name no parameter can have)."""
    text = raw.decode("ascii") if isinstance(raw, bytes | bytearray) else str(raw)
    text = text.split("\0", 1)[0][:MAX_ID_LEN]
    if not text.isascii() or not text.isprintable():
        raise ValueError(f"parameter id {text!r} is not printable ASCII")
    return text
