"""Unit tests of the MAVLink edge's ground-station encodings: ArduCopter's reading of type
masks, the FTP NAK, chunked STATUSTEXT, parameter ids and types, mission items."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from bridge.mavlink.ftp import (
    ERR_FILE_NOT_FOUND,
    OP_NAK,
    OP_OPEN_FILE_RO,
    PAYLOAD_LEN,
    nak_payload,
    parse_header,
)
from bridge.mavlink.mission import MissionItem, item_from_message
from bridge.mavlink.params import INT8, INT32, REAL32, decode_param_id, integer_range
from bridge.mavlink.statustext import CHUNK_LEN, chunks
from bridge.mavlink.targets import (
    CONTENT_MASKS,
    GLOBAL_FRAMES,
    MASK_POS,
    arducopter_mask_use,
)


def test_arducopter_reads_a_group_as_ignored_when_any_of_its_bits_is_set() -> None:
    # the bridge's own masks mean what they say
    for mask in CONTENT_MASKS.values():
        use = arducopter_mask_use(mask)
        assert use is not None and use.pos
    # MAVProxy's `velocity` (4039 = 0x0FC7) and `position` (3576) masks
    vel = arducopter_mask_use(4039)
    assert vel is not None and (vel.pos, vel.vel, vel.acc, vel.yaw, vel.yaw_rate) == (
        False, True, False, False, False)
    pos = arducopter_mask_use(MASK_POS)
    assert pos is not None and (pos.pos, pos.vel, pos.acc) == (True, False, False)
    # x alone ignored: the whole position group is ignored, velocity + acceleration remain
    half = arducopter_mask_use(0x0001)
    assert half is not None and (half.pos, half.vel, half.acc) == (False, True, True)
    # where ArduCopter stops the vehicle instead
    assert arducopter_mask_use(0x0DFC) is None  # every group partly ignored: nothing
    assert arducopter_mask_use(0x0FFF) is None  # nothing at all
    assert arducopter_mask_use(0x0C00 | 0x0200) is None  # force with acceleration used
    assert arducopter_mask_use(0x0C38) is None  # position + acceleration without velocity
    # the force bit with acceleration ignored is harmless
    assert arducopter_mask_use(MASK_POS | 0x0200) is not None
    assert set(GLOBAL_FRAMES) == {0, 3, 5, 6, 10, 11}


def test_an_ftp_request_gets_a_nak_naming_its_opcode_and_seq() -> None:
    req = bytes([7, 1, 3, OP_OPEN_FILE_RO, 5, 0, 0, 0, 0, 0, 0, 0]) + b"@PARA"
    head = parse_header(req.ljust(PAYLOAD_LEN, b"\0"))
    assert (head.seq, head.session, head.opcode, head.size) == (263, 3, OP_OPEN_FILE_RO, 5)
    nak = nak_payload(head, ERR_FILE_NOT_FOUND)
    assert len(nak) == PAYLOAD_LEN
    reply = parse_header(nak)
    assert (reply.seq, reply.session, reply.opcode, reply.req_opcode, reply.size) == (
        264, 3, OP_NAK, OP_OPEN_FILE_RO, 1)
    assert nak[12] == ERR_FILE_NOT_FOUND
    with pytest.raises(ValueError, match="shorter than its header"):
        parse_header(b"\x01\x02")


def test_long_texts_go_in_chunks_that_join_back_whole() -> None:
    assert chunks("short", 9) == [(b"short", 0, 0)]
    text = "x" * 120 + "é"
    parts = chunks(text, 42)
    assert [p[1:] for p in parts] == [(42, 0), (42, 1), (42, 2)]
    assert b"".join(p[0] for p in parts).decode() == "x" * 120 + "?"
    exact = chunks("y" * (2 * CHUNK_LEN), 5)  # a multiple of 50 ends with an empty chunk
    assert [len(p[0]) for p in exact] == [50, 50, 0]
    with pytest.raises(ValueError, match="text_id"):
        chunks("z" * 60, 0)


def test_parameter_ids_and_types() -> None:
    assert decode_param_id(b"RTL_ALT\0\0\0") == "RTL_ALT"
    assert decode_param_id("A" * 16) == "A" * 16
    with pytest.raises(ValueError, match="printable"):
        decode_param_id(b"\x07BAD")
    assert integer_range(INT8) == (-128, 127)
    assert integer_range(INT32) == (-(2**31), 2**31 - 1)
    assert integer_range(REAL32) is None
    with pytest.raises(ValueError, match="unknown MAV_PARAM_TYPE"):
        integer_range(99)


def test_mission_items_read_from_either_message_alike() -> None:
    ints = mav.MAVLink_mission_item_int_message(1, 1, 2, 6, 16, 0, 1, 3.0, 0, 0, math.nan,
                                                430000900, 100000000, 6.0, 0)
    floats = mav.MAVLink_mission_item_message(1, 1, 2, 6, 16, 0, 1, 3.0, 0, 0, math.nan,
                                              43.00009, 10.0, 6.0, 0)
    a, b = item_from_message(ints), item_from_message(floats)
    assert (a.x, a.y, a.z, a.command, a.frame) == (430000900, 100000000, 6.0, 16, 6)
    assert (b.x, b.y) == (a.x, a.y)
    assert math.isnan(a.param4)  # NaN parameters mean "unused" in the protocol
    item = MissionItem(3, 3, 22, z=5.0)
    assert item.int_args(255, 190)[:5] == (255, 190, 3, 3, 22)
    assert item.renumbered(1).seq == 1
    bad = mav.MAVLink_mission_item_message(1, 1, 1, 3, 16, 0, 1, 0, 0, 0, 0, math.inf, 0, 5, 0)
    with pytest.raises(ValueError, match="not finite"):
        item_from_message(bad)
