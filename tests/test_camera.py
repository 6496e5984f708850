"""The AI-deck camera renderer: exact geometry, occlusion-aware truth, image effects.

Expected boxes are computed by hand from the pinhole: f = 162 / tan(43.5 deg),
principal point (162, 122), u = cx + f * (left-right offset) / depth with the
world's +y (left) going to smaller u, v = cy + f * (height below the camera) / depth.
The renderer rasterises pixel centres, so edges agree within a pixel.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ocu.protocol import ObstacleClass
from ocu.sim.camera import Camera, CameraConfig, CameraPose, camera_rotation
from ocu.sim.world import Box, Lighting, Obstacle, Room, Scenario

pytestmark = pytest.mark.unit

F = 162 / math.tan(math.radians(43.5))
CX, CY = 162.0, 122.0
TOL = 1.0  # px
ROOM = Room(-2.0, 9.0, -3.0, 3.0, 2.5)
CLEAN = CameraConfig(noise_sigma=0, fixed_pattern_sigma=0, row_noise_sigma=0, optics_blur_sigma=0)


def scene(*obstacles: Obstacle, clutter: tuple[Box, ...] = (), seed: int = 0) -> Scenario:
    return Scenario(
        "test", (0.0, 0.0, 0.0), ((8.0, 2.5),), obstacles, ROOM, clutter, Lighting(), seed
    )


def cube(x: float, y: float, oid: int = 0, cls: ObstacleClass = ObstacleClass.CUBE) -> Obstacle:
    return Obstacle(oid, cls, x, y, 0.0)


def only_box(render, oid: int = 0):
    boxes = [b for b in render.boxes if b.obstacle_id == oid]
    assert len(boxes) == 1, render.boxes
    return boxes[0]


def assert_box(box, xm: float, ym: float, xM: float, yM: float) -> None:
    got = (box.xm, box.ym, box.xM, box.yM)
    assert np.allclose(got, (xm, ym, xM, yM), atol=TOL), (got, (xm, ym, xM, yM))


def test_focal_length_and_principal_point_follow_the_87_degree_fov() -> None:
    cfg = CameraConfig()
    assert cfg.focal_px == pytest.approx(F)
    assert cfg.focal_px == pytest.approx(170.7, abs=0.05)
    assert (cfg.cx, cfg.cy) == (CX, CY)


@pytest.mark.parametrize("d", [0.8, 1.0, 2.0, 3.0])
def test_cube_straight_ahead_projects_to_the_hand_computed_box(d: float) -> None:
    # Camera at the cube's mid-height: only its front face (depth d - 0.25) shows.
    cam = Camera(CLEAN, scene(cube(d, 0.0)))
    r = cam.render(CameraPose(0.0, 0.0, 0.25, 0.0))
    half = F * 0.25 / (d - 0.25)
    box = only_box(r)
    assert_box(box, CX - half, CY - half, CX + half, CY + half)
    assert box.cls == ObstacleClass.CUBE
    assert box.visible_fraction == pytest.approx(1.0)


def test_large_obstacle_is_wide_across_the_path_and_short() -> None:
    cam = Camera(CLEAN, scene(Obstacle(0, ObstacleClass.LARGE, 2.0, 0.0, 0.0)))
    r = cam.render(CameraPose(0.0, 0.0, 0.3, 0.0))
    z = 1.75  # depth of the front face
    assert_box(only_box(r), CX - F * 0.5 / z, CY - F * 0.2 / z, CX + F * 0.5 / z, CY + F * 0.3 / z)


def test_obstacle_on_the_left_appears_left_with_its_side_face() -> None:
    # Cube centred at (2, 0.6): front face x = 1.75, y in [0.35, 0.85]; its right
    # side face (y = 0.35, x in [1.75, 2.25]) faces the camera too.
    cam = Camera(CLEAN, scene(cube(2.0, 0.6)))
    r = cam.render(CameraPose(0.0, 0.0, 0.25, 0.0))
    half_v = F * 0.25 / 1.75
    assert_box(only_box(r), CX - F * 0.85 / 1.75, CY - half_v, CX - F * 0.35 / 2.25, CY + half_v)
    mirrored = Camera(CLEAN, scene(cube(2.0, -0.6))).render(CameraPose(0.0, 0.0, 0.25, 0.0))
    b = only_box(mirrored)
    assert_box(b, CX + F * 0.35 / 2.25, CY - half_v, CX + F * 0.85 / 1.75, CY + half_v)


def test_yaw_turns_the_view_counter_clockwise() -> None:
    # Turning left (yaw > 0) brings something on the left towards the centre.
    sc = scene(cube(2.0, 1.0))
    cam = Camera(CLEAN, sc)
    ahead = only_box(cam.render(CameraPose(0.0, 0.0, 0.25, 0.0)))
    turned = only_box(cam.render(CameraPose(0.0, 0.0, 0.25, math.degrees(math.atan2(1.0, 2.0)))))
    assert (turned.xm + turned.xM) / 2 == pytest.approx(CX, abs=6)
    assert (ahead.xm + ahead.xM) / 2 < CX - 40


def test_obstacle_behind_the_camera_is_not_visible() -> None:
    cam = Camera(CLEAN, scene(cube(2.0, 0.0)))
    assert cam.render(CameraPose(0.0, 0.0, 0.25, 180.0)).boxes == []
    assert cam.render(CameraPose(3.0, 0.0, 0.25, 0.0)).boxes == []


def test_box_is_clipped_at_the_image_border() -> None:
    # Turn right until the cube's centre sits on the left border.
    cam = Camera(CLEAN, scene(cube(2.0, 0.0)))
    yaw = -43.5
    r = cam.render(CameraPose(0.0, 0.0, 0.25, yaw))
    box = only_box(r)
    assert box.xm == 0.0
    # The right edge: the front face's right corner (1.75, -0.25), in the turned camera.
    # Forward is (cos t, -sin t) and right (-sin t, -cos t) for a right turn by t.
    t = math.radians(-yaw)
    x, y = 1.75, -0.25
    depth, right = x * math.cos(t) - y * math.sin(t), -x * math.sin(t) - y * math.cos(t)
    assert box.xM == pytest.approx(CX + F * right / depth, abs=TOL)
    assert box.visible_fraction == pytest.approx(1.0)  # cut by the border, not hidden
    gone = cam.render(CameraPose(0.0, 0.0, 0.25, -80.0))
    assert gone.boxes == []


def test_partly_hidden_obstacle_gets_the_box_of_its_visible_part() -> None:
    far = cube(4.0, 0.5, oid=1)  # u in [128, 151]; the near cube covers u > 137.6
    near = cube(2.0, 0.0, oid=0)
    pose = CameraPose(0.0, 0.0, 0.25, 0.0)
    alone = only_box(Camera(CLEAN, scene(far)).render(pose), 1)
    both = Camera(CLEAN, scene(near, far)).render(pose)
    hidden = only_box(both, 1)
    assert hidden.xM < alone.xM - 3  # its right part is behind the near cube
    assert hidden.xm == pytest.approx(alone.xm, abs=TOL)
    assert 0.05 < hidden.visible_fraction < 0.95
    assert only_box(both, 0).visible_fraction == pytest.approx(1.0)


def test_fully_hidden_obstacle_has_no_box() -> None:
    # A cube 4 m away sits entirely behind a large obstacle 2 m away.
    sc = scene(Obstacle(0, ObstacleClass.LARGE, 2.0, 0.0, 0.0), cube(4.0, 0.0, oid=1))
    r = Camera(CLEAN, sc).render(CameraPose(0.0, 0.0, 0.25, 0.0))
    assert [b.obstacle_id for b in r.boxes] == [0]


def test_clutter_hides_an_obstacle_behind_it() -> None:
    wall = Box((2.0, 0.0, 0.5), (0.3, 2.0, 1.0), 0.0, "wood", 0.5)
    sc = Scenario("t", (0.0, 0.0, 0.0), ((0.5, 2.5),), (cube(4.0, 0.0),), ROOM, (wall,))
    assert Camera(CLEAN, sc).render(CameraPose(0.0, 0.0, 0.3, 0.0)).boxes == []


def test_draw_order_is_exact_where_a_distance_sort_fails() -> None:
    # A long bench whose centre is nearer than the cube's; the cube stands in
    # front of the bench's far end. Sorting by centre distance would paint the
    # bench over the cube.
    bench = Box((3.5, 1.4, 0.4), (6.0, 0.4, 0.8), 0.0, "wood", 0.5)
    sc = Scenario("t", (0.0, 0.0, 0.0), ((0.0, -2.0),), (cube(4.5, 0.7),), ROOM, (bench,))
    cam = Camera(CLEAN, sc)
    assert math.dist((0, 0), (3.5, 1.4)) < math.dist((0, 0), (4.5, 0.7))
    r = cam.render(CameraPose(0.0, 0.0, 0.3, 15.0))
    box = only_box(r)
    assert box.visible_fraction == pytest.approx(1.0)
    # ... and the cube really overlaps the bench on screen (the test means something).
    uv, _ = cam.project(
        CameraPose(0.0, 0.0, 0.3, 15.0), np.array([[6.5, 1.2, 0.8], [3.0, 1.2, 0.0]])
    )
    assert uv[:, 0].min() < box.xM and box.xm < uv[:, 0].max()


def half_centroids(mask: np.ndarray) -> tuple[float, float]:
    """Mean u of a mask's upper half and of its lower half."""
    v, u = np.nonzero(mask)
    mid = (v.min() + v.max()) / 2
    return float(u[v < mid].mean()), float(u[v > mid].mean())


