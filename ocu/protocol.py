"""The app-channel messages between the OCU and the drone, as Python values.

The wire format has exactly one definition: `firmware_app/nav_protocol.c`,
the code that flies. These dataclasses only move their fields into the C
structs and back, and call the C encoders and decoders through the cffi
extension, so the laptop can never disagree with the drone about a byte,
a range or a validation rule. Floats come back as float32, because that is
what travels.

Sans-I/O: bytes in, messages out (and back); no sockets, no radio here.
docs/protocol.md has the byte tables.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, ClassVar

from ocu._firmware import ffi, lib

__all__ = [
    "AGE_UNKNOWN",
    "MTU",
    "PROTOCOL_VERSION",
    "WAYPOINTS_PER_CHUNK",
    "Command",
    "CommandKind",
    "Detection",
    "DownlinkMessage",
    "ObstacleClass",
    "Plan",
    "Pose",
    "ProtocolError",
    "State",
    "UplinkMessage",
    "Waypoints",
    "parse_downlink",
    "parse_uplink",
    "waypoint_chunks",
]

PROTOCOL_VERSION: int = lib.NAV_PROTOCOL_VERSION
AGE_UNKNOWN: int = lib.NAV_AGE_UNKNOWN  # DETECTION.age_ms when the age is not known
# The firmware crops app-channel packets longer than this.
MTU: int = lib.NAV_MTU
WAYPOINTS_PER_CHUNK: int = lib.NAV_WAYPOINTS_PER_CHUNK

# NAV_ERR_* code -> name, read from the header so a new code needs no edit here.
_ERROR_NAMES: dict[int, str] = {
    getattr(lib, name): name for name in dir(lib) if name.startswith("NAV_ERR_")
}


class ProtocolError(ValueError):
    """A message the C codec refused, with its NAV_ERR_* code.

    A ValueError, because it is always about a value: the peer's bytes when
    parsing, our own fields when serializing.
    """

    def __init__(self, code: int, context: str = "") -> None:
        self.code = code
        self.name = _ERROR_NAMES.get(code, f"NAV_ERR_UNKNOWN({code})")
        super().__init__(f"{context}: {self.name}" if context else self.name)


class CommandKind(IntEnum):
    """COMMAND.command, as in nav_protocol.h."""

    TAKEOFF = lib.NAV_CMD_TAKEOFF
    START = lib.NAV_CMD_START
    STOP = lib.NAV_CMD_STOP
    EMERGENCY = lib.NAV_CMD_EMERGENCY


class ObstacleClass(IntEnum):
    """DETECTION.obstacle_class: the four obstacle classes, or none in the frame."""

    CUBE = lib.NAV_CLASS_CUBE
    SHORT = lib.NAV_CLASS_SHORT
    LARGE = lib.NAV_CLASS_LARGE
    COLUMN = lib.NAV_CLASS_COLUMN
    NONE = lib.NAV_CLASS_NONE


def _encode(encoder: Callable[..., int], struct: Any, what: str) -> bytes:
    """Runs a C encoder into an MTU-sized buffer; every message fits one packet."""
    buf = ffi.new("uint8_t[]", MTU)
    n = encoder(struct, buf, MTU)
    if n < 0:
        raise ProtocolError(n, f"cannot serialize {what}")
    return bytes(ffi.buffer(buf, n))


def _decode(decoder: Callable[..., int], ctype: str, data: bytes, what: str) -> Any:
    """Runs a C decoder on the packet's bytes and returns the filled struct."""
    data = bytes(data)
    out = ffi.new(ctype)
    rc = decoder(ffi.from_buffer("uint8_t[]", data), len(data), out)
    if rc != lib.NAV_OK:
        raise ProtocolError(rc, f"cannot parse {what}")
    return out


def _new(ctype: str, what: str, **fields: Any) -> Any:
    """A C struct with the given fields. An integer that does not fit its C
    field would be truncated on the wire; refuse it as the C refuses values."""
    try:
        return ffi.new(ctype, fields)
    except OverflowError as exc:
        raise ProtocolError(lib.NAV_ERR_VALUE, f"cannot serialize {what}: {exc}") from exc


