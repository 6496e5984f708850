"""The detector: ONNX contract, decoding, NMS, resizing, errors, Algorithm 1.

The models are built here with onnx.helper: each output is a constant plus
mean(image) * gain, so onnxruntime really runs the graph on the frame (and
`gain` lets a test see the normalisation), while the test picks the logits,
deltas and anchors and so knows the boxes to expect.
"""

from __future__ import annotations

import math
import random
import time
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from ocu.detector import (
    BBOX_XFORM_CLIP,
    DEFAULT_CLASS_NAMES,
    BatchingDetector,
    BoxDetection,
    Detector,
    DetectorError,
    FakeDetector,
    InTurn,
    OnnxDetector,
    batching_for,
    best_detection,
    by_range,
    decode_boxes,
    nms,
)

pytestmark = pytest.mark.unit

H, W = 60, 80  # model input size used by most tests
BG = -20.0  # a background logit that never matters with sigmoid


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def make_model(
    path: Path,
    logits: np.ndarray,
    anchors: np.ndarray,
    deltas: np.ndarray | None = None,
    height: int = H,
    width: int = W,
    metadata: dict[str, str] | None = None,
    logit_gain: np.ndarray | None = None,
    input_name: str = "image",
    output_names: tuple[str, ...] = ("cls_logits", "bbox_regression", "anchors"),
    input_shape: list[int | str] | None = None,
    input_type: int = TensorProto.FLOAT,
) -> Path:
    """Writes a model of the detector contract whose outputs are
    const + mean(image) * gain; returns its path."""
    logits = np.asarray(logits, dtype=np.float32)
    anchors = np.asarray(anchors, dtype=np.float32)
    n = anchors.shape[0]
    deltas = np.zeros((n, 4), np.float32) if deltas is None else np.asarray(deltas, np.float32)
    gains = {
        "cls_logits": np.zeros_like(logits[None]) if logit_gain is None else logit_gain[None],
        "bbox_regression": np.zeros((1, n, 4), np.float32),
        "anchors": np.zeros((n, 4), np.float32),
    }
    values = {"cls_logits": logits[None], "bbox_regression": deltas[None], "anchors": anchors}

    nodes = []
    inp = input_name
    if input_type != TensorProto.FLOAT:
        nodes.append(helper.make_node("Cast", [input_name], ["image_f"], to=TensorProto.FLOAT))
        inp = "image_f"
    nodes.append(helper.make_node("ReduceMean", [inp], ["mean"], keepdims=0))
    outputs = []
    for real, name in zip(("cls_logits", "bbox_regression", "anchors"), output_names, strict=True):
        const = numpy_helper.from_array(values[real].astype(np.float32), f"{real}_const")
        gain = numpy_helper.from_array(gains[real].astype(np.float32), f"{real}_gain")
        nodes += [
            helper.make_node("Constant", [], [f"{real}_c"], value=const),
            helper.make_node("Constant", [], [f"{real}_g"], value=gain),
            helper.make_node("Mul", ["mean", f"{real}_g"], [f"{real}_m"]),
            helper.make_node("Add", [f"{real}_m", f"{real}_c"], [name]),
        ]
        outputs.append(
            helper.make_tensor_value_info(name, TensorProto.FLOAT, list(values[real].shape))
        )
    shape = [1, 1, height, width] if input_shape is None else input_shape
    graph = helper.make_graph(
        nodes, "tiny_ssd", [helper.make_tensor_value_info(input_name, input_type, shape)], outputs
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8  # old enough for any onnxruntime of the last years
    if metadata:
        helper.set_model_props(model, metadata)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def one_hot_logits(rows: list[tuple[int, float]], num_classes: int = 4) -> np.ndarray:
    """One row per anchor: class k gets the logit of score p, the others -20."""
    out = np.full((len(rows), num_classes + 1), BG, np.float32)
    for i, (k, p) in enumerate(rows):
        out[i, k + 1] = logit(p)
    return out


def boxes_of(dets: list[BoxDetection]) -> np.ndarray:
    return np.array([[d.xm, d.ym, d.xM, d.yM] for d in dets], dtype=np.float64)


FRAME = np.zeros((H, W), np.uint8)


# --- decoding -----------------------------------------------------------------


def test_zero_deltas_give_the_anchors_back(tmp_path: Path) -> None:
    anchors = np.array([[10, 5, 30, 25], [40, 20, 70, 55]], np.float32)
    path = make_model(tmp_path / "m.onnx", one_hot_logits([(2, 0.9), (0, 0.8)]), anchors)
    dets = OnnxDetector(path).detect(FRAME)
    assert [d.class_id for d in dets] == [2, 0]
    assert [d.score for d in dets] == pytest.approx([0.9, 0.8], abs=1e-6)
    np.testing.assert_allclose(boxes_of(dets), anchors, atol=1e-4)


def test_known_delta_decodes_to_the_hand_computed_box(tmp_path: Path) -> None:
    # Anchor (10, 20, 50, 100): centre (30, 60), size 40 x 80. Deltas with
    # weights (10, 10, 5, 5): dx = 0.1 -> centre x + 4; dy = -0.2 -> centre y - 16;
    # dw = ln 1.5 -> width 60; dh = 0 -> height 80. Box: (4, 4, 64, 84).
    anchors = np.array([[10, 20, 50, 100]], np.float32)
    deltas = np.array([[1.0, -2.0, 5 * math.log(1.5), 0.0]], np.float32)
    path = make_model(
        tmp_path / "m.onnx", one_hot_logits([(1, 0.7)]), anchors, deltas, height=120, width=100
    )
    (det,) = OnnxDetector(path).detect(np.zeros((120, 100), np.uint8))
    assert det.class_id == 1
    assert (det.xm, det.ym, det.xM, det.yM) == pytest.approx((4, 4, 64, 84), abs=1e-4)


def test_boxes_are_clipped_to_the_image(tmp_path: Path) -> None:
    # Centre shifted left by a whole anchor width: x spans -10 .. 10 -> 0 .. 10.
    anchors = np.array([[10, 10, 30, 70]], np.float32)
    deltas = np.array([[-10.0, 0.0, 0.0, 0.0]], np.float32)
    path = make_model(tmp_path / "m.onnx", one_hot_logits([(0, 0.9)]), anchors, deltas)
    (det,) = OnnxDetector(path).detect(FRAME)
    assert (det.xm, det.ym, det.xM, det.yM) == pytest.approx((0, 10, 10, H), abs=1e-4)


def test_box_wholly_outside_the_image_is_dropped(tmp_path: Path) -> None:
    anchors = np.array([[10, 10, 30, 30], [20, 20, 40, 40]], np.float32)
    deltas = np.array([[0, 0, 0, 0], [200.0, 0, 0, 0]], np.float32)  # second: x + 400 px
    path = make_model(tmp_path / "m.onnx", one_hot_logits([(0, 0.6), (1, 0.9)]), anchors, deltas)
    dets = OnnxDetector(path).detect(FRAME)
    assert [d.class_id for d in dets] == [0]


def test_decode_clamps_huge_size_deltas_like_torchvision() -> None:
    anchors = np.array([[0, 0, 10, 20]], np.float32)
    (box,) = decode_boxes(np.array([[0, 0, 1e4, 1e4]], np.float32), anchors)
    scale = math.exp(BBOX_XFORM_CLIP)  # 62.5
    assert np.all(np.isfinite(box))
    assert box[2] - box[0] == pytest.approx(10 * scale, rel=1e-5)
    assert box[3] - box[1] == pytest.approx(20 * scale, rel=1e-5)


# --- scores, classes, threshold -------------------------------------------------


def test_background_column_is_never_a_class(tmp_path: Path) -> None:
    # The background logit is huge and the class logits tiny: nothing to report,
    # and in particular no box of "class -1" or of class 0 from column 0.
    logits = np.array([[20.0, -20, -20, -20, -20]], np.float32)
    path = make_model(tmp_path / "m.onnx", logits, np.array([[0, 0, 10, 10]], np.float32))
    assert OnnxDetector(path).detect(FRAME) == []


def test_sigmoid_is_the_default_and_ignores_the_background(tmp_path: Path) -> None:
    logits = np.array([[3.0, 1.0, -20, -20, -20]], np.float32)
    path = make_model(tmp_path / "m.onnx", logits, np.array([[0, 0, 10, 10]], np.float32))
    det = OnnxDetector(path)
    assert det.score_activation == "sigmoid"
    (d,) = det.detect(FRAME)
    assert (d.class_id, d.score) == (0, pytest.approx(sigmoid(1.0), abs=1e-6))


def test_softmax_metadata_normalises_over_background_and_classes(tmp_path: Path) -> None:
    logits = np.array([[3.0, 1.0, 0.0, 0.0, 0.0]], np.float32)
    path = make_model(
        tmp_path / "m.onnx",
        logits,
        np.array([[0, 0, 10, 10]], np.float32),
        metadata={"score_activation": "softmax"},
    )
    det = OnnxDetector(path, score_threshold=0.09)
    denom = math.exp(3) + math.exp(1) + 3.0
    dets = det.detect(FRAME)
    # Class 0 (logit 1) passes 0.09; classes 1..3 (logit 0, p = 0.039) do not.
    assert [(d.class_id, d.score) for d in dets] == [(0, pytest.approx(math.exp(1) / denom))]


def test_score_threshold_is_per_box_and_strict(tmp_path: Path) -> None:
    anchors = np.array([[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10]], np.float32)
    logits = one_hot_logits([(0, 0.29), (0, 0.31), (3, 0.5)])
    path = make_model(tmp_path / "m.onnx", logits, anchors)
    dets = OnnxDetector(path, score_threshold=0.3).detect(FRAME)
    assert sorted((d.class_id, round(d.score, 3)) for d in dets) == [(0, 0.31), (3, 0.5)]


def test_frame_is_normalised_as_in_the_paper(tmp_path: Path) -> None:
    # cls logit of class 0 = mean((img - 127.5) / 127.5): +1 for white, -1 for black.
    logits = np.array([[BG, 0.0]], np.float32)
    gain = np.array([[0.0, 1.0]], np.float32)
    path = make_model(
        tmp_path / "m.onnx", logits, np.array([[0, 0, 10, 10]], np.float32), logit_gain=gain
    )
    det = OnnxDetector(path)
    assert det.class_names == ("0",)
    (white,) = det.detect(np.full((H, W), 255, np.uint8))
    (black,) = det.detect(np.zeros((H, W), np.uint8))
    assert white.score == pytest.approx(sigmoid(1.0), abs=1e-6)
    assert black.score == pytest.approx(sigmoid(-1.0), abs=1e-6)


def test_class_names_come_from_metadata_or_default(tmp_path: Path) -> None:
    anchors = np.array([[0, 0, 10, 10]], np.float32)
    plain = make_model(tmp_path / "a.onnx", one_hot_logits([(0, 0.9)]), anchors)
    named = make_model(
        tmp_path / "b.onnx",
        one_hot_logits([(0, 0.9)]),
        anchors,
        metadata={"class_names": "box, low, high, pillar"},
    )
    assert OnnxDetector(plain).class_names == DEFAULT_CLASS_NAMES
    assert OnnxDetector(named).class_names == ("box", "low", "high", "pillar")
    assert OnnxDetector(named).num_classes == 4


# --- NMS --------------------------------------------------------------------------


def test_nms_suppresses_overlapping_boxes_of_one_class_only(tmp_path: Path) -> None:
    anchors = np.array(
        [
            [10, 10, 40, 40],  # class 1, 0.9
            [11, 11, 41, 41],  # class 1, 0.8: IoU 0.88 with the first -> suppressed
            [11, 10, 41, 40],  # class 2, 0.7: same place, other class -> kept
            [50, 10, 70, 30],  # class 1, 0.6: no overlap -> kept
        ],
        np.float32,
    )
    logits = one_hot_logits([(1, 0.9), (1, 0.8), (2, 0.7), (1, 0.6)])
    path = make_model(tmp_path / "m.onnx", logits, anchors)
    dets = OnnxDetector(path, nms_iou=0.6).detect(FRAME)
    assert [(d.class_id, round(d.score, 3)) for d in dets] == [(1, 0.9), (2, 0.7), (1, 0.6)]
    np.testing.assert_allclose(boxes_of(dets), anchors[[0, 2, 3]], atol=1e-4)


def test_nms_threshold_decides_a_moderate_overlap(tmp_path: Path) -> None:
    # Two 20x20 boxes shifted by 5 px: IoU = 300 / 500 = 0.6.
    anchors = np.array([[10, 10, 30, 30], [15, 10, 35, 30]], np.float32)
    path = make_model(tmp_path / "m.onnx", one_hot_logits([(0, 0.9), (0, 0.8)]), anchors)
    assert len(OnnxDetector(path, nms_iou=0.5).detect(FRAME)) == 1
    assert len(OnnxDetector(path, nms_iou=0.7).detect(FRAME)) == 2
    # Suppression needs IoU strictly above the threshold, as in torchvision.
    assert len(OnnxDetector(path, nms_iou=0.6).detect(FRAME)) == 2


def test_max_detections_keeps_the_best(tmp_path: Path) -> None:
    n = 12
    anchors = np.array([[6 * i, 0, 6 * i + 5, 5] for i in range(n)], np.float32)
    probs = [0.2 + 0.05 * ((i * 5) % n) for i in range(n)]  # a shuffled ladder
    path = make_model(tmp_path / "m.onnx", one_hot_logits([(0, p) for p in probs]), anchors)
    dets = OnnxDetector(path, max_detections=3).detect(FRAME)
    assert [d.score for d in dets] == pytest.approx(sorted(probs, reverse=True)[:3], abs=1e-6)


def test_pre_nms_top_k_limits_candidates_per_class(tmp_path: Path) -> None:
    anchors = np.array([[6 * i, 0, 6 * i + 5, 5] for i in range(6)], np.float32)
    logits = one_hot_logits([(0, 0.9), (0, 0.8), (0, 0.7), (1, 0.6), (1, 0.5), (1, 0.4)])
    path = make_model(tmp_path / "m.onnx", logits, anchors)
    dets = OnnxDetector(path, pre_nms_top_k=2).detect(FRAME)
    assert [(d.class_id, round(d.score, 3)) for d in dets] == [
        (0, 0.9),
        (0, 0.8),
        (1, 0.6),
        (1, 0.5),
    ]


def reference_nms(boxes: np.ndarray, scores: np.ndarray, classes: np.ndarray, thr: float) -> list:
    """Textbook greedy NMS, one pair at a time."""

    def iou(a: np.ndarray, b: np.ndarray) -> float:
        iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
        ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
        inter = iw * ih
        union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
        return inter / union if union > 0 else 0.0

    order = sorted(range(len(scores)), key=lambda i: -scores[i])
    keep: list[int] = []
    for i in order:
        if all(classes[i] != classes[k] or iou(boxes[i], boxes[k]) <= thr for k in keep):
            keep.append(i)
    return keep


@pytest.mark.parametrize("seed", range(20))
def test_vectorised_nms_matches_the_textbook_one(seed: int) -> None:
    rng = random.Random(seed)
    n = rng.randint(1, 60)
    xy = np.array([[rng.uniform(0, 80), rng.uniform(0, 60)] for _ in range(n)])
    wh = np.array([[rng.uniform(1, 30), rng.uniform(1, 30)] for _ in range(n)])
    boxes = np.concatenate([xy, xy + wh], axis=1)
    scores = np.array([rng.random() for _ in range(n)])
    classes = np.array([rng.randint(0, 3) for _ in range(n)])
    thr = rng.choice([0.3, 0.5, 0.6])
    assert nms(boxes, scores, classes, thr).tolist() == reference_nms(boxes, scores, classes, thr)


def test_nms_of_nothing_is_nothing() -> None:
    assert nms(np.zeros((0, 4)), np.zeros(0), np.zeros(0, int), 0.5).size == 0


# --- frame sizes -------------------------------------------------------------------


def test_frame_of_another_size_is_resized_and_boxes_mapped_back(tmp_path: Path) -> None:
    anchors = np.array([[8, 6, 40, 30]], np.float32)
    path = make_model(tmp_path / "m.onnx", one_hot_logits([(3, 0.9)]), anchors)
    det = OnnxDetector(path)
    # 324 x 244 (W x H), the AI-deck's size: scale x by 324/80, y by 244/60.
    (d,) = det.detect(np.zeros((244, 324), np.uint8))
    sx, sy = 324 / W, 244 / H
    assert (d.xm, d.ym, d.xM, d.yM) == pytest.approx((8 * sx, 6 * sy, 40 * sx, 30 * sy), abs=1e-3)
    # A non-uniform change: twice as wide, half as tall.
    (d,) = det.detect(np.zeros((H // 2, W * 2), np.uint8))
    assert (d.xm, d.ym, d.xM, d.yM) == pytest.approx((16, 3, 80, 15), abs=1e-3)


def test_boxes_stay_inside_a_resized_frame(tmp_path: Path) -> None:
    anchors = np.array([[0, 0, W, H]], np.float32)
    deltas = np.array([[0, 0, 5.0, 5.0]], np.float32)  # e-fold the size: beyond every edge
    path = make_model(tmp_path / "m.onnx", one_hot_logits([(0, 0.9)]), anchors, deltas)
    (d,) = OnnxDetector(path).detect(np.zeros((244, 324), np.uint8))
    assert (d.xm, d.ym, d.xM, d.yM) == (0.0, 0.0, 324.0, 244.0)


def test_model_size_is_read_from_the_model(tmp_path: Path) -> None:
    path = make_model(
        tmp_path / "m.onnx", one_hot_logits([(0, 0.9)]), np.array([[0, 0, 5, 5]], np.float32)
    )
    det = OnnxDetector(path, input_size=(H, W))
    assert (det.input_height, det.input_width) == (H, W)
    with pytest.raises(DetectorError, match="input_size"):
        OnnxDetector(path, input_size=(W, H))


# --- errors --------------------------------------------------------------------------


def test_missing_model_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(DetectorError, match="not found"):
        OnnxDetector(tmp_path / "absent.onnx")


def test_file_that_is_no_model_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "junk.onnx"
    path.write_bytes(b"this is not a protobuf \x00\xff" * 10)
    with pytest.raises(DetectorError, match="cannot load"):
        OnnxDetector(path)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"output_names": ("cls_logits", "bbox_regression", "priors")}, "missing outputs"),
        ({"output_names": ("scores", "bbox_regression", "anchors")}, "missing outputs"),
        ({"input_name": "input"}, "one input 'image'"),
        ({"input_shape": [1, 1, "h", "w"]}, "fixed H, W"),
        ({"input_shape": [1, 3, H, W]}, r"\(1, 1, H, W\)"),
        ({"input_type": TensorProto.UINT8}, "float32"),
        ({"metadata": {"score_activation": "relu"}}, "neither sigmoid nor softmax"),
        ({"metadata": {"class_names": "a,b"}}, "2 names for 4 classes"),
    ],
)
def test_model_off_the_contract_is_refused(tmp_path: Path, kwargs: dict, message: str) -> None:
    path = make_model(
        tmp_path / "m.onnx",
        one_hot_logits([(0, 0.9)]),
        np.array([[0, 0, 5, 5]], np.float32),
        **kwargs,
    )
    with pytest.raises(DetectorError, match=message):
        OnnxDetector(path)


