"""`nanonav eval` on a standard COCO folder: where images are found, the
default model, the one-line error for a missing image, and JPEG files scored
as stored."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("pycocotools")

import ocu.detector
import ocu.train.evaluate as evaluate
from ocu.detector import BoxDetection

pytestmark = pytest.mark.unit

# The shipped model's input size, so the real model can run on these frames.
H, W = 244, 324
BOXES = [[60.0, 50.0, 80.0, 90.0], [150.0, 40.0, 100.0, 120.0], [20.0, 100.0, 60.0, 60.0]]


def _write_folder(
    root: Path, subdir: str = "images", ext: str = ".png", info: dict | None = None
) -> Path:
    """A standard COCO folder: annotations.json and three frames with one box
    each, ``file_name`` relative to ``root`` (or to ``root/subdir`` when
    ``subdir`` is left out of the names: see the callers)."""
    images, anns = [], []
    (root / subdir).mkdir(parents=True, exist_ok=True)
    for i, (x, y, w, h) in enumerate(BOXES, start=1):
        gray = np.full((H, W), 40, np.uint8)
        cv2.rectangle(gray, (int(x), int(y)), (int(x + w), int(y + h)), 220, -1)
        name = f"{subdir}/f{i}{ext}" if subdir else f"f{i}{ext}"
        assert cv2.imwrite(str(root / name), gray)
        images.append({"id": i, "file_name": name, "width": W, "height": H})
        anns.append(
            {
                "id": i,
                "image_id": i,
                "category_id": 1,
                "bbox": [x, y, w, h],
                "area": w * h,
                "iscrowd": 0,
            }
        )
    coco = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "cube"}]}
    if info is not None:
        coco["info"] = info
    ann = root / "annotations.json"
    ann.write_text(json.dumps(coco))
    return ann


class _TruthDetector:
    """Finds the bright rectangle exactly: a stub for the ONNX model."""

    def __init__(self, path: str | Path, **_: object) -> None:
        self.path = Path(path)

    def detect(self, gray: np.ndarray) -> list[BoxDetection]:
        ys, xs = np.nonzero(gray > 128)
        if not len(xs):
            return []
        return [
            BoxDetection(0, 0.9, float(xs.min()), float(ys.min()), xs.max() + 1.0, ys.max() + 1.0)
        ]


@pytest.fixture
def stub_model(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(ocu.detector, "OnnxDetector", _TruthDetector)


def test_file_names_relative_to_the_json_folder_are_found(tmp_path, stub_model) -> None:
    _write_folder(tmp_path / "set")
    report = evaluate.evaluate_folder(evaluate.DEFAULT_MODEL, tmp_path / "set")
    assert report["images"] == 3
    assert report["raw"]["generic"]["map50"] == pytest.approx(1.0)
    assert report["stored_as_jpeg"] == 0


def test_bare_file_names_beside_the_json_are_found(tmp_path, stub_model) -> None:
    _write_folder(tmp_path / "set", subdir="")
    report = evaluate.evaluate_folder(evaluate.DEFAULT_MODEL, tmp_path / "set")
    assert report["raw"]["recall_at_0.5"]["recall"] == 1.0


def test_image_root_option_is_where_file_names_start(tmp_path, stub_model, capsys) -> None:
    ann = _write_folder(tmp_path / "pics", subdir="")
    labels = tmp_path / "labels"
    labels.mkdir()
    (labels / "instances.json").write_text(ann.read_text())
    ann.unlink()
    code = evaluate.cli([str(labels / "instances.json"), "--image-root", str(tmp_path / "pics")])
    assert code == 0
    assert "3 images" in capsys.readouterr().out


def test_project_folders_keep_their_info_image_root(tmp_path, stub_model) -> None:
    # As ocu.train.record's splits: the JSON in a split folder, the images one up.
    _write_folder(tmp_path, subdir="")
    coco = json.loads((tmp_path / "annotations.json").read_text())
    coco["info"] = {"image_root": ".."}
    (tmp_path / "test").mkdir()
    (tmp_path / "test" / "annotations.json").write_text(json.dumps(coco))
    report = evaluate.evaluate_folder(evaluate.DEFAULT_MODEL, tmp_path / "test")
    assert report["raw"]["generic"]["map50"] == pytest.approx(1.0)


def test_missing_image_is_a_one_line_error_naming_it(tmp_path, stub_model, capsys) -> None:
    _write_folder(tmp_path)
    (tmp_path / "images" / "f2.png").unlink()
    code = evaluate.cli([str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1
    assert "images/f2.png" in err and "no such file" in err


def test_missing_image_root_folder_is_refused(tmp_path, capsys) -> None:
    _write_folder(tmp_path)
    assert evaluate.cli([str(tmp_path), "--image-root", str(tmp_path / "nowhere")]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_default_model_is_the_shipped_one_from_any_directory(tmp_path, monkeypatch, capsys) -> None:
    _write_folder(tmp_path / "set")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert evaluate.get_args_parser().parse_args(["x"]).model.is_file()
    assert evaluate.cli([str(tmp_path / "set")]) == 0  # the real shipped model
    out = capsys.readouterr().out
    assert "detector.onnx on" in out and "3 images" in out


def test_jpeg_files_are_scored_as_stored_not_encoded_again(
    tmp_path, stub_model, monkeypatch, capsys
) -> None:
    _write_folder(tmp_path, ext=".jpg")

    def never(*_: object) -> np.ndarray:
        raise AssertionError("a stored JPEG was encoded again")

    monkeypatch.setattr(evaluate, "jpeg_degrade", never)
    report = evaluate.evaluate_folder(evaluate.DEFAULT_MODEL, tmp_path)
    assert report["stored_as_jpeg"] == 3
    assert report["jpeg"]["generic"] == report["raw"]["generic"]
    assert "as stored" in evaluate.format_report(report)


def test_png_frames_are_still_degraded_for_the_jpeg_column(
    tmp_path, stub_model, monkeypatch
) -> None:
    _write_folder(tmp_path)
    calls = []
    real = evaluate.jpeg_degrade

    def counting(gray: np.ndarray, quality: int = 80) -> np.ndarray:
        calls.append(quality)
        return real(gray, quality)

    monkeypatch.setattr(evaluate, "jpeg_degrade", counting)
    evaluate.evaluate_folder(evaluate.DEFAULT_MODEL, tmp_path, jpeg_quality=55)
    assert calls == [55, 55, 55]


def test_mixed_set_encodes_only_the_lossless_frames(tmp_path, stub_model, monkeypatch) -> None:
    ann = _write_folder(tmp_path)
    coco = json.loads(ann.read_text())
    gray = cv2.imread(str(tmp_path / "images" / "f1.png"), cv2.IMREAD_GRAYSCALE)
    # A JPEG whatever its name: the file's bytes decide, not its extension.
    ok, buf = cv2.imencode(".jpg", gray)
    assert ok
    (tmp_path / "images" / "f1.png").write_bytes(buf.tobytes())
    ann.write_text(json.dumps(coco))
    calls = []
    real = evaluate.jpeg_degrade
    monkeypatch.setattr(evaluate, "jpeg_degrade", lambda g, q: calls.append(q) or real(g, q))
    report = evaluate.evaluate_folder(evaluate.DEFAULT_MODEL, tmp_path)
    assert report["stored_as_jpeg"] == 1
    assert len(calls) == 2
