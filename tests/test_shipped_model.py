"""The shipped detector (ocu/models/detector.onnx) loads and sees the paper's obstacles."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("onnxruntime")

from ocu.cli import DEFAULT_MODEL, DEFAULT_PLANNER, DEMO_SCENARIO
from ocu.cpx import FrameFormat
from ocu.detector import OnnxDetector, best_detection, box_iou
from ocu.firmware import planner_mode
from ocu.protocol import ObstacleClass
from ocu.sim.camera import Camera, CameraConfig, CameraPose
from ocu.sim.lockstep import RunConfig, run_lockstep
from ocu.sim.world import load_scenario, paper_scenario

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def detector() -> OnnxDetector:
    return OnnxDetector(DEFAULT_MODEL)


def test_shipped_model_is_the_native_frame_four_class_detector(detector) -> None:
    assert (detector.input_height, detector.input_width) == (244, 324)
    assert detector.class_names == ("cube", "short", "large", "column")
    # The model card's record describes this very file.
    card = json.loads((Path(DEFAULT_MODEL).parent / "detector.json").read_text())
    meta = detector._session.get_modelmeta().custom_metadata_map
    assert json.loads(meta["model_config"]) == card["model_config"]
    assert int(meta["training_step"]) == card["training"]["stages"][-1]["steps"]


@pytest.mark.parametrize("cls", [ObstacleClass.SHORT, ObstacleClass.LARGE])
@pytest.mark.parametrize("x", [0.0, 0.8])
def test_it_finds_the_paper_obstacle_ahead(detector, cls, x) -> None:
    # From the take-off point and on the way, facing B: the obstacle 2 m from A.
    cam = Camera(CameraConfig(), paper_scenario(cls), seed=1)
    frame = cam.render(CameraPose(x, 0.0, 0.3, 0.0))
    (truth,) = frame.boxes
    best = best_detection(detector.detect(frame.image))
    assert best is not None
    assert (
        box_iou((best.xm, best.ym, best.xM, best.yM), (truth.xm, truth.ym, truth.xM, truth.yM))
        >= 0.6
    )


def test_it_stays_quiet_on_the_paper_room_without_an_obstacle_in_view(detector) -> None:
    # Views all round from three spots of the paper's room (desks, cabinets, a
    # sofa, shelves, other cardboard boxes): the frames that show no obstacle.
    cam = Camera(CameraConfig(), paper_scenario(ObstacleClass.LARGE), seed=1)
    quiet, alarms = 0, []
    for x, y in [(0.0, 0.0), (3.0, 0.0), (1.0, 1.0)]:
        for yaw in range(0, 360, 30):
            frame = cam.render(CameraPose(x, y, 0.3, float(yaw)))
            if frame.boxes:
                continue
            quiet += 1
            best = best_detection(detector.detect(frame.image))
            if best is not None:
                alarms.append((x, y, yaw, round(best.score, 2)))
    assert quiet >= 20
    assert len(alarms) <= 1, alarms


@pytest.mark.parametrize("fmt", [FrameFormat.RAW, FrameFormat.JPEG])
def test_it_flies_the_demo_with_the_demo_s_settings(detector, fmt) -> None:
    # `nanonav demo`'s defaults: this model, the demo's scenario and planner, in
    # lockstep (the real-time demo flies the same C on the same frames).
    scenario = load_scenario(DEMO_SCENARIO)
    for seed in range(3):
        cfg = RunConfig(
            scenario=scenario,
            k_vel=1.5,
            fmt=fmt,
            seed=seed,
            planner=(("mode", int(planner_mode(DEFAULT_PLANNER))),),
        )
        out = run_lockstep(cfg, detector)
        assert out.success, (fmt.name, seed, out.collision_with, out.min_clearance_m)
        # Never touching is the contract; how close it comes depends on the
        # learned boxes' range errors (docs/experiments.md: 0.01-0.45 m over
        # 20 flights of the demo scenario).
        assert out.min_clearance_m > 0.0
        assert out.detections_sent == out.frames


def test_the_flight_path_picks_the_full_path_s_boxes_on_generated_frames(
    detector, tmp_path
) -> None:
    # Frames of every appearance family, so scores land on both sides of 0.5.
    import cv2

    from ocu.detector import by_range
    from ocu.sim.dataset import DatasetConfig, generate
    from ocu.sim.randomise import Randomisation

    ann = generate(
        tmp_path / "set",
        48,
        seed=21,
        config=DatasetConfig(randomisation=Randomisation()),
        progress=False,
    )
    flight = OnnxDetector.for_flight(DEFAULT_MODEL)
    images = json.loads(ann.read_text())["images"]
    chosen = 0
    for image in images:
        gray = cv2.imread(str(ann.parent / "images" / image["file_name"]), cv2.IMREAD_GRAYSCALE)
        full, fast = detector.detect(gray), flight.detect(gray)
        assert fast == [d for d in full if d.score > 0.5], image["file_name"]
        assert best_detection(fast) == best_detection(full)
        assert by_range(fast) == by_range(full)
        chosen += best_detection(fast) is not None
    assert 0 < chosen < len(images)  # both kinds of frame were seen
