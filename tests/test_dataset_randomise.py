"""Domain randomisation of the data set: every knob shows, draws are seeded, held-out
families stay out, and with it off the flights' frames and the data set are unchanged."""

from __future__ import annotations

import hashlib
import json
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from ocu.cli import main
from ocu.protocol import ObstacleClass
from ocu.sim.camera import OBSTACLE_SURFACES, Appearance, Camera, CameraConfig, CameraPose
from ocu.sim.dataset import DatasetConfig, _class_plan, _make_image, generate, validate_coco
from ocu.sim.randomise import (
    FAMILIES,
    Randomisation,
    _class_like,
    draw_family,
    family_rng,
    randomise,
)
from ocu.sim.world import OBSTACLE_CLASSES, Obstacle, paper_scenario, slalom_scenario

pytestmark = pytest.mark.unit

# sha256 of default-camera frames and of a default data set, computed from the
# renderer and the generator as they were before randomisation was added: the
# flights (lockstep, benchmarks, the shipped-model tests) must see the same pixels.
CAMERA_SHA256 = "5dc6276b54d738b332916571af57f18d4d28ef48e135c11bd0ff3d5fdd772654"
DATASET_SHA256 = "6368a43ef316adc46a50cc761113d9fb51274386f5c1b9227ccf33527fbff194"

POSES = (
    (CameraPose(0.0, 0.0, 0.3, 0.0), 0.0),
    (CameraPose(1.2, 0.1, 0.35, 5.0, 2.0, -3.0), 40.0),
    (CameraPose(0.5, -0.4, 0.3, -20.0), -120.0),
)
AHEAD = CameraPose(0.8, 0.0, 0.3, 0.0)  # the paper's obstacle 1.2 m ahead, filling the view


def _dataset_digest(coco_path: Path) -> str:
    coco = json.loads(coco_path.read_text())
    h = hashlib.sha256()
    for im in coco["images"]:
        h.update((coco_path.parent / "images" / im["file_name"]).read_bytes())
    h.update(json.dumps([coco["images"], coco["annotations"]], sort_keys=True).encode())
    return h.hexdigest()


def _frame(appearance: Appearance | None, pose: CameraPose = AHEAD) -> np.ndarray:
    cam = Camera(CameraConfig(), paper_scenario(ObstacleClass.LARGE, seed=3), appearance=appearance)
    return cam.render(pose).image


def test_default_camera_renders_the_flights_frames_unchanged() -> None:
    h = hashlib.sha256()
    for sc in (paper_scenario(ObstacleClass.LARGE, seed=3), slalom_scenario(seed=1)):
        cam = Camera(CameraConfig(), sc)
        for pose, rate in POSES:
            r = cam.render(pose, yaw_rate_dps=rate)
            h.update(r.image.tobytes())
            h.update(r.ids.tobytes())
    assert h.hexdigest() == CAMERA_SHA256


def test_project_appearance_is_the_default_look() -> None:
    assert np.array_equal(_frame(Appearance()), _frame(None))


def test_dataset_without_randomisation_is_unchanged(tmp_path: Path) -> None:
    path = generate(tmp_path, 6, seed=7, progress=False)
    assert _dataset_digest(path) == DATASET_SHA256
    assert all("appearance" not in im for im in json.loads(path.read_text())["images"])


@pytest.mark.parametrize("style", [s for s in OBSTACLE_SURFACES if s != "project"])
def test_each_obstacle_surface_changes_the_image(style: str) -> None:
    base = _frame(None)
    img = _frame(Appearance(obstacle=style, obstacle_noise=0.2))
    assert np.mean(img != base) > 0.05
    assert np.array_equal(img, _frame(Appearance(obstacle=style, obstacle_noise=0.2)))


def test_obstacle_surfaces_differ_from_one_another() -> None:
    frames = {s: _frame(Appearance(obstacle=s, obstacle_noise=0.2)) for s in OBSTACLE_SURFACES}
    digests = {hashlib.sha256(f.tobytes()).hexdigest() for f in frames.values()}
    assert len(digests) == len(OBSTACLE_SURFACES)


