"""Sans-I/O codec for CPX over TCP, the AI-deck's packet stream, and its image protocol.

Bytes go in (:meth:`CPXParser.receive_data`, :meth:`CPXParser.receive_eof`), events
come out (:meth:`CPXParser.events`). Nothing here touches a socket or an event loop,
so the asyncio shell (:mod:`ocu.deck`), the simulator and the tests share one parser.

Wire format (see ``docs/cpx.md``)::

    uint16 length (LE, counts routing header + data) | routing header (2 B) | data

Routing header byte 0: destination bits 0-2, source bits 3-5, lastPacket bit 6,
bit 7 reserved; byte 1: function bits 0-5, version bits 6-7.

The image stream (function APP, GAP8 -> WIFI_HOST) is an image-header packet of 11 data
bytes (``'<BHHBBI'``: magic 0xBC, width, height, depth, type, size) followed by data
chunks until ``size`` bytes have arrived. ``lastPacket`` is 1 on every packet of the real
deck, so only ``size`` delimits frames.

Errors: the peer's garbage never raises; it is counted in :class:`CPXStats` and the
parser resynchronises. Misuse of the API by the caller raises :class:`CPXLocalError`;
the explicit one-packet decoder :meth:`CPXPacket.parse` raises :class:`CPXFormatError`.
"""

from __future__ import annotations

import enum
import struct
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, fields

import numpy as np

__all__ = [
    "IMAGE_HEADER_MAGIC",
    "MAX_DATA_SIZE",
    "MAX_DIMENSION",
    "MAX_FRAME_SIZE",
    "MAX_PACKET_LENGTH",
    "CPXError",
    "CPXFormatError",
    "CPXFunction",
    "CPXLocalError",
    "CPXPacket",
    "CPXParser",
    "CPXStats",
    "CPXTarget",
    "EndOfStream",
    "Event",
    "Frame",
    "FrameDecodeError",
    "FrameDropped",
    "FrameFormat",
    "FrameReceived",
    "ImageHeader",
    "PacketReceived",
    "encode_frame",
    "encode_image_header",
    "encode_packet",
    "max_jpeg_size",
]

# --------------------------------------------------------------------------- limits

#: Bytes of the little-endian length prefix in front of every packet on TCP.
LENGTH_PREFIX_SIZE = 2
#: Bytes of the routing header, counted in ``length``.
ROUTING_HEADER_SIZE = 2
#: The ESP32 firmware's Wi-Fi MTU (routing header + data). The deck never sends a longer
#: packet, so any larger ``length`` on the wire is garbage, not a big packet.
MAX_PACKET_LENGTH = 1022
#: A packet always carries its routing header; a zero-data packet is legal.
MIN_PACKET_LENGTH = ROUTING_HEADER_SIZE
#: At most 1020 data bytes per packet (MTU minus the routing header).
MAX_DATA_SIZE = MAX_PACKET_LENGTH - ROUTING_HEADER_SIZE

#: First byte of the image header, Bitcraze's wifi-img-streamer constant.
IMAGE_HEADER_MAGIC = 0xBC
_IMAGE_HEADER = struct.Struct("<BHHBBI")
#: 11 data bytes; the header packet therefore has length 13 (``0D 00``).
IMAGE_HEADER_SIZE = _IMAGE_HEADER.size
IMAGE_HEADER_PACKET_LENGTH = ROUTING_HEADER_SIZE + IMAGE_HEADER_SIZE
#: Largest accepted width or height. The AI-deck's HM01B0 gives 324 x 324 at most and
#: the GAP8 cannot hold much more in RAM; 2048 leaves room for other camera modules
#: while still rejecting headers made of random bytes (a uint16 reaches 65535).
MAX_DIMENSION = 2048
#: Largest accepted bytes per pixel: 1 (mono or Bayer) up to 4 (RGBA-like output).
MAX_DEPTH = 4
#: Largest accepted frame ``size``: the AI-deck's external HyperRAM is 8 MiB, so the GAP8
#: cannot produce a larger frame. It also bounds what the parser buffers per frame.
MAX_FRAME_SIZE = 8 * 1024 * 1024
#: JPEG bound as a multiple of the raw size: baseline JPEG of pure noise at quality 100
#: measures about 1.63 x the raw size for 8-bit greyscale (0.69 x for BGR), so 2 x never
#: rejects a real frame while still bounding a corrupt ``size`` field.
JPEG_EXPANSION_LIMIT = 2
#: Plus room for JPEG markers, quantisation and Huffman tables (~600 B in practice).
JPEG_OVERHEAD_LIMIT = 4096
#: Header packets checked in a row before resynchronising on a packet that is not an
#: image header: random bytes pass one routing/length check with odds of about 1e-5,
#: three in a chain essentially never.
RESYNC_CHAIN_PACKETS = 3
#: Bytes of a cut-off image-header packet (length, routing and magic: 40 bits) that
#: count as a real header when the stream ends before the rest: random data shows them
#: with odds of about 1e-12, so a frame is dropped for them, not delivered.
HEADER_EVIDENCE = 5


def max_jpeg_size(width: int, height: int, depth: int) -> int:
    """Largest plausible ``size`` of a JPEG frame of these dimensions (see the limits)."""
    return min(MAX_FRAME_SIZE, JPEG_EXPANSION_LIMIT * width * height * depth + JPEG_OVERHEAD_LIMIT)


