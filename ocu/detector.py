"""The obstacle detector: camera frame in, boxes out, and the paper's Algorithm 1.

The paper runs an SSD-MobileNetV2 on the laptop and sends the drone the single
best obstacle of each frame (Algorithm 1, `runInference`). Here the network
runs in onnxruntime, and everything data-dependent (box decoding, score
threshold, NMS) is done in numpy: exporting torchvision's whole SSD with its
topk/NMS is fragile, while backbone + head alone exports cleanly and runs in a
few ms on a laptop CPU.

ONNX model contract (what the detector-training code exports)
-------------------------------------------------------------
Input
    ``image``: float32, shape (1, 1, H, W), a greyscale frame normalised as
    ``(img - 127.5) / 127.5`` (the paper's normalisation), so pixels lie in
    [-1, 1]. H and W must be fixed in the model; they are the model's input
    size. Frames of another size are resized to it (``cv2.resize``,
    INTER_LINEAR) and the boxes scaled back to the frame's pixels.
Outputs (by name)
    ``cls_logits``: float32 (1, A, C + 1), raw class logits per anchor; index 0
    is the background (torchvision's convention), 1..C the obstacle classes,
    so detector class ``k`` is logit column ``k + 1``.
    ``bbox_regression``: float32 (1, A, 4), SSD box-coder deltas
    (dx, dy, dw, dh) relative to the anchors, with weights (10, 10, 5, 5), as
    torchvision's ``det_utils.BoxCoder`` encodes them.
    ``anchors``: float32 (A, 4), the anchors as (x1, y1, x2, y2) pixels of the
    model's input image: a constant output, so the model file is
    self-contained (no anchor generator to keep in sync).
Metadata (optional ``metadata_props``)
    ``class_names``: comma-separated names of the C classes, in order.
    ``score_activation``: ``sigmoid`` (default; models trained with sigmoid
    focal loss, as the paper's) or ``softmax`` (torchvision's stock SSD loss).
    With softmax the background takes part in the normalisation.

Class ids follow the radio protocol: 0 cube, 1 short, 2 large, 3 column.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

__all__ = [
    "DEFAULT_CLASS_NAMES",
    "DEFAULT_NMS_IOU",
    "EVAL_SCORE_THRESHOLD",
    "FLIGHT_SCORE_THRESHOLD",
    "BatchingDetector",
    "BoxDetection",
    "Detector",
    "DetectorError",
    "FakeDetector",
    "OnnxDetector",
    "batching_for",
    "best_detection",
    "box_iou",
    "decode_boxes",
    "nms",
]

#: The paper's four obstacle classes, in the protocol's order.
DEFAULT_CLASS_NAMES: tuple[str, ...] = ("cube", "short", "large", "column")

#: torchvision's SSD box-coder weights (dx, dy, dw, dh).
BOX_CODER_WEIGHTS: tuple[float, float, float, float] = (10.0, 10.0, 5.0, 5.0)
#: torchvision's clamp on dw, dh before exp(): an untrained or diverged head can
#: emit huge deltas, and exp() of them would overflow to inf-sized boxes.
BBOX_XFORM_CLIP: float = math.log(1000.0 / 16)
#: Per-class NMS IoU, torchvision SSD's postprocess value.
DEFAULT_NMS_IOU = 0.6
#: Algorithm 1's threshold: a detection counts for flight only above this
#: score. ``OnnxDetector.for_flight`` decodes only the anchors above it.
FLIGHT_SCORE_THRESHOLD: float = 0.5
#: What COCO mAP needs (torchvision SSD's ``score_thresh``): the evaluator's
#: and the constructor's default.
EVAL_SCORE_THRESHOLD: float = 0.01
#: Anchors whose sigmoid logit is this far below the threshold's logit are
#: skipped before the sigmoid: far more than float32's rounding of the
#: sigmoid near the threshold, so the exact ``score > threshold`` test that
#: follows sees every anchor it could pass, and the flight path keeps exactly
#: the boxes the full path keeps above the same threshold.
_LOGIT_MARGIN: float = 1e-3
#: Per class, at most this many candidates enter NMS (torchvision SSD's
#: ``topk_candidates``): bounds the NMS cost when many anchors pass a low
#: threshold, as with a poorly trained model.
DEFAULT_PRE_NMS_TOP_K: int = 400

# (img - 127.5) / 127.5 for every uint8 value: one table look-up per frame
# instead of a subtract and a divide, and bit-identical to the formula.
_LEVELS = np.arange(256, dtype=np.float32)
_NORMALISE_LUT: np.ndarray = (_LEVELS - np.float32(127.5)) / np.float32(127.5)

_INPUT_NAME = "image"
_OUTPUT_NAMES = ("cls_logits", "bbox_regression", "anchors")


class DetectorError(Exception):
    """A detector that cannot be built (missing file, model off the contract)
    or a frame it cannot take (not a 2-D uint8 array)."""


@dataclass(frozen=True, slots=True)
class BoxDetection:
    """One detected obstacle in one frame (the detector's output, not the radio
    message: that is ``ocu.protocol.Detection``)."""

    class_id: int  # 0 cube, 1 short, 2 large, 3 column
    score: float  # [0, 1]
    xm: float  # box corners, px in the input frame, clipped to [0, W] x [0, H]
    ym: float
    xM: float
    yM: float


@runtime_checkable
class Detector(Protocol):
    """Anything that turns a greyscale frame into boxes.

    ``detect`` takes an (H, W) uint8 frame of any size and returns boxes in
    that frame's pixels, best first. It runs in an executor thread, so it must
    not touch the event loop.
    """

    name: str

    def detect(self, gray: np.ndarray) -> list[BoxDetection]: ...


def best_detection(dets: Sequence[BoxDetection], threshold: float = 0.5) -> BoxDetection | None:
    """The paper's Algorithm 1: the single highest score strictly above
    ``threshold`` and at most 1, whatever its class; None if there is none.

    On a tie the first wins (the paper's loop uses a strict ``>``). A NaN
    score never wins, since every comparison with NaN is false.
    """
    best: BoxDetection | None = None
    max_score = threshold
    for det in dets:
        if det.score > max_score and det.score <= 1:
            max_score = det.score
            best = det
    return best


@functools.cache
def _planner_class_heights() -> tuple[float, ...]:
    from ocu.firmware import PlannerConfig

    return PlannerConfig.default().class_height


def by_range(
    dets: Sequence[BoxDetection],
    threshold: float = 0.5,
    class_heights: Sequence[float] | None = None,
) -> list[BoxDetection]:
    """The detections scoring strictly above ``threshold`` (and at most 1),
    nearest first by the guard planner's own range estimate: focal length x
    the class's height / box height, so by class_height / box height.
    class_heights: m per class id; None: the planner's (PlannerConfig's
    class_height). Equal ranges keep their order; NaN scores and boxes
    without height are left out."""
    if class_heights is None:
        class_heights = _planner_class_heights()
    keyed = []
    for det in dets:
        height = det.yM - det.ym
        known = 0 <= det.class_id < len(class_heights)
        if det.score > threshold and det.score <= 1 and height > 0 and known:
            keyed.append((class_heights[det.class_id] / height, len(keyed), det))
    return [det for _, _, det in sorted(keyed)]


class InTurn:
    """The guard planner's box choice: each frame the next of its detections
    in range order, nearest first, so every obstacle in view reaches the
    drone's memory within a few frames (a DETECTION carries one box, and the
    highest score of Algorithm 1 can hide a near obstacle behind a far one).
    Call it like best_detection; one per drone (it counts frames)."""

    def __init__(self, class_heights: Sequence[float] | None = None) -> None:
        self.class_heights = class_heights
        self.frames = 0

    def __call__(self, dets: Sequence[BoxDetection], threshold: float = 0.5) -> BoxDetection | None:
        ranked = by_range(dets, threshold, self.class_heights)
        if not ranked:
            return None
        self.frames += 1
        return ranked[(self.frames - 1) % len(ranked)]


def check_frame(gray: Any) -> np.ndarray:
    """Returns ``gray`` if it is a non-empty (H, W) uint8 array, else raises
    DetectorError: a colour or float frame would be normalised wrongly and
    give silently wrong boxes."""
    if not isinstance(gray, np.ndarray):
        raise DetectorError(f"frame must be a numpy array, got {type(gray).__name__}")
    if gray.dtype != np.uint8:
        raise DetectorError(f"frame must be uint8, got {gray.dtype}")
    if gray.ndim != 2:
        raise DetectorError(f"frame must be 2-D (H, W) greyscale, got shape {gray.shape}")
    if gray.shape[0] == 0 or gray.shape[1] == 0:
        raise DetectorError(f"frame is empty, shape {gray.shape}")
    return gray


def decode_boxes(deltas: np.ndarray, anchors: np.ndarray) -> np.ndarray:
    """SSD box decoding, as torchvision's ``BoxCoder.decode_single`` with
    weights (10, 10, 5, 5): (N, 4) deltas (dx, dy, dw, dh) on (N, 4) xyxy
    anchors -> (N, 4) xyxy boxes, float32."""
    deltas = np.asarray(deltas, dtype=np.float32)
    anchors = np.asarray(anchors, dtype=np.float32)
    widths = anchors[:, 2] - anchors[:, 0]
    heights = anchors[:, 3] - anchors[:, 1]
    ctr_x = anchors[:, 0] + 0.5 * widths
    ctr_y = anchors[:, 1] + 0.5 * heights

    wx, wy, ww, wh = BOX_CODER_WEIGHTS
    dx = deltas[:, 0] / wx
    dy = deltas[:, 1] / wy
    dw = np.minimum(deltas[:, 2] / ww, BBOX_XFORM_CLIP)
    dh = np.minimum(deltas[:, 3] / wh, BBOX_XFORM_CLIP)

    pred_ctr_x = dx * widths + ctr_x
    pred_ctr_y = dy * heights + ctr_y
    half_w = 0.5 * np.exp(dw) * widths
    half_h = 0.5 * np.exp(dh) * heights
    return np.stack(
        (pred_ctr_x - half_w, pred_ctr_y - half_h, pred_ctr_x + half_w, pred_ctr_y + half_h),
        axis=1,
    ).astype(np.float32, copy=False)


def box_iou(a: Sequence[float], b: Sequence[float]) -> float:
    """IoU of two xyxy boxes (xm, ym, xM, yM); 0 when their union is empty."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def nms(
    boxes: np.ndarray,
    scores: np.ndarray,
    class_ids: np.ndarray,
    iou_threshold: float,
    max_keep: int | None = None,
) -> np.ndarray:
    """Greedy per-class NMS, as torchvision's ``batched_nms``: indices of the
    kept boxes, by descending score.

    A box is suppressed by a higher-scoring box of the same class whose IoU
    with it is above ``iou_threshold``. Classes are kept apart by shifting each
    class's boxes by its own offset, larger than any coordinate, so boxes of
    different classes never overlap and one NMS pass handles all classes.
    Each iteration keeps one box and is vectorised over the rest, so the loop
    runs at most ``max_keep`` times.
    """
    n = len(scores)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    boxes = np.asarray(boxes, dtype=np.float64)
    offset_unit = float(np.max(np.abs(boxes))) + 1.0
    shifted = boxes + (np.asarray(class_ids, dtype=np.float64) * offset_unit)[:, None]
    x1, y1, x2, y2 = shifted.T
    areas = np.maximum(x2 - x1, 0.0) * np.maximum(y2 - y1, 0.0)

    # Stable sort: among equal scores the earlier candidate wins, deterministically.
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    keep: list[int] = []
    limit = n if max_keep is None else max_keep
    while order.size and len(keep) < limit:
        i = int(order[0])
        keep.append(i)
        rest = order[1:]
        iw = np.maximum(np.minimum(x2[i], x2[rest]) - np.maximum(x1[i], x1[rest]), 0.0)
        ih = np.maximum(np.minimum(y2[i], y2[rest]) - np.maximum(y1[i], y1[rest]), 0.0)
        inter = iw * ih
        union = areas[i] + areas[rest] - inter
        # A zero union (two empty boxes) counts as no overlap, not a division by zero.
        iou = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
        order = rest[iou <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    # The tanh form never overflows, unlike 1 / (1 + exp(-x)) for large -x.
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - np.max(x, axis=-1, keepdims=True))
    return e / np.sum(e, axis=-1, keepdims=True)


