"""Socket tests of the asyncio shells (ocu.deck) and interoperability with cflib."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import struct
import time

import cv2
import numpy as np
import pytest

from ocu.cpx import CPXFunction as OurFunction
from ocu.cpx import CPXPacket as OurPacket
from ocu.cpx import (
    CPXParser,
    Frame,
    FrameFormat,
    FrameReceived,
    ImageHeader,
    PacketReceived,
    encode_frame,
)
from ocu.cpx import CPXTarget as OurTarget
from ocu.deck import (
    BackoffPolicy,
    DeckClient,
    DeckListener,
    FrameStreamer,
    PeerFrame,
    StreamFault,
)

FAST = BackoffPolicy(initial=0.05, factor=2.0, maximum=0.2, jitter=0.0)


def raw_frame(seed: int, width: int = 324, height: int = 244) -> tuple[bytes, bytes]:
    px = np.random.default_rng(seed).integers(0, 256, (height, width), dtype=np.uint8)
    return px.tobytes(), encode_frame(px, width, height)


def jpeg_frame(seed: int) -> tuple[bytes, bytes]:
    px = np.random.default_rng(seed).integers(0, 256, (244, 324), dtype=np.uint8)
    px = cv2.GaussianBlur(px, (15, 15), 4)
    ok, enc = cv2.imencode(".jpg", px)
    assert ok
    jpeg = enc.tobytes()
    return jpeg, encode_frame([jpeg[:200], jpeg[200:-2], jpeg[-2:]], 324, 244, FrameFormat.JPEG)


async def collect(client: DeckClient, n: int, timeout: float = 10.0) -> list[Frame]:
    out: list[Frame] = []

    async def run() -> None:
        async for frame in client.frames():
            out.append(frame)
            if len(out) >= n:
                return

    await asyncio.wait_for(run(), timeout)
    return out


async def wait_until(cond, timeout: float = 10.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


# --------------------------------------------------------------------------- unit


@pytest.mark.unit
def test_backoff_grows_to_its_cap() -> None:
    policy = BackoffPolicy(initial=0.25, factor=2.0, maximum=5.0, jitter=0.0)
    assert [policy.delay(i) for i in range(7)] == [0.25, 0.5, 1.0, 2.0, 4.0, 5.0, 5.0]
    jittery = BackoffPolicy(initial=1.0, maximum=1.0, jitter=0.1)
    assert all(0.9 <= jittery.delay(3) <= 1.1 for _ in range(50))
    with pytest.raises(ValueError):
        BackoffPolicy(initial=2.0, maximum=1.0)


# --------------------------------------------------------------------------- client


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_client_receives_raw_and_jpeg_frames_bit_identical() -> None:
    originals = [raw_frame(1), jpeg_frame(2), raw_frame(3), jpeg_frame(4)]
    async with FrameStreamer([w for _, w in originals], fps=60) as streamer:
        host, port = streamer.address
        async with DeckClient(host, port, backoff=FAST) as client:
            frames = await collect(client, 8)
    by_data = {d: w for d, w in originals}
    for f in frames:
        assert f.data in by_data
        header = ImageHeader.parse(by_data[f.data][4:15])
        assert header is not None
        assert (f.width, f.height, f.fmt) == (header.width, header.height, header.fmt)
        assert f.to_gray().shape == (244, 324)
    assert {f.data for f in frames} == set(by_data)
    assert client.stats.cpx.garbage_bytes == 0


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_client_reconnects_after_server_cuts_mid_frame() -> None:
    originals = [raw_frame(s) for s in range(3)]
    wire_len = len(originals[0][1])
    cut = StreamFault(after_bytes=2 * wire_len + 5000, action="cut")  # inside frame 3
    connects_at_frame: list[int] = []
    async with FrameStreamer([w for _, w in originals], fps=60, faults=[cut]) as streamer:
        host, port = streamer.address
        client = DeckClient(
            host,
            port,
            backoff=FAST,
            on_frame=lambda f: connects_at_frame.append(client.stats.connects),
        )
        async with client:
            frames = await collect(client, 5)
            await wait_until(lambda: connects_at_frame.count(2) >= 2, what="frames after reconnect")
    assert {f.data for f in frames} <= {d for d, _ in originals}
    stats = client.stats
    assert stats.connects >= 2
    assert stats.disconnects >= 1
    assert stats.cpx.frames_dropped_truncated == 1  # the frame cut by the disconnect
    assert connects_at_frame[:2] == [1, 1]


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_silent_link_times_out_within_two_seconds_and_reconnects() -> None:
    originals = [raw_frame(s, 160, 120) for s in range(2)]
    wire_len = len(originals[0][1])
    stall = StreamFault(after_bytes=wire_len + 100, action="stall")
    async with FrameStreamer([w for _, w in originals], fps=60, faults=[stall]) as streamer:
        host, port = streamer.address
        async with DeckClient(host, port, backoff=FAST, silence_timeout=2.0) as client:
            t0 = time.monotonic()
            await wait_until(lambda: client.stats.timeouts == 1, timeout=6, what="timeout")
            detected = time.monotonic() - t0
            frames = await collect(client, 3)
    assert 1.5 <= detected <= 3.5
    assert client.stats.connects >= 2
    assert len(frames) == 3
    assert {f.data for f in frames} <= {d for d, _ in originals}


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_second_client_waits_until_the_first_disconnects() -> None:
    originals = [raw_frame(s, 160, 120) for s in range(2)]
    async with FrameStreamer([w for _, w in originals], fps=60) as streamer:
        host, port = streamer.address
        first = DeckClient(host, port, backoff=FAST)
        second = DeckClient(host, port, backoff=FAST, silence_timeout=10.0)
        async with first:
            await collect(first, 2)
            second.start()
            await wait_until(lambda: streamer.waiting == 1, what="second client queued")
            await asyncio.sleep(0.5)
            assert second.connected  # the kernel accepted it ...
            assert second.stats.frames_delivered == 0  # ... but the deck does not serve it
        frames = await collect(second, 2)
        await second.close()
    assert len(frames) == 2
    assert streamer.connections_served == 2


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_garbage_is_counted_and_warned_about_at_a_bounded_rate(
    caplog: pytest.LogCaptureFixture,
) -> None:
    good = [raw_frame(s, 64, 48) for s in range(3)]
    junk = b"\xff\x13\x37" * 40
    async with FrameStreamer([w + junk for _, w in good] + [w for _, w in good], fps=200) as st:
        with caplog.at_level(logging.WARNING, logger="ocu.deck"):
            async with DeckClient(*st.address, backoff=FAST) as client:
                frames = await collect(client, 6)
    assert {f.data for f in frames} <= {d for d, _ in good}
    assert client.stats.cpx.resyncs >= 3
    warnings = [r for r in caplog.records if "damaged stream" in r.getMessage()]
    assert len(warnings) == 1  # many resyncs, one line per WARNING_INTERVAL_S
    message = warnings[0].getMessage()
    assert "\\x" not in message and "\x13" not in message and len(message) < 200  # no peer bytes


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_client_keeps_retrying_when_nothing_listens() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    client = DeckClient("127.0.0.1", port, backoff=FAST, connect_timeout=1.0)
    client.start()
    await wait_until(lambda: client.stats.connect_failures >= 3, what="retries")
    await client.close()
    assert client.stats.connects == 0
    got = [f async for f in client.frames()]  # ends at once after close
    assert got == []


# --------------------------------------------------------------------------- listener


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_listener_tags_frames_with_their_peer() -> None:
    a_frames = [raw_frame(10, 64, 48), raw_frame(11, 64, 48)]
    b_frames = [raw_frame(20, 80, 60), raw_frame(21, 80, 60)]
    async with DeckListener("127.0.0.1", 0) as listener:
        host, port = listener.address
        peers = {}
        for name, frames in (("a", a_frames), ("b", b_frames)):
            _, writer = await asyncio.open_connection(host, port)
            peers[writer.get_extra_info("sockname")[:2]] = (name, {d for d, _ in frames})
            writer.write(b"".join(w for _, w in frames))
            await writer.drain()
            writer.close()
            await writer.wait_closed()
        got: list[PeerFrame] = []
        async for item in listener.frames():
            got.append(item)
            if len(got) == 4:
                break
    assert len(got) == 4
    for item in got:
        name, datas = peers[item.peer]
        assert item.frame.data in datas
    assert {peers[i.peer][0] for i in got} == {"a", "b"}
    assert listener.stats.connects == 2


# --------------------------------------------------------------------------- cflib


def _cflib_read_frames(host: str, port: int, n: int) -> list[tuple[ImageHeader, bytes]]:
    """cflib's own CPX client, reassembling image header + chunks as Bitcraze's viewer."""
    from cflib.cpx import CPX, CPXFunction, CPXTarget
    from cflib.cpx.transports import SocketTransport

    cpx = CPX(SocketTransport(host, port))
    frames: list[tuple[ImageHeader, bytes]] = []
    try:
        header: ImageHeader | None = None
        data = bytearray()
        while len(frames) < n:
            pkt = cpx.receivePacket(CPXFunction.APP, timeout=5)
            assert pkt.source == CPXTarget.GAP8 and pkt.destination == CPXTarget.HOST
            assert pkt.lastPacket  # as on the real deck
            if header is None:
                if len(pkt.data) == 11 and pkt.data[0] == 0xBC:
                    header = ImageHeader.parse(bytes(pkt.data))
                    data = bytearray()
                continue  # cflib's queue may start mid-frame: wait for a header
            data += pkt.data
            if len(data) >= header.size:
                assert len(data) == header.size
                frames.append((header, bytes(data)))
                header = None
    finally:
        cpx.close()
    return frames


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_cflib_client_reads_frames_from_our_streamer() -> None:
    originals = [raw_frame(30), jpeg_frame(31)]
    async with FrameStreamer([w for _, w in originals], fps=60) as streamer:
        host, port = streamer.address
        frames = await asyncio.to_thread(_cflib_read_frames, host, port, 4)
        await wait_until(lambda: streamer.waiting == 0, what="cflib client gone")
    by_data = {d: w for d, w in originals}
    for header, data in frames:
        assert data in by_data
        assert header == ImageHeader.parse(by_data[data][4:15])
    assert {d for _, d in frames} == set(by_data)


def _cflib_image_packets(pixels: bytes, width: int, height: int) -> list:
    """An image stream built with cflib's CPXPacket, the way the GAP8 example does."""
    from cflib.cpx import CPXFunction, CPXPacket, CPXTarget

    def packet(data: bytes) -> CPXPacket:
        p = CPXPacket(CPXFunction.APP, CPXTarget.HOST, CPXTarget.GAP8, bytearray(data))
        p.lastPacket = True
        return p

    header = struct.pack("<BHHBBI", 0xBC, width, height, 1, 0, len(pixels))
    return [packet(header)] + [packet(pixels[i : i + 1020]) for i in range(0, len(pixels), 1020)]