# --------------------------------------------------------------------------- errors


class CPXError(Exception):
    """Base class of this module's errors."""


class CPXLocalError(CPXError):
    """We misused the API (e.g. fed data after EOF, or asked to encode an impossible
    packet). Never raised because of what the peer sent."""


class CPXFormatError(CPXError, ValueError):
    """Bytes handed to an explicit decoder (:meth:`CPXPacket.parse`) are not a valid
    packet. The streaming parser never raises this: it counts and resynchronises."""


class FrameDecodeError(CPXError, ValueError):
    """A frame's bytes cannot be turned into pixels (bad JPEG, unsupported depth)."""


# --------------------------------------------------------------------------- enums


class CPXTarget(enum.IntEnum):
    """Routing targets (3-bit fields of routing byte 0)."""

    STM32 = 1  #: the Crazyflie's main MCU
    ESP32 = 2  #: the AI-deck's Wi-Fi MCU (NINA module)
    WIFI_HOST = 3  #: the laptop over TCP (cflib calls it HOST)
    GAP8 = 4  #: the AI-deck's vision processor


class CPXFunction(enum.IntEnum):
    """Functions (6-bit field of routing byte 1)."""

    SYSTEM = 1
    CONSOLE = 2
    CRTP = 3
    WIFI_CTRL = 4
    APP = 5  #: user applications; the image stream uses it
    TEST = 14
    BOOTLOADER = 15


class FrameFormat(enum.IntEnum):
    """The image header's ``type`` byte."""

    RAW = 0
    JPEG = 1


#: Capture to the frame's last byte at the OCU, mean and sd, s, as measured on
#: the AI-deck (paper Sec. IV-A; spec cpx.md). The stream carries no capture
#: time, so the OCU estimates a frame's age from these means.
CAPTURE_TO_ARRIVAL_S: dict[FrameFormat, tuple[float, float]] = {
    FrameFormat.RAW: (0.326, 0.048),
    FrameFormat.JPEG: (0.223, 0.054),
}


CPX_VERSION = 0

_TARGET_OK = tuple(v in CPXTarget._value2member_map_ for v in range(8))
_FUNCTION_OK = tuple(v in CPXFunction._value2member_map_ for v in range(64))


def _route_byte0(destination: int, source: int, last_packet: bool) -> int:
    return (destination & 0x7) | ((source & 0x7) << 3) | (0x40 if last_packet else 0)


def _route_byte1(function: int, version: int) -> int:
    return (function & 0x3F) | ((version & 0x3) << 6)


def _plausible_routing(r0: int, r1: int) -> bool:
    """A routing header any real CPX peer could send: reserved bit clear, known source,
    destination and function, version 0 (cflib itself rejects other versions)."""
    return (
        not (r0 & 0x80)
        and _TARGET_OK[r0 & 0x7]
        and _TARGET_OK[(r0 >> 3) & 0x7]
        and _FUNCTION_OK[r1 & 0x3F]
        and (r1 >> 6) == CPX_VERSION
    )


def _build_plausible_lut() -> np.ndarray:
    lut = np.zeros((256, 256), dtype=bool)
    for r0 in range(256):
        for r1 in range(256):
            lut[r0, r1] = _plausible_routing(r0, r1)
    return lut


#: (r0, r1) -> plausible, for the vectorised resync scan.
_ROUTING_LUT = _build_plausible_lut()

#: Routing bytes of the image stream: dest WIFI_HOST, src GAP8, lastPacket 1; APP, v0.
IMAGE_ROUTE0 = _route_byte0(CPXTarget.WIFI_HOST, CPXTarget.GAP8, True)  # 0x63
IMAGE_ROUTE1 = _route_byte1(CPXFunction.APP, CPX_VERSION)  # 0x05
#: Routing byte 0 with lastPacket masked off: the flag does not matter for images.
_IMAGE_ROUTE0_NOLAST = IMAGE_ROUTE0 & ~0x40
#: The first bytes of every image-header packet (routing byte 0 compared without
#: lastPacket); searched for inside frame chunks.
_HEADER_START = bytes((IMAGE_HEADER_PACKET_LENGTH, 0, IMAGE_ROUTE0, IMAGE_ROUTE1, 0xBC))
#: Bytes 3-4 of an image-header packet (``05 BC``): rare in any data, so a cheap
#: bytes.find() on them finds every candidate inside a chunk.
_HEADER_ANCHOR = _HEADER_START[3:5]
_HEADER_WIRE_SIZE = LENGTH_PREFIX_SIZE + IMAGE_HEADER_PACKET_LENGTH  # 15


def _header_prefix_matches(buf: bytearray, i: int, n: int) -> bool:
    """The bytes from ``i`` (up to ``n``, at most 5) begin an image-header packet."""
    for k in range(min(n - i, len(_HEADER_START))):
        b = buf[i + k] & ~0x40 if k == 2 else buf[i + k]
        if b != (_IMAGE_ROUTE0_NOLAST if k == 2 else _HEADER_START[k]):
            return False
    return True


def _is_header_at(buf: bytearray, i: int) -> bool:
    """A whole, plausible image-header packet starts at ``i`` (15 bytes available)."""
    return _header_prefix_matches(buf, i, i + 5) and (
        ImageHeader.parse(buf[i + 4 : i + _HEADER_WIRE_SIZE]) is not None
    )