_ACTIVATIONS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "sigmoid": _sigmoid,
    "softmax": _softmax,
}


class OnnxDetector:
    """An SSD exported to the module's ONNX contract, run by onnxruntime.

    ``input_size`` (height, width) only double-checks the model's input shape:
    the model file is the authority, since its anchors are built for it.
    ``score_threshold`` and ``nms_iou`` are per class, as in torchvision's SSD
    (its defaults are 0.01 and 0.45; 0.6 is the TF zoo config's). Two
    thresholds, one decoding: the constructor's 0.01 keeps what COCO mAP
    needs (the evaluator's path), and ``for_flight`` keeps only what
    Algorithm 1 can use, above 0.5 (the OCU's path). ``providers`` defaults
    to the CPU alone: a laptop's GPU provider, where installed, must be asked
    for, so that timings do not change with what happens to be installed.
    """

    def __init__(
        self,
        path: str | Path,
        input_size: tuple[int, int] | None = None,
        providers: Sequence[str] | None = None,
        score_threshold: float = EVAL_SCORE_THRESHOLD,
        nms_iou: float = DEFAULT_NMS_IOU,
        max_detections: int = 100,
        intra_op_threads: int = 2,
        pre_nms_top_k: int = DEFAULT_PRE_NMS_TOP_K,
    ) -> None:
        # Imported here so that modules using only FakeDetector or
        # best_detection do not need onnxruntime.
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise DetectorError(f"model file not found: {path}")
        if not 0.0 <= nms_iou <= 1.0:
            raise DetectorError(f"nms_iou must be in [0, 1], got {nms_iou}")
        if not 0.0 <= score_threshold < 1.0:
            raise DetectorError(f"score_threshold must be in [0, 1), got {score_threshold}")
        if max_detections < 1 or pre_nms_top_k < 1:
            raise DetectorError("max_detections and pre_nms_top_k must be >= 1")
        if intra_op_threads < 1:
            raise DetectorError(f"intra_op_threads must be >= 1, got {intra_op_threads}")

        options = ort.SessionOptions()
        options.intra_op_num_threads = intra_op_threads
        # One frame at a time: extra inter-op threads would only compete with
        # the intra-op ones for the laptop's cores.
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self._session = ort.InferenceSession(
                str(path),
                sess_options=options,
                providers=list(providers) if providers else ["CPUExecutionProvider"],
            )
        except Exception as exc:  # onnxruntime raises its own types for bad files
            raise DetectorError(f"{path.name}: onnxruntime cannot load it: {exc}") from exc

        self.path = path
        self.name = f"onnx:{path.name}"
        self.score_threshold = float(score_threshold)
        self.nms_iou = float(nms_iou)
        self.max_detections = int(max_detections)
        self.pre_nms_top_k = int(pre_nms_top_k)

        self.input_height, self.input_width = self._check_signature(input_size)
        meta = self._session.get_modelmeta().custom_metadata_map
        activation = meta.get("score_activation", "sigmoid").strip().lower()
        if activation not in _ACTIVATIONS:
            raise DetectorError(
                f"{path.name}: score_activation {activation!r} is neither sigmoid nor softmax"
            )
        self.score_activation = activation
        self._activation = _ACTIVATIONS[activation]
        # With a sigmoid, score > t exactly when logit > log(t / (1 - t)): one
        # comparison on the raw logits finds the few anchors worth a sigmoid.
        # (A softmax couples the classes, so it is computed for every anchor.)
        t = self.score_threshold
        self._logit_floor = (
            math.log(t / (1.0 - t)) - _LOGIT_MARGIN
            if activation == "sigmoid" and t > 0.0
            else -math.inf
        )

        # One run on a blank frame checks the output shapes against each other
        # and fetches the constant anchors once; it also warms the session up,
        # so the first real frame is not the slow one.
        logits, deltas, anchors = self._run(
            np.zeros((self.input_height, self.input_width), dtype=np.uint8), with_anchors=True
        )
        n_anchors = anchors.shape[0] if anchors.ndim == 2 else -1
        if anchors.ndim != 2 or anchors.shape[1] != 4:
            raise DetectorError(f"{path.name}: anchors must be (A, 4), got {anchors.shape}")
        if logits.ndim != 3 or logits.shape[:2] != (1, n_anchors) or logits.shape[2] < 2:
            raise DetectorError(
                f"{path.name}: cls_logits must be (1, {n_anchors}, C + 1) with C >= 1, "
                f"got {logits.shape}"
            )
        if deltas.shape != (1, n_anchors, 4):
            raise DetectorError(
                f"{path.name}: bbox_regression must be (1, {n_anchors}, 4), got {deltas.shape}"
            )
        self._anchors = anchors.astype(np.float32)
        self.num_classes = logits.shape[2] - 1

        if "class_names" in meta:
            names = tuple(n.strip() for n in meta["class_names"].split(","))
            if len(names) != self.num_classes:
                raise DetectorError(
                    f"{path.name}: class_names has {len(names)} names for "
                    f"{self.num_classes} classes"
                )
            self.class_names = names
        elif self.num_classes == len(DEFAULT_CLASS_NAMES):
            self.class_names = DEFAULT_CLASS_NAMES
        else:
            self.class_names = tuple(str(i) for i in range(self.num_classes))

    @classmethod
    def for_flight(cls, path: str | Path, **kwargs: Any) -> OnnxDetector:
        """The detector the OCU flies with: it decodes only the boxes scoring
        above Algorithm 1's threshold, the only ones the drone can be sent.
        Those boxes are exactly the full path's above the same threshold
        (per-class NMS only lets a box suppress a lower-scoring one), at a
        fraction of its post-processing cost."""
        kwargs.setdefault("score_threshold", FLIGHT_SCORE_THRESHOLD)
        return cls(path, **kwargs)

    def _check_signature(self, input_size: tuple[int, int] | None) -> tuple[int, int]:
        """The model's fixed (H, W), after checking its inputs and outputs
        against the contract."""
        inputs = {i.name: i for i in self._session.get_inputs()}
        outputs = {o.name for o in self._session.get_outputs()}
        where = self.path.name
        if _INPUT_NAME not in inputs or len(inputs) != 1:
            raise DetectorError(f"{where}: expected one input 'image', got {sorted(inputs)}")
        missing = [n for n in _OUTPUT_NAMES if n not in outputs]
        if missing:
            raise DetectorError(f"{where}: missing outputs {missing}, has {sorted(outputs)}")
        image = inputs[_INPUT_NAME]
        if image.type != "tensor(float)":
            raise DetectorError(f"{where}: input 'image' must be float32, got {image.type}")
        shape = image.shape
        # A dynamic batch dimension (a name or None) is fine: detect feeds 1,
        # detect_batch as many frames as are waiting.
        batch_ok = len(shape) == 4 and (shape[0] == 1 or not isinstance(shape[0], int))
        self._batch_free = batch_ok and not isinstance(shape[0], int)
        if not batch_ok or shape[1] != 1:
            raise DetectorError(f"{where}: input 'image' must be (1, 1, H, W), got {shape}")
        height, width = shape[2], shape[3]
        if not (isinstance(height, int) and isinstance(width, int)) or height < 1 or width < 1:
            # The anchors are constants for one size, so a dynamic size cannot work.
            raise DetectorError(f"{where}: input 'image' needs a fixed H, W, got {shape}")
        if input_size is not None and tuple(input_size) != (height, width):
            raise DetectorError(
                f"{where}: input_size {tuple(input_size)} differs from the model's "
                f"(H, W) = ({height}, {width})"
            )
        return height, width

    def _input(self, gray: np.ndarray) -> np.ndarray:
        """A frame as the model takes it: resized and normalised, (H, W) float32."""
        if gray.shape != (self.input_height, self.input_width):
            gray = cv2.resize(
                gray, (self.input_width, self.input_height), interpolation=cv2.INTER_LINEAR
            )
        return _NORMALISE_LUT[gray]

    def _run(self, gray: np.ndarray, with_anchors: bool = False) -> list[np.ndarray]:
        names = list(_OUTPUT_NAMES) if with_anchors else list(_OUTPUT_NAMES[:2])
        return self._session.run(names, {_INPUT_NAME: self._input(gray)[None, None]})

    @property
    def batches(self) -> bool:
        """Whether the model takes several frames in one call (a free batch
        dimension, as ``nanonav export`` writes it)."""
        return self._batch_free

    def detect(self, gray: np.ndarray) -> list[BoxDetection]:
        """Boxes in ``gray``'s pixels, best first, at most ``max_detections``."""
        check_frame(gray)
        logits, deltas = self._run(gray)
        return self.postprocess(logits[0], deltas[0], gray.shape[0], gray.shape[1])

    def detect_batch(self, grays: Sequence[np.ndarray]) -> list[list[BoxDetection]]:
        """``detect`` of each frame, in one session call where the model allows
        it (``batches``), else one call per frame. Frames may differ in size."""
        for gray in grays:
            check_frame(gray)
        if not grays:
            return []
        if not self._batch_free or len(grays) == 1:
            return [self.detect(gray) for gray in grays]
        images = np.stack([self._input(gray) for gray in grays])[:, None]
        logits, deltas = self._session.run(list(_OUTPUT_NAMES[:2]), {_INPUT_NAME: images})
        return [
            self.postprocess(logits[i], deltas[i], gray.shape[0], gray.shape[1])
            for i, gray in enumerate(grays)
        ]

    def postprocess(
        self, logits: np.ndarray, deltas: np.ndarray, frame_h: int, frame_w: int
    ) -> list[BoxDetection]:
        """Raw (A, C + 1) logits and (A, 4) deltas -> boxes in a frame_h x frame_w
        frame: scores, per-class threshold and top-k, decoding, clipping, NMS."""
        logits = np.asarray(logits, dtype=np.float32)
        if self._logit_floor > -math.inf:
            # Sigmoid scores are per class: only the anchors with some class
            # logit near or above the threshold's need one.
            rows = np.flatnonzero((logits[:, 1:] > self._logit_floor).any(axis=1))
            scores = self._activation(logits[rows])[:, 1:]  # drop background
        else:
            rows = None
            scores = self._activation(logits)[:, 1:]

        anchor_idx: list[np.ndarray] = []
        class_idx: list[np.ndarray] = []
        for c in range(scores.shape[1]):
            idx = np.flatnonzero(scores[:, c] > self.score_threshold)
            if idx.size > self.pre_nms_top_k:
                top = np.argpartition(-scores[idx, c], self.pre_nms_top_k - 1)
                idx = idx[top[: self.pre_nms_top_k]]
            anchor_idx.append(idx)
            class_idx.append(np.full(idx.size, c, dtype=np.int64))
        a = np.concatenate(anchor_idx)
        if a.size == 0:
            return []
        cls = np.concatenate(class_idx)
        cand_scores = scores[a, cls]
        if rows is not None:
            a = rows[a]  # back to anchor indices

        boxes = decode_boxes(np.asarray(deltas)[a], self._anchors[a])
        # Clip in the model's image first (as torchvision does before NMS), then
        # scale to the frame; boxes wholly outside the image become empty.
        np.clip(boxes[:, 0::2], 0.0, self.input_width, out=boxes[:, 0::2])
        np.clip(boxes[:, 1::2], 0.0, self.input_height, out=boxes[:, 1::2])
        nonempty = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        boxes, cls, cand_scores = boxes[nonempty], cls[nonempty], cand_scores[nonempty]

        keep = nms(boxes, cand_scores, cls, self.nms_iou, self.max_detections)
        sx = frame_w / self.input_width
        sy = frame_h / self.input_height
        out: list[BoxDetection] = []
        for k in keep:
            x1, y1, x2, y2 = boxes[k]
            out.append(
                BoxDetection(
                    class_id=int(cls[k]),
                    score=float(cand_scores[k]),
                    xm=min(max(float(x1) * sx, 0.0), float(frame_w)),
                    ym=min(max(float(y1) * sy, 0.0), float(frame_h)),
                    xM=min(max(float(x2) * sx, 0.0), float(frame_w)),
                    yM=min(max(float(y2) * sy, 0.0), float(frame_h)),
                )
            )
        return out