def test_outputs_of_inconsistent_shapes_are_refused(tmp_path: Path) -> None:
    # Two anchors but logits for one.
    path = make_model(
        tmp_path / "m.onnx",
        one_hot_logits([(0, 0.9)]),
        np.array([[0, 0, 5, 5], [5, 5, 9, 9]], np.float32),
        deltas=np.zeros((2, 4), np.float32),
    )
    with pytest.raises(DetectorError, match="cls_logits"):
        OnnxDetector(path)


@pytest.mark.parametrize(
    "frame",
    [
        np.zeros((H, W), np.float32),
        np.zeros((H, W, 3), np.uint8),
        np.zeros((1, H, W), np.uint8),
        np.zeros((0, W), np.uint8),
        [[0, 1], [2, 3]],
    ],
    ids=["float32", "colour", "3-D", "empty", "list"],
)
def test_bad_frames_are_refused(tmp_path: Path, frame: object) -> None:
    path = make_model(
        tmp_path / "m.onnx", one_hot_logits([(0, 0.9)]), np.array([[0, 0, 5, 5]], np.float32)
    )
    with pytest.raises(DetectorError, match="frame"):
        OnnxDetector(path).detect(frame)  # type: ignore[arg-type]
    with pytest.raises(DetectorError, match="frame"):
        FakeDetector().detect(frame)  # type: ignore[arg-type]


