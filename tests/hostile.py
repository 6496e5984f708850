"""A hostile CPX image stream with known ground truth, shared by tests and a benchmark.

:func:`hostile_stream` mixes valid frames (RAW and JPEG, encoded with the project's own
:func:`ocu.cpx.encode_frame`) with the damage a robust receiver must survive: garbage
between packets, empty (length 0) and zero-data packets, image headers with a bad magic
or an impossible size, a JPEG whose ``size`` claims more than is sent, foreign packets,
frames cut short (often inside their last chunk) and one mid-frame disconnect, after
which the next connection joins in the middle of a frame. :func:`split` cuts a byte
string into random reads; :func:`score` counts what a receiver made of it.

Threat model (what "valid" means): a valid frame is an intact header and all its chunks,
back to back. Damage sits between frames, never inside a valid one, and a frame cut short
is always followed by the next frame's header (the streamer gave up on it and went on):
a cut frame followed by garbage is indistinguishable, byte for byte, from an intact
frame with different last bytes, so no receiver can be asked to tell them apart.
"""

from __future__ import annotations

import asyncio
import random
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np

from ocu.cpx import (
    CPXFunction,
    CPXParser,
    CPXStats,
    CPXTarget,
    Frame,
    FrameFormat,
    FrameReceived,
    encode_frame,
    encode_packet,
)
from ocu.deck import BackoffPolicy, DeckClient, SingleClientServer

#: Damage kinds the generator draws from (each may occur before any valid frame).
HAZARDS = (
    "garbage",
    "empty_packet",
    "zero_data_packet",
    "bad_magic",
    "absurd_size",
    "lying_jpeg_size",
    "foreign_packet",
    "truncated_frame",
)


@dataclass(frozen=True)
class SentFrame:
    """A valid frame as it was sent: what a receiver must deliver, bit for bit."""

    data: bytes
    width: int
    height: int
    fmt: FrameFormat


@dataclass
class HostileStream:
    """One seed's stream: the bytes of each TCP connection and the ground truth."""

    connections: list[bytes]  #: one per TCP connection; the first ends mid-frame
    valid: list[SentFrame]  #: every valid frame, in order
    hazards: Counter[str] = field(default_factory=Counter)  #: damage injected, by kind
    cut_in_last_chunk: int = 0  #: truncated frames whose cut lies in their last chunk


@dataclass(frozen=True)
class Score:
    """What a receiver delivered, against the ground truth."""

    sent: int  #: valid frames sent
    delivered: int  #: valid frames delivered bit-identical (counted once)
    lost: int  #: valid frames never delivered
    corrupt: int  #: deliveries matching no valid frame (bytes or header fields)
    duplicate: int  #: extra deliveries of a valid frame