class _Request:
    __slots__ = ("done", "error", "gray", "lead", "result")

    def __init__(self, gray: np.ndarray) -> None:
        self.gray = gray
        self.done = threading.Event()
        self.lead = False  # woken to run the next batch, not with a result
        self.result: list[BoxDetection] = []
        self.error: BaseException | None = None


class BatchingDetector:
    """One inference call for the frames that several drones have waiting.

    Each drone's pipeline calls ``detect`` from its own executor thread, as
    with any detector. A call that finds no batch running runs one: its own
    frame and every frame waiting (at most ``max_batch``), in one
    ``detect_batch``. Calls that arrive meanwhile wait; when the batch is
    done, the first of them runs the next batch with everyone then waiting.
    Nothing ever waits for a frame that has not arrived, so one drone alone
    is served as fast as without batching, and each pipeline's
    latest-frame-wins slot is untouched: a batch holds at most one frame per
    drone. One session call at a time also keeps concurrent calls from
    fighting over the same cores.
    """

    def __init__(self, detector: OnnxDetector, max_batch: int = 8) -> None:
        if max_batch < 1:
            raise DetectorError(f"max_batch must be >= 1, got {max_batch}")
        self.detector = detector
        self.max_batch = int(max_batch)
        self.name = f"batched:{detector.name}"
        self._lock = threading.Lock()
        self._pending: list[_Request] = []
        self._running = False
        #: batch size -> how many batches of that size ran
        self.batch_sizes: dict[int, int] = {}

    def detect(self, gray: np.ndarray) -> list[BoxDetection]:
        check_frame(gray)
        request = _Request(gray)
        with self._lock:
            self._pending.append(request)
            lead = not self._running
            self._running = True
        while not lead:
            request.done.wait()
            if not request.lead:
                break
            request.lead, lead = False, True
            request.done.clear()
        if lead:
            self._run_batch()
        if request.error is not None:
            raise request.error
        return request.result

    def _run_batch(self) -> None:
        with self._lock:
            batch = self._pending[: self.max_batch]
            del self._pending[: self.max_batch]
        try:
            results = self.detector.detect_batch([r.gray for r in batch])
        except Exception as exc:  # each caller gets the error, as detect would raise it
            for r in batch:
                r.error = exc
        else:
            for r, result in zip(batch, results, strict=True):
                r.result = result
        with self._lock:
            self.batch_sizes[len(batch)] = self.batch_sizes.get(len(batch), 0) + 1
            nxt = self._pending[0] if self._pending else None
            if nxt is None:
                self._running = False
            else:
                nxt.lead = True  # the batch stays "running": nxt runs it
        for r in batch:
            r.done.set()
        if nxt is not None:
            nxt.done.set()