# --- best_detection (Algorithm 1) ------------------------------------------------------


def box(score: float, class_id: int = 0, x: float = 0.0) -> BoxDetection:
    return BoxDetection(class_id, score, x, 0.0, x + 1.0, 1.0)


def test_best_detection_takes_the_highest_score_of_any_class() -> None:
    dets = [box(0.6, 0), box(0.9, 3), box(0.7, 1)]
    assert best_detection(dets) == dets[1]


def test_best_detection_of_nothing_is_none() -> None:
    assert best_detection([]) is None


def test_threshold_itself_is_not_above_the_threshold() -> None:
    assert best_detection([box(0.5), box(0.2)]) is None
    assert best_detection([box(0.5), box(0.5000001)]) == box(0.5000001)
    assert best_detection([box(0.7)], threshold=0.7) is None
    assert best_detection([box(0.7)], threshold=0.69) == box(0.7)


def test_scores_above_one_are_ignored() -> None:
    dets = [box(1.2, 0), box(0.8, 2), box(1.0, 1), box(float("nan"), 3)]
    assert best_detection(dets) == dets[2]  # 1.0 itself is allowed
    assert best_detection([box(1.0001)]) is None


def test_ties_go_to_the_first() -> None:
    dets = [box(0.8, 2, x=1.0), box(0.8, 1, x=2.0)]
    assert best_detection(dets) is dets[0]


