"""The oracle detector: ground truth in, detections out, with chosen errors."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from ocu.detector import best_detection
from ocu.sim.oracle import PERFECT, OracleDetector, OracleErrors

pytestmark = pytest.mark.unit


@dataclass
class Truth:
    cls: int
    xm: float
    ym: float
    xM: float
    yM: float


BOXES = [Truth(2, 40.0, 50.0, 200.0, 180.0), Truth(0, 250.0, 60.0, 300.0, 120.0)]


def test_perfect_oracle_returns_the_truth():
    dets = OracleDetector(errors=PERFECT).from_truth(BOXES, 324, 244)
    assert [(d.class_id, d.xm, d.ym, d.xM, d.yM) for d in dets] == [
        (2, 40.0, 50.0, 200.0, 180.0),
        (0, 250.0, 60.0, 300.0, 120.0),
    ]
    assert all(0.8 <= d.score <= 0.99 for d in dets)
    assert best_detection(dets) is not None


def test_lookup_by_frame():
    frame = np.zeros((244, 324), np.uint8)
    oracle = OracleDetector(lambda gray: BOXES if gray is frame else None)
    assert len(oracle.detect(frame)) == 2
    assert oracle.detect(np.ones((244, 324), np.uint8)) == []
    assert oracle.unknown_frames == 1


def test_misses_and_false_positives_at_their_rates():
    oracle = OracleDetector(errors=OracleErrors(miss_rate=0.3, false_positive_rate=0.2), seed=5)
    n = 4000
    counts = [oracle.from_truth(BOXES[:1], 324, 244) for _ in range(n)]
    real = sum(any(d.class_id == 2 and d.xm == 40.0 for d in c) for c in counts)
    spurious = sum(len(c) - any(d.class_id == 2 and d.xm == 40.0 for d in c) for c in counts)
    assert real / n == pytest.approx(0.7, abs=0.03)
    assert spurious / n == pytest.approx(0.2, abs=0.03)


def test_box_noise_stays_inside_the_image():
    oracle = OracleDetector(errors=OracleErrors(box_noise_px=20.0), seed=1)
    edge = [Truth(1, 0.0, 0.0, 324.0, 244.0)]
    for _ in range(200):
        for d in oracle.from_truth(edge, 324, 244):
            assert 0.0 <= d.xm < d.xM <= 324.0 and 0.0 <= d.ym < d.yM <= 244.0


def test_same_seed_same_detections():
    errors = OracleErrors(box_noise_px=2.0, miss_rate=0.2, false_positive_rate=0.1)
    a = [OracleDetector(errors=errors, seed=3).from_truth(BOXES, 324, 244) for _ in range(1)]
    b = [OracleDetector(errors=errors, seed=3).from_truth(BOXES, 324, 244) for _ in range(1)]
    assert a == b


def test_invalid_errors_are_refused():
    with pytest.raises(ValueError):
        OracleErrors(miss_rate=1.5)
    with pytest.raises(ValueError):
        OracleErrors(score_range=(0.9, 0.5))


@pytest.mark.parametrize("noise", [float("nan"), float("inf"), -1.0])
def test_a_jitter_that_is_not_a_finite_non_negative_number_is_refused(noise):
    with pytest.raises(ValueError, match="box_noise_px"):
        OracleErrors(box_noise_px=noise)