def test_roll_rotates_the_box_and_pitch_moves_it() -> None:
    sc = scene(cube(3.0, 0.0, cls=ObstacleClass.COLUMN))
    cam = Camera(CLEAN, sc)
    level = only_box(cam.render(CameraPose(0.0, 0.0, 0.75, 0.0)))
    rolled = cam.render(CameraPose(0.0, 0.0, 0.75, 0.0, roll_deg=20.0))
    assert only_box(rolled).width > level.width + 10
    # Right side down turns the scene counter-clockwise: the column's top goes left.
    top_u, bottom_u = half_centroids(rolled.ids == 1)
    assert top_u < bottom_u - 10
    nose_up = only_box(cam.render(CameraPose(0.0, 0.0, 0.75, 0.0, pitch_deg=10.0)))
    assert nose_up.ym > level.ym + 10 and nose_up.yM > level.yM + 10


def test_camera_rotation_axes() -> None:
    r = camera_rotation(CameraPose(0, 0, 0, 90.0))
    assert np.allclose(r[:, 2], [0, 1, 0])  # looking along world +y
    assert np.allclose(r[:, 0], [1, 0, 0])  # right is +x
    up = camera_rotation(CameraPose(0, 0, 0, 0.0, pitch_deg=30.0))[:, 2]
    assert up[2] > 0.4  # nose up looks upwards
    rr = camera_rotation(CameraPose(0, 0, 0, 0.0, roll_deg=30.0))[:, 0]
    assert rr[2] < -0.4  # right side down: the camera's right axis points down


