"""The perception pipeline: latest frame wins, errors are counted, the best
detection goes out as one DETECTION message."""

from __future__ import annotations

import asyncio
import contextlib
import threading

import numpy as np
import pytest

from ocu.cpx import Frame, FrameFormat
from ocu.detector import BoxDetection, FakeDetector
from ocu.pipeline import DronePipeline, LatestSlot, to_message
from ocu.protocol import Detection, ObstacleClass, parse_uplink
from ocu.radio import MemoryLink

pytestmark = [pytest.mark.unit, pytest.mark.timeout(30)]


def frame(seq: int, fmt: FrameFormat = FrameFormat.RAW, data: bytes | None = None) -> Frame:
    if data is None:
        data = bytes(np.full(324 * 244, seq % 256, dtype=np.uint8))
    return Frame(324, 244, 1, fmt, data, seq, float(seq), float(seq))


class GatedDetector(FakeDetector):
    """Blocks each detect() until released: lets a test hold inference busy."""

    def __init__(self, detections):
        super().__init__(detections)
        self.gate = threading.Semaphore(0)
        self.seen: list[int] = []

    def detect(self, gray):
        self.gate.acquire()
        self.seen.append(int(gray[0, 0]))
        return super().detect(gray)


@contextlib.asynccontextmanager
async def running(pipeline: DronePipeline):
    task = asyncio.get_running_loop().create_task(pipeline.run())
    try:
        yield
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task


async def test_latest_slot_keeps_only_the_newest():
    slot: LatestSlot[Frame] = LatestSlot()
    assert slot.put(frame(1)) is None
    replaced = slot.put(frame(2))
    assert replaced is not None and replaced.seq == 1
    assert (await slot.get()).seq == 2
    getter = asyncio.ensure_future(slot.get())
    await asyncio.sleep(0)
    assert not getter.done()
    slot.put(frame(3))
    assert (await getter).seq == 3


async def test_frames_arriving_while_busy_replace_each_other():
    ocu, drone = MemoryLink.pair()
    await ocu.open()
    await drone.open()
    detector = GatedDetector([])
    pipeline = DronePipeline(detector, ocu)
    async with running(pipeline):
        pipeline.submit(frame(1))
        await asyncio.sleep(0.05)  # frame 1 is in the detector, which waits
        for seq in (2, 3, 4):  # all arrive while it is busy
            pipeline.submit(frame(seq))
        detector.gate.release()
        detector.gate.release()
        await asyncio.wait_for(drone.recv(), 2)
        await asyncio.wait_for(drone.recv(), 2)
    assert detector.seen == [1, 4]  # never a stale frame
    assert pipeline.stats.dropped_stale == 2
    assert pipeline.stats.processed == 2 and pipeline.stats.sent == 2


async def test_the_best_detection_is_sent():
    ocu, drone = MemoryLink.pair()
    await ocu.open()
    await drone.open()
    dets = [
        BoxDetection(0, 0.6, 10, 10, 50, 50),
        BoxDetection(3, 0.95, 100, 20, 200, 240),
        BoxDetection(1, 0.3, 0, 0, 5, 5),
    ]
    pipeline = DronePipeline(FakeDetector(dets), ocu)
    async with running(pipeline):
        pipeline.submit(frame(7))
        msg = parse_uplink(await asyncio.wait_for(drone.recv(), 2))
    assert isinstance(msg, Detection)
    assert msg.obstacle_class == ObstacleClass.COLUMN
    assert (msg.xm, msg.xM, msg.img_w, msg.img_h) == (100, 200, 324, 244)
    assert msg.score == pytest.approx(0.95, abs=1e-4)
    assert msg.frame_seq == 1


async def test_no_detection_above_threshold_sends_no_obstacle():
    ocu, drone = MemoryLink.pair()
    await ocu.open()
    await drone.open()
    pipeline = DronePipeline(FakeDetector([BoxDetection(0, 0.5, 1, 1, 9, 9)]), ocu)
    async with running(pipeline):
        pipeline.submit(frame(1))
        msg = parse_uplink(await asyncio.wait_for(drone.recv(), 2))
    assert msg.obstacle_class == ObstacleClass.NONE  # 0.5 is not above 0.5
    assert pipeline.stats.obstacles_sent == 0


async def test_a_bad_jpeg_is_counted_and_skipped():
    ocu, drone = MemoryLink.pair()
    await ocu.open()
    await drone.open()
    pipeline = DronePipeline(FakeDetector([]), ocu)
    async with running(pipeline):
        pipeline.submit(frame(1, FrameFormat.JPEG, b"\xff\xd8 not a jpeg"))
        await asyncio.sleep(0.05)
        pipeline.submit(frame(2))
        await asyncio.wait_for(drone.recv(), 2)
    assert pipeline.stats.decode_errors == 1
    assert pipeline.stats.sent == 1


async def test_a_failing_detector_is_counted_and_survived():
    ocu, drone = MemoryLink.pair()
    await ocu.open()
    await drone.open()
    calls = 0

    def flaky(gray):
        nonlocal calls
        calls += 1
        if calls == 1:
            raise RuntimeError("out of memory")
        return []

    pipeline = DronePipeline(FakeDetector(flaky), ocu)
    async with running(pipeline):
        pipeline.submit(frame(1))
        await asyncio.sleep(0.05)
        pipeline.submit(frame(2))
        await asyncio.wait_for(drone.recv(), 2)
    assert pipeline.stats.detector_errors == 1 and pipeline.stats.sent == 1


async def test_a_radio_fault_is_counted_not_fatal():
    ocu, drone = MemoryLink.pair()
    await ocu.open()
    await drone.open()
    pipeline = DronePipeline(FakeDetector([]), ocu)
    ocu.inject_fault("unplugged")
    async with running(pipeline):
        pipeline.submit(frame(1))
        await asyncio.sleep(0.1)
        pipeline.submit(frame(2))
        await asyncio.sleep(0.1)
    assert pipeline.stats.send_errors == 2 and pipeline.stats.processed == 2


def test_message_clips_a_box_that_overhangs_the_image():
    best = BoxDetection(2, 1.0, -3.0, 5.0, 330.0, 250.0)
    msg = to_message(best, 1, 0, 324, 244)
    assert (msg.xm, msg.xM, msg.yM) == (0.0, 324.0, 244.0)
    assert Detection.parse(msg.serialize()) == msg