def _embedded_header(buf: bytearray, lo: int, hi: int) -> int:
    """First offset in ``[lo, hi)`` where a whole image-header packet lies inside
    ``buf[lo:hi]``, or -1. Such a chunk swallowed the next frame's header: its length
    field pointed past bytes that were lost, so it is not image data."""
    j = lo + 3
    stop = hi - _HEADER_WIRE_SIZE + 3  # anchor offset of the last candidate that fits
    while j <= stop:
        j = buf.find(_HEADER_ANCHOR, j, stop + 2)
        if j < 0:
            return -1
        if _is_header_at(buf, j - 3):
            return j - 3
        j += 1
    return -1


def _straddling_header(buf: bytearray, lo: int, end: int, n: int, eof: bool) -> int | None:
    """An image-header packet that starts in a frame's last chunk (``[lo, end)``) and
    runs past its end: the chunk was cut short and swallowed the header's first bytes.

    Returns its offset, -1 if there is none, or None while the bytes up to ``n`` are a
    prefix of one and cannot tell (at most 14 more bytes decide). At the end of the
    stream a prefix of :data:`HEADER_EVIDENCE` bytes counts as a header.
    """
    for i in range(max(lo, end - _HEADER_WIRE_SIZE + 1), end):
        if not _header_prefix_matches(buf, i, n):
            continue
        if n - i >= _HEADER_WIRE_SIZE:
            if _is_header_at(buf, i):
                return i
            continue
        if not eof:
            return None
        if n - i >= HEADER_EVIDENCE:
            return i
    return -1


# --------------------------------------------------------------------------- packets


@dataclass(frozen=True, slots=True)
class CPXPacket:
    """One CPX packet: routing and data (at most :data:`MAX_DATA_SIZE` bytes)."""

    destination: CPXTarget
    source: CPXTarget
    function: CPXFunction
    data: bytes = b""
    last_packet: bool = True
    version: int = CPX_VERSION

    def routing_header(self) -> bytes:
        """The 2 routing bytes (what cflib's ``wireData`` starts with)."""
        return bytes(
            (
                _route_byte0(self.destination, self.source, self.last_packet),
                _route_byte1(self.function, self.version),
            )
        )

    def serialize(self) -> bytes:
        """Wire bytes on TCP: length prefix, routing header, data."""
        if len(self.data) > MAX_DATA_SIZE:
            raise CPXLocalError(f"{len(self.data)} data bytes exceed the {MAX_DATA_SIZE} MTU")
        if not 0 <= self.version <= 3:
            raise CPXLocalError(f"version {self.version} does not fit in 2 bits")
        length = ROUTING_HEADER_SIZE + len(self.data)
        return length.to_bytes(2, "little") + self.routing_header() + bytes(self.data)

    @classmethod
    def from_routed(cls, routed: bytes | bytearray | memoryview) -> CPXPacket:
        """Decode routing header + data (no length prefix), as cflib's ``wireData``."""
        if len(routed) < ROUTING_HEADER_SIZE:
            raise CPXFormatError("packet shorter than its routing header")
        if len(routed) > MAX_PACKET_LENGTH:
            raise CPXFormatError(f"packet of {len(routed)} bytes exceeds the MTU")
        r0, r1 = routed[0], routed[1]
        if not _plausible_routing(r0, r1):
            raise CPXFormatError(f"invalid routing header {r0:02x} {r1:02x}")
        return cls(
            destination=CPXTarget(r0 & 0x7),
            source=CPXTarget((r0 >> 3) & 0x7),
            function=CPXFunction(r1 & 0x3F),
            data=bytes(routed[ROUTING_HEADER_SIZE:]),
            last_packet=bool(r0 & 0x40),
            version=r1 >> 6,
        )

    @classmethod
    def parse(cls, wire: bytes | bytearray | memoryview) -> CPXPacket:
        """Decode exactly one packet with its length prefix; the inverse of serialize."""
        if len(wire) < LENGTH_PREFIX_SIZE:
            raise CPXFormatError("no length prefix")
        length = wire[0] | (wire[1] << 8)
        if not MIN_PACKET_LENGTH <= length <= MAX_PACKET_LENGTH:
            raise CPXFormatError(f"length {length} outside {MIN_PACKET_LENGTH}..MTU")
        if len(wire) != LENGTH_PREFIX_SIZE + length:
            raise CPXFormatError(f"length field says {length}, got {len(wire) - 2} bytes")
        return cls.from_routed(wire[LENGTH_PREFIX_SIZE:])


def encode_packet(
    destination: CPXTarget,
    source: CPXTarget,
    function: CPXFunction,
    data: bytes | bytearray | memoryview = b"",
    *,
    last_packet: bool = True,
    version: int = CPX_VERSION,
) -> bytes:
    """Wire bytes of one packet (length prefix included)."""
    return CPXPacket(destination, source, function, bytes(data), last_packet, version).serialize()


# --------------------------------------------------------------------------- images