@dataclass(frozen=True)
class Command:
    """OCU -> drone: a flight command. The OCU resends it with the same seq
    until STATE confirms it, so the drone acts on each seq once."""

    seq: int  # u16; a resend of the same command keeps its seq
    command: CommandKind
    arg: float = 0.0  # TAKEOFF: height m (0 = default, else 0.1 .. 2.0); others 0

    TYPE: ClassVar[int] = lib.NAV_MSG_COMMAND

    def serialize(self) -> bytes:
        """The packet's bytes; ProtocolError if the drone would reject it."""
        m = _new("nav_command_t *", "COMMAND", seq=self.seq, command=self.command, arg=self.arg)
        return _encode(lib.nav_encode_command, m, "COMMAND")

    @classmethod
    def parse(cls, data: bytes) -> Command:
        """The message in a packet; ProtocolError if it is malformed."""
        m = _decode(lib.nav_decode_command, "nav_command_t *", data, "COMMAND")
        return cls(seq=m.seq, command=CommandKind(m.command), arg=m.arg)


@dataclass(frozen=True)
class Detection:
    """OCU -> drone: the detector's best obstacle in one camera frame.

    The box (corners xm, ym, xM, yM, px) travels in 1/8 px and the score in
    1/65535 steps, so parsed values are the nearest such steps.
    """

    frame_seq: int  # u32, the camera frame's sequence number
    capture_ms: int  # u32, OCU clock, ms (0 = unknown)
    obstacle_class: ObstacleClass
    score: float  # [0, 1]; 0 with NONE
    xm: float  # box corners, px, inside [0, img_w] x [0, img_h]; 0 with NONE
    ym: float
    xM: float
    yM: float
    img_w: int  # image size, px (> 0 with a box)
    img_h: int
    # u16, ms from capture to sending, the OCU's estimate (AGE_UNKNOWN: none)
    age_ms: int = AGE_UNKNOWN

    TYPE: ClassVar[int] = lib.NAV_MSG_DETECTION

    @classmethod
    def none(
        cls,
        frame_seq: int,
        capture_ms: int,
        img_w: int,
        img_h: int,
        age_ms: int = AGE_UNKNOWN,
    ) -> Detection:
        """A frame without an obstacle. It is still sent: the drone's
        perception failsafe counts frames, not obstacles."""
        return cls(
            frame_seq, capture_ms, ObstacleClass.NONE, 0.0, 0.0, 0.0, 0.0, 0.0, img_w, img_h, age_ms
        )

    def serialize(self) -> bytes:
        """The packet's bytes; ProtocolError if the drone would reject it."""
        m = _new(
            "nav_detection_t *",
            "DETECTION",
            frame_seq=self.frame_seq,
            capture_ms=self.capture_ms,
            obstacle_class=self.obstacle_class,
            score=self.score,
            xm=self.xm,
            ym=self.ym,
            xM=self.xM,
            yM=self.yM,
            img_w=self.img_w,
            img_h=self.img_h,
            age_ms=self.age_ms,
        )
        return _encode(lib.nav_encode_detection, m, "DETECTION")

    @classmethod
    def parse(cls, data: bytes) -> Detection:
        """The message in a packet; ProtocolError if it is malformed."""
        m = _decode(lib.nav_decode_detection, "nav_detection_t *", data, "DETECTION")
        return cls(
            frame_seq=m.frame_seq,
            capture_ms=m.capture_ms,
            obstacle_class=ObstacleClass(m.obstacle_class),
            score=m.score,
            xm=m.xm,
            ym=m.ym,
            xM=m.xM,
            yM=m.yM,
            img_w=m.img_w,
            img_h=m.img_h,
            age_ms=m.age_ms,
        )


