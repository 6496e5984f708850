"""The oracle detector: the renderer's ground truth, with the errors of a real one.

Behind the OCU's `Detector` interface it stands in for the learned model: the
ablation "perfect perception" with noise=0, misses=0, false positives=0, and a
configurable imitation of a detector's failures otherwise (box jitter, missed
obstacles, spurious boxes). Over sockets it looks up the truth of the frame it
was handed (the simulated deck keys its truth log by the pixels the OCU sees);
in lockstep it is given the truth directly.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ocu.detector import BoxDetection

#: Boxes smaller than this (px) are not reported: a real detector does not
#: find an obstacle 3 pixels wide either.
MIN_BOX_PX = 3.0


@dataclass(frozen=True)
class OracleErrors:
    """How far the oracle falls short of perfect (all zero: perfect)."""

    box_noise_px: float = 0.0  # sd of the jitter of each box edge, px
    miss_rate: float = 0.0  # probability that a visible obstacle is not reported
    false_positive_rate: float = 0.0  # probability of one spurious box per frame
    score_range: tuple[float, float] = (0.8, 0.99)  # scores drawn uniformly in it

    def __post_init__(self) -> None:
        if not 0 <= self.box_noise_px < float("inf"):  # NaN fails too
            raise ValueError("box_noise_px must be finite and >= 0")
        for name in ("miss_rate", "false_positive_rate"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1]")
        lo, hi = self.score_range
        if not 0.0 < lo <= hi <= 1.0:
            raise ValueError("score_range must satisfy 0 < lo <= hi <= 1")


PERFECT = OracleErrors()
#: A plausible learned detector: a few pixels of jitter, some misses.
REALISTIC = OracleErrors(box_noise_px=3.0, miss_rate=0.05, false_positive_rate=0.02)


class OracleDetector:
    """Ground-truth boxes as detections (see the module docstring)."""

    name = "oracle"

    def __init__(
        self,
        truth_lookup: Callable[[np.ndarray], Sequence[Any] | None] | None = None,
        errors: OracleErrors = PERFECT,
        seed: int = 0,
    ) -> None:
        self.truth_lookup = truth_lookup
        self.errors = errors
        self._rng = random.Random(seed)
        self.unknown_frames = 0  # frames whose truth was not found

    def detect(self, gray: np.ndarray) -> list[BoxDetection]:
        if self.truth_lookup is None:
            raise RuntimeError("this oracle has no truth lookup: use from_truth()")
        truth = self.truth_lookup(gray)
        if truth is None:
            self.unknown_frames += 1
            return []
        height, width = gray.shape[:2]
        return self.from_truth(truth, width, height)

    def from_truth(self, truth: Sequence[Any], width: int, height: int) -> list[BoxDetection]:
        """Detections for ground-truth boxes (objects with cls, xm, ym, xM, yM)."""
        e, rng = self.errors, self._rng
        out = []
        for box in truth:
            if e.miss_rate and rng.random() < e.miss_rate:
                continue
            edges = [box.xm, box.ym, box.xM, box.yM]
            if e.box_noise_px:
                edges = [v + rng.gauss(0.0, e.box_noise_px) for v in edges]
            xm, xM = sorted((min(max(edges[0], 0.0), width), min(max(edges[2], 0.0), width)))
            ym, yM = sorted((min(max(edges[1], 0.0), height), min(max(edges[3], 0.0), height)))
            if xM - xm < MIN_BOX_PX or yM - ym < MIN_BOX_PX:
                continue
            out.append(BoxDetection(int(box.cls), rng.uniform(*e.score_range), xm, ym, xM, yM))
        if e.false_positive_rate and rng.random() < e.false_positive_rate:
            w = rng.uniform(0.05, 0.4) * width
            h = rng.uniform(0.05, 0.4) * height
            x = rng.uniform(0.0, width - w)
            y = rng.uniform(0.0, height - h)
            out.append(
                BoxDetection(rng.randrange(4), rng.uniform(*e.score_range), x, y, x + w, y + h)
            )
        return out