@dataclass(frozen=True, slots=True)
class ImageHeader:
    """The image stream's header packet payload (``'<BHHBBI'``)."""

    width: int
    height: int
    depth: int
    fmt: FrameFormat
    size: int

    def serialize(self) -> bytes:
        """The 11 data bytes."""
        return _IMAGE_HEADER.pack(
            IMAGE_HEADER_MAGIC, self.width, self.height, self.depth, int(self.fmt), self.size
        )

    @classmethod
    def parse(cls, data: bytes | bytearray | memoryview) -> ImageHeader | None:
        """The header if ``data`` is a valid, plausible image header, else None.

        Every field is checked, so a header is also the anchor the parser resyncs on.
        """
        if len(data) != IMAGE_HEADER_SIZE:
            return None
        magic, width, height, depth, fmt, size = _IMAGE_HEADER.unpack(data)
        if magic != IMAGE_HEADER_MAGIC:
            return None
        if not (1 <= width <= MAX_DIMENSION and 1 <= height <= MAX_DIMENSION):
            return None
        if not 1 <= depth <= MAX_DEPTH:
            return None
        raw_size = width * height * depth
        if fmt == FrameFormat.RAW:
            if size != raw_size or size > MAX_FRAME_SIZE:
                return None
        elif fmt == FrameFormat.JPEG:
            if not 1 <= size <= max_jpeg_size(width, height, depth):
                return None
        else:
            return None
        return cls(width, height, depth, FrameFormat(fmt), size)


def encode_image_header(
    width: int, height: int, fmt: FrameFormat, size: int, depth: int = 1
) -> bytes:
    """Wire bytes of the image-header packet exactly as the GAP8 sends it."""
    header = ImageHeader(width, height, depth, FrameFormat(fmt), size)
    if ImageHeader.parse(header.serialize()) is None:
        raise CPXLocalError(f"implausible image header {header}")
    return encode_packet(CPXTarget.WIFI_HOST, CPXTarget.GAP8, CPXFunction.APP, header.serialize())


def _chunk_packets(segment: bytes, chunk_size: int, out: list[bytes]) -> None:
    prefix_route = bytes((IMAGE_ROUTE0, IMAGE_ROUTE1))
    mv = memoryview(segment)
    for start in range(0, len(segment), chunk_size):
        chunk = mv[start : start + chunk_size]
        out.append((len(chunk) + 2).to_bytes(2, "little") + prefix_route + chunk)


def encode_frame(
    payload: bytes | bytearray | memoryview | np.ndarray | Sequence[bytes],
    width: int,
    height: int,
    fmt: FrameFormat = FrameFormat.RAW,
    depth: int = 1,
    *,
    chunk_size: int = MAX_DATA_SIZE,
) -> bytes:
    """Wire bytes of one frame as Bitcraze's wifi-img-streamer sends it.

    An image-header packet (length 13, routing ``63 05``), then the payload in chunks of
    ``chunk_size`` (1020 on the deck) with the same routing header. ``payload`` is the
    frame's bytes, a uint8 array (RAW, shape (H, W) or (H, W, depth)), or for JPEG a
    sequence of segments (header, data, footer) each chunked on its own, like the deck.
    """
    if not 1 <= chunk_size <= MAX_DATA_SIZE:
        raise CPXLocalError(f"chunk_size {chunk_size} outside 1..{MAX_DATA_SIZE}")
    fmt = FrameFormat(fmt)
    if isinstance(payload, np.ndarray):
        if payload.dtype != np.uint8:
            raise CPXLocalError(f"pixels must be uint8, not {payload.dtype}")
        shapes = {(height, width, depth)} | ({(height, width)} if depth == 1 else set())
        if fmt == FrameFormat.RAW and payload.shape not in shapes:
            raise CPXLocalError(f"pixel shape {payload.shape} does not match {width}x{height}")
        segments = [np.ascontiguousarray(payload).tobytes()]
    elif isinstance(payload, (bytes, bytearray, memoryview)):
        segments = [bytes(payload)]
    else:
        segments = [bytes(s) for s in payload]
    size = sum(len(s) for s in segments)
    out = [encode_image_header(width, height, fmt, size, depth)]
    for segment in segments:
        _chunk_packets(segment, chunk_size, out)
    return b"".join(out)