@pytest.mark.parametrize(
    ("floor", "walls"),
    [("plain", "project"), ("noise", "project"), ("project", "plain"), ("project", "noise")],
)
def test_floor_and_wall_surfaces_change_the_image(floor: str, walls: str) -> None:
    pose = CameraPose(0.0, 0.0, 0.3, 90.0, -10.0)  # a wall and the floor, no obstacle
    img = _frame(Appearance(floor=floor, walls=walls), pose)
    assert np.mean(img != _frame(None, pose)) > 0.05


def test_plain_floor_is_flatter_than_the_project_floor() -> None:
    pose = CameraPose(0.0, 0.0, 0.6, 90.0, -40.0)  # looking down at the floor
    rows = slice(170, 244)
    plain = _frame(Appearance(floor="plain"), pose)[rows].astype(float)
    proj = _frame(None, pose)[rows].astype(float)
    assert plain.std() < proj.std()


def test_appearance_rejects_unknown_surfaces() -> None:
    with pytest.raises(ValueError, match="obstacle"):
        Appearance(obstacle="chrome")
    with pytest.raises(ValueError, match="floor"):
        Appearance(floor="marble")


def _view(family: str, seed: int = 4, knobs: Randomisation | None = None):
    sc = paper_scenario(ObstacleClass.CUBE, seed=1)
    return randomise(
        family_rng(seed, 0), family, knobs or Randomisation(), sc, AHEAD, CameraConfig(), 1.0
    )


@pytest.mark.parametrize("family", [f for f in FAMILIES if f != "project"])
def test_lighting_and_sensor_are_redrawn_outside_the_project_family(family: str) -> None:
    base = paper_scenario(ObstacleClass.CUBE, seed=1)
    rv = _view(family)
    assert rv.scenario.lighting != base.lighting
    assert rv.camera != CameraConfig()
    assert rv.appearance is not None
    assert rv.record["family"] == family


def test_project_family_keeps_the_look_and_adds_hard_negatives() -> None:
    base = paper_scenario(ObstacleClass.CUBE, seed=1)
    rv = _view("project", knobs=Randomisation(hard_negatives=(5, 5)))
    assert rv.appearance is None
    assert rv.scenario.lighting == base.lighting and rv.camera == CameraConfig()
    extra = rv.scenario.distractors[len(base.distractors) :]
    assert len(extra) == rv.record["hard_negatives"] >= 1
    assert not any(_class_like(b.size) for b in extra)


def test_dark_family_is_darker() -> None:
    def mean(family: str) -> float:
        out = []
        for seed in range(6):
            rv = _view(family, seed)
            cam = Camera(rv.camera, rv.scenario, appearance=rv.appearance)
            out.append(cam.render(rv.pose, exposure=rv.exposure).image.mean())
        return float(np.mean(out))

    assert mean("dark") < 0.7 * mean("project")


def test_jitter_moves_the_camera_only_a_little() -> None:
    rv = _view("flat")
    assert rv.pose != AHEAD
    assert abs(rv.pose.roll_deg) <= 9.0 + 1e-9 and abs(rv.pose.pitch_deg) <= 9.0 + 1e-9
    assert abs(rv.pose.z - AHEAD.z) < 0.3
    still = _view("flat", knobs=Randomisation(tilt_std_deg=0.0, height_std_m=0.0))
    assert (still.pose.roll_deg, still.pose.pitch_deg, still.pose.z) == (0.0, 0.0, AHEAD.z)


def test_randomise_is_deterministic_per_seed() -> None:
    assert _view("textured", 9) == _view("textured", 9)
    assert _view("textured", 9).record != _view("textured", 10).record


def test_class_sizes_are_recognised() -> None:
    for cls in OBSTACLE_CLASSES:
        assert _class_like(Obstacle(0, cls, 0.0, 0.0).size)
    assert not _class_like((0.3, 0.3, 0.3))
    assert not _class_like((1.2, 0.6, 0.8))


