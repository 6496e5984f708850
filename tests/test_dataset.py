"""The synthetic COCO dataset: valid structure, balance, negatives, determinism, splits."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from ocu.protocol import ObstacleClass
from ocu.sim.camera import CameraPose, Render, TruthBox
from ocu.sim.dataset import (
    CATEGORIES,
    DatasetConfig,
    _annotate,
    category_id,
    generate,
    make_splits,
    obstacle_class,
    split_seed,
    validate_coco,
)

pytestmark = pytest.mark.unit

N = 12


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate(tmp_path_factory.mktemp("tiny"), N, seed=1, split_name="train", progress=False)


def load(path: Path) -> dict:
    return json.loads(path.read_text())


def test_tiny_generation_is_valid_coco(tiny: Path) -> None:
    assert validate_coco(tiny) == []
    d = load(tiny)
    assert len(d["images"]) == N
    assert [c["id"] for c in d["categories"]] == [1, 2, 3, 4]
    assert [c["name"] for c in d["categories"]] == ["cube", "short", "large", "column"]
    ids = [a["id"] for a in d["annotations"]]
    assert len(ids) == len(set(ids)) and len({im["id"] for im in d["images"]}) == N
    for im in d["images"]:
        assert (im["width"], im["height"]) == (324, 244)
        assert (tiny.parent / "images" / im["file_name"]).is_file()
    for a in d["annotations"]:
        x, y, w, h = a["bbox"]
        assert all(isinstance(v, int) for v in a["bbox"])
        assert x >= 0 and y >= 0 and w >= 4 and h >= 4 and x + w <= 324 and y + h <= 244
        assert a["area"] == w * h and a["iscrowd"] == 0
        assert a["visible_fraction"] >= 0.15
    assert d["info"]["category_mapping"] == "ObstacleClass = category_id - 1"


def test_loads_with_a_coco_api_when_installed(tiny: Path) -> None:
    try:
        from faster_coco_eval import COCO  # type: ignore[import-not-found]
    except ImportError:
        try:
            from pycocotools.coco import COCO  # type: ignore[import-not-found]
        except ImportError:
            pytest.skip("neither faster-coco-eval nor pycocotools is installed")
    coco = COCO(str(tiny))
    assert len(coco.getImgIds()) == N and sorted(coco.getCatIds()) == [1, 2, 3, 4]


def test_classes_are_balanced_and_targets_annotated(tiny: Path) -> None:
    d = load(tiny)
    targets = Counter(im["target"] for im in d["images"])
    assert targets[None] == round(0.1 * N)
    per_class = [targets[c["name"]] for c in CATEGORIES]
    assert max(per_class) - min(per_class) <= 1
    by_image: dict[int, list[int]] = {im["id"]: [] for im in d["images"]}
    for a in d["annotations"]:
        by_image[a["image_id"]].append(a["category_id"])
    names = {c["name"]: c["id"] for c in CATEGORIES}
    for im in d["images"]:
        if im["negative"]:
            assert by_image[im["id"]] == []
        else:
            assert names[im["target"]] in by_image[im["id"]]


def test_same_seed_same_bytes_and_other_seed_differs(tmp_path: Path, tiny: Path) -> None:
    again = generate(tmp_path / "again", N, seed=1, split_name="train", progress=False)
    assert again.read_bytes() == tiny.read_bytes()
    first = load(tiny)["images"][0]["file_name"]
    assert (again.parent / "images" / first).read_bytes() == (
        tiny.parent / "images" / first
    ).read_bytes()
    other = generate(tmp_path / "other", N, seed=2, split_name="train", progress=False)
    assert load(other)["annotations"] != load(tiny)["annotations"]


def test_workers_do_not_change_the_output(tmp_path: Path) -> None:
    one = generate(tmp_path / "one", 4, seed=9, split_name="val", progress=False)
    two = generate(tmp_path / "two", 4, seed=9, split_name="val", workers=2, progress=False)
    assert one.read_bytes() == two.read_bytes()


def test_make_splits_are_80_10_10_with_distinct_seeds(tmp_path: Path) -> None:
    paths = make_splits(tmp_path, 10, seed=0, progress=False)
    sizes = {s: len(load(p)["images"]) for s, p in paths.items()}
    assert sizes == {"train": 8, "val": 1, "test": 1}
    seeds = {s: load(p)["info"]["seed"] for s, p in paths.items()}
    assert seeds == {"train": 1, "val": 2, "test": 3}
    for p in paths.values():
        assert validate_coco(p) == []


def test_a_test_seed_is_never_a_training_seed() -> None:
    train = {split_seed(s, "train") for s in range(200)}
    test = {split_seed(s, "test") for s in range(200)}
    val = {split_seed(s, "val") for s in range(200)}
    assert not train & test and not train & val and not val & test
    with pytest.raises(ValueError, match="unknown split"):
        split_seed(0, "holdout")


def test_category_mapping() -> None:
    assert category_id(ObstacleClass.CUBE) == 1 and category_id(ObstacleClass.COLUMN) == 4
    assert all(
        obstacle_class(category_id(c)) == c for c in ObstacleClass if c != ObstacleClass.NONE
    )


def fake_render(*boxes: TruthBox) -> Render:
    z = np.zeros((244, 324), np.uint8)
    return Render(z, list(boxes), z, CameraPose(0, 0, 0.3, 0))


def test_heavily_occluded_obstacles_are_dropped_or_ignored() -> None:
    hidden = TruthBox(1, ObstacleClass.SHORT, 10, 20, 40, 80, 0.1, 300)
    seen = TruthBox(0, ObstacleClass.LARGE, 100, 100, 200, 150, 0.9, 4000)
    tiny_box = TruthBox(2, ObstacleClass.CUBE, 5, 5, 7, 30, 1.0, 40)
    dropped = _annotate(fake_render(hidden, seen, tiny_box), DatasetConfig())
    assert [a["category_id"] for a in dropped] == [3]
    assert dropped[0]["bbox"] == [100, 100, 100, 50] and dropped[0]["area"] == 5000
    ignored = _annotate(fake_render(hidden, seen), DatasetConfig(occluded="ignore"))
    assert [(a["category_id"], a["iscrowd"]) for a in ignored] == [(2, 1), (3, 0)]


def test_validate_coco_finds_problems(tmp_path: Path, tiny: Path) -> None:
    d = load(tiny)
    d["annotations"].append({**d["annotations"][0], "bbox": [300, 200, 50, 50], "area": 2500})
    bad = tiny.parent / "bad.json"
    bad.write_text(json.dumps(d))
    problems = validate_coco(bad)
    assert any("duplicate annotation id" in p for p in problems)
    assert any("outside its image" in p for p in problems)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"negative_fraction": 1.5},
        {"occluded": "blur"},
        {"distance_m": (3.0, 1.0)},
        {"exposure": (0.0, 1.0)},
    ],
)
def test_bad_dataset_config_fails_fast(kwargs: dict) -> None:
    with pytest.raises(ValueError, match="bad DatasetConfig"):
        DatasetConfig(**kwargs)


def test_generate_refuses_nonsense(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="n_images"):
        generate(tmp_path, 0, seed=1)
    with pytest.raises(ValueError, match="leaves a split empty"):
        make_splits(tmp_path, 3, progress=False)
