"""The simulated AI-deck: rendered frames over CPX/TCP with the real link's timing.

Like the deck (spec/cpx.md) it is a TCP server, port 5000 by default, serving
one client at a time: a second connection is accepted by the kernel but gets
nothing until the first one leaves (the same lock as `ocu.deck.FrameStreamer`).
The GAP8 only streams while a client is connected, so captures happen only then.

For each connection a seeded `FrameSchedule` gives capture and arrival times.
At each capture time `render(t)` returns the image and its ground-truth boxes;
the frame is encoded exactly as the deck sends it (`ocu.cpx.encode_frame`; JPEG
through OpenCV, sent as header, data and footer packets like the GAP8's
encoder) and written to the socket at the scheduled arrival time: the link's
delay is modelled as happening before the bytes reach the socket, so the OCU
sees them at capture + delay (on loopback the write itself is instant).

Every frame's truth goes into a bounded `TruthLog` keyed by the pixels as the
OCU will decode them (RAW: the bytes; JPEG: `cv2.imdecode(..., IMREAD_GRAYSCALE)`
of the bytes sent, as `ocu.cpx.Frame.to_gray` does), so that an oracle detector
on the OCU side can look up the truth of the very frame it was handed.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import hashlib
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocu.aio import wait_for
from ocu.cpx import IMAGE_HEADER_PACKET_LENGTH, LENGTH_PREFIX_SIZE, FrameFormat, encode_frame
from ocu.deck import SingleClientServer
from ocu.sim.timing import FrameSchedule, LinkTiming, ScheduledFrame

logger = logging.getLogger(__name__)

#: The deck's CPX port (aideck-esp-firmware).
DEFAULT_PORT = 5000
#: Frames kept in the truth log: 32 s at 8 frames/s, far longer than any frame
#: stays in the OCU's pipeline (which keeps only the newest), small in memory
#: (boxes and a pose per frame, no pixels).
DEFAULT_TRUTH_CAPACITY = 256
#: Encoded frames waiting for their arrival time. About 3 are in flight with the
#: paper's delays; when a client reads too slowly the queue fills and captures
#: wait, as the GAP8 blocks on a full Wi-Fi buffer instead of piling frames up.
MAX_IN_FLIGHT = 16
#: A write later than its scheduled arrival by more than this is counted as late
#: (rendering or a slow reader held it up): a sign the timing model is not met.
LATE_TOLERANCE_S = 0.010
#: OpenCV's JPEG quality; the GAP8 example's encoder gives ~6 kB frames, which
#: quality 80 matches for 324 x 244 greyscale scenes.
DEFAULT_JPEG_QUALITY = 80

# Bytes of the image-header packet at the start of every encoded frame.
_HEADER_WIRE = LENGTH_PREFIX_SIZE + IMAGE_HEADER_PACKET_LENGTH

# JPEG markers: start of scan (the header ends after its segment) and end of image.
_SOS = b"\xff\xda"
_EOI = b"\xff\xd9"

RenderResult = tuple[np.ndarray, Sequence[Any]] | tuple[np.ndarray, Sequence[Any], Any]
RenderFn = Callable[[float], RenderResult]


@dataclass(frozen=True)
class FrameTruth:
    """What was in front of the camera when a frame was captured."""

    index: int  # capture index on its connection
    capture_s: float  # s, on the deck's clock
    arrival_s: float  # s, scheduled arrival of the frame's last byte at the OCU
    boxes: tuple[Any, ...]  # the renderer's ground-truth boxes (e.g. TruthBox)
    pose: Any | None = None  # the camera's true pose, if the renderer gave one


def frame_key(gray: np.ndarray) -> bytes:
    """The truth log's key of a decoded frame: a digest of its shape and pixels."""
    arr = np.ascontiguousarray(gray)
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((arr.shape, arr.dtype.str)).encode())
    h.update(arr.data)
    return h.digest()


