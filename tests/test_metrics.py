"""COCO mAP, recall at 0.5 and window mAP on hand-made cases."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest

pytest.importorskip("pycocotools")

import ocu.train.evaluate as evaluate
from ocu.train.evaluate import (
    coco_map,
    jpeg_degrade,
    merge_classes,
    plot_window_map,
    recall_at_threshold,
    window_map,
)

pytestmark = pytest.mark.unit

CATS = [{"id": 1, "name": "cube"}, {"id": 2, "name": "short"}]


def _gt(boxes_per_image: list[list[tuple[int, list[float]]]]) -> dict:
    images, anns = [], []
    for i, boxes in enumerate(boxes_per_image, start=1):
        images.append({"id": i, "file_name": f"{i}.png", "width": 324, "height": 244})
        for cat, b in boxes:
            anns.append(
                {
                    "id": len(anns) + 1,
                    "image_id": i,
                    "category_id": cat,
                    "bbox": b,
                    "area": b[2] * b[3],
                    "iscrowd": 0,
                }
            )
    return {"images": images, "annotations": anns, "categories": CATS}


def _perfect(gt: dict) -> list[dict]:
    return [
        {
            "image_id": a["image_id"],
            "category_id": a["category_id"],
            "bbox": a["bbox"],
            "score": 0.9,
        }
        for a in gt["annotations"]
    ]


GT = _gt([[(1, [10, 10, 50, 60])], [(2, [100, 50, 80, 40]), (1, [200, 100, 30, 30])], []])


def test_perfect_predictions_score_one() -> None:
    s = coco_map(GT, _perfect(GT))
    assert s.map == pytest.approx(1.0)
    assert s.map50 == pytest.approx(1.0)
    assert s.per_class == {"cube": pytest.approx(1.0), "short": pytest.approx(1.0)}
    g = coco_map(*merge_classes(GT, _perfect(GT)))
    assert g.map == pytest.approx(1.0)
    # 30 x 30 is small, 50 x 60 and 80 x 40 medium; nothing is large.
    assert g.by_size["small"] == pytest.approx(1.0)
    assert g.by_size["medium"] == pytest.approx(1.0)
    assert math.isnan(g.by_size["large"])


def test_ap_by_size_scores_each_size_on_its_own() -> None:
    # The small box missed, the medium ones found: small 0, medium 1.
    dets = [d for d in _perfect(GT) if d["bbox"][2] * d["bbox"][3] >= 32**2]
    g = coco_map(*merge_classes(GT, dets))
    assert g.by_size["small"] == pytest.approx(0.0)
    assert g.by_size["medium"] == pytest.approx(1.0)
    assert g.map < 1.0


def test_generic_class_counts_one_object_named_twice_once() -> None:
    # Image 1: its obstacle found as "cube" (0.9) and, on the same box, as "short"
    # (0.85); image 2: its obstacle found at 0.8. Merged without NMS the second
    # name ranks above image 2's hit as a false positive; as one obstacle it is not.
    gt = _gt([[(1, [10, 10, 50, 60])], [(2, [100, 50, 80, 40])]])
    dets = [
        {"image_id": 1, "category_id": 1, "bbox": [10, 10, 50, 60], "score": 0.9},
        {"image_id": 1, "category_id": 2, "bbox": [11, 10, 50, 61], "score": 0.85},
        {"image_id": 2, "category_id": 2, "bbox": [100, 50, 80, 40], "score": 0.8},
    ]
    g, merged = merge_classes(gt, dets)
    assert [d["score"] for d in merged] == [0.9, 0.8]
    assert coco_map(g, merged).map50 == pytest.approx(1.0)
    g, every = merge_classes(gt, dets, nms_iou=None)
    assert len(every) == 3
    assert coco_map(g, every).map50 < 0.9
    # Two obstacles side by side (IoU below the NMS threshold) both stay.
    apart = [
        {"image_id": 1, "category_id": 1, "bbox": [10, 10, 50, 60], "score": 0.9},
        {"image_id": 1, "category_id": 2, "bbox": [45, 10, 50, 60], "score": 0.85},
    ]
    assert len(merge_classes(gt, apart)[1]) == 2


def test_empty_predictions_score_zero_without_crash() -> None:
    s = coco_map(GT, [])
    assert s.map == 0.0 and s.map50 == 0.0
    assert s.per_class["cube"] == 0.0
    assert s.by_size["small"] == 0.0 and s.by_size["medium"] == 0.0
    assert math.isnan(s.by_size["large"])  # nothing of that size to find
    r = recall_at_threshold(GT, [])
    assert r["recall"] == 0.0 and r["false_alarm"] == 0.0


def test_no_ground_truth_gives_nan_not_zero() -> None:
    s = coco_map(GT, _perfect(GT), image_ids=[3])
    assert math.isnan(s.map)


def test_hand_made_case_has_known_ap() -> None:
    # One class, two objects in two images. Detections by score: a hit on
    # image 1 (0.9), a false positive (0.8), then the hit on image 2 (0.7).
    # The precision envelope is 1.0 up to recall 0.5 and 2/3 up to recall 1,
    # so COCO's 101-point AP is (51 * 1 + 50 * 2/3) / 101 at every IoU.
    gt = _gt([[(1, [10, 10, 50, 50])], [(1, [100, 100, 40, 40])]])
    gt["categories"] = CATS[:1]
    dets = [
        {"image_id": 1, "category_id": 1, "bbox": [10, 10, 50, 50], "score": 0.9},
        {"image_id": 1, "category_id": 1, "bbox": [200, 150, 40, 40], "score": 0.8},
        {"image_id": 2, "category_id": 1, "bbox": [100, 100, 40, 40], "score": 0.7},
    ]
    expected = (51 * 1.0 + 50 * (2 / 3)) / 101
    s = coco_map(gt, dets)
    assert s.map50 == pytest.approx(expected, abs=1e-6)
    assert s.map == pytest.approx(expected, abs=1e-6)


def test_shifted_box_counts_at_low_iou_only() -> None:
    # IoU of [0,0,100,100] with [20,0,100,100] is 80 / 120 = 0.667: a hit at
    # IoU thresholds 0.50 .. 0.65 (4 of 10), a miss above.
    gt = _gt([[(1, [0, 0, 100, 100])]])
    dets = [{"image_id": 1, "category_id": 1, "bbox": [20, 0, 100, 100], "score": 0.9}]
    s = coco_map(gt, dets)
    assert s.map50 == pytest.approx(1.0)
    assert s.map == pytest.approx(0.4)


def test_coco_json_round_trip(tmp_path) -> None:
    path = tmp_path / "dets.json"
    dets = _perfect(GT)
    path.write_text(json.dumps(dets))
    gt_path = tmp_path / "gt.json"
    gt_path.write_text(json.dumps(GT))
    again = coco_map(json.loads(gt_path.read_text()), json.loads(path.read_text()))
    assert again.map == pytest.approx(coco_map(GT, dets).map)


def test_recall_takes_top1_above_half_whatever_the_class() -> None:
    dets = [
        # image 1: best is a right-place, wrong-class box: a hit, class wrong
        {"image_id": 1, "category_id": 2, "bbox": [10, 10, 50, 60], "score": 0.8},
        {"image_id": 1, "category_id": 1, "bbox": [10, 10, 50, 60], "score": 0.6},
        # image 2: top-1 below 0.5: a miss
        {"image_id": 2, "category_id": 2, "bbox": [100, 50, 80, 40], "score": 0.4},
        # image 3 (no obstacle): a false alarm
        {"image_id": 3, "category_id": 1, "bbox": [0, 0, 10, 10], "score": 0.55},
    ]
    r = recall_at_threshold(GT, dets)
    assert r["recall"] == pytest.approx(0.5)
    assert r["class_accuracy"] == pytest.approx(0.0)
    assert r["false_alarm"] == pytest.approx(1.0)


def test_window_map_on_hand_made_sequence(tmp_path) -> None:
    # 12 frames with one box each; frames 0 .. 5 detected perfectly, 6 .. 11
    # missed. A window of 4 over frames s .. s+3 finds k of 4 boxes, all
    # ranked above any miss, so its AP@.5 is the recall envelope: k/4 of the
    # 101 recall points (plus the 0 point), i.e. (floor(100 k / 4) + 1) / 101.
    gt = _gt([[(1, [10, 10, 50, 50])] for _ in range(12)])
    dets = [
        {"image_id": i, "category_id": 1, "bbox": [10, 10, 50, 50], "score": 0.9}
        for i in range(1, 7)
    ]
    mean, per_window = window_map(gt, dets, window=4)
    assert len(per_window) == 9
    found = [max(0, min(4, 6 - s)) for s in range(9)]
    expected = [(100 * k // 4 + 1) / 101 if k else 0.0 for k in found]
    assert per_window == pytest.approx(expected, abs=1e-6)
    assert mean == pytest.approx(np.mean(expected))
    png = plot_window_map(per_window, tmp_path / "window_map.png")
    assert png.stat().st_size > 1000


def test_jpeg_degrade_keeps_shape_and_changes_pixels() -> None:
    rng = np.random.default_rng(0)
    gray = rng.integers(0, 256, (244, 324), dtype=np.uint8)
    out = jpeg_degrade(gray, 80)
    assert out.shape == gray.shape and out.dtype == np.uint8
    assert not np.array_equal(out, gray)


def test_split_is_80_10_10_and_keeps_annotations(tmp_path) -> None:
    from ocu.train.record import split_coco

    gt = _gt([[(1, [10, 10, 20, 20])] for _ in range(20)])
    (tmp_path / "annotations.json").write_text(json.dumps(gt))
    paths = split_coco(tmp_path, seed=3)
    parts = {k: json.loads(p.read_text()) for k, p in paths.items()}
    assert [len(parts[k]["images"]) for k in ("train", "val", "test")] == [16, 2, 2]
    ids = [i["id"] for p in parts.values() for i in p["images"]]
    assert sorted(ids) == list(range(1, 21))
    assert all(len(p["annotations"]) == len(p["images"]) for p in parts.values())
    assert parts["test"]["info"]["image_root"] == "../images"


async def test_record_writes_pngs_and_an_empty_coco_file(tmp_path) -> None:
    from ocu.train.data import CocoFolder
    from ocu.train.record import record_frames

    class _Frame:
        def __init__(self, k: int) -> None:
            self.seq = k

        def to_gray(self) -> np.ndarray:
            return np.full((244, 324), self.seq, dtype=np.uint8)

    async def frames():
        for k in range(7):
            yield _Frame(k)

    path = await record_frames(frames(), tmp_path, max_frames=3, every=2)
    coco = json.loads(path.read_text())
    assert [i["seq"] for i in coco["images"]] == [0, 2, 4]
    assert coco["annotations"] == [] and len(coco["categories"]) == 4
    ds = CocoFolder(path)
    gray, item = ds.raw(1)
    assert gray.shape == (244, 324) and int(gray[0, 0]) == 2 and len(item.boxes) == 0


def test_record_cli_splits_a_folder(tmp_path, capsys) -> None:
    from ocu.train.record import cli

    gt = _gt([[(1, [10, 10, 20, 20])] for _ in range(10)])
    (tmp_path / "annotations.json").write_text(json.dumps(gt))
    assert cli(["--split", str(tmp_path), "--seed", "1"]) == 0
    assert "train: 8 images" in capsys.readouterr().out
    assert cli([]) == 2


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_record_saves_a_live_stream_given_as_deck_host_port(tmp_path) -> None:
    from ocu.cpx import encode_frame
    from ocu.deck import FrameStreamer
    from ocu.train.record import _record, get_args_parser

    frames = [np.full((244, 324), 40 * k, dtype=np.uint8) for k in range(1, 4)]
    async with FrameStreamer([encode_frame(f, 324, 244) for f in frames], fps=60) as deck:
        host, port = deck.address
        args = get_args_parser().parse_args(
            [str(tmp_path), "--deck", f"{host}:{port}", "--frames", "3"]
        )
        path = await _record(args)
    coco = json.loads(path.read_text())
    assert len(coco["images"]) == 3
    saved = [cv2.imread(str(tmp_path / "images" / i["file_name"]), 0) for i in coco["images"]]
    # Frames cycle through the three; each saved one is one of them, bit for bit.
    assert all(any(np.array_equal(s, f) for f in frames) for s in saved)


def test_record_refuses_a_bad_deck_address(tmp_path, capsys) -> None:
    from ocu.train.record import cli

    assert cli([str(tmp_path), "--deck", "nowhere:port"]) == 2
    assert "HOST:PORT" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_top1_outcomes_name_what_the_top1_does_in_each_frame() -> None:
    gt = _gt(
        [
            [(1, [10, 10, 50, 60])],  # 1: right
            [(1, [10, 10, 50, 60])],  # 2: wrong class
            [(1, [10, 10, 50, 60])],  # 3: loose (IoU 0.25)
            [(1, [10, 10, 50, 60])],  # 4: phantom (elsewhere)
            [(1, [10, 10, 50, 60])],  # 5: missed (top-1 below 0.5)
            [],  # 6: phantom on an empty frame
            [],  # 7: quiet
        ]
    )
    dets = [
        {"image_id": 1, "category_id": 1, "bbox": [10, 10, 50, 60], "score": 0.9},
        {"image_id": 1, "category_id": 2, "bbox": [200, 10, 50, 60], "score": 0.6},
        {"image_id": 2, "category_id": 3, "bbox": [12, 10, 50, 60], "score": 0.7},
        {"image_id": 3, "category_id": 1, "bbox": [10, 10, 20, 37.5], "score": 0.7},
        {"image_id": 4, "category_id": 1, "bbox": [150, 100, 50, 60], "score": 0.8},
        {"image_id": 5, "category_id": 1, "bbox": [10, 10, 50, 60], "score": 0.5},
        {"image_id": 6, "category_id": 4, "bbox": [0, 0, 30, 30], "score": 0.51},
    ]
    outcomes = evaluate.top1_outcomes(gt, dets)
    assert {i: o for i, (o, _) in outcomes.items()} == {
        1: "right",
        2: "wrong class",
        3: "loose",
        4: "phantom",
        5: "missed",
        6: "phantom",
        7: "quiet",
    }
    assert outcomes[1][1]["score"] == 0.9 and outcomes[5][1] is None
    counts = evaluate.count_outcomes(outcomes)
    assert counts == {
        "phantom": 2,
        "missed": 1,
        "loose": 1,
        "wrong class": 1,
        "right": 1,
        "quiet": 1,
    }
    # recall@0.5 counts the same frames as hits
    r = recall_at_threshold(gt, dets)
    assert r["recall"] == pytest.approx(2 / 5)
    assert r["false_alarm"] == pytest.approx(1 / 2)


def test_the_errors_figure_is_written(tmp_path) -> None:
    gt = _gt([[(1, [10, 10, 50, 60])], []])
    paths = []
    for i in (1, 2):
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), np.full((120, 160), 90, np.uint8))
        paths.append(p)
    dets = [{"image_id": 2, "category_id": 1, "bbox": [0, 0, 30, 30], "score": 0.8}]
    out = evaluate.plot_errors(gt, evaluate.top1_outcomes(gt, dets), paths, tmp_path / "e.png")
    image = cv2.imread(str(out))
    assert image is not None and image.shape[0] > 200
    # the top-1 is drawn in red somewhere on the figure
    red = (image[:, :, 2] > 200) & (image[:, :, 1] < 80) & (image[:, :, 0] < 80)
    assert red.sum() > 20