# --- FakeDetector and the protocol ------------------------------------------------------


def test_fake_detector_returns_its_fixed_list_every_time() -> None:
    dets = [box(0.9, 1)]
    fake = FakeDetector(dets, name="fixed")
    first = fake.detect(FRAME)
    first.clear()  # the caller's list is its own
    assert fake.detect(FRAME) == dets
    assert fake.calls == 2
    assert fake.name == "fixed"


def test_fake_detector_calls_its_function_with_the_frame() -> None:
    def by_brightness(frame: np.ndarray) -> list[BoxDetection]:
        return [box(float(frame.mean()) / 255.0)] if frame.mean() > 0 else []

    fake = FakeDetector(by_brightness)
    assert fake.detect(np.zeros((4, 4), np.uint8)) == []
    assert fake.detect(np.full((4, 4), 255, np.uint8)) == [box(1.0)]


def test_fake_detector_delay_stands_in_for_inference() -> None:
    import time

    fake = FakeDetector(delay_s=0.05)
    start = time.monotonic()
    fake.detect(FRAME)
    assert time.monotonic() - start >= 0.045
    with pytest.raises(DetectorError):
        FakeDetector(delay_s=-1)


def test_both_detectors_satisfy_the_protocol(tmp_path: Path) -> None:
    path = make_model(
        tmp_path / "m.onnx", one_hot_logits([(0, 0.9)]), np.array([[0, 0, 5, 5]], np.float32)
    )
    onnx_det = OnnxDetector(path)
    assert isinstance(onnx_det, Detector)
    assert isinstance(FakeDetector(), Detector)
    assert onnx_det.name == "onnx:m.onnx"