@dataclass(frozen=True)
class Waypoints:
    """OCU -> drone: one chunk of a plan upload (waypoint_chunks makes them).

    The drone assembles the chunks of one plan_id and loads the plan when
    all `total` waypoints have arrived; a chunk carries points
    first .. first + len(points) - 1.
    """

    plan_id: int  # u8, changes with every new plan
    total: int  # waypoints in the whole plan, 1 .. 255
    first: int  # index of points[0] in the plan
    points: tuple[tuple[float, float], ...]  # 1 .. WAYPOINTS_PER_CHUNK (x, y), m, global

    TYPE: ClassVar[int] = lib.NAV_MSG_WAYPOINTS

    def serialize(self) -> bytes:
        """The packet's bytes; ProtocolError if the drone would reject it."""
        # Extra points do not fit the struct; count says how many there were,
        # and the C refuses a count above the chunk size.
        xy = [c for point in self.points[:WAYPOINTS_PER_CHUNK] for c in point]
        m = _new(
            "nav_waypoints_t *",
            "WAYPOINTS",
            plan_id=self.plan_id,
            total=self.total,
            first=self.first,
            count=len(self.points),
            xy=xy,
        )
        return _encode(lib.nav_encode_waypoints, m, "WAYPOINTS")

    @classmethod
    def parse(cls, data: bytes) -> Waypoints:
        """The message in a packet; ProtocolError if it is malformed."""
        m = _decode(lib.nav_decode_waypoints, "nav_waypoints_t *", data, "WAYPOINTS")
        points = tuple((m.xy[2 * i], m.xy[2 * i + 1]) for i in range(m.count))
        return cls(plan_id=m.plan_id, total=m.total, first=m.first, points=points)


def waypoint_chunks(plan_id: int, points: Sequence[tuple[float, float]]) -> list[Waypoints]:
    """A plan as the WAYPOINTS chunks that upload it, in order.

    Every chunk is serialized once here, so an invalid plan (empty, longer
    than 255 points, a non-finite coordinate) fails now rather than halfway
    through an upload. The drone's own limit (PLANNER_MAX_WAYPOINTS) is its
    decision: it reports a plan too long in STATE.
    """
    if not points:
        raise ProtocolError(lib.NAV_ERR_VALUE, "a plan needs at least one waypoint")
    chunks = [
        Waypoints(
            plan_id=plan_id,
            total=len(points),
            first=first,
            points=tuple(
                (float(x), float(y)) for x, y in points[first : first + WAYPOINTS_PER_CHUNK]
            ),
        )
        for first in range(0, len(points), WAYPOINTS_PER_CHUNK)
    ]
    for chunk in chunks:
        chunk.serialize()
    return chunks


@dataclass(frozen=True)
class State:
    """Drone -> OCU: the state machine's report, on every change and as a
    heartbeat. Numbers of state, event, result and flags: sm.h."""

    state: int  # ground 0, hovering 1, ready 2, stopping 3
    event: int  # SM_EVENT_*, the latest event
    event_count: int  # u16, events so far (wraps); shows events a lost STATE hid
    waypoint_index: int  # the waypoint headed for
    waypoint_count: int  # waypoints of the loaded plan (0 = none)
    plan_id: int  # id of the loaded plan
    last_cmd_seq: int  # u16, the last command seen
    last_cmd_result: int  # SM_RESULT_* of that command
    flags: int  # SM_FLAG_* bits
    rx_errors: int  # u16, uplink packets rejected so far (wraps)
    time_ms: int  # u32, drone clock

    TYPE: ClassVar[int] = lib.NAV_MSG_STATE
    _FIELDS: ClassVar[tuple[str, ...]] = (
        "state",
        "event",
        "event_count",
        "waypoint_index",
        "waypoint_count",
        "plan_id",
        "last_cmd_seq",
        "last_cmd_result",
        "flags",
        "rx_errors",
        "time_ms",
    )

    def serialize(self) -> bytes:
        """The packet's bytes; ProtocolError if the OCU would reject it."""
        m = _new("nav_state_t *", "STATE", **{f: getattr(self, f) for f in self._FIELDS})
        return _encode(lib.nav_encode_state, m, "STATE")

    @classmethod
    def parse(cls, data: bytes) -> State:
        """The message in a packet; ProtocolError if it is malformed."""
        m = _decode(lib.nav_decode_state, "nav_state_t *", data, "STATE")
        return cls(**{f: getattr(m, f) for f in cls._FIELDS})


