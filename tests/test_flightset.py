"""Frames of simulated flights as a COCO set, in flight order."""

from __future__ import annotations

import json

import pytest

from ocu.protocol import ObstacleClass
from ocu.sim.dataset import validate_coco
from ocu.sim.flightset import record_flights

pytestmark = pytest.mark.unit


def test_flight_frames_are_a_valid_coco_set_in_order(tmp_path):
    path = record_flights(tmp_path, runs=1, k_values=(1.5,), classes=(ObstacleClass.LARGE,))
    assert validate_coco(path) == []
    coco = json.loads(path.read_text())
    ids = [im["id"] for im in coco["images"]]
    assert ids == sorted(ids) and len(ids) > 40  # ~8 frames/s over a flight
    (flight,) = coco["info"]["flights"]
    assert flight["frames"] == len(ids) and flight["class"] == "large"
    assert {a["category_id"] for a in coco["annotations"]} == {ObstacleClass.LARGE + 1}
    # The obstacle is in view for much of the approach, then behind the drone.
    assert 0.2 < len({a["image_id"] for a in coco["annotations"]}) / len(ids) < 1.0