@dataclass(frozen=True, slots=True, eq=False)
class Frame:
    """One image from the stream; ``data`` is exactly what the deck sent.

    Compared by identity: two frames with equal bytes are still two arrivals.
    """

    width: int
    height: int
    depth: int
    fmt: FrameFormat
    data: bytes = field(repr=False)  # kept out of repr: up to MAX_FRAME_SIZE peer bytes
    #: Index of this frame's image header in its stream (0-based, counting headers of
    #: dropped frames too, so a gap in ``seq`` shows a loss).
    seq: int
    #: Parser clock (default time.monotonic(), s) when the frame's last byte arrived.
    arrival: float
    #: Parser clock (s) when the first byte of its header packet arrived.
    first_byte_time: float
    #: The sensor is a colour module whose RAW output is a Bayer BG mosaic. The deck's
    #: header cannot say so; it is the user's setting, copied from the parser.
    bayer: bool = False

    def _raw_array(self) -> np.ndarray:
        arr = np.frombuffer(self.data, dtype=np.uint8)
        if self.depth == 1:
            return arr.reshape(self.height, self.width)
        return arr.reshape(self.height, self.width, self.depth)

    def _decode_jpeg(self, flags: int) -> np.ndarray:
        import cv2

        img = cv2.imdecode(np.frombuffer(self.data, dtype=np.uint8), flags)
        if img is None:
            raise FrameDecodeError(f"frame {self.seq}: {len(self.data)} bytes are no valid JPEG")
        return img

    def to_gray(self) -> np.ndarray:
        """Pixels as an (H, W) uint8 array (H, W from the header, never assumed)."""
        import cv2

        if self.fmt == FrameFormat.JPEG:
            return self._decode_jpeg(cv2.IMREAD_GRAYSCALE)
        if self.depth == 1:
            if self.bayer:
                return cv2.cvtColor(self.to_bgr(), cv2.COLOR_BGR2GRAY)
            return self._raw_array()
        if self.depth == 3:
            return cv2.cvtColor(self._raw_array(), cv2.COLOR_BGR2GRAY)
        if self.depth == 4:
            return cv2.cvtColor(self._raw_array(), cv2.COLOR_BGRA2GRAY)
        raise FrameDecodeError(f"frame {self.seq}: RAW depth {self.depth} has no known layout")

    def to_bgr(self) -> np.ndarray:
        """Pixels as an (H, W, 3) uint8 BGR array; Bayer RAW is demosaiced (BG pattern,
        as Bitcraze's viewer does), mono RAW is replicated."""
        import cv2

        if self.fmt == FrameFormat.JPEG:
            return self._decode_jpeg(cv2.IMREAD_COLOR)
        if self.depth == 1:
            code = cv2.COLOR_BayerBG2BGR if self.bayer else cv2.COLOR_GRAY2BGR
            return cv2.cvtColor(self._raw_array(), code)
        if self.depth == 3:
            return self._raw_array().copy()
        if self.depth == 4:
            return cv2.cvtColor(self._raw_array(), cv2.COLOR_BGRA2BGR)
        raise FrameDecodeError(f"frame {self.seq}: RAW depth {self.depth} has no known layout")


# --------------------------------------------------------------------------- events


@dataclass(frozen=True, slots=True)
class PacketReceived:
    """A packet that is not part of the image stream (e.g. CRTP, console, WIFI_CTRL)."""

    packet: CPXPacket


@dataclass(frozen=True, slots=True)
class FrameReceived:
    """A complete frame, checked against its header and its neighbours."""

    frame: Frame


class DropReason(enum.Enum):
    """Why a frame in assembly was given up."""

    CORRUPT = "corrupt"  #: stream lost sync or chunks did not add up to ``size``
    TRUNCATED = "truncated"  #: the stream ended before the frame did


@dataclass(frozen=True, slots=True)
class FrameDropped:
    """A frame whose header arrived but that will never be delivered."""

    seq: int
    reason: DropReason


@dataclass(frozen=True, slots=True)
class EndOfStream:
    """The peer closed the stream; emitted once after :meth:`CPXParser.receive_eof`."""


Event = PacketReceived | FrameReceived | FrameDropped | EndOfStream


@dataclass(slots=True)
class CPXStats:
    """Counters of one parser (or, summed with ``+=``, of many connections)."""

    bytes: int = 0  #: bytes fed in
    packets: int = 0  #: well-formed packets (any function)
    frames: int = 0  #: frames delivered
    frames_dropped_corrupt: int = 0  #: headers whose frame was corrupt or unconfirmed
    frames_dropped_truncated: int = 0  #: frames cut by the end of the stream
    #: delivered unconfirmed (confirm_frames=False), then shown to have swallowed the
    #: start of a real packet
    frames_suspect: int = 0
    resyncs: int = 0  #: times packet sync was lost and searched for again
    garbage_bytes: int = 0  #: bytes skipped while out of sync (re-scanned ones again)
    invalid_headers: int = 0  #: length/routing checks failed at a packet boundary
    invalid_image_headers: int = 0  #: 13-byte 0xBC packets with impossible fields
    orphan_chunks: int = 0  #: image-stream packets outside any frame (joined mid-frame)
    foreign_packets: int = 0  #: non-image packets (delivered as PacketReceived)

    def __iadd__(self, other: CPXStats) -> CPXStats:
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))
        return self

    def copy(self) -> CPXStats:
        return CPXStats(**{f.name: getattr(self, f.name) for f in fields(self)})


# --------------------------------------------------------------------------- parser


@dataclass(slots=True)
class _Assembly:
    """The frame being put together: its header and a preallocated buffer."""

    header: ImageHeader
    seq: int
    first_byte_time: float
    buf: bytearray
    filled: int = 0


@dataclass(slots=True)
class _Tail:
    """A complete frame whose end is not proven yet. Its last packet spans
    ``[start, end)`` in stream offsets (bytes fed since the start)."""

    frame: Frame
    start: int
    end: int
    released: bool = False  #: already delivered (confirm_frames=False)
    checked: bool = False  #: the straddling-header check is done