def _box(class_id: int, score: float, height: float) -> BoxDetection:
    return BoxDetection(class_id, score, 10.0, 20.0, 60.0, 20.0 + height)


def test_by_range_orders_nearest_first_by_class_height_and_drops_low_scores():
    far_column = _box(3, 0.9, 60.0)  # 1.5 m / 60 px
    near_cube = _box(0, 0.6, 40.0)  # 0.5 m / 40 px: nearer
    weak = _box(0, 0.4, 200.0)  # under the threshold
    flat = _box(1, 0.9, 0.0)  # no height: no range
    ranked = by_range([far_column, weak, near_cube, flat], 0.5)
    assert ranked == [near_cube, far_column]


def test_in_turn_sends_every_obstacle_in_view_nearest_first():
    a, b = _box(0, 0.9, 80.0), _box(0, 0.99, 40.0)  # a is nearer, b scores higher
    choose = InTurn()
    assert [choose([b, a], 0.5) for _ in range(4)] == [a, b, a, b]
    assert choose([_box(0, 0.3, 40.0)], 0.5) is None
    assert best_detection([b, a]) is b  # Algorithm 1 would only ever send b


# --- the flight path ------------------------------------------------------------


def _near_threshold_model(tmp_path: Path, num: int = 200) -> tuple[Path, np.ndarray]:
    """Many overlapping anchors of mixed classes with scores spread around the
    flight threshold, some a float32 ulp from it, and their logits."""
    rng = np.random.default_rng(7)
    x = rng.uniform(0, 60, num)
    y = rng.uniform(0, 40, num)
    anchors = np.stack([x, y, x + rng.uniform(5, 20, num), y + rng.uniform(5, 20, num)], 1)
    logits = rng.normal(-2.0, 2.0, (num, 5)).astype(np.float32)
    logits[:20, 1] = np.float32(0.0)  # sigmoid exactly 0.5: not strictly above
    logits[20:40, 2] = np.nextafter(np.float32(0.0), np.float32(1.0))  # a hair above
    logits[40:60, 3] = np.nextafter(np.float32(0.0), np.float32(-1.0))  # a hair below
    return make_model(tmp_path / "m.onnx", logits, anchors.astype(np.float32)), logits


