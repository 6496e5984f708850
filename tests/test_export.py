"""The ONNX export meets OnnxDetector's contract and decodes as PyTorch does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from ocu.detector import OnnxDetector, best_detection
from ocu.train.export import export_onnx
from ocu.train.model import ModelConfig, build_model, postprocess
from ocu.train.presets import normalise

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[torch.nn.Module, Path]:
    torch.manual_seed(0)
    model = build_model(ModelConfig(width_mult=0.35))
    # An untrained network scores every anchor of a level alike (tiny
    # activations against BatchNorm's initial unit variance): ties
    # everywhere, which two engines may break differently. BatchNorm
    # statistics calibrated on a few frames spread the activations, as
    # training does, and random class biases the scores, so threshold, top-k
    # and NMS all have real work.
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        model.train()
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.momentum = None  # cumulative average over the calibration batches
        for _ in range(2):
            model(torch.randn(4, 1, 244, 324, generator=g))
        model.eval()
        for block in model.head.classification_head.module_list:
            block[-1].bias.uniform_(-5.0, -2.0)
    model.eval()
    path = export_onnx(model, tmp_path_factory.mktemp("onnx") / "det.onnx")
    return model, path


def _frames(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(3)
    frames = []
    for _ in range(n):
        f = rng.normal(110, 30, (244, 324)).clip(0, 255).astype(np.uint8)
        x, y = rng.integers(20, 200), rng.integers(20, 120)
        f[y : y + 80, x : x + 60] = 230  # a bright box
        frames.append(f)
    return frames


def test_export_meets_the_contract(exported) -> None:
    import onnx

    model, path = exported
    proto = onnx.load(str(path))
    assert [i.name for i in proto.graph.input] == ["image"]
    assert [o.name for o in proto.graph.output] == ["cls_logits", "bbox_regression", "anchors"]
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["class_names"] == "cube,short,large,column"
    assert meta["score_activation"] == "sigmoid"
    det = OnnxDetector(path)
    assert (det.input_height, det.input_width) == (244, 324)
    assert det.num_classes == 4
    np.testing.assert_allclose(det._anchors, model.anchors.numpy(), atol=1e-4)


def test_raw_outputs_match_pytorch(exported) -> None:
    import onnxruntime as ort

    model, path = exported
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    frame = _frames(1)[0]
    x = normalise(torch.from_numpy(frame))[None, None]
    with torch.no_grad():
        cls_t, box_t = model(x)
    cls_o, box_o = sess.run(["cls_logits", "bbox_regression"], {"image": x.numpy()})
    np.testing.assert_allclose(cls_o, cls_t.numpy(), atol=1e-3, rtol=1e-3)
    np.testing.assert_allclose(box_o, box_t.numpy(), atol=1e-3, rtol=1e-3)


def test_decoded_detections_match_onnx_detector(exported) -> None:
    model, path = exported
    det = OnnxDetector(path)
    for frame in _frames(3):
        onnx_dets = det.detect(frame)
        x = normalise(torch.from_numpy(frame))[None, None]
        with torch.no_grad():
            cls_t, box_t = model(x)
        torch_dets = postprocess(cls_t, box_t, model.anchors, (244, 324))[0]
        assert len(onnx_dets) > 5
        assert len(onnx_dets) == len(torch_dets.scores)
        t_boxes = torch_dets.boxes.numpy()
        t_scores = torch_dets.scores.numpy()
        t_cls = torch_dets.labels.numpy()
        o_boxes = np.array([[d.xm, d.ym, d.xM, d.yM] for d in onnx_dets])
        np.testing.assert_allclose([d.score for d in onnx_dets], t_scores, atol=1e-4)
        np.testing.assert_allclose(o_boxes, t_boxes, atol=0.05)
        np.testing.assert_array_equal([d.class_id for d in onnx_dets], t_cls)
        # and Algorithm 1 picks the same obstacle
        best = best_detection(onnx_dets)
        if best is not None:
            assert best.class_id == t_cls[0] and best.score == pytest.approx(t_scores[0], abs=1e-4)


def test_the_export_takes_batches_that_decode_frame_by_frame_alike(exported) -> None:
    _, path = exported
    det = OnnxDetector(path)
    assert det.batches
    frames = _frames(3)
    batched = det.detect_batch(frames)
    single = [det.detect(f) for f in frames]
    assert [len(b) for b in batched] == [len(s) for s in single]
    for b, s in zip(batched, single, strict=True):
        np.testing.assert_allclose(
            [[d.score, d.xm, d.ym, d.xM, d.yM] for d in b],
            [[d.score, d.xm, d.ym, d.xM, d.yM] for d in s],
            atol=1e-4,
        )
