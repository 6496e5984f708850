"""The app-channel protocol: byte layout, validation and the C decoders' contract.

The expected bytes are written by hand from the tables in docs/protocol.md,
so these tests check byte order and offsets, not only that the C agrees
with itself.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from ocu._firmware import ffi, lib
from ocu.protocol import (
    MTU,
    Command,
    CommandKind,
    Detection,
    ObstacleClass,
    Plan,
    Pose,
    ProtocolError,
    State,
    Waypoints,
    parse_downlink,
    parse_uplink,
    waypoint_chunks,
)

pytestmark = pytest.mark.unit

# ---- hand-written packets ---------------------------------------------------
# float32 little-endian: 1.0 = 0000803f, -1.0 = 000080bf, 0.5 = 0000003f,
# -0.5 = 000000bf, 2.0 = 00000040, 0.25 = 0000803e, 1.5 = 0000c03f,
# 10.0 = 00002041, 90.0 = 0000b442.

COMMAND_HEX = "01 02 3412 01 0000003f"
COMMAND = Command(seq=0x1234, command=CommandKind.TAKEOFF, arg=0.5)

# score 1.0 -> 0xffff; box in 1/8 px: 10.5 -> 84, 20.25 -> 162, 100.125 -> 801,
# 200.0 -> 1600; image 324 x 244.
# age 0x0140 = 320 ms.
DETECTION_HEX = "02 02 04030201 0d0c0b0a 02 ffff 5400 a200 2103 4006 4401 f400 4001"
DETECTION = Detection(
    frame_seq=0x01020304,
    capture_ms=0x0A0B0C0D,
    obstacle_class=ObstacleClass.LARGE,
    score=1.0,
    xm=10.5,
    ym=20.25,
    xM=100.125,
    yM=200.0,
    img_w=324,
    img_h=244,
    age_ms=320,
)

# No age: NAV_AGE_UNKNOWN.
DETECTION_NONE_HEX = "02 02 07000000 00000000 ff 0000 0000 0000 0000 0000 4401 f400 ffff"
DETECTION_NONE = Detection.none(frame_seq=7, capture_ms=0, img_w=324, img_h=244)

WAYPOINTS_HEX = "03 02 05 07 03 02 0000803f 000080bf 00000040 0000003f"
WAYPOINTS = Waypoints(plan_id=5, total=7, first=3, points=((1.0, -1.0), (2.0, 0.5)))

STATE_HEX = "81 02 02 04 0201 01 03 05 3412 01 05 0900 44332211"
STATE = State(
    state=2,
    event=4,
    event_count=0x0102,
    waypoint_index=1,
    waypoint_count=3,
    plan_id=5,
    last_cmd_seq=0x1234,
    last_cmd_result=1,
    flags=0x05,
    rx_errors=9,
    time_ms=0x11223344,
)

POSE_HEX = "82 02 e8030000 0000803f 000000bf 0000803e 0000b442"
POSE = Pose(time_ms=1000, x=1.0, y=-0.5, z=0.25, yaw_deg=90.0)

PLAN_HEX = "83 02 e8030000 2a000000 0000003f 00002041 0000c03f 0000803e 00000000"
PLAN = Plan(
    time_ms=1000, frame_seq=42, v_forward=0.5, yaw_rate=10.0, safety=1.5, v_rep=0.25, risk=0.0
)

# (message, hex, parse, C decoder, C struct type, offsets of wire floats)
CASES: list[tuple[Any, str, Callable[[bytes], Any], Any, str, tuple[int, ...]]] = [
    (COMMAND, COMMAND_HEX, Command.parse, lib.nav_decode_command, "nav_command_t *", (5,)),
    (DETECTION, DETECTION_HEX, Detection.parse, lib.nav_decode_detection, "nav_detection_t *", ()),
    (
        DETECTION_NONE,
        DETECTION_NONE_HEX,
        Detection.parse,
        lib.nav_decode_detection,
        "nav_detection_t *",
        (),
    ),
    (
        WAYPOINTS,
        WAYPOINTS_HEX,
        Waypoints.parse,
        lib.nav_decode_waypoints,
        "nav_waypoints_t *",
        (6, 10, 14, 18),
    ),
    (STATE, STATE_HEX, State.parse, lib.nav_decode_state, "nav_state_t *", ()),
    (POSE, POSE_HEX, Pose.parse, lib.nav_decode_pose, "nav_pose_t *", (6, 10, 14, 18)),
    (PLAN, PLAN_HEX, Plan.parse, lib.nav_decode_plan, "nav_plan_t *", (10, 14, 18, 22, 26)),
]
IDS = ["command", "detection", "detection_none", "waypoints", "state", "pose", "plan"]

DECODERS: list[tuple[Callable[[bytes], Any], Any, str]] = [
    (Command.parse, lib.nav_decode_command, "nav_command_t *"),
    (Detection.parse, lib.nav_decode_detection, "nav_detection_t *"),
    (Waypoints.parse, lib.nav_decode_waypoints, "nav_waypoints_t *"),
    (State.parse, lib.nav_decode_state, "nav_state_t *"),
    (Pose.parse, lib.nav_decode_pose, "nav_pose_t *"),
    (Plan.parse, lib.nav_decode_plan, "nav_plan_t *"),
]

NAN = struct.pack("<I", 0x7FC00000)
SIGNALLING_NAN = struct.pack("<I", 0x7F800001)
INF = struct.pack("<f", math.inf)
NEG_INF = struct.pack("<f", -math.inf)


def packet(hex_text: str) -> bytes:
    return bytes.fromhex(hex_text.replace(" ", ""))


def error_code(parse: Callable[[bytes], Any], data: bytes) -> int:
    with pytest.raises(ProtocolError) as info:
        parse(data)
    return info.value.code


def serialize_error(message: Any) -> int:
    """The code with which the encoder refuses a message."""
    with pytest.raises(ProtocolError) as info:
        message.serialize()
    return info.value.code


def f32(x: float) -> float:
    """x as the nearest float32, which is what the wire keeps."""
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


def c_decode_leaves_untouched(decoder: Any, ctype: str, data: bytes) -> int:
    """Calls a C decoder on a struct full of a sentinel; asserts it kept it."""
    out = ffi.new(ctype)
    size = ffi.sizeof(out[0])
    ffi.buffer(out)[:] = b"\xa5" * size
    rc = decoder(ffi.from_buffer("uint8_t[]", data), len(data), out)
    assert rc < 0
    assert ffi.buffer(out)[:] == b"\xa5" * size
    return int(rc)


# ---- layout -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("message", "hex_text", "parse", "decoder", "ctype", "floats"), CASES, ids=IDS
)
def test_serializes_to_the_hand_written_bytes(message, hex_text, parse, decoder, ctype, floats):
    assert message.serialize() == packet(hex_text)


@pytest.mark.parametrize(
    ("message", "hex_text", "parse", "decoder", "ctype", "floats"), CASES, ids=IDS
)
def test_parses_the_hand_written_bytes(message, hex_text, parse, decoder, ctype, floats):
    assert parse(packet(hex_text)) == message


@pytest.mark.parametrize(
    ("message", "hex_text", "parse", "decoder", "ctype", "floats"), CASES, ids=IDS
)
def test_every_message_fits_the_app_channel_mtu(message, hex_text, parse, decoder, ctype, floats):
    assert len(packet(hex_text)) <= MTU == 30


def test_largest_messages_fill_the_mtu_exactly():
    full = Waypoints(plan_id=1, total=3, first=0, points=((1.0, 2.0), (3.0, 4.0), (5.0, 6.0)))
    assert len(full.serialize()) == 30
    assert len(PLAN.serialize()) == 30


def test_lengths_match_the_header():
    assert len(COMMAND.serialize()) == lib.NAV_LEN_COMMAND == 9
    assert len(DETECTION.serialize()) == lib.NAV_LEN_DETECTION == 27
    assert len(STATE.serialize()) == lib.NAV_LEN_STATE == 19
    assert len(POSE.serialize()) == lib.NAV_LEN_POSE == 22
    assert len(PLAN.serialize()) == lib.NAV_LEN_PLAN == 30
    one = Waypoints(plan_id=0, total=1, first=0, points=((0.0, 0.0),))
    assert len(one.serialize()) == lib.NAV_LEN_WAYPOINTS_HEADER + 8 == 14


def test_score_is_rounded_to_the_nearest_step():
    # 0.5 * 65535 = 32767.5 rounds (half away from zero) to 0x8000.
    d = Detection(1, 0, ObstacleClass.CUBE, 0.5, 0.0, 0.0, 1.0, 1.0, 2, 2)
    assert d.serialize()[11:13] == bytes.fromhex("0080")
    assert Detection.parse(d.serialize()).score == f32(32768 / 65535)


def test_box_is_rounded_to_the_nearest_eighth_pixel():
    d = Detection(1, 0, ObstacleClass.CUBE, 0.0, 1.06, 1.07, 2.0, 2.0, 4, 4)
    data = d.serialize()
    assert data[13:17] == bytes.fromhex("08000900")  # 8.48 -> 8, 8.56 -> 9
    back = Detection.parse(data)
    assert (back.xm, back.ym) == (1.0, 1.125)


def test_floats_come_back_as_float32():
    back = Pose.parse(Pose(0, 0.1, 0.2, 0.3, 45.1).serialize())
    assert back.x == f32(0.1) != 0.1
    assert back == Pose(0, f32(0.1), f32(0.2), f32(0.3), f32(45.1))


def test_peek_type():
    data = packet(STATE_HEX)
    assert lib.nav_peek_type(ffi.from_buffer("uint8_t[]", data), len(data)) == lib.NAV_MSG_STATE
    assert lib.nav_peek_type(ffi.from_buffer("uint8_t[]", data), 0) == lib.NAV_ERR_LENGTH
    assert lib.nav_peek_type(ffi.NULL, 5) == lib.NAV_ERR_LENGTH


# ---- dispatch -----------------------------------------------------------------


def test_parse_uplink_dispatches_on_the_type_byte():
    assert parse_uplink(packet(COMMAND_HEX)) == COMMAND
    assert parse_uplink(packet(DETECTION_HEX)) == DETECTION
    assert parse_uplink(packet(WAYPOINTS_HEX)) == WAYPOINTS


def test_parse_downlink_dispatches_on_the_type_byte():
    assert parse_downlink(packet(STATE_HEX)) == STATE
    assert parse_downlink(packet(POSE_HEX)) == POSE
    assert parse_downlink(packet(PLAN_HEX)) == PLAN


@pytest.mark.parametrize("hex_text", [STATE_HEX, POSE_HEX, PLAN_HEX, "00 01", "ff"])
def test_parse_uplink_refuses_other_types(hex_text):
    assert error_code(parse_uplink, packet(hex_text)) == lib.NAV_ERR_TYPE


@pytest.mark.parametrize("hex_text", [COMMAND_HEX, DETECTION_HEX, WAYPOINTS_HEX, "80", "84 01"])
def test_parse_downlink_refuses_other_types(hex_text):
    assert error_code(parse_downlink, packet(hex_text)) == lib.NAV_ERR_TYPE


def test_dispatch_refuses_an_empty_packet():
    assert error_code(parse_uplink, b"") == lib.NAV_ERR_LENGTH
    assert error_code(parse_downlink, b"") == lib.NAV_ERR_LENGTH


def test_protocol_error_is_a_value_error_with_a_name():
    with pytest.raises(ValueError, match="NAV_ERR_VERSION") as info:
        State.parse(b"\x81\x03" + bytes(17))
    assert isinstance(info.value, ProtocolError)
    assert (info.value.code, info.value.name) == (lib.NAV_ERR_VERSION, "NAV_ERR_VERSION")


# ---- malformed packets --------------------------------------------------------


@pytest.mark.parametrize(
    ("message", "hex_text", "parse", "decoder", "ctype", "floats"), CASES, ids=IDS
)
def test_every_truncation_is_a_length_error(message, hex_text, parse, decoder, ctype, floats):
    data = packet(hex_text)
    for n in range(len(data)):
        assert error_code(parse, data[:n]) == lib.NAV_ERR_LENGTH, n
        assert c_decode_leaves_untouched(decoder, ctype, data[:n]) == lib.NAV_ERR_LENGTH


@pytest.mark.parametrize(
    ("message", "hex_text", "parse", "decoder", "ctype", "floats"), CASES, ids=IDS
)
def test_one_extra_byte_is_a_length_error(message, hex_text, parse, decoder, ctype, floats):
    data = packet(hex_text) + b"\x00"
    assert error_code(parse, data) == lib.NAV_ERR_LENGTH
    assert c_decode_leaves_untouched(decoder, ctype, data) == lib.NAV_ERR_LENGTH


@pytest.mark.parametrize(
    ("message", "hex_text", "parse", "decoder", "ctype", "floats"), CASES, ids=IDS
)
@pytest.mark.parametrize("version", [0, 1, 3, 255])
def test_other_version_is_refused(message, hex_text, parse, decoder, ctype, floats, version):
    data = bytearray(packet(hex_text))
    data[1] = version
    assert error_code(parse, bytes(data)) == lib.NAV_ERR_VERSION
    assert c_decode_leaves_untouched(decoder, ctype, bytes(data)) == lib.NAV_ERR_VERSION


@pytest.mark.parametrize(
    ("message", "hex_text", "parse", "decoder", "ctype", "floats"), CASES, ids=IDS
)
def test_each_decoder_refuses_the_other_types(message, hex_text, parse, decoder, ctype, floats):
    data = packet(hex_text)
    others = [(p, d, t) for p, d, t in DECODERS if p != parse]
    assert len(others) == 5
    for other_parse, other_decoder, other_ctype in others:
        assert error_code(other_parse, data) == lib.NAV_ERR_TYPE
        assert c_decode_leaves_untouched(other_decoder, other_ctype, data) == lib.NAV_ERR_TYPE


@pytest.mark.parametrize(
    ("message", "hex_text", "parse", "decoder", "ctype", "floats"), CASES, ids=IDS
)
@pytest.mark.parametrize(
    "bad", [NAN, SIGNALLING_NAN, INF, NEG_INF], ids=["nan", "snan", "inf", "-inf"]
)
def test_non_finite_floats_are_refused(message, hex_text, parse, decoder, ctype, floats, bad):
    for offset in floats:
        data = bytearray(packet(hex_text))
        data[offset : offset + 4] = bad
        assert error_code(parse, bytes(data)) == lib.NAV_ERR_VALUE, offset
        assert c_decode_leaves_untouched(decoder, ctype, bytes(data)) == lib.NAV_ERR_VALUE


def command_bytes(command: int, arg: bytes) -> bytes:
    return bytes([lib.NAV_MSG_COMMAND, lib.NAV_PROTOCOL_VERSION, 1, 0, command]) + arg


@pytest.mark.parametrize("command", [0, 5, 127, 255])
def test_unknown_command_is_refused(command):
    data = command_bytes(command, bytes(4))
    assert error_code(Command.parse, data) == lib.NAV_ERR_COMMAND
    assert (
        c_decode_leaves_untouched(lib.nav_decode_command, "nav_command_t *", data)
        == lib.NAV_ERR_COMMAND
    )


@pytest.mark.parametrize(
    ("command", "arg", "ok"),
    [
        (CommandKind.TAKEOFF, 0.0, True),
        (CommandKind.TAKEOFF, 0.1, True),
        (CommandKind.TAKEOFF, 2.0, True),
        (CommandKind.TAKEOFF, 0.09, False),
        (CommandKind.TAKEOFF, 2.01, False),
        (CommandKind.TAKEOFF, -0.5, False),
        (CommandKind.START, 0.0, True),
        (CommandKind.START, 0.5, False),
        (CommandKind.STOP, 1.0, False),
        (CommandKind.EMERGENCY, 0.0, True),
        (CommandKind.EMERGENCY, -1.0, False),
    ],
)
def test_command_argument_range(command, arg, ok):
    data = command_bytes(command, struct.pack("<f", arg))
    if ok:
        assert Command.parse(data) == Command(1, command, f32(arg))
        assert Command(1, command, arg).serialize() == data
    else:
        assert error_code(Command.parse, data) == lib.NAV_ERR_VALUE
        assert serialize_error(Command(1, command, arg)) == lib.NAV_ERR_VALUE


def detection_bytes(
    cls: int, score: int, box: tuple[int, int, int, int], w: int, h: int, age: int = 100
) -> bytes:
    return bytes([lib.NAV_MSG_DETECTION, lib.NAV_PROTOCOL_VERSION]) + struct.pack(
        "<IIBH4HHHH", 9, 0, cls, score, *box, w, h, age
    )


@pytest.mark.parametrize(
    ("box", "w", "h"),
    [
        ((0, 0, 8 * 325, 8), 324, 244),  # xM right of the image
        ((0, 0, 8, 8 * 245), 324, 244),  # yM below the image
        ((80, 0, 79, 8), 324, 244),  # inverted in x
        ((0, 80, 8, 79), 324, 244),  # inverted in y
        ((0, 0, 0, 0), 0, 244),  # zero image width
        ((0, 0, 0, 0), 324, 0),  # zero image height
    ],
    ids=["right", "below", "inverted_x", "inverted_y", "zero_w", "zero_h"],
)
def test_bad_boxes_are_refused(box, w, h):
    data = detection_bytes(ObstacleClass.SHORT, 100, box, w, h)
    assert error_code(Detection.parse, data) == lib.NAV_ERR_BOX
    assert (
        c_decode_leaves_untouched(lib.nav_decode_detection, "nav_detection_t *", data)
        == lib.NAV_ERR_BOX
    )
    xm, ym, xM, yM = (v / 8 for v in box)
    refused = Detection(9, 0, ObstacleClass.SHORT, 0.5, xm, ym, xM, yM, w, h)
    assert serialize_error(refused) == lib.NAV_ERR_BOX


def test_box_touching_the_image_edges_is_accepted():
    data = detection_bytes(ObstacleClass.COLUMN, 0, (0, 0, 8 * 324, 8 * 244), 324, 244)
    d = Detection.parse(data)
    assert (d.xm, d.ym, d.xM, d.yM) == (0.0, 0.0, 324.0, 244.0)
    assert d.serialize() == data


@pytest.mark.parametrize("field", [1, 2, 3, 4, 5])  # score, xm, ym, xM, yM
def test_none_with_a_score_or_box_is_refused(field):
    values = [0, 0, 0, 0, 0]
    values[field - 1] = 1
    data = detection_bytes(ObstacleClass.NONE, values[0], tuple(values[1:]), 324, 244)  # type: ignore[arg-type]
    assert error_code(Detection.parse, data) == lib.NAV_ERR_VALUE
    assert (
        c_decode_leaves_untouched(lib.nav_decode_detection, "nav_detection_t *", data)
        == lib.NAV_ERR_VALUE
    )
    floats = [0.0] * 5
    floats[field - 1] = 0.125
    refused = Detection(9, 0, ObstacleClass.NONE, *floats, 324, 244)
    assert serialize_error(refused) == lib.NAV_ERR_VALUE


def test_none_allows_any_image_size():
    data = detection_bytes(ObstacleClass.NONE, 0, (0, 0, 0, 0), 0, 0)
    assert Detection.parse(data) == Detection.none(9, 0, 0, 0, age_ms=100)


@pytest.mark.parametrize("cls", [4, 100, 254])
def test_unknown_obstacle_class_is_refused(cls):
    data = detection_bytes(cls, 0, (0, 0, 8, 8), 324, 244)
    assert error_code(Detection.parse, data) == lib.NAV_ERR_VALUE
    assert (
        c_decode_leaves_untouched(lib.nav_decode_detection, "nav_detection_t *", data)
        == lib.NAV_ERR_VALUE
    )


def waypoints_bytes(total: int, first: int, count: int, points: int | None = None) -> bytes:
    n = count if points is None else points
    body = struct.pack(f"<{2 * n}f", *range(2 * n))
    return bytes([lib.NAV_MSG_WAYPOINTS, lib.NAV_PROTOCOL_VERSION, 1, total, first, count]) + body


@pytest.mark.parametrize(
    ("total", "first", "count", "points"),
    [
        (3, 0, 0, 0),  # empty chunk
        (9, 0, 4, 4),  # more than a chunk holds (and more than the MTU)
        (0, 0, 1, 1),  # empty plan
        (4, 2, 3, 3),  # runs past the plan's end
        (255, 254, 3, 3),  # first + count wraps a byte
    ],
)
def test_bad_waypoint_chunks_are_refused(total, first, count, points):
    data = waypoints_bytes(total, first, count, points)
    assert error_code(Waypoints.parse, data) == lib.NAV_ERR_VALUE
    assert (
        c_decode_leaves_untouched(lib.nav_decode_waypoints, "nav_waypoints_t *", data)
        == lib.NAV_ERR_VALUE
    )
    refused = Waypoints(1, total, first, tuple((2.0 * i, 2.0 * i + 1) for i in range(points)))
    assert serialize_error(refused) == lib.NAV_ERR_VALUE


def test_waypoint_length_must_match_the_count():
    assert error_code(Waypoints.parse, waypoints_bytes(3, 0, 2, points=3)) == lib.NAV_ERR_LENGTH
    assert error_code(Waypoints.parse, waypoints_bytes(3, 0, 3, points=2)) == lib.NAV_ERR_LENGTH


def test_last_chunk_may_end_the_plan():
    assert Waypoints.parse(waypoints_bytes(255, 252, 3)).first == 252


@pytest.mark.parametrize("state", [4, 128, 255])
def test_unknown_state_is_refused(state):
    data = bytearray(packet(STATE_HEX))
    data[2] = state
    assert error_code(State.parse, bytes(data)) == lib.NAV_ERR_VALUE
    assert (
        c_decode_leaves_untouched(lib.nav_decode_state, "nav_state_t *", bytes(data))
        == lib.NAV_ERR_VALUE
    )
    refused = State(**{**STATE.__dict__, "state": state})
    assert serialize_error(refused) == lib.NAV_ERR_VALUE


def test_null_pointers_are_length_errors():
    data = packet(POSE_HEX)
    out = ffi.new("nav_pose_t *")
    buf = ffi.new("uint8_t[]", MTU)
    assert lib.nav_decode_pose(ffi.NULL, len(data), out) == lib.NAV_ERR_LENGTH
    assert lib.nav_decode_pose(ffi.from_buffer("uint8_t[]", data), len(data), ffi.NULL) == (
        lib.NAV_ERR_LENGTH
    )
    assert lib.nav_encode_pose(ffi.NULL, buf, MTU) == lib.NAV_ERR_LENGTH
    assert lib.nav_encode_pose(out, ffi.NULL, MTU) == lib.NAV_ERR_LENGTH


def test_decoder_writes_its_output_on_success():
    out = ffi.new("nav_state_t *")
    ffi.buffer(out)[:] = b"\xa5" * ffi.sizeof("nav_state_t")
    data = packet(STATE_HEX)
    assert lib.nav_decode_state(ffi.from_buffer("uint8_t[]", data), len(data), out) == lib.NAV_OK
    assert (out.state, out.time_ms, out.rx_errors) == (2, 0x11223344, 9)


def test_waypoint_decoder_zeroes_the_unused_points():
    out = ffi.new("nav_waypoints_t *")
    ffi.buffer(out)[:] = b"\xa5" * ffi.sizeof("nav_waypoints_t")
    data = packet(WAYPOINTS_HEX)
    assert lib.nav_decode_waypoints(ffi.from_buffer("uint8_t[]", data), len(data), out) == 0
    assert list(out.xy) == [1.0, -1.0, 2.0, 0.5, 0.0, 0.0]


# ---- encoders -----------------------------------------------------------------

ENCODERS = [
    (lib.nav_encode_command, "nav_command_t *", {"seq": 1, "command": 1}, 9),
    (
        lib.nav_encode_detection,
        "nav_detection_t *",
        {"obstacle_class": 255, "img_w": 1, "img_h": 1},
        27,
    ),
    (lib.nav_encode_waypoints, "nav_waypoints_t *", {"total": 1, "count": 1}, 14),
    (lib.nav_encode_state, "nav_state_t *", {}, 19),
    (lib.nav_encode_pose, "nav_pose_t *", {}, 22),
    (lib.nav_encode_plan, "nav_plan_t *", {}, 30),
]


@pytest.mark.parametrize(("encoder", "ctype", "fields", "length"), ENCODERS)
def test_encoder_needs_room_and_writes_nothing_without_it(encoder, ctype, fields, length):
    m = ffi.new(ctype, fields)
    buf = ffi.new("uint8_t[]", MTU)
    ffi.buffer(buf)[:] = b"\xa5" * MTU
    assert encoder(m, buf, length - 1) == lib.NAV_ERR_LENGTH
    assert ffi.buffer(buf)[:] == b"\xa5" * MTU
    assert encoder(m, buf, length) == length


@pytest.mark.parametrize(
    ("message", "code"),
    [
        (Command(1, 9, 0.0), lib.NAV_ERR_COMMAND),  # type: ignore[arg-type]
        (Command(1, CommandKind.TAKEOFF, math.nan), lib.NAV_ERR_VALUE),
        (Command(1, CommandKind.TAKEOFF, math.inf), lib.NAV_ERR_VALUE),
        (Command(70000, CommandKind.STOP), lib.NAV_ERR_VALUE),  # seq is u16
        (Detection(1, 0, 4, 0.5, 0, 0, 1, 1, 2, 2), lib.NAV_ERR_VALUE),  # type: ignore[arg-type]
        (Detection(1, 0, ObstacleClass.CUBE, math.nan, 0, 0, 1, 1, 2, 2), lib.NAV_ERR_VALUE),
        (Detection(1, 0, ObstacleClass.CUBE, 1.01, 0, 0, 1, 1, 2, 2), lib.NAV_ERR_VALUE),
        (Detection(1, 0, ObstacleClass.CUBE, -0.01, 0, 0, 1, 1, 2, 2), lib.NAV_ERR_VALUE),
        (Detection(1, 0, ObstacleClass.CUBE, 0.5, math.nan, 0, 1, 1, 2, 2), lib.NAV_ERR_VALUE),
        (Detection(1, 0, ObstacleClass.CUBE, 0.5, 0, 0, math.inf, 1, 2, 2), lib.NAV_ERR_VALUE),
        (Detection(1, 0, ObstacleClass.CUBE, 0.5, -0.5, 0, 1, 1, 2, 2), lib.NAV_ERR_BOX),
        # Inside a 9000 px image, but past 8191.875 px, the fixed point's range.
        (Detection(1, 0, ObstacleClass.CUBE, 0.5, 0, 0, 8200, 1, 9000, 2), lib.NAV_ERR_BOX),
        (Detection(1, 0, ObstacleClass.NONE, 0.0, 0, 0, 0, math.nan, 2, 2), lib.NAV_ERR_VALUE),
        (Waypoints(1, 1, 0, ((math.nan, 0.0),)), lib.NAV_ERR_VALUE),
        (Waypoints(1, 2, 0, ((0.0, 0.0), (0.0, -math.inf))), lib.NAV_ERR_VALUE),
        (Waypoints(1, 300, 0, ((0.0, 0.0),)), lib.NAV_ERR_VALUE),  # total is u8
        (Pose(0, 0.0, math.nan, 0.0, 0.0), lib.NAV_ERR_VALUE),
        (Pose(0, 0.0, 0.0, 0.0, math.inf), lib.NAV_ERR_VALUE),
        (Pose(0, 1e39, 0.0, 0.0, 0.0), lib.NAV_ERR_VALUE),  # inf as a float32
        (Plan(0, 0, 0.0, 0.0, 0.0, 0.0, math.nan), lib.NAV_ERR_VALUE),
        (Plan(0, 0, -math.inf, 0.0, 0.0, 0.0, 0.0), lib.NAV_ERR_VALUE),
        (State(4, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0), lib.NAV_ERR_VALUE),
        (State(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, -1), lib.NAV_ERR_VALUE),  # time_ms is u32
    ],
)
def test_encoder_refuses_invalid_messages(message, code):
    assert serialize_error(message) == code


def test_waypoint_chunks_split_a_plan():
    points = [(float(i), -float(i)) for i in range(7)]
    chunks = waypoint_chunks(4, points)
    assert [(c.plan_id, c.total, c.first, len(c.points)) for c in chunks] == [
        (4, 7, 0, 3),
        (4, 7, 3, 3),
        (4, 7, 6, 1),
    ]
    assert [p for c in chunks for p in c.points] == points
    assert all(Waypoints.parse(c.serialize()) == c for c in chunks)


def test_waypoint_chunks_of_a_short_plan():
    assert waypoint_chunks(0, [(1.0, 2.0)]) == [Waypoints(0, 1, 0, ((1.0, 2.0),))]


@pytest.mark.parametrize(
    "points",
    [[], [(0.0, math.nan)], [(0.0, 0.0)] * 256],
    ids=["empty", "nan", "too_long"],
)
def test_waypoint_chunks_refuse_an_invalid_plan(points):
    with pytest.raises(ProtocolError) as info:
        waypoint_chunks(1, points)
    assert info.value.code == lib.NAV_ERR_VALUE


# ---- properties ---------------------------------------------------------------

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
finite32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


@st.composite
def commands(draw: st.DrawFn) -> Command:
    kind = draw(st.sampled_from(CommandKind))
    arg = 0.0
    if kind == CommandKind.TAKEOFF:
        arg = draw(st.just(0.0) | st.floats(f32(0.1), 2.0, width=32))
    return Command(draw(u16), kind, arg)


@st.composite
def detections(draw: st.DrawFn) -> Detection:
    frame_seq, capture_ms = draw(u32), draw(u32)
    if draw(st.booleans()):
        return Detection.none(frame_seq, capture_ms, draw(u16), draw(u16))
    # Values on the fixed-point grid survive the trip exactly.
    w, h = draw(st.integers(1, 8191)), draw(st.integers(1, 8191))
    xs = sorted(draw(st.lists(st.integers(0, 8 * w), min_size=2, max_size=2)))
    ys = sorted(draw(st.lists(st.integers(0, 8 * h), min_size=2, max_size=2)))
    score = f32(draw(u16) / 65535)
    cls = draw(st.sampled_from([c for c in ObstacleClass if c != ObstacleClass.NONE]))
    return Detection(
        frame_seq, capture_ms, cls, score, xs[0] / 8, ys[0] / 8, xs[1] / 8, ys[1] / 8, w, h
    )


@st.composite
def waypoints(draw: st.DrawFn) -> Waypoints:
    count = draw(st.integers(1, 3))
    total = draw(st.integers(count, 255))
    first = draw(st.integers(0, total - count))
    points = tuple((draw(finite32), draw(finite32)) for _ in range(count))
    return Waypoints(draw(u8), total, first, points)


states = st.builds(State, st.integers(0, 3), u8, u16, u8, u8, u8, u16, u8, u8, u16, u32)
poses = st.builds(Pose, u32, finite32, finite32, finite32, finite32)
plans = st.builds(Plan, u32, u32, finite32, finite32, finite32, finite32, finite32)
messages = st.one_of(commands(), detections(), waypoints(), states, poses, plans)


@given(messages)
def test_parse_inverts_serialize(message):
    data = message.serialize()
    assert len(data) <= MTU
    assert type(message).parse(data) == message
    assert (parse_uplink if data[0] < 0x80 else parse_downlink)(data) == message


@given(
    st.floats(0.0, 1.0),
    st.floats(0.0, 324.0),
    st.floats(0.0, 324.0),
)
def test_quantisation_stays_within_half_a_step(score, a, b):
    xm, xM = min(a, b), max(a, b)
    d = Detection(1, 0, ObstacleClass.CUBE, score, xm, 0.0, xM, 244.0, 324, 244)
    back = Detection.parse(d.serialize())
    assert abs(back.score - score) <= 0.5 / 65535 + 1e-7
    # Half a 1/8 px step, plus the float32 rounding of the pixel the C receives.
    px_bound = 1 / 16 + 324.0 * 2.0**-24
    assert abs(back.xm - xm) <= px_bound and abs(back.xM - xM) <= px_bound
    assert Detection.parse(back.serialize()) == back  # a parsed message is a fixed point


@given(st.binary(max_size=40))
def test_random_bytes_parse_or_raise_protocol_error(data):
    for parse in (parse_uplink, parse_downlink, *(p for p, _, _ in DECODERS)):
        try:
            message = parse(data)
        except ProtocolError:
            continue
        # Whatever is accepted is canonical: it re-encodes to the same bytes.
        assert message.serialize() == data


@given(
    st.sampled_from([1, 2, 3, 129, 130, 131]),
    st.binary(min_size=0, max_size=28),
)
def test_random_bodies_parse_or_raise_protocol_error(kind, body):
    # Type and version right, so the field checks are what is exercised.
    data = bytes([kind, lib.NAV_PROTOCOL_VERSION]) + body
    parse = parse_uplink if kind < 0x80 else parse_downlink
    try:
        message = parse(data)
    except ProtocolError as exc:
        assert exc.code in (
            lib.NAV_ERR_LENGTH,
            lib.NAV_ERR_VALUE,
            lib.NAV_ERR_BOX,
            lib.NAV_ERR_COMMAND,
        )
        return
    assert message.serialize() == data
