"""The simulated AI-deck: deck-exact frames, the link's timing, the truth log."""

from __future__ import annotations

import asyncio
import statistics
import time

import cv2
import numpy as np
import pytest

from ocu.cpx import FrameFormat, ImageHeader
from ocu.deck import DeckClient
from ocu.protocol import ObstacleClass
from ocu.sim.camera import TruthBox
from ocu.sim.simdeck import FrameTruth, SimDeck, TruthLog, frame_key, split_jpeg
from ocu.sim.timing import LinkTiming

W, H = 324, 244


def noise_render(t: float) -> tuple[np.ndarray, list[TruthBox]]:
    """A different image for every capture time (so every frame has its own key),
    with one box whose position encodes the time."""
    seed = round(t * 1e6) % 2**32
    image = np.random.default_rng(seed).integers(0, 256, (H, W), dtype=np.uint8)
    image = cv2.GaussianBlur(image, (5, 5), 0)  # JPEG-friendly, like a real scene
    return image, [TruthBox(1, ObstacleClass(2), 10.0, 20.0, 100.0 + (seed % 100), 200.0, 1.0)]


async def wait_until(cond, timeout: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


async def collect(client: DeckClient, seconds: float) -> list:
    frames = []

    async def read() -> None:
        async for frame in client.frames():
            frames.append(frame)

    task = asyncio.get_running_loop().create_task(read())
    await asyncio.sleep(seconds)
    task.cancel()
    return frames


# --------------------------------------------------------------------------- unit


@pytest.mark.unit
def test_split_jpeg_cuts_header_data_and_footer():
    image, _ = noise_render(0.5)
    ok, buf = cv2.imencode(".jpg", image)
    assert ok
    jpeg = buf.tobytes()
    header, data, footer = split_jpeg(jpeg)
    assert header + data + footer == jpeg
    assert header.startswith(b"\xff\xd8") and footer == b"\xff\xd9"
    assert b"\xff\xda" in header[-20:] or header.rfind(b"\xff\xda") > 0
    with pytest.raises(ValueError):
        split_jpeg(b"\xff\xd8 no scan \xff\xd9")


@pytest.mark.unit
def test_truth_log_is_bounded_and_keyed_by_pixels():
    log = TruthLog(capacity=3)
    images = [np.full((4, 5), i, np.uint8) for i in range(5)]
    for i, img in enumerate(images):
        log.add(frame_key(img), FrameTruth(i, float(i), float(i) + 0.3, ()))
    assert len(log) == 3
    assert log.lookup(images[0]) is None and log.lookup(images[1]) is None
    assert log.lookup(images[4].copy()).index == 4  # equal pixels, another array
    assert frame_key(np.zeros((4, 5), np.uint8)) != frame_key(np.zeros((5, 4), np.uint8))
    with pytest.raises(ValueError):
        TruthLog(0)


@pytest.mark.unit
def test_bad_configuration_fails_at_construction():
    with pytest.raises(ValueError, match="jpeg_quality"):
        SimDeck(noise_render, jpeg_quality=0)
    with pytest.raises(ValueError, match="header_lead_s"):
        SimDeck(noise_render, header_lead_s=-1.0)


# --------------------------------------------------------------------------- sockets


@pytest.mark.integration
@pytest.mark.timeout(60)
@pytest.mark.parametrize("fmt", [FrameFormat.RAW, FrameFormat.JPEG])
async def test_streams_at_8_fps_with_the_modelled_delay(fmt):
    timing = LinkTiming.for_format(fmt)
    async with SimDeck(noise_render, timing, fmt, port=0, seed=3) as deck:
        host, port = deck.address
        client = DeckClient(host, port, confirm_frames=False)
        frames = await collect(client, 4.0)
        await client.close()
    assert deck.error is None
    assert len(frames) >= 25
    delays, modelled = [], []
    for frame in frames:
        assert (frame.width, frame.height, frame.fmt) == (W, H, fmt)
        truth = deck.truth_for(frame.to_gray())
        assert truth is not None, "every received frame has its truth"
        delays.append(frame.arrival - truth.capture_s)
        modelled.append(truth.arrival_s - truth.capture_s)
    captures = sorted(deck.truth_for(f.to_gray()).capture_s for f in frames)
    rate = (len(captures) - 1) / (captures[-1] - captures[0])
    assert rate == pytest.approx(8.3, abs=0.8)
    # The loopback adds next to nothing to the modelled delay ...
    assert statistics.mean(delays) - statistics.mean(modelled) == pytest.approx(0.0, abs=0.015)
    assert min(d - m for d, m in zip(delays, modelled, strict=True)) > -0.002
    # ... and the modelled delay is the paper's (a small sample: wide tolerance).
    assert statistics.mean(delays) == pytest.approx(timing.delay_mean_s, abs=0.04)
    assert deck.stats.frames_sent >= len(frames)
    # On a loaded machine a write can slip past its time; it must stay rare and small.
    assert deck.stats.late_writes <= len(frames) // 10
    assert deck.stats.max_lateness_s < 0.05


@pytest.mark.integration
@pytest.mark.timeout(60)
async def test_truth_lookup_gives_the_rendered_boxes_for_jpeg_and_raw():
    for fmt in (FrameFormat.RAW, FrameFormat.JPEG):
        async with SimDeck(noise_render, LinkTiming.instant(0.05), fmt, port=0) as deck:
            client = DeckClient(*deck.address)
            frames = await collect(client, 0.6)
            await client.close()
        assert frames
        for frame in frames:
            truth = deck.truth_for(frame.to_gray())
            assert truth is not None
            image, boxes = noise_render(truth.capture_s)
            assert list(truth.boxes) == boxes
            assert deck.boxes_for(frame.to_gray()) == boxes
            if fmt == FrameFormat.RAW:
                assert np.array_equal(frame.to_gray(), image)
        assert deck.truth_for(np.zeros((H, W), np.uint8)) is None


@pytest.mark.integration
@pytest.mark.timeout(60)
async def test_a_second_client_waits_until_the_first_leaves():
    async with SimDeck(noise_render, LinkTiming.instant(0.05), port=0) as deck:
        first = DeckClient(*deck.address)
        first_frames = await collect(first, 0.5)
        second = DeckClient(*deck.address)
        second.start()
        await wait_until(lambda: deck.waiting == 1, what="the second client queued")
        await asyncio.sleep(0.3)
        assert second.stats.frames_delivered == 0
        captured = deck.stats.frames_captured
        await first.close()
        second_frames = await collect(second, 0.5)
        await second.close()
    assert first_frames and second_frames
    assert deck.clients_served == 2
    assert deck.stats.frames_captured > captured


@pytest.mark.integration
@pytest.mark.timeout(60)
async def test_captures_only_while_a_client_is_connected():
    async with SimDeck(noise_render, LinkTiming.instant(0.05), port=0) as deck:
        await asyncio.sleep(0.3)
        assert deck.stats.frames_captured == 0 and not deck.connected
        client = DeckClient(*deck.address)
        await collect(client, 0.3)
        await client.close()
        await wait_until(lambda: not deck.connected, what="the client gone")
        captured = deck.stats.frames_captured
        await asyncio.sleep(0.3)
        assert deck.stats.frames_captured == captured > 0


@pytest.mark.integration
@pytest.mark.timeout(60)
async def test_header_lead_sends_the_header_before_the_data():
    timing = LinkTiming(
        interval_s=0.2, interval_sd_s=0.0, interval_min_s=0.2, delay_mean_s=0.15, delay_sd_s=0.0
    )
    async with SimDeck(noise_render, timing, port=0, header_lead_s=0.1) as deck:
        # The default client confirms a frame on the next header: with the lead
        # it gets each frame ~0.1 s after its last byte instead of ~0.2 s.
        client = DeckClient(*deck.address)
        got: list[float] = []
        client.on_frame = lambda f: got.append(time.monotonic() - f.arrival)
        await collect(client, 1.5)
        await client.close()
    assert len(got) >= 4
    assert statistics.mean(got) == pytest.approx(0.1, abs=0.03)


@pytest.mark.integration
@pytest.mark.timeout(60)
async def test_a_failing_renderer_is_reported_not_raised():
    def bad(t: float):
        return np.zeros((H, W), np.float32), []

    async with SimDeck(bad, LinkTiming.instant(0.05), port=0, offload=False) as deck:
        client = DeckClient(*deck.address)
        await collect(client, 0.3)
        await client.close()
    assert isinstance(deck.error, ValueError)


def _cflib_read_one_frame(host: str, port: int) -> tuple[ImageHeader, bytes]:
    from cflib.cpx import CPX, CPXFunction, CPXTarget
    from cflib.cpx.transports import SocketTransport

    cpx = CPX(SocketTransport(host, port))
    try:
        header: ImageHeader | None = None
        data = bytearray()
        while True:
            pkt = cpx.receivePacket(CPXFunction.APP, timeout=5)
            assert pkt.source == CPXTarget.GAP8 and pkt.destination == CPXTarget.HOST
            if header is None:
                if len(pkt.data) == 11 and pkt.data[0] == 0xBC:
                    header = ImageHeader.parse(bytes(pkt.data))
                continue
            data += pkt.data
            if len(data) >= header.size:
                return header, bytes(data)
    finally:
        cpx.close()


@pytest.mark.integration
@pytest.mark.timeout(60)
async def test_cflibs_cpx_client_reads_a_frame():
    async with SimDeck(noise_render, LinkTiming.instant(0.1), port=0) as deck:
        header, data = await asyncio.to_thread(_cflib_read_one_frame, *deck.address)
        await wait_until(lambda: not deck.connected, what="cflib gone")
    assert (header.width, header.height, header.depth, header.size) == (W, H, 1, W * H)
    gray = np.frombuffer(data, np.uint8).reshape(H, W)
    assert deck.truth_for(gray) is not None
