"""When the AI-deck captures a frame and when its last byte reaches the OCU.

Measured on hardware (paper Sec. IV-A, spec/cpx.md): ~120 ms between frames
(~8 frames/s) in both modes, and a capture-to-OCU delay of 326 +- 48 ms for
RAW and 223 +- 54 ms for JPEG. `LinkTiming` holds those numbers (configurable);
`FrameSchedule` draws, from a seed, the capture time and the arrival time of
each frame. Pure code: no clock, no I/O; the simulated deck sleeps to these
times.

The delay is normal, truncated at `delay_min_s` by redrawing (a frame cannot
arrive before it has been read out and sent). The frame interval is normal
around its mean, truncated at `interval_min_s`. A TCP stream cannot reorder:
a drawn arrival earlier than the previous frame's is moved to just after it
(`order_gap_s`), as a frame stuck behind a slow one would be.
"""

from __future__ import annotations

import math
import random
from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import Any

from ocu.cpx import CAPTURE_TO_ARRIVAL_S, FrameFormat

# Paper Sec. IV-A: capture-to-OCU delay, mean and sd, s.
RAW_DELAY = CAPTURE_TO_ARRIVAL_S[FrameFormat.RAW]
JPEG_DELAY = CAPTURE_TO_ARRIVAL_S[FrameFormat.JPEG]
# ~8 frames/s in both modes.
FRAME_INTERVAL_S = 0.120

# Redraws of a truncated normal before falling back to the bound: with the
# defaults a draw falls under the bound about 1 % of the time, so 100 redraws
# never run out in practice; the cap only keeps a silly configuration finite.
_MAX_REDRAWS = 100


@dataclass(frozen=True)
class LinkTiming:
    """The camera link's timing (s)."""

    interval_s: float = FRAME_INTERVAL_S  # mean time between captures
    interval_sd_s: float = 0.010  # jitter of that interval (sd)
    interval_min_s: float = 0.050  # the sensor and the GAP8 need at least this
    delay_mean_s: float = RAW_DELAY[0]  # capture to the last byte at the OCU
    delay_sd_s: float = RAW_DELAY[1]
    delay_min_s: float = 0.100  # truncation of the delay distribution
    order_gap_s: float = 0.001  # an arrival pushed back by a slower frame comes this much later

    def __post_init__(self) -> None:
        for name in ("interval_s", "interval_min_s", "delay_mean_s", "order_gap_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"LinkTiming.{name} must be finite and > 0, got {value}")
        for name in ("interval_sd_s", "delay_sd_s", "delay_min_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"LinkTiming.{name} must be finite and >= 0, got {value}")
        if self.interval_min_s > self.interval_s:
            raise ValueError(
                f"LinkTiming.interval_min_s ({self.interval_min_s}) exceeds the mean "
                f"interval ({self.interval_s})"
            )
        if self.delay_min_s > self.delay_mean_s:
            raise ValueError(
                f"LinkTiming.delay_min_s ({self.delay_min_s}) exceeds the mean delay "
                f"({self.delay_mean_s})"
            )

    @classmethod
    def for_format(cls, fmt: FrameFormat | int, **changes: Any) -> LinkTiming:
        """The paper's timing for RAW or JPEG frames, with optional changes."""
        mean, sd = RAW_DELAY if FrameFormat(fmt) == FrameFormat.RAW else JPEG_DELAY
        return replace(cls(delay_mean_s=mean, delay_sd_s=sd), **changes)

    @classmethod
    def instant(cls, interval_s: float = FRAME_INTERVAL_S) -> LinkTiming:
        """Regular frames with (almost) no delay: for tests and lockstep runs."""
        return cls(
            interval_s=interval_s,
            interval_sd_s=0.0,
            interval_min_s=interval_s,
            delay_mean_s=1e-6,
            delay_sd_s=0.0,
            delay_min_s=0.0,
            order_gap_s=1e-6,
        )


@dataclass(frozen=True)
class ScheduledFrame:
    index: int  # 0, 1, ... in capture order
    capture_s: float  # s, on the schedule's clock
    arrival_s: float  # s, last byte at the OCU; never before the previous arrival
    drawn_delay_s: float  # s, the delay drawn, before keeping the order

    @property
    def delay_s(self) -> float:
        """Capture to arrival as it happens (after keeping the order)."""
        return self.arrival_s - self.capture_s


def _truncated_normal(rng: random.Random, mean: float, sd: float, low: float) -> float:
    if sd == 0.0:
        return max(mean, low)
    for _ in range(_MAX_REDRAWS):
        value = rng.gauss(mean, sd)
        if value >= low:
            return value
    return low


class FrameSchedule:
    """Seeded capture and arrival times, frame after frame (an iterator)."""

    def __init__(self, timing: LinkTiming, seed: int | None = 0, start_s: float = 0.0) -> None:
        if not math.isfinite(start_s):
            raise ValueError(f"start_s must be finite, got {start_s}")
        self.timing = timing
        # Separate streams for intervals and delays: changing the jitter of one
        # does not reshuffle the other for the same seed.
        base = random.Random(seed)
        self._interval_rng = random.Random(base.getrandbits(64))
        self._delay_rng = random.Random(base.getrandbits(64))
        self._next_capture = start_s
        self._last_arrival = -math.inf
        self._index = 0

    def __iter__(self) -> Iterator[ScheduledFrame]:
        return self

    def __next__(self) -> ScheduledFrame:
        t = self.timing
        capture = self._next_capture
        delay = _truncated_normal(self._delay_rng, t.delay_mean_s, t.delay_sd_s, t.delay_min_s)
        arrival = max(capture + delay, self._last_arrival + t.order_gap_s)
        frame = ScheduledFrame(self._index, capture, arrival, delay)
        self._index += 1
        self._last_arrival = arrival
        self._next_capture = capture + _truncated_normal(
            self._interval_rng, t.interval_s, t.interval_sd_s, t.interval_min_s
        )
        return frame

    def take(self, n: int) -> list[ScheduledFrame]:
        """The next n frames."""
        return [next(self) for _ in range(n)]


__all__ = [
    "FRAME_INTERVAL_S",
    "JPEG_DELAY",
    "RAW_DELAY",
    "FrameSchedule",
    "LinkTiming",
    "ScheduledFrame",
]