class TruthLog:
    """Bounded map: frame key -> FrameTruth, oldest forgotten first.

    Two frames with identical pixels share a key; the later one wins (a blank
    stand-in image repeated, say: its truth is then the latest). Thread-safe:
    the deck adds on the event loop while an oracle detector looks up from the
    OCU's inference thread.
    """

    def __init__(self, capacity: int = DEFAULT_TRUTH_CAPACITY) -> None:
        if capacity < 1:
            raise ValueError(f"TruthLog capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._entries: collections.OrderedDict[bytes, FrameTruth] = collections.OrderedDict()
        self._lock = threading.Lock()

    def add(self, key: bytes, truth: FrameTruth) -> None:
        with self._lock:
            self._entries.pop(key, None)
            self._entries[key] = truth
            while len(self._entries) > self.capacity:
                self._entries.popitem(last=False)

    def get(self, key: bytes) -> FrameTruth | None:
        with self._lock:
            return self._entries.get(key)

    def lookup(self, gray: np.ndarray) -> FrameTruth | None:
        return self.get(frame_key(gray))

    def __len__(self) -> int:
        return len(self._entries)


def split_jpeg(jpeg: bytes) -> list[bytes]:
    """A JPEG cut as the GAP8's encoder sends it: header (to the end of the
    start-of-scan segment), entropy-coded data, footer (end of image)."""
    sos = jpeg.find(_SOS)
    if sos < 0 or not jpeg.endswith(_EOI) or sos + 4 > len(jpeg):
        raise ValueError("not a baseline JPEG with a start of scan and an end of image")
    header_end = sos + 2 + int.from_bytes(jpeg[sos + 2 : sos + 4], "big")
    if not header_end < len(jpeg) - len(_EOI):
        raise ValueError("JPEG start-of-scan segment runs past the data")
    return [jpeg[:header_end], jpeg[header_end : -len(_EOI)], _EOI]


@dataclass
class SimDeckStats:
    frames_captured: int = 0  # renders done (only while a client was connected)
    frames_sent: int = 0  # frames fully written to a client
    bytes_sent: int = 0
    late_writes: int = 0  # written more than LATE_TOLERANCE_S after their arrival time
    max_lateness_s: float = 0.0
    dropped_in_flight: int = 0  # captured, but the client left before their arrival


@dataclass(frozen=True)
class _Outgoing:
    frame: ScheduledFrame
    wire: bytes


class SimDeck(SingleClientServer):
    """A simulated AI-deck serving rendered frames (see the module docstring).

    ``render(t)`` gets the capture time (s, on ``clock``) and returns
    ``(image, boxes)`` or ``(image, boxes, pose)``: a (H, W) uint8 greyscale
    image and ground-truth boxes. With ``offload`` it runs, with the encoding,
    in a worker thread so that a slow renderer does not stall the event loop
    (the simulator's 10 ms control tick runs on it); it must then be safe to
    call from that thread.

    ``header_lead_s`` > 0 writes each frame's image-header packet that long
    before the rest (never before the previous frame is out), as the real deck
    sends the header first and then spends tens of milliseconds on the data
    (Bitcraze measured ~63 ms for a RAW frame); a header never leaves before
    its capture. It matters to a receiver that
    confirms a frame only when the next header arrives (`ocu.cpx.CPXParser`'s
    ``confirm_frames``); with 0 every frame goes out whole at its arrival time.
    """

    def __init__(
        self,
        render: RenderFn,
        timing: LinkTiming | None = None,
        fmt: FrameFormat = FrameFormat.RAW,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        *,
        jpeg_quality: int = DEFAULT_JPEG_QUALITY,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
        truth_capacity: int = DEFAULT_TRUTH_CAPACITY,
        offload: bool = True,
        header_lead_s: float = 0.0,
    ) -> None:
        self.fmt = FrameFormat(fmt)
        if not header_lead_s >= 0:
            raise ValueError(f"header_lead_s must be >= 0, got {header_lead_s}")
        if not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 1..100, got {jpeg_quality}")
        self.render = render
        self.timing = timing if timing is not None else LinkTiming.for_format(self.fmt)
        super().__init__(host, port)
        self.jpeg_quality = jpeg_quality
        self.seed = seed
        self.clock = clock
        self.offload = offload
        self.header_lead_s = header_lead_s
        self.truth = TruthLog(truth_capacity)
        self.stats = SimDeckStats()
        self._encode = self._encode_jpeg if self.fmt == FrameFormat.JPEG else self._encode_raw

    # -- lifecycle

    @property
    def connected(self) -> bool:
        """Whether a client is being streamed to now."""
        return self.client_connected

    # -- the truth, for an oracle on the OCU side

    def truth_for(self, gray: np.ndarray) -> FrameTruth | None:
        """The truth of the frame whose decoded greyscale pixels these are."""
        return self.truth.lookup(gray)

    def boxes_for(self, gray: np.ndarray) -> list[Any] | None:
        """Only the boxes (the shape `ocu.sim.oracle.OracleDetector` looks up)."""
        truth = self.truth.lookup(gray)
        return None if truth is None else list(truth.boxes)

    # -- encoding (the GAP8's side)

    def _encode_raw(self, image: np.ndarray) -> tuple[bytes, bytes]:
        height, width = image.shape
        return encode_frame(image, width, height, FrameFormat.RAW), frame_key(image)

    def _encode_jpeg(self, image: np.ndarray) -> tuple[bytes, bytes]:
        import cv2

        height, width = image.shape
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise RuntimeError("OpenCV could not encode the frame as JPEG")
        jpeg = buf.tobytes()
        # Key by what the OCU will decode, not by what was rendered.
        seen = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
        return encode_frame(split_jpeg(jpeg), width, height, FrameFormat.JPEG), frame_key(seen)

    def _capture(self, frame: ScheduledFrame) -> tuple[bytes, FrameTruth, bytes]:
        result = self.render(frame.capture_s)
        image, boxes = result[0], result[1]
        pose = result[2] if len(result) > 2 else None
        image = np.asarray(image)
        if image.dtype != np.uint8 or image.ndim != 2:
            raise ValueError(
                f"render() must return a (H, W) uint8 image, got {image.dtype} {image.shape}"
            )
        wire, key = self._encode(image)
        truth = FrameTruth(frame.index, frame.capture_s, frame.arrival_s, tuple(boxes), pose)
        return wire, truth, key

    # -- serving (the ESP32's side)

    async def _serve(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, index: int
    ) -> None:
        gone = asyncio.ensure_future(_drain_input(reader))
        outbox: asyncio.Queue[_Outgoing] = asyncio.Queue(MAX_IN_FLIGHT)
        sender = asyncio.ensure_future(self._send(writer, outbox))
        # One schedule per connection, from the deck's seed and the connection's
        # number: a run is reproducible, and a reconnect does not replay frames.
        schedule = FrameSchedule(self.timing, self.seed * 1_000_003 + index, self.clock())
        loop = asyncio.get_running_loop()
        try:
            for frame in schedule:
                if not await self._wait_until(frame.capture_s, gone) or sender.done():
                    break
                if self.offload:
                    wire, truth, key = await loop.run_in_executor(None, self._capture, frame)
                else:
                    wire, truth, key = self._capture(frame)
                self.truth.add(key, truth)
                self.stats.frames_captured += 1
                if not await _put_unless(outbox, _Outgoing(frame, wire), gone, sender):
                    break
        finally:
            sender.cancel()
            gone.cancel()
            for task in (sender, gone):
                with contextlib.suppress(asyncio.CancelledError, ConnectionError, OSError):
                    await task
            self.stats.dropped_in_flight += outbox.qsize()

    async def _send(self, writer: asyncio.StreamWriter, outbox: asyncio.Queue[_Outgoing]) -> None:
        while True:
            item = await outbox.get()
            wire = item.wire
            if self.header_lead_s > 0:
                delay = item.frame.arrival_s - self.header_lead_s - self.clock()
                if delay > 0:
                    await asyncio.sleep(delay)
                writer.write(wire[:_HEADER_WIRE])
                await writer.drain()
                wire = wire[_HEADER_WIRE:]
            delay = item.frame.arrival_s - self.clock()
            if delay > 0:
                await asyncio.sleep(delay)
            lateness = self.clock() - item.frame.arrival_s
            if lateness > LATE_TOLERANCE_S:
                self.stats.late_writes += 1
                self.stats.max_lateness_s = max(self.stats.max_lateness_s, lateness)
            writer.write(wire)
            await writer.drain()
            self.stats.frames_sent += 1
            self.stats.bytes_sent += len(item.wire)

    async def _wait_until(self, t: float, gone: asyncio.Future[None]) -> bool:
        """Sleep until clock() reaches t; False if the client left or we close."""
        delay = t - self.clock()
        if delay > 0:
            with contextlib.suppress(asyncio.TimeoutError):
                await wait_for(asyncio.shield(gone), delay)
        return not gone.done() and not self._closing


async def _put_unless(
    queue: asyncio.Queue[_Outgoing], item: _Outgoing, *stops: asyncio.Future[None]
) -> bool:
    """Put item, waiting for room, unless one of stops finishes first (then False)."""
    if not queue.full():
        queue.put_nowait(item)
        return True
    put = asyncio.ensure_future(queue.put(item))
    await asyncio.wait([put, *stops], return_when=asyncio.FIRST_COMPLETED)
    if put.done():
        return True
    put.cancel()
    return False


async def _drain_input(reader: asyncio.StreamReader) -> None:
    # What the client sends (CRTP over CPX, say) is read and discarded; EOF
    # means it has gone.
    while await reader.read(4096):
        pass


__all__ = [
    "DEFAULT_PORT",
    "FrameTruth",
    "SimDeck",
    "SimDeckStats",
    "TruthLog",
    "frame_key",
    "split_jpeg",
]
