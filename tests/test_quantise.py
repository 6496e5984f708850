"""`nanonav quantise`: the shipped model in int8, loadable by the OCU, seeing what
the float one sees."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("onnxruntime")
pytest.importorskip("onnx")

import onnx

from ocu.detector import OnnxDetector, best_detection, box_iou
from ocu.protocol import ObstacleClass
from ocu.sim.camera import Camera, CameraConfig, CameraPose
from ocu.sim.dataset import generate, split_seed
from ocu.sim.world import paper_scenario
from ocu.train.quantise import DEFAULT_MODEL, cli, quantise_model

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def quantised(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("q")
    calib = generate(root / "val", 12, split_seed(0, "val"), "val", progress=False).parent
    return quantise_model(DEFAULT_MODEL, root / "int8.onnx", calib, frames=12)


def test_the_int8_model_keeps_the_metadata_and_the_heads_in_float(quantised) -> None:
    proto = onnx.load(str(quantised))
    meta = {p.key: p.value for p in proto.metadata_props}
    source = {p.key: p.value for p in onnx.load(str(DEFAULT_MODEL)).metadata_props}
    for key, value in source.items():
        assert meta[key] == value
    q = json.loads(meta["quantisation"])
    assert q["heads"] == "float" and q["frames"] == 12
    quantised_nodes = [n.name for n in proto.graph.node if n.op_type == "QuantizeLinear"]
    assert quantised_nodes, "nothing was quantised"
    head_convs = [n for n in proto.graph.node if n.op_type == "Conv" and "/head/" in n.name]
    assert head_convs
    # a float head conv reads a float weight, not a DequantizeLinear output
    producers = {o: n.op_type for n in proto.graph.node for o in n.output}
    assert all(producers.get(n.input[1]) != "DequantizeLinear" for n in head_convs)
    assert quantised.stat().st_size < DEFAULT_MODEL.stat().st_size


@pytest.mark.parametrize("cls", [ObstacleClass.SHORT, ObstacleClass.LARGE])
def test_the_int8_model_finds_what_the_float_model_finds(quantised, cls) -> None:
    float_det = OnnxDetector(DEFAULT_MODEL)
    int8_det = OnnxDetector(quantised)
    cam = Camera(CameraConfig(), paper_scenario(cls), seed=1)
    for x in (0.0, 0.5, 1.0):
        image = cam.render(CameraPose(x, 0.0, 0.3, 0.0)).image
        a, b = best_detection(float_det.detect(image)), best_detection(int8_det.detect(image))
        assert a is not None and b is not None
        assert b.class_id == a.class_id
        assert box_iou((a.xm, a.ym, a.xM, a.yM), (b.xm, b.ym, b.xM, b.yM)) > 0.85
        assert abs(a.score - b.score) < 0.15


def test_bad_input_is_one_line_and_writes_nothing(tmp_path, capsys) -> None:
    out = tmp_path / "x.onnx"
    assert cli(["--calibration", str(tmp_path), "--output", str(out)]) == 2
    assert "no annotations.json" in capsys.readouterr().err
    assert cli(["--calibration", str(tmp_path), "--model", str(tmp_path / "no.onnx")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert not out.exists()