def test_held_out_family_is_never_drawn() -> None:
    knobs = Randomisation().without("flat")
    drawn = Counter(draw_family(family_rng(1, k), knobs) for k in range(300))
    assert "flat" not in drawn and set(drawn) == set(FAMILIES) - {"flat"}
    only = Randomisation().only("dark")
    assert {draw_family(family_rng(1, k), only) for k in range(50)} == {"dark"}


def test_randomisation_rejects_bad_knobs() -> None:
    with pytest.raises(ValueError, match="unknown families"):
        Randomisation(families=("flat", "neon"))
    with pytest.raises(ValueError, match="empty"):
        Randomisation(families=())
    with pytest.raises(ValueError, match="ambient"):
        Randomisation(ambient=(0.8, 0.2))


@pytest.mark.parametrize("n", [1, 2, 5, 9, 10, 11, 37])
def test_empty_frame_fraction_is_at_least_the_share(n: int) -> None:
    plan = _class_plan(n, 3, 0.1, at_least=True)
    assert sum(t is None for t in plan) >= math.ceil(0.1 * n)


@pytest.fixture(scope="module")
def randomised(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = DatasetConfig(randomisation=Randomisation().without("dark"))
    return generate(tmp_path_factory.mktemp("dr"), 10, seed=11, config=cfg, progress=False)


def test_randomised_data_set_is_valid_coco_with_families(randomised: Path) -> None:
    assert validate_coco(randomised) == []
    coco = json.loads(randomised.read_text())
    families = [im["appearance"] for im in coco["images"]]
    assert set(families) <= set(FAMILIES) - {"dark"}
    assert all(im["randomisation"]["family"] == im["appearance"] for im in coco["images"])
    assert coco["info"]["config"]["randomisation"]["families"] == ["project", "flat", "textured"]
    negatives = {im["id"] for im in coco["images"] if im["negative"]}
    assert len(negatives) >= 1
    assert not any(a["image_id"] in negatives for a in coco["annotations"])


def test_randomised_image_depends_only_on_seed_and_index(tmp_path: Path) -> None:
    cfg = DatasetConfig(randomisation=Randomisation())
    outs = []
    for run in ("a", "b"):
        d = tmp_path / run
        d.mkdir()
        entry = _make_image((5, 3, ObstacleClass.SHORT, cfg, "train", str(d)))
        outs.append((entry, (d / entry["image"]["file_name"]).read_bytes()))
    assert outs[0] == outs[1]
    other = _make_image((5, 4, ObstacleClass.SHORT, cfg, "train", str(tmp_path)))
    assert other["image"]["randomisation"] != outs[0][0]["image"]["randomisation"]


def test_cli_documents_the_randomisation(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["dataset", "--help"])
    out = capsys.readouterr().out
    for option in ("--no-randomise", "--randomise-family", "--hold-out"):
        assert option in out
    for family in FAMILIES:
        assert family in out


def test_cli_randomises_by_default_and_can_turn_it_off(tmp_path: Path) -> None:
    on, off = tmp_path / "on", tmp_path / "off"
    assert main(["dataset", "--out", str(on), "--n", "3", "--hold-out", "dark"]) == 0
    images = json.loads((on / "annotations.json").read_text())["images"]
    assert all(im["appearance"] in ("project", "flat", "textured") for im in images)
    assert main(["dataset", "--out", str(off), "--n", "3", "--no-randomise"]) == 0
    images = json.loads((off / "annotations.json").read_text())["images"]
    assert all("appearance" not in im for im in images)


def test_cli_rejects_unknown_or_empty_families(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["dataset", "--out", str(tmp_path), "--hold-out", "neon"]) == 2
    assert "neon" in capsys.readouterr().out
    argv = ["dataset", "--out", str(tmp_path), "--randomise-family", "flat", "--hold-out", "flat"]
    assert main(argv) == 2
    assert "no appearance family" in capsys.readouterr().out