def test_the_flight_path_keeps_exactly_the_full_path_s_boxes_above_its_threshold(
    tmp_path: Path,
) -> None:
    path, _ = _near_threshold_model(tmp_path)
    full = OnnxDetector(path, max_detections=400).detect(FRAME)
    flight = OnnxDetector.for_flight(path, max_detections=400).detect(FRAME)
    assert flight, "the model must put boxes above 0.5"
    assert flight == [d for d in full if d.score > 0.5]
    assert best_detection(flight) == best_detection(full)
    assert all(d.score > 0.5 for d in flight)
    assert len(full) > 2 * len(flight)  # the full path does decode more


def test_the_flight_path_with_softmax_scores_matches_too(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    logits = rng.normal(0.0, 3.0, (120, 5)).astype(np.float32)
    x = rng.uniform(0, 60, 120)
    anchors = np.stack([x, x * 0.5, x + 15, x * 0.5 + 15], 1).astype(np.float32)
    path = make_model(
        tmp_path / "m.onnx", logits, anchors, metadata={"score_activation": "softmax"}
    )
    full = OnnxDetector(path, max_detections=400).detect(FRAME)
    flight = OnnxDetector.for_flight(path, max_detections=400).detect(FRAME)
    assert flight and flight == [d for d in full if d.score > 0.5]


def test_a_score_threshold_outside_zero_to_one_is_refused(tmp_path: Path) -> None:
    path, _ = _near_threshold_model(tmp_path)
    for bad in (-0.1, 1.0, 2.0, float("nan")):
        with pytest.raises(DetectorError, match="score_threshold"):
            OnnxDetector(path, score_threshold=bad)


# --- batching several drones' frames --------------------------------------------


def _batch_free_model(tmp_path: Path) -> Path:
    """A contract model with a free batch dimension: one anchor, whose class-0
    logit is twice each frame's mean (normalised) brightness, so each frame
    of a batch gets its own score."""
    n = 1
    logits = np.array([[[BG, 0.0, BG, BG, BG]]], np.float32)
    gain = np.array([[[0.0, 2.0, 0.0, 0.0, 0.0]]], np.float32)

    def const(name: str, value: np.ndarray) -> onnx.NodeProto:
        return helper.make_node(
            "Constant", [], [name], value=numpy_helper.from_array(value.astype(np.float32), name)
        )

    nodes = [
        helper.make_node("ReduceMean", ["image"], ["m4"], axes=[1, 2, 3], keepdims=1),
        helper.make_node("Constant", [], ["ax"], value=numpy_helper.from_array(np.array([3]))),
        helper.make_node("Squeeze", ["m4", "ax"], ["m"]),  # (B, 1, 1)
        const("lc", logits),
        const("lg", gain),
        helper.make_node("Mul", ["m", "lg"], ["lm"]),
        helper.make_node("Add", ["lm", "lc"], ["cls_logits"]),
        const("dz", np.zeros((1, n, 4))),
        helper.make_node("Mul", ["m", "dz"], ["bbox_regression"]),
        const("anchors", np.array([[0, 0, 10, 10]])),
    ]
    graph = helper.make_graph(
        nodes,
        "batch_ssd",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["batch", 1, H, W])],
        [
            helper.make_tensor_value_info("cls_logits", TensorProto.FLOAT, ["batch", n, 5]),
            helper.make_tensor_value_info("bbox_regression", TensorProto.FLOAT, ["batch", n, 4]),
            helper.make_tensor_value_info("anchors", TensorProto.FLOAT, [n, 4]),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    path = tmp_path / "b.onnx"
    onnx.save(model, str(path))
    return path


def test_detect_batch_gives_each_frame_its_own_boxes(tmp_path: Path) -> None:
    det = OnnxDetector(_batch_free_model(tmp_path))
    assert det.batches
    frames = [np.full((H, W), v, np.uint8) for v in (0, 127, 200, 255)]
    frames.append(np.full((H * 2, W * 2), 255, np.uint8))  # another size is scaled back
    batched = det.detect_batch(frames)
    assert batched == [det.detect(f) for f in frames]
    assert len({d[0].score for d in batched[:4]}) == 4
    assert batched[-1][0].xM == pytest.approx(20.0)
    assert det.detect_batch([]) == []
    with pytest.raises(DetectorError, match="uint8"):
        det.detect_batch([frames[0], frames[0].astype(np.float32)])


def test_a_batch_one_model_is_run_frame_by_frame(tmp_path: Path) -> None:
    path = make_model(tmp_path / "m.onnx", one_hot_logits([(1, 0.9)]), np.array([[0, 0, 5, 5]]))
    det = OnnxDetector(path)
    assert not det.batches
    assert det.detect_batch([FRAME, FRAME]) == [det.detect(FRAME)] * 2
    assert batching_for(det, 8) is det  # nothing to gain: not wrapped


def test_batching_detector_serves_concurrent_callers_each_their_own_result(
    tmp_path: Path,
) -> None:
    import concurrent.futures

    det = OnnxDetector(_batch_free_model(tmp_path))
    batching = batching_for(det, 8)
    assert isinstance(batching, BatchingDetector)
    assert batching_for(det, 1) is det
    frames = [np.full((H, W), v, np.uint8) for v in range(0, 256, 8)]
    expected = [det.detect(f) for f in frames]
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        for _ in range(5):
            assert list(pool.map(batching.detect, frames)) == expected
    sizes = batching.batch_sizes
    assert sum(n * count for n, count in sizes.items()) == 5 * len(frames)
    assert max(sizes) <= 8


def test_batching_detector_hands_every_caller_the_detector_s_error(tmp_path: Path) -> None:
    import concurrent.futures

    class Failing(OnnxDetector):
        def detect_batch(self, grays):  # type: ignore[override]
            raise RuntimeError("session died")

    batching = BatchingDetector(Failing(_batch_free_model(tmp_path)), max_batch=4)
    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        futures = [pool.submit(batching.detect, FRAME) for _ in range(12)]
        for f in futures:
            with pytest.raises(RuntimeError, match="session died"):
                f.result(timeout=10)
    # and it still serves after the failures
    assert BatchingDetector(OnnxDetector(_batch_free_model(tmp_path))).detect(FRAME)
    with pytest.raises(DetectorError, match="max_batch"):
        BatchingDetector(OnnxDetector(_batch_free_model(tmp_path)), max_batch=0)


def test_frames_that_wait_during_a_batch_go_together_in_the_next(tmp_path: Path) -> None:
    import concurrent.futures

    class Slow(OnnxDetector):
        def detect_batch(self, grays):  # type: ignore[override]
            time.sleep(0.05)
            return super().detect_batch(grays)

    slow = Slow(_batch_free_model(tmp_path))
    batching = BatchingDetector(slow, max_batch=8)
    frames = [np.full((H, W), v, np.uint8) for v in range(0, 240, 30)]
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        results = list(pool.map(batching.detect, frames))
    assert results == [slow.detect(f) for f in frames]
    # The first caller runs alone; the others arrive while it runs.
    assert max(batching.batch_sizes) > 1
    assert sum(batching.batch_sizes.values()) < len(frames)