@pytest.mark.unit
def test_our_parser_reads_cflib_wire_data() -> None:
    from cflib.cpx import CPXFunction, CPXPacket, CPXTarget

    crtp = CPXPacket(CPXFunction.CRTP, CPXTarget.STM32, CPXTarget.HOST, bytearray(b"\x3c\x01"))
    pixels, _ = raw_frame(40, 64, 48)
    packets = [crtp, *_cflib_image_packets(pixels, 64, 48)]
    # SocketTransport.writePacket: struct.pack('H', length + 2) + wireData.
    wire = b"".join(struct.pack("<H", p.length + 2) + bytes(p.wireData) for p in packets)
    parser = CPXParser()
    parser.receive_data(wire)
    parser.receive_eof()
    events = list(parser.events())
    (pkt,) = [e.packet for e in events if isinstance(e, PacketReceived)]
    assert pkt == OurPacket(
        OurTarget.STM32, OurTarget.WIFI_HOST, OurFunction.CRTP, b"\x3c\x01", last_packet=False
    )
    assert bytes(crtp.wireData) == pkt.routing_header() + pkt.data
    (frame,) = [e.frame for e in events if isinstance(e, FrameReceived)]
    assert frame.data == pixels and (frame.width, frame.height) == (64, 48)
    # And the image stream bytes are the very bytes our encoder produces.
    assert wire[len(crtp.wireData) + 2 :] == encode_frame(pixels, 64, 48)


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_our_parser_reads_cflib_socket_transport() -> None:
    from cflib.cpx import CPX
    from cflib.cpx.transports import SocketTransport

    pixels, _ = raw_frame(41, 160, 120)
    received: list[Frame] = []
    done = asyncio.Event()

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        parser = CPXParser(confirm_frames=False)
        while data := await reader.read(65536):
            parser.receive_data(data)
            received.extend(e.frame for e in parser.events() if isinstance(e, FrameReceived))
            if received:
                done.set()
        writer.close()

    server = await asyncio.start_server(handle, "127.0.0.1", 0)
    host, port = server.sockets[0].getsockname()[:2]

    def send() -> None:
        cpx = CPX(SocketTransport(host, port))
        try:
            for p in _cflib_image_packets(pixels, 160, 120):
                cpx.sendPacket(p)
        finally:
            time.sleep(0.2)
            cpx.close()

    await asyncio.to_thread(send)
    await asyncio.wait_for(done.wait(), 5)
    server.close()
    with contextlib.suppress(Exception):
        await server.wait_closed()
    assert [f.data for f in received] == [pixels]