class CPXParser:
    """Incremental CPX-over-TCP parser: bytes in, :data:`Event` objects out.

    A frame is complete when chunks adding up to exactly its header's ``size`` have
    arrived. Nothing on the wire marks its end (``lastPacket`` is always 1), so a
    complete frame is still in doubt in one way: its last chunk may have been cut
    short, its length field then swallowing the first bytes of whatever came next.
    What is checked, for both settings of ``confirm_frames``:

    - a chunk that holds a whole image-header packet swallowed the next frame's header:
      the frame is dropped and parsing resumes at that header;
    - a frame whose last chunk ends with a prefix of an image-header packet (on random
      data 1 frame in ~256 ends with ``0D``) is held until at most 14 more bytes
      decide; a real header there drops the frame and parsing resumes at it.

    ``confirm_frames=True`` (the default) also waits for what follows the frame and
    releases it as soon as one of these holds:

    - the next 4 bytes are a plausible packet header (on the stock streamer, the next
      frame's header one capture, ~60 ms, later; ``Frame.arrival`` is still when the
      last byte came);
    - the stream ends right after it;
    - the next bytes are garbage and the resynchronisation rules out every offset
      inside the frame's last chunk as the start of a packet (the garbage lies after
      the frame, which is intact). If instead it finds a packet starting inside that
      chunk (a header, or a chain of plausible packets), the chunk was cut short and
      the frame is dropped. At the end of the stream, a candidate cut off by the end
      counts only if it shows :data:`HEADER_EVIDENCE` bytes of an image header.

    ``confirm_frames=False`` releases a frame as soon as the checks above allow and
    counts in ``stats.frames_suspect`` a released frame that the later look proves
    damaged (e.g. a cut last chunk followed by a packet other than a frame header).

    Not detectable by any setting, because the image protocol has no checksum: bytes
    inserted inside a frame's last chunk, or a last chunk cut short and followed by
    garbage, read exactly like an intact frame (with other last bytes) followed by
    garbage; such a frame is delivered.

    Packets that are not the image stream (anything but GAP8 -> WIFI_HOST APP) come out
    as :class:`PacketReceived`. The ESP32 legitimately interleaves them with image
    chunks (e.g. CRTP tunnelled over the same TCP link), so by default they do not
    disturb a frame; ``foreign_aborts_frame=True`` treats them as corruption instead.
    """

    def __init__(
        self,
        *,
        bayer: bool = False,
        confirm_frames: bool = True,
        foreign_aborts_frame: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.bayer = bayer
        self.confirm_frames = confirm_frames
        self.foreign_aborts_frame = foreign_aborts_frame
        self._clock = clock
        self.stats = CPXStats()
        # _buf holds the last accepted packet (kept so that a resync can look back into
        # it: a bogus but plausible header may have swallowed real packets) followed by
        # unparsed bytes from offset _resume on.
        self._buf = bytearray()
        self._base = 0  # stream offset of _buf[0]
        self._resume = 0
        self._last_start = -1  # offset of the last accepted packet in _buf, -1: none
        # When the first byte at _resume arrived (an incomplete packet started then).
        self._resume_time = 0.0
        self._events: deque[Event] = deque()
        self._assembly: _Assembly | None = None
        self._tail: _Tail | None = None  # complete, its end not proven yet
        # Set by _complete() for _process(), which knows where the last chunk lies.
        self._completed: Frame | None = None
        self._synced = True  # a stream starts on a packet boundary
        self._next_seq = 0
        self._eof = False

    # ---------------------------------------------------------------- public API

    def receive_data(self, data: bytes | bytearray | memoryview) -> None:
        """Feed bytes from the stream. Never raises on what the bytes contain."""
        if self._eof:
            raise CPXLocalError("receive_data() after receive_eof()")
        if not data:
            return
        now = self._clock()
        self.stats.bytes += len(data)
        new_start = len(self._buf)
        self._buf += data
        self._process(now, new_start)

    def receive_eof(self) -> None:
        """The peer closed the stream. Drops a cut frame; settles a complete one that
        waits for its end (see the class docstring)."""
        if self._eof:
            return
        self._eof = True
        buf = self._buf
        n = len(buf)
        unparsed = n - self._resume
        tail = self._tail
        if tail is not None:
            end = tail.end - self._base
            if not tail.checked:
                hit = _straddling_header(buf, tail.start - self._base + 4, end, n, eof=True)
                tail.checked = True
                if hit >= 0:
                    self._tail_damaged()
                elif not self.confirm_frames:
                    self._release_tail()
        if self._tail is not None:
            if self._synced and unparsed == 0:
                self._tail_intact()
            else:
                # Look into the last chunk as a resync would; nothing waits for more data.
                start = self._tail.start - self._base + 1 if self._synced else self._resume
                with memoryview(buf) as mv:
                    found = self._scan(mv, start, n, eof=True)
                self._settle_tail(found, found if found >= 0 else n)
        if self._assembly is not None:
            self._drop_assembly(DropReason.TRUNCATED)
        if unparsed and self._synced:
            # An incomplete packet at the end is lost bytes, not a resync.
            self.stats.garbage_bytes += unparsed
        self._base += n
        buf.clear()
        self._resume = 0
        self._last_start = -1
        self._events.append(EndOfStream())

    def next_event(self) -> Event | None:
        """The oldest pending event, or None when the parser needs more data."""
        return self._events.popleft() if self._events else None

    def events(self) -> Iterator[Event]:
        """Drain the pending events."""
        while self._events:
            yield self._events.popleft()

    @property
    def buffered(self) -> int:
        """Bytes held: the last packet (for look-back) plus an incomplete one, or while
        resynchronising the chain of packets being checked; a few KiB at most."""
        return len(self._buf)

    @property
    def in_frame(self) -> bool:
        """A frame is being assembled (or waits, undelivered, for its end's proof)."""
        return self._assembly is not None or (self._tail is not None and not self._tail.released)

    # ---------------------------------------------------------------- internals

    def _process(self, now: float, new_start: int) -> None:
        buf = self._buf
        n = len(buf)
        pos = self._resume
        last = self._last_start
        mv = memoryview(buf)
        try:
            while True:
                tail = self._tail
                if tail is not None and not tail.checked:
                    hit = _straddling_header(
                        buf, tail.start - self._base + 4, tail.end - self._base, n, eof=False
                    )
                    if hit is None:
                        break  # a few more bytes decide
                    tail.checked = True
                    if hit >= 0:
                        self._tail_damaged()
                        pos, last = hit, -1
                        continue
                    if not self.confirm_frames:
                        self._release_tail()
                if not self._synced:
                    found = self._scan(mv, pos, n)
                    if self._tail is not None:
                        self._settle_tail(found, found if found >= 0 else -found - 1)
                    if found < 0:
                        # Keep the last 3 bytes (a header needs 4) or a candidate that
                        # waits for more data; -found-1 is where to keep from.
                        keep = -found - 1
                        self.stats.garbage_bytes += keep - pos
                        pos = keep
                        break
                    self.stats.garbage_bytes += found - pos
                    pos = found
                    self._synced = True
                if n - pos < 4:
                    break
                length = buf[pos] | (buf[pos + 1] << 8)
                r0 = buf[pos + 2]
                r1 = buf[pos + 3]
                if not (
                    MIN_PACKET_LENGTH <= length <= MAX_PACKET_LENGTH and _plausible_routing(r0, r1)
                ):
                    self.stats.invalid_headers += 1
                    self._lose_sync()
                    # The previous packet may itself have been garbage that happened to
                    # look plausible and swallowed real headers: search from inside it.
                    # (With a complete frame waiting, that is its last chunk.)
                    if last >= 0:
                        pos = last + 1
                    else:
                        pos += 1
                        self.stats.garbage_bytes += 1
                    last = -1
                    continue
                if self._tail is not None:
                    self._tail_intact()  # a plausible packet follows the frame
                end = pos + LENGTH_PREFIX_SIZE + length
                if end > n:
                    break
                if (
                    self._assembly is not None
                    and (r0 & ~0x40) == _IMAGE_ROUTE0_NOLAST
                    and r1 == IMAGE_ROUTE1
                ):
                    hit = _embedded_header(buf, pos + 4, end)
                    if hit >= 0:
                        # This chunk swallowed the next frame's header: its length field
                        # belongs to a chunk cut short. Resume at that header.
                        self._drop_assembly(DropReason.CORRUPT)
                        self.stats.garbage_bytes += hit - pos
                        pos, last = hit, -1
                        continue
                started = now if pos >= new_start else self._resume_time
                if not self._handle_packet(mv, pos + 4, end, r0, r1, now, started):
                    self._lose_sync()
                    pos += 1
                    self.stats.garbage_bytes += 1
                    last = -1
                    continue
                if self._completed is not None:
                    self._tail = _Tail(self._completed, self._base + pos, self._base + end)
                    self._completed = None
                last = pos
                pos = end
        finally:
            mv.release()
        if pos >= new_start:
            self._resume_time = now  # the incomplete rest arrived in this call
        keep_from = min(pos, last) if last >= 0 else pos
        if keep_from:
            del buf[:keep_from]
            self._base += keep_from
        self._resume = pos - keep_from
        self._last_start = last - keep_from if last >= 0 else -1

    def _scan(self, mv: memoryview, start: int, n: int, eof: bool = False) -> int:
        """First offset >= start where packet sync can be resumed, or ``-(keep+1)`` where
        ``keep`` is the offset from which bytes must be kept for more data (at the end
        of the stream, ``eof``, nothing waits: the result is an offset or -(n-2)).

        Vectorised: numpy marks every offset whose 4 bytes pass the length and routing
        checks; only those few candidates are examined in Python.
        """
        if n - start < 4:
            return -(start + 1)
        # A copy, so no numpy view pins the bytearray (it is resized afterwards). Only
        # taken while out of sync, which a healthy stream never is.
        arr = np.frombuffer(bytes(mv[start:n]), dtype=np.uint8)
        length = arr[:-3].astype(np.uint16) | (arr[1:-2].astype(np.uint16) << 8)
        ok = (length >= MIN_PACKET_LENGTH) & (length <= MAX_PACKET_LENGTH)
        ok &= _ROUTING_LUT[arr[2:-1], arr[3:]]
        candidates = np.flatnonzero(ok)
        buf = self._buf
        for c in candidates.tolist():
            i = start + c
            verdict = self._confirm_candidate(buf, i, n, eof)
            if verdict is True:
                return i
            if verdict is None:
                return -(i + 1)  # need more bytes to judge this candidate
        return -(max(start, n - 3) + 1)

    @staticmethod
    def _confirm_candidate(buf: bytearray, i: int, n: int, eof: bool = False) -> bool | None:
        """True: resume here. False: not here. None: cannot tell yet (need more data;
        never at the end of the stream, ``eof``)."""
        length = buf[i] | (buf[i + 1] << 8)
        if (
            length == IMAGE_HEADER_PACKET_LENGTH
            and (buf[i + 2] & ~0x40) == _IMAGE_ROUTE0_NOLAST
            and buf[i + 3] == IMAGE_ROUTE1
            and (n - i < 5 or buf[i + 4] == IMAGE_HEADER_MAGIC)
        ):
            # Looks like an image header: all 11 fields decide.
            if n - i < LENGTH_PREFIX_SIZE + length:
                return n - i >= HEADER_EVIDENCE if eof else None
            return ImageHeader.parse(buf[i + 4 : i + 15]) is not None
        # Any other packet: demand a chain of plausible headers behind it.
        j = i
        for _ in range(RESYNC_CHAIN_PACKETS - 1):
            j += LENGTH_PREFIX_SIZE + (buf[j] | (buf[j + 1] << 8))
            if n - j < 4:
                # At the end of the stream a chain running off it is no evidence.
                return False if eof else None
            nxt = buf[j] | (buf[j + 1] << 8)
            if not (
                MIN_PACKET_LENGTH <= nxt <= MAX_PACKET_LENGTH
                and _plausible_routing(buf[j + 2], buf[j + 3])
            ):
                return False
        return True

    def _lose_sync(self) -> None:
        # A complete frame waiting for its end is not dropped here: the resync decides
        # whether the lost sync is garbage after it or a cut in its last chunk.
        self._synced = False
        self.stats.resyncs += 1
        if self._assembly is not None:
            self._drop_assembly(DropReason.CORRUPT)

    def _settle_tail(self, found: int, open_from: int) -> None:
        """After a resync scan: ``found`` is where sync resumes (-1 or less: not yet),
        ``open_from`` the first offset not yet ruled out as a packet start."""
        tail = self._tail
        assert tail is not None
        end = tail.end - self._base
        if 0 <= found < end:
            self._tail_damaged()  # a real packet starts inside its last chunk
        elif open_from >= end:
            self._tail_intact()  # nothing starts inside it: the garbage came after it

    def _handle_packet(
        self, mv: memoryview, start: int, end: int, r0: int, r1: int, now: float, started: float
    ) -> bool:
        """Act on one well-framed packet; False if it shows that sync was lost."""
        self.stats.packets += 1
        size = end - start
        if (r0 & ~0x40) != _IMAGE_ROUTE0_NOLAST or r1 != IMAGE_ROUTE1:
            self.stats.foreign_packets += 1
            if self.foreign_aborts_frame and self._assembly is not None:
                self._drop_assembly(DropReason.CORRUPT)
            self._events.append(PacketReceived(CPXPacket.from_routed(mv[start - 2 : end])))
            return True
        asm = self._assembly
        header: ImageHeader | None = None
        if size == IMAGE_HEADER_SIZE and mv[start] == IMAGE_HEADER_MAGIC:
            header = ImageHeader.parse(mv[start:end])
            if header is None:
                # Magic and length of a header with impossible fields: most likely
                # misaligned garbage that may hide a real header inside; look there.
                self.stats.invalid_image_headers += 1
                return False
        if asm is not None:
            remaining = asm.header.size - asm.filled
            if header is not None and size != remaining:
                # A new header while chunks are still owed: chunks were lost.
                self._drop_assembly(DropReason.CORRUPT)
            elif size > remaining:
                self._drop_assembly(DropReason.CORRUPT)
                self.stats.orphan_chunks += 1
                return True
            else:
                asm.buf[asm.filled : asm.filled + size] = mv[start:end]
                asm.filled += size
                if asm.filled == asm.header.size:
                    self._complete(now)
                return True
        if header is None:
            self.stats.orphan_chunks += 1
            return True
        seq = self._next_seq
        self._next_seq += 1
        self._assembly = _Assembly(header, seq, started, bytearray(header.size))
        return True

    def _complete(self, now: float) -> None:
        asm = self._assembly
        assert asm is not None
        self._assembly = None
        h = asm.header
        self._completed = Frame(
            width=h.width,
            height=h.height,
            depth=h.depth,
            fmt=h.fmt,
            data=bytes(asm.buf),
            seq=asm.seq,
            arrival=now,
            first_byte_time=asm.first_byte_time,
            bayer=self.bayer,
        )

    def _release_tail(self) -> None:
        """Deliver the waiting frame now (its end may still prove damaged)."""
        tail = self._tail
        assert tail is not None and not tail.released
        tail.released = True
        self.stats.frames += 1
        self._events.append(FrameReceived(tail.frame))

    def _tail_intact(self) -> None:
        tail = self._tail
        assert tail is not None
        self._tail = None
        if not tail.released:
            self.stats.frames += 1
            self._events.append(FrameReceived(tail.frame))

    def _tail_damaged(self) -> None:
        tail = self._tail
        assert tail is not None
        self._tail = None
        if tail.released:
            self.stats.frames_suspect += 1
        else:
            self.stats.frames_dropped_corrupt += 1
            self._events.append(FrameDropped(tail.frame.seq, DropReason.CORRUPT))

    def _drop_assembly(self, reason: DropReason) -> None:
        asm = self._assembly
        assert asm is not None
        self._assembly = None
        if reason is DropReason.TRUNCATED:
            self.stats.frames_dropped_truncated += 1
        else:
            self.stats.frames_dropped_corrupt += 1
        self._events.append(FrameDropped(asm.seq, reason))
