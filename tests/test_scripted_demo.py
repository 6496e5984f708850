"""The scripted demo: its camera geometry and a whole flight of the C."""

from __future__ import annotations

import pytest

from ocu import scripted_demo
from ocu.cli import main
from ocu.protocol import ObstacleClass

pytestmark = pytest.mark.unit


def test_box_straight_ahead_projects_centred():
    cube = scripted_demo.Obstacle(2.25, 0.0, 0.5, 0.5, 0.5, ObstacleClass.CUBE)
    xm, ym, xM, yM = scripted_demo.project_box(cube, 0.0, 0.0, 0.25, 0.0)
    # Near face 2 m away, 0.5 m wide: f * 0.5 / 2 = 42.5 px, centred on 162.
    assert (xm, xM) == (pytest.approx(162 - 21.25), pytest.approx(162 + 21.25))
    assert (ym + yM) / 2 == pytest.approx(122.0)


def test_box_to_the_left_moves_left_in_the_image():
    cube = scripted_demo.Obstacle(2.0, 0.5, 0.5, 0.5, 0.5, ObstacleClass.CUBE)
    _, _, xM, _ = scripted_demo.project_box(cube, 0.0, 0.0, 0.25, 0.0)
    assert xM < 162
    turned = scripted_demo.project_box(cube, 0.0, 0.0, 0.25, 45.0)
    assert turned is not None and turned[0] > 162  # turned left, the box is to the right


def test_box_behind_is_not_seen():
    cube = scripted_demo.Obstacle(-2.0, 0.0, 0.5, 0.5, 0.5, ObstacleClass.CUBE)
    assert scripted_demo.project_box(cube, 0.0, 0.0, 0.25, 0.0) is None


def test_flight_reaches_b_and_lands_in_order():
    result = scripted_demo.run()
    names = [name for _, name in result.events]
    assert names.index("HOVERING") < names.index("FINAL_REACHED") < names.index("LANDED")
    assert result.reached and result.landed
    assert result.path_m > 4.0  # it went around, not through


def test_demo_command_writes_the_plot(tmp_path):
    assert main(["demo", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "topview.png").stat().st_size > 10_000