@dataclass(frozen=True)
class Pose:
    """Drone -> OCU: the onboard estimate, every 10 ms."""

    time_ms: int  # u32, drone clock
    x: float  # m
    y: float  # m
    z: float  # m
    yaw_deg: float  # deg, counter-clockwise positive

    TYPE: ClassVar[int] = lib.NAV_MSG_POSE

    def serialize(self) -> bytes:
        """The packet's bytes; ProtocolError if the OCU would reject it."""
        m = _new(
            "nav_pose_t *",
            "POSE",
            time_ms=self.time_ms,
            x=self.x,
            y=self.y,
            z=self.z,
            yaw_deg=self.yaw_deg,
        )
        return _encode(lib.nav_encode_pose, m, "POSE")

    @classmethod
    def parse(cls, data: bytes) -> Pose:
        """The message in a packet; ProtocolError if it is malformed."""
        m = _decode(lib.nav_decode_pose, "nav_pose_t *", data, "POSE")
        return cls(time_ms=m.time_ms, x=m.x, y=m.y, z=m.z, yaw_deg=m.yaw_deg)


@dataclass(frozen=True)
class Plan:
    """Drone -> OCU: the planner's output on one tick, for logs and plots."""

    time_ms: int  # u32, drone clock
    frame_seq: int  # u32, the last frame the planner observed
    v_forward: float  # m/s
    yaw_rate: float  # deg/s
    safety: float  # S
    v_rep: float
    risk: float

    TYPE: ClassVar[int] = lib.NAV_MSG_PLAN
    _FIELDS: ClassVar[tuple[str, ...]] = (
        "time_ms",
        "frame_seq",
        "v_forward",
        "yaw_rate",
        "safety",
        "v_rep",
        "risk",
    )

    def serialize(self) -> bytes:
        """The packet's bytes; ProtocolError if the OCU would reject it."""
        m = _new("nav_plan_t *", "PLAN", **{f: getattr(self, f) for f in self._FIELDS})
        return _encode(lib.nav_encode_plan, m, "PLAN")

    @classmethod
    def parse(cls, data: bytes) -> Plan:
        """The message in a packet; ProtocolError if it is malformed."""
        m = _decode(lib.nav_decode_plan, "nav_plan_t *", data, "PLAN")
        return cls(**{f: getattr(m, f) for f in cls._FIELDS})


UplinkMessage = Command | Detection | Waypoints
DownlinkMessage = State | Pose | Plan

_UPLINK: dict[int, Callable[[bytes], UplinkMessage]] = {
    cls.TYPE: cls.parse for cls in (Command, Detection, Waypoints)
}
_DOWNLINK: dict[int, Callable[[bytes], DownlinkMessage]] = {
    cls.TYPE: cls.parse for cls in (State, Pose, Plan)
}


def _message_type(data: bytes, direction: str) -> int:
    kind = lib.nav_peek_type(ffi.from_buffer("uint8_t[]", data), len(data))
    if kind < 0:
        raise ProtocolError(kind, f"cannot parse {direction} packet")
    return int(kind)


def parse_uplink(data: bytes) -> UplinkMessage:
    """An OCU -> drone packet (what a simulated drone receives), by its type byte."""
    data = bytes(data)
    kind = _message_type(data, "uplink")
    if kind not in _UPLINK:
        raise ProtocolError(lib.NAV_ERR_TYPE, f"not an uplink message: type {kind}")
    return _UPLINK[kind](data)


def parse_downlink(data: bytes) -> DownlinkMessage:
    """A drone -> OCU packet (what the OCU receives), by its type byte."""
    data = bytes(data)
    kind = _message_type(data, "downlink")
    if kind not in _DOWNLINK:
        raise ProtocolError(lib.NAV_ERR_TYPE, f"not a downlink message: type {kind}")
    return _DOWNLINK[kind](data)