def test_camera_inside_or_against_a_box_does_not_crash() -> None:
    sc = scene(cube(2.0, 0.0), Obstacle(1, ObstacleClass.COLUMN, 4.0, 1.0, 0.0))
    cam = Camera(CameraConfig(), sc)
    poses = [CameraPose(2.0, 0.0, 0.25, yaw) for yaw in (0, 45, 137)]  # inside the cube
    poses += [CameraPose(1.7, y, 0.3, yaw, 5, -5) for y in (0.0, 0.24, 0.26) for yaw in (0, 60, 89)]
    poses += [CameraPose(1.749, 0.0, 0.3, 0.0), CameraPose(1.76, 0.3, 0.3, 0.0)]
    for p in poses:
        r = cam.render(p)
        assert r.image.shape == (244, 324) and r.image.dtype == np.uint8
    close = cam.render(CameraPose(1.70, 0.0, 0.3, 0.0))  # 5 cm from the face
    assert_box(only_box(close), 0, 0, 324, 244)


def test_same_seed_same_image_and_noise_and_exposure_change_it() -> None:
    sc = scene(cube(2.0, 0.0))
    pose = CameraPose(0.0, 0.3, 0.3, 5.0)
    a = Camera(CameraConfig(), sc, seed=7).render(pose).image
    b = Camera(CameraConfig(), sc, seed=7).render(pose).image
    assert np.array_equal(a, b)
    c = Camera(CameraConfig(), sc, seed=8).render(pose).image
    assert not np.array_equal(a, c)
    cam = Camera(CameraConfig(), sc, seed=7)
    first, second = cam.render(pose).image, cam.render(pose).image
    assert not np.array_equal(first, second)  # fresh noise every frame
    bright = Camera(CLEAN, sc).render(pose, exposure=1.5).image
    dark = Camera(CLEAN, sc).render(pose, exposure=0.6).image
    assert bright.mean() > dark.mean() + 30


