"""Time per frame of the detector's numpy post-processing (scores, decode, NMS).

The network itself is replaced by a constant ONNX graph, so what is timed is
the part this project wrote: score activation, per-class threshold and top-k,
box decoding, clipping and NMS, on an SSD-sized anchor set (a 320 x 240 input,
six feature maps, six anchors per cell: about 2,400 anchors, 4 classes).

Two score regimes: "trained" (few anchors above the 0.01 threshold) and
"untrained" (every anchor above it, so each class sends its 400 top
candidates into NMS: the worst case). Prints figures; asserts nothing.

    python benchmarks/bench_detector.py [--repeat 200]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from ocu.detector import OnnxDetector

INPUT_H, INPUT_W = 240, 320
NUM_CLASSES = 4
FEATURE_MAPS = [(15, 20), (8, 10), (4, 5), (2, 3), (1, 2), (1, 1)]  # (rows, cols), SSD-like
SCALES = [0.1, 0.25, 0.4, 0.55, 0.7, 0.85]
ASPECTS = [1.0, 2.0, 0.5, 3.0, 1 / 3, 1.0]


def ssd_anchors() -> np.ndarray:
    """xyxy pixel anchors, six per cell, one size per feature map."""
    out = []
    for (rows, cols), scale in zip(FEATURE_MAPS, SCALES, strict=True):
        for r in range(rows):
            for c in range(cols):
                cx, cy = (c + 0.5) * INPUT_W / cols, (r + 0.5) * INPUT_H / rows
                for k, aspect in enumerate(ASPECTS):
                    s = scale * min(INPUT_W, INPUT_H) * (1.2 if k == 5 else 1.0)
                    w, h = s * np.sqrt(aspect), s / np.sqrt(aspect)
                    out.append([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
    return np.asarray(out, np.float32)


def constant_model(path: Path, logits: np.ndarray, deltas: np.ndarray, anchors: np.ndarray) -> None:
    """An ONNX model of the detector contract whose outputs are constants
    (plus 0 * mean(image), so the input is used)."""
    nodes = [helper.make_node("ReduceMean", ["image"], ["mean"], keepdims=0)]
    nodes.append(
        helper.make_node("Mul", ["mean", "zero"], ["zero_mean"]),
    )
    initializers = [numpy_helper.from_array(np.zeros((), np.float32), "zero")]
    outputs = []
    for name, value in (("cls_logits", logits), ("bbox_regression", deltas), ("anchors", anchors)):
        initializers.append(numpy_helper.from_array(value.astype(np.float32), f"{name}_c"))
        nodes.append(helper.make_node("Add", ["zero_mean", f"{name}_c"], [name]))
        outputs.append(helper.make_tensor_value_info(name, TensorProto.FLOAT, list(value.shape)))
    graph = helper.make_graph(
        nodes,
        "constant_ssd",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 1, INPUT_H, INPUT_W])],
        outputs,
        initializer=initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))


def time_it(fn, repeat: int) -> tuple[float, float]:
    """Median and 90th percentile, ms."""
    fn()  # warm-up
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return float(np.median(times)), float(np.percentile(times, 90))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=200)
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    anchors = ssd_anchors()
    n = len(anchors)
    deltas = rng.normal(0, 1, (1, n, 4)).astype(np.float32)
    trained = np.full((1, n, NUM_CLASSES + 1), -6.0, np.float32)  # sigmoid(-6) = 0.0025
    hits = rng.choice(n, 40, replace=False)
    trained[0, hits, 1 + rng.integers(0, NUM_CLASSES, 40)] = rng.uniform(-3, 4, 40)
    untrained = rng.normal(0, 1, (1, n, NUM_CLASSES + 1)).astype(np.float32)

    frame = rng.integers(0, 256, (244, 324), dtype=np.uint8)  # the AI-deck's frame size
    print(f"{n} anchors, {NUM_CLASSES} classes, model input {INPUT_W}x{INPUT_H}")
    print(
        f"{'scores':<10}{'candidates':>11}{'kept':>6}{'post ms p50':>13}{'p90':>7}"
        f"{'detect ms p50':>15}{'p90':>7}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for label, logits in (("trained", trained), ("untrained", untrained)):
            path = Path(tmp) / f"{label}.onnx"
            constant_model(path, logits, deltas, anchors)
            det = OnnxDetector(path)
            scores = 1 / (1 + np.exp(-logits[0, :, 1:]))
            cand = int(np.minimum((scores > det.score_threshold).sum(axis=0), 400).sum())
            kept = len(det.detect(frame))
            post = time_it(
                lambda d=det, g=logits: d.postprocess(g[0], deltas[0], 244, 324), args.repeat
            )
            full = time_it(lambda d=det: d.detect(frame), args.repeat)
            print(
                f"{label:<10}{cand:>11}{kept:>6}{post[0]:>13.2f}{post[1]:>7.2f}"
                f"{full[0]:>15.2f}{full[1]:>7.2f}"
            )


if __name__ == "__main__":
    main()
