"""The per-drone perception pipeline: frame in, DETECTION out.

Latest frame wins: a frame that arrives while the detector is busy replaces
the one waiting, and the replaced frame is counted as dropped, never queued
(a queue would feed the planner ever older views of the world). Inference runs
in an executor so the event loop never blocks; the result goes through the
paper's Algorithm 1 (highest score above 0.5, any class) and is sent at once.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np

from ocu.cpx import CAPTURE_TO_ARRIVAL_S, Frame, FrameFormat
from ocu.detector import (
    FLIGHT_SCORE_THRESHOLD,
    BoxDetection,
    Detector,
    InTurn,
    best_detection,
)
from ocu.firmware import PlannerMode
from ocu.protocol import AGE_UNKNOWN, Detection, ObstacleClass, ProtocolError
from ocu.radio import LinkError, RadioLink
from ocu.telemetry import EventKind, FrameRecord, RunLog, SentDetection

log = logging.getLogger(__name__)

T = TypeVar("T")

#: How the box a DETECTION carries is chosen from a frame's detections.
Selection = Callable[[Sequence[BoxDetection], float], "BoxDetection | None"]


def selection_for(mode: PlannerMode) -> Selection:
    """A new box choice for one drone, as its onboard planner mode wants it:
    Algorithm 1's highest score for the paper's; for the guard, which
    remembers obstacles, each one in view in turn, nearest first."""
    return best_detection if mode == PlannerMode.PAPER else InTurn()


#: Algorithm 1's threshold: a detection counts above this score (the
#: detector's flight path decodes only those).
SCORE_THRESHOLD = FLIGHT_SCORE_THRESHOLD


@dataclass
class PipelineStats:
    received: int = 0
    processed: int = 0
    dropped_stale: int = 0  # replaced by a newer frame before inference
    decode_errors: int = 0
    detector_errors: int = 0
    sent: int = 0
    send_errors: int = 0
    obstacles_sent: int = 0


class LatestSlot(Generic[T]):
    """A one-item mailbox: put() replaces what waits, get() takes the newest."""

    def __init__(self) -> None:
        self._item: T | None = None
        self._event = asyncio.Event()

    def put(self, item: T) -> T | None:
        """Stores item; returns the item it replaced (now dropped), if any."""
        replaced, self._item = self._item, item
        self._event.set()
        return replaced

    async def get(self) -> T:
        while self._item is None:
            self._event.clear()
            await self._event.wait()
        item, self._item = self._item, None
        return item


def frame_age_ms(since_arrival_s: float, nominal_delay_s: float) -> int:
    """DETECTION.age_ms: the stream's nominal capture-to-arrival delay
    (CAPTURE_TO_ARRIVAL_S for a real deck) plus the OCU's own time since the
    frame's last byte, in ms (below AGE_UNKNOWN)."""
    age = max(nominal_delay_s, 0.0) + max(since_arrival_s, 0.0)
    return min(round(age * 1000), AGE_UNKNOWN - 1)


def to_message(
    best: BoxDetection | None,
    frame_seq: int,
    capture_ms: int,
    width: int,
    height: int,
    age_ms: int = AGE_UNKNOWN,
) -> Detection:
    """The DETECTION message for the best box of a frame (or "no obstacle")."""
    if best is None:
        return Detection.none(frame_seq, capture_ms, width, height, age_ms)
    return Detection(
        frame_seq=frame_seq,
        capture_ms=capture_ms,
        obstacle_class=ObstacleClass(best.class_id),
        score=min(max(best.score, 0.0), 1.0),
        xm=min(max(best.xm, 0.0), width),
        ym=min(max(best.ym, 0.0), height),
        xM=min(max(best.xM, 0.0), width),
        yM=min(max(best.yM, 0.0), height),
        img_w=width,
        img_h=height,
        age_ms=age_ms,
    )


class DronePipeline:
    """Frames from one deck -> detector -> DETECTION messages on one radio link."""

    def __init__(
        self,
        detector: Detector,
        link: RadioLink,
        *,
        executor: concurrent.futures.Executor | None = None,
        runlog: RunLog | None = None,
        drone_id: int = 0,
        threshold: float = SCORE_THRESHOLD,
        select: Selection = best_detection,
        capture_time: Callable[[Frame], float | None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.detector = detector
        self.link = link
        self.executor = executor
        self.runlog = runlog
        self.drone_id = drone_id
        self.threshold = threshold
        self.select = select
        self.capture_time = capture_time
        self.clock = clock
        self.stats = PipelineStats()
        self._slot: LatestSlot[tuple[Frame, float]] = LatestSlot()
        self._frame_seq = 0  # across reconnections, unlike Frame.seq

    def submit(self, frame: Frame) -> None:
        """Called for each arriving frame (e.g. a DeckClient's on_frame)."""
        self.stats.received += 1
        replaced = self._slot.put((frame, self.clock()))
        if replaced is not None:
            self.stats.dropped_stale += 1
            if self.runlog:
                old, delivered = replaced
                self.runlog.frame(
                    FrameRecord(
                        self.drone_id, old.seq, old.arrival, delivered=delivered, dropped=True
                    )
                )

    async def run(self) -> None:
        """Processes frames until cancelled; errors are counted, never fatal."""
        loop = asyncio.get_running_loop()
        while True:
            frame, delivered = await self._slot.get()
            await self._process(loop, frame, delivered)

    async def _process(
        self, loop: asyncio.AbstractEventLoop, frame: Frame, delivered: float
    ) -> None:
        record = FrameRecord(self.drone_id, frame.seq, frame.arrival, delivered=delivered)
        if self.capture_time is not None:
            record.capture = self.capture_time(frame)
        try:
            gray = frame.to_gray()
        except Exception as exc:  # a bad JPEG: the peer's fault, counted
            self.stats.decode_errors += 1
            log.warning("drone %d: frame %d does not decode: %s", self.drone_id, frame.seq, exc)
            return
        record.decoded = self.clock()
        record.infer_start = record.decoded
        try:
            detections = await loop.run_in_executor(self.executor, self.detector.detect, gray)
        except Exception as exc:
            self.stats.detector_errors += 1
            log.error("drone %d: detector failed: %s", self.drone_id, exc)
            if self.runlog:
                self.runlog.event(EventKind.ERROR, f"detector failed: {exc}", self.drone_id)
            return
        record.infer_done = self.clock()
        self.stats.processed += 1
        best = self.select(detections, self.threshold)
        self._frame_seq += 1
        capture_ms = 0
        if record.capture is not None:
            capture_ms = int(record.capture * 1000) & 0xFFFFFFFF
        height, width = np.shape(gray)[:2]
        try:
            nominal_s = CAPTURE_TO_ARRIVAL_S[FrameFormat(frame.fmt)][0]
            age_ms = frame_age_ms(self.clock() - frame.arrival, nominal_s)
            message = to_message(best, self._frame_seq, capture_ms, width, height, age_ms)
            packet = message.serialize()
        except ProtocolError as exc:  # a detector box that cannot travel: send nothing
            self.stats.detector_errors += 1
            log.error("drone %d: unsendable detection %s: %s", self.drone_id, best, exc)
            return
        try:
            await self.link.send(packet)
        except LinkError as exc:
            self.stats.send_errors += 1
            log.warning("drone %d: DETECTION not sent: %s", self.drone_id, exc)
        else:
            record.sent = self.clock()
            self.stats.sent += 1
            if best is not None:
                self.stats.obstacles_sent += 1
                record.detection = SentDetection(
                    best.class_id, best.score, best.xm, best.ym, best.xM, best.yM
                )
        if self.runlog:
            self.runlog.frame(record)