def test_truth_does_not_depend_on_noise_or_exposure() -> None:
    sc = scene(cube(2.0, 0.3))
    pose = CameraPose(0.0, 0.0, 0.3, 0.0)
    a = Camera(CameraConfig(), sc, seed=1).render(pose, exposure=0.5)
    b = Camera(CLEAN, sc, seed=2).render(pose, exposure=2.0)
    assert a.boxes == b.boxes


def gradient_energy(img: np.ndarray) -> float:
    return float(np.abs(np.diff(img.astype(np.float64), axis=1)).sum())


def test_motion_blur_reduces_horizontal_gradients() -> None:
    cam = Camera(CLEAN, scene(cube(2.0, 0.0)))
    pose = CameraPose(0.0, 0.0, 0.3, 0.0)
    still = cam.render(pose, yaw_rate_dps=0.0)
    turning = cam.render(pose, yaw_rate_dps=300.0)
    assert gradient_energy(turning.image) < 0.8 * gradient_energy(still.image)
    assert still.boxes == turning.boxes  # truth is the sharp frame's
    off = Camera(CameraConfig(**{**CLEAN.__dict__, "motion_blur": False}), scene(cube(2.0, 0.0)))
    assert np.array_equal(off.render(pose, 300.0).image, off.render(pose, 0.0).image)


def test_rolling_shutter_skews_vertical_edges_with_the_yaw_rate() -> None:
    cfg = CameraConfig(**{**CLEAN.__dict__, "rolling_shutter": True, "motion_blur": False})
    cam = Camera(cfg, scene(cube(2.5, 0.0, cls=ObstacleClass.COLUMN)))
    pose = CameraPose(0.0, 0.0, 0.75, 0.0)
    top_u, bottom_u = half_centroids(cam.render(pose, yaw_rate_dps=400.0).ids == 1)
    # 170.7 px * 6.98 rad/s * 20 ms / 244 rows = 0.098 px per row, over ~60 rows
    assert bottom_u > top_u + 3
    top_u, bottom_u = half_centroids(cam.render(pose, yaw_rate_dps=-400.0).ids == 1)
    assert bottom_u < top_u - 3  # later rows see the scene further right


def test_project_matches_the_pinhole() -> None:
    cam = Camera(CLEAN, scene(cube(2.0, 0.0)))
    uv, depth = cam.project(CameraPose(0.0, 0.0, 0.3, 0.0), np.array([[2.0, 0.5, 0.8]]))
    assert depth[0] == pytest.approx(2.0)
    assert uv[0] == pytest.approx([CX - F * 0.25, CY - F * 0.25])


def test_image_shows_the_obstacle_where_the_truth_box_is() -> None:
    # A dark cube on a bright room: the box region must differ from its surroundings.
    sc = scene(Obstacle(0, ObstacleClass.CUBE, 2.0, 0.0, 0.0, shade=0.1))
    r = Camera(CLEAN, sc).render(CameraPose(0.0, 0.0, 0.25, 0.0))
    b = only_box(r)
    inside = r.image[int(b.ym) + 2 : int(b.yM) - 2, int(b.xm) + 2 : int(b.xM) - 2].mean()
    above = r.image[int(b.ym) - 12 : int(b.ym) - 4, int(b.xm) : int(b.xM)].mean()
    assert inside < above - 20


@pytest.mark.parametrize(
    "kwargs",
    [
        {"width": 0},
        {"hfov_deg": 180},
        {"near": 0},
        {"noise_sigma": -1},
        {"vignetting": 1.0},
        {"gamma": 0},
        {"texture_ppm": 1},
    ],
)
def test_bad_camera_config_fails_fast(kwargs: dict) -> None:
    with pytest.raises(ValueError, match="bad CameraConfig"):
        CameraConfig(**kwargs)


def test_bad_exposure_is_refused() -> None:
    cam = Camera(CLEAN, scene(cube(2.0, 0.0)))
    with pytest.raises(ValueError, match="exposure"):
        cam.render(CameraPose(0, 0, 0.3, 0), exposure=0.0)