def batching_for(detector: Detector, drones: int) -> Detector:
    """``detector`` as several drones should share it: a BatchingDetector
    when there is more than one drone and the model takes batches."""
    if drones > 1 and isinstance(detector, OnnxDetector) and detector.batches:
        return BatchingDetector(detector, max_batch=drones)
    return detector


class FakeDetector:
    """A deterministic stand-in for tests and the simulator.

    ``result`` is either a fixed list of boxes, returned for every frame, or a
    function ``frame -> boxes``. ``delay_s`` sleeps that long per call, to
    stand in for inference time (detection runs in an executor thread, so a
    blocking sleep is what a real model would do too). Frames are checked as
    the real detector checks them, so a test cannot pass a frame that the
    real one would refuse.
    """

    def __init__(
        self,
        result: Sequence[BoxDetection] | Callable[[np.ndarray], Sequence[BoxDetection]] = (),
        delay_s: float = 0.0,
        name: str = "fake",
    ) -> None:
        if delay_s < 0:
            raise DetectorError(f"delay_s must be >= 0, got {delay_s}")
        self._result = result
        self.delay_s = delay_s
        self.name = name
        self._lock = threading.Lock()
        self.calls = 0  # frames seen, for tests that count inferences

    def detect(self, gray: np.ndarray) -> list[BoxDetection]:
        check_frame(gray)
        with self._lock:
            self.calls += 1
        if self.delay_s:
            time.sleep(self.delay_s)
        if callable(self._result):
            return list(self._result(gray))
        return list(self._result)