def _pixels(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    return rng.integers(0, 256, (height, width), dtype=np.uint8)


def _raw(rng: np.random.Generator, r: random.Random) -> tuple[SentFrame, bytes]:
    if r.random() < 0.1:
        width, height = 324, 244  # the stock streamer: 77 full chunks and one of 516
    else:
        width, height = r.randint(1, 160), r.randint(1, 120)
    px = _pixels(rng, width, height)
    return SentFrame(px.tobytes(), width, height, FrameFormat.RAW), encode_frame(px, width, height)


def _jpeg(rng: np.random.Generator, r: random.Random) -> tuple[SentFrame, bytes]:
    width, height = r.randint(16, 324), r.randint(16, 244)
    px = cv2.GaussianBlur(_pixels(rng, width, height), (9, 9), 3)
    ok, enc = cv2.imencode(".jpg", px, [cv2.IMWRITE_JPEG_QUALITY, r.randint(30, 95)])
    assert ok
    jpeg = enc.tobytes()
    # The deck sends the JPEG header, data and footer as separate packets.
    segments = [jpeg[:200], jpeg[200:-2], jpeg[-2:]]
    wire = encode_frame(segments, width, height, FrameFormat.JPEG)
    return SentFrame(jpeg, width, height, FrameFormat.JPEG), wire


def _frame(rng: np.random.Generator, r: random.Random) -> tuple[SentFrame, bytes]:
    return _jpeg(rng, r) if r.random() < 0.35 else _raw(rng, r)


def _with_header_field(wire: bytes, offset: int, value: bytes) -> bytes:
    """``wire`` (an encoded frame) with bytes of its 11-byte image header replaced."""
    data = bytearray(wire)
    data[4 + offset : 4 + offset + len(value)] = value
    return bytes(data)


def _last_packet_start(wire: bytes) -> int:
    pos = last = 0
    while pos < len(wire):
        last = pos
        pos += 2 + int.from_bytes(wire[pos : pos + 2], "little")
    return last


def _cut(wire: bytes, r: random.Random) -> tuple[bytes, bool]:
    """The frame cut short (at least one byte missing); True if cut in its last chunk,
    the case only a look at the bytes after the frame can reveal."""
    last_chunk = _last_packet_start(wire)
    at = r.randrange(last_chunk if r.random() < 0.5 else 1, len(wire))
    return wire[:at], at >= last_chunk


def _hazard(kind: str, rng: np.random.Generator, r: random.Random, out: HostileStream) -> bytes:
    out.hazards[kind] += 1
    if kind == "garbage":
        n = r.choice((1, 2, 3, 4, 5, r.randint(6, 64), r.randint(65, 3000)))
        return rng.integers(0, 256, n, dtype=np.uint8).tobytes()
    if kind == "empty_packet":  # a length of 0: not even a routing header
        return b"\x00\x00" * r.randint(1, 3)
    if kind == "zero_data_packet":  # legal: routing header, no data
        return b"\x02\x00\x63\x05"
    if kind == "foreign_packet":  # CRTP tunnelled over the same link, as the ESP32 does
        return encode_packet(
            CPXTarget.WIFI_HOST, CPXTarget.STM32, CPXFunction.CRTP, rng.bytes(r.randint(0, 30))
        )
    _, wire = _frame(rng, r)
    if kind == "bad_magic":
        return _with_header_field(wire, 0, bytes((r.choice([b for b in range(256) if b != 0xBC]),)))
    if kind == "absurd_size":
        return _with_header_field(
            wire, 7, r.choice((0xFFFFFFFF, 0, 1, 9 << 20)).to_bytes(4, "little")
        )
    if kind == "lying_jpeg_size":
        # A JPEG header claiming more bytes than follow (never exactly one header more:
        # 11 owed bytes would make the next header look like the last chunk).
        _, wire = _jpeg(rng, r)
        size = int.from_bytes(wire[11:15], "little") + r.randint(100, 5000)
        return _with_header_field(wire, 7, size.to_bytes(4, "little"))
    if kind == "truncated_frame":
        cut, in_last = _cut(wire, r)
        out.cut_in_last_chunk += in_last
        return cut
    raise ValueError(kind)


def hostile_stream(seed: int, frames: int = 60) -> HostileStream:
    """``frames`` valid frames among damage, over two connections (see the module)."""
    r = random.Random(seed)
    rng = np.random.default_rng(seed)
    out = HostileStream(connections=[], valid=[])
    disconnect_before = r.randint(frames // 3, 2 * frames // 3)
    current: list[bytes] = []
    for i in range(frames):
        if i == disconnect_before:
            # Cut the connection inside a frame; the next one joins in its middle.
            _, victim = _frame(rng, r)
            at = r.randrange(16, len(victim))
            current.append(victim[:at])
            out.connections.append(b"".join(current))
            current = [victim[at:]]
            out.hazards["disconnect_mid_frame"] += 1
        kinds = [k for k in HAZARDS if r.random() < 0.12]
        # A cut frame must be followed by a frame header (see the threat model).
        kinds.sort(key=lambda k: k == "truncated_frame")
        for kind in kinds:
            current.append(_hazard(kind, rng, r, out))
        sent, wire = _frame(rng, r)
        out.valid.append(sent)
        current.append(wire)
    if r.random() < 0.5:
        current.append(_hazard("garbage", rng, r, out))  # trailing bytes before the close
    out.connections.append(b"".join(current))
    return out


def split(data: bytes, r: random.Random) -> list[bytes]:
    """``data`` in random reads: single bytes, TCP-segment sizes and large reads."""
    out: list[bytes] = []
    pos = 0
    while pos < len(data):
        n = r.choice((1, r.randint(2, 16), r.randint(17, 1460), r.randint(1461, 70_000)))
        out.append(data[pos : pos + n])
        pos += n
    return out


def score(stream: HostileStream, delivered: Iterable[Frame]) -> Score:
    """Compare deliveries with the valid frames (data and header fields must match)."""
    truth = {(f.data, f.width, f.height, f.fmt) for f in stream.valid}
    seen: Counter[tuple[bytes, int, int, FrameFormat]] = Counter()
    corrupt = 0
    for f in delivered:
        key = (f.data, f.width, f.height, f.fmt)
        if key in truth:
            seen[key] += 1
        else:
            corrupt += 1
    got = len(seen)
    return Score(
        sent=len(truth),
        delivered=got,
        lost=len(truth) - got,
        corrupt=corrupt,
        duplicate=sum(seen.values()) - got,
    )


def feed_parser(
    stream: HostileStream, *, confirm_frames: bool, seed: int
) -> tuple[list[Frame], CPXStats]:
    """Each connection through a fresh parser in random reads, as DeckClient does."""
    r = random.Random(seed)
    frames: list[Frame] = []
    stats = CPXStats()
    for wire in stream.connections:
        parser = CPXParser(confirm_frames=confirm_frames)
        for piece in split(wire, r):
            parser.receive_data(piece)
            frames += [e.frame for e in parser.events() if isinstance(e, FrameReceived)]
        parser.receive_eof()
        frames += [e.frame for e in parser.events() if isinstance(e, FrameReceived)]
        stats += parser.stats
    return frames, stats


class HostileServer(SingleClientServer):
    """Serves connection ``i`` of a hostile stream to the ``i``-th client, in random
    writes, then closes it; later clients get nothing and wait."""

    def __init__(self, stream: HostileStream, seed: int) -> None:
        super().__init__("127.0.0.1", 0)
        self.stream = stream
        self.finished = 0  #: connections written in full and closed
        self._rng = random.Random(seed)

    async def _serve(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, index: int
    ) -> None:
        if index >= len(self.stream.connections):
            await reader.read()  # nothing left to send: wait for the client to leave
            return
        for piece in split(self.stream.connections[index], self._rng):
            writer.write(piece)
            await writer.drain()
            if self._rng.random() < 0.02:
                await asyncio.sleep(0.001)  # let the client read a partial packet
        self.finished += 1


async def over_tcp(
    stream: HostileStream, *, confirm_frames: bool, seed: int, timeout: float = 30.0
) -> tuple[list[Frame], CPXStats]:
    """The stream from a loopback TCP server to a real DeckClient (reconnecting after
    the mid-frame disconnect); returns once every connection has ended."""
    frames: list[Frame] = []
    fast = BackoffPolicy(initial=0.01, factor=1.0, maximum=0.01, jitter=0.0)
    n = len(stream.connections)
    async with HostileServer(stream, seed) as server:
        host, port = server.address
        client = DeckClient(
            host, port, backoff=fast, confirm_frames=confirm_frames, on_frame=frames.append
        )
        async with client:
            deadline = time.monotonic() + timeout
            while client.stats.disconnects < n or server.finished < n:
                if time.monotonic() > deadline:
                    raise TimeoutError(f"hostile stream over TCP: {client.stats}")
                await asyncio.sleep(0.005)
        return frames, client.stats.cpx
