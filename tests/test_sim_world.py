"""The simulated world: obstacle geometry, footprints, validation, scenario files."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import pytest

from ocu.protocol import ObstacleClass
from ocu.sim import world
from ocu.sim.world import (
    BOX_EDGE,
    Box,
    Footprint,
    Lighting,
    Obstacle,
    Room,
    Scenario,
    ScenarioError,
    list_scenarios,
    load_scenario,
    paper_scenario,
    save_scenario,
)

pytestmark = pytest.mark.unit

ROOM = Room(-1.0, 5.0, -2.0, 2.0, 2.5)


def scenario(*obstacles: Obstacle, **kw) -> Scenario:
    base = {
        "name": "t",
        "start": (0.0, 0.0, 0.0),
        "waypoints": [(4.0, 0.0)],
        "obstacles": list(obstacles),
        "room": ROOM,
    }
    return Scenario(**{**base, **kw})


# -- obstacle geometry


@pytest.mark.parametrize(
    ("cls", "n_boxes", "sx", "sy", "height"),
    [
        (ObstacleClass.CUBE, 1, 0.5, 0.5, 0.5),
        (ObstacleClass.SHORT, 2, 0.5, 0.5, 1.0),
        (ObstacleClass.LARGE, 2, 0.5, 1.0, 0.5),
        (ObstacleClass.COLUMN, 3, 0.5, 0.5, 1.5),
    ],
)
def test_each_class_is_made_of_half_metre_boxes(
    cls: ObstacleClass, n_boxes: int, sx: float, sy: float, height: float
) -> None:
    o = Obstacle(3, cls, 2.0, 0.0, 0.0)
    fp = o.footprint()
    assert (fp.cx, fp.cy, fp.sx, fp.sy, fp.yaw_deg) == (2.0, 0.0, sx, sy, 0.0)
    assert fp.obstacle_id == 3
    boxes = o.boxes()
    assert len(boxes) == n_boxes
    assert all(b.size == (BOX_EDGE,) * 3 and b.obstacle_id == 3 for b in boxes)
    assert all(b.material == "cardboard" for b in boxes)
    assert min(b.bottom for b in boxes) == 0.0  # standing on the floor
    assert max(b.top for b in boxes) == pytest.approx(height)
    # The boxes tile the footprint exactly.
    xs = [c[0] for b in boxes for c in b.footprint().corners()]
    ys = [c[1] for b in boxes for c in b.footprint().corners()]
    assert max(xs) - min(xs) == pytest.approx(sx) and max(ys) - min(ys) == pytest.approx(sy)


def test_large_is_wide_across_the_path_and_turns_with_yaw() -> None:
    o = Obstacle(0, ObstacleClass.LARGE, 2.0, 0.0, 90.0)
    corners = o.footprint().corners()
    assert corners[:, 0].max() - corners[:, 0].min() == pytest.approx(1.0)
    assert corners[:, 1].max() - corners[:, 1].min() == pytest.approx(0.5)
    centres = sorted(b.center[0] for b in o.boxes())
    assert centres == pytest.approx([1.75, 2.25])


def test_boxes_of_an_obstacle_differ_a_little_in_shade() -> None:
    shades = [b.shade for b in Obstacle(0, ObstacleClass.COLUMN, 0, 0).boxes()]
    assert len(set(shades)) == 3 and max(shades) - min(shades) < 0.1


def test_footprint_distance_and_overlap() -> None:
    fp = Footprint(2.0, 0.0, 0.5, 1.0, 0.0)
    assert fp.signed_distance(2.0, 0.0) == pytest.approx(-0.25)
    assert fp.signed_distance(1.0, 0.0) == pytest.approx(0.75)
    assert fp.signed_distance(2.25 + 0.3, 0.5 + 0.4) == pytest.approx(0.5)
    assert fp.contains(1.7, 0.0, margin=0.065) and not fp.contains(1.6, 0.0, margin=0.065)
    assert fp.overlaps(Footprint(2.6, 0.0, 0.8, 0.5, 45.0))
    assert not fp.overlaps(Footprint(3.0, 0.0, 0.5, 0.5, 45.0))
    assert fp.separating_axis(Footprint(2.0, 2.0, 0.5, 0.5, 30.0)) is not None


def test_non_obstacle_class_is_refused() -> None:
    with pytest.raises(ScenarioError, match="not an obstacle class"):
        Obstacle(0, ObstacleClass.NONE, 0, 0)
    with pytest.raises(ScenarioError, match="unknown class"):
        Obstacle(0, 17, 0, 0)  # type: ignore[arg-type]


# -- validation


def test_a_sound_scenario_validates() -> None:
    sc = scenario(Obstacle(0, ObstacleClass.SHORT, 2.0, 0.0))
    assert sc.validate() is sc
    assert sc.waypoints == ((4.0, 0.0),)  # lists are normalised to tuples


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        (
            {
                "obstacles": [
                    Obstacle(0, ObstacleClass.CUBE, 2, 0),
                    Obstacle(1, ObstacleClass.LARGE, 2.3, 0.2),
                ]
            },
            "obstacles 0 and 1 overlap",
        ),
        (
            {
                "obstacles": [
                    Obstacle(0, ObstacleClass.CUBE, 2, 0),
                    Obstacle(0, ObstacleClass.CUBE, 3, 1),
                ]
            },
            "ids must be unique",
        ),
        ({"obstacles": [Obstacle(0, ObstacleClass.LARGE, 2, 1.8)]}, "not inside the room"),
        (
            {"waypoints": [(2.1, 0.1)], "obstacles": [Obstacle(0, ObstacleClass.CUBE, 2, 0)]},
            "waypoint 0 .* is inside obstacle 0",
        ),
        (
            {"start": (1.72, 0.0, 0.0), "obstacles": [Obstacle(0, ObstacleClass.CUBE, 2, 0)]},
            "start is inside obstacle 0",
        ),
        ({"start": (-3.0, 0.0, 0.0)}, "start is not inside the room"),
        ({"waypoints": []}, "no waypoints"),
        (
            {
                "distractors": [Box((2.0, 0.0, 0.25), (0.5, 0.5, 0.5))],
                "obstacles": [Obstacle(0, ObstacleClass.CUBE, 2.2, 0)],
            },
            "overlaps obstacle 0",
        ),
        (
            {
                "distractors": [
                    Box((1.0, 1.0, 0.25), (0.5, 0.5, 0.5)),
                    Box((1.2, 1.1, 0.25), (0.5, 0.5, 0.5)),
                ]
            },
            "distractors 0 and 1 overlap",
        ),
        (
            {"distractors": [Box((1.0, 1.0, 2.0), (0.5, 0.5, 1.5))]},
            "between the floor and the ceiling",
        ),
        ({"distractors": [Box((1.0, 1.0, 0.25), (0.5, 0.5, 0.5), material="lava")]}, "material"),
    ],
)
def test_validation_names_the_problem(kw: dict, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        scenario(**kw).validate()


def test_validation_lists_every_problem_at_once() -> None:
    sc = scenario(
        Obstacle(0, ObstacleClass.CUBE, 2, 0),
        Obstacle(0, ObstacleClass.CUBE, 9, 0),
        start=(9, 9, 0),
    )
    problems = sc.problems()
    assert len(problems) >= 3
    with pytest.raises(ScenarioError) as e:
        sc.validate()
    assert all(p in str(e.value) for p in problems)


def test_bad_room_and_lighting_fail_at_construction() -> None:
    with pytest.raises(ScenarioError, match="x_min < x_max"):
        Room(1.0, 0.0, 0.0, 1.0)
    with pytest.raises(ScenarioError, match="floor"):
        Room(0, 1, 0, 1, floor="lava")
    with pytest.raises(ScenarioError, match="key_dir"):
        Lighting(key_dir=(0.0, 0.0, 0.0))
    with pytest.raises(ScenarioError, match="exposure"):
        Lighting(exposure=0.0)
    with pytest.raises(ScenarioError, match="start must have 3"):
        scenario(start=(0.0, 0.0))


# -- the paper's experiment and the files


@pytest.mark.parametrize("cls", [ObstacleClass.SHORT, ObstacleClass.LARGE])
def test_paper_scenario_is_the_field_experiment(cls: ObstacleClass) -> None:
    sc = paper_scenario(cls)
    assert sc.start == (0.0, 0.0, 0.0) and sc.waypoints == ((4.0, 0.0),)
    (o,) = sc.obstacles
    assert (o.cls, o.x, o.y) == (cls, 2.0, 0.0)
    # It blocks the straight path from A to B.
    assert o.footprint().contains(2.0, 0.0)
    assert len(sc.distractors) >= 8
    assert len(sc.all_boxes()) == len(o.boxes()) + len(sc.distractors)
    assert sc.footprints() == [o.footprint()]
    # Clutter stands at the walls, well away from the straight path.
    for fp in sc.distractor_footprints():
        assert abs(fp.cy) >= 1.2 or fp.cx <= -0.8 or fp.cx >= 4.8


def test_shipped_files_equal_the_code_that_defines_them() -> None:
    names = list_scenarios()
    assert {"paper", "paper-short", "paper-large", "slalom"} <= set(names)
    for name, expected in world.builtin_scenarios().items():
        assert load_scenario(name) == expected, name
    assert load_scenario("paper") == paper_scenario(ObstacleClass.LARGE)
    assert load_scenario("paper-short") == paper_scenario(ObstacleClass.SHORT)


def test_slalom_has_two_obstacles_and_two_waypoints() -> None:
    sc = load_scenario("slalom")
    assert len(sc.obstacles) == 2 and len(sc.waypoints) == 2


def test_save_and_load_round_trip(tmp_path: Path) -> None:
    sc = replace(paper_scenario(ObstacleClass.SHORT), name="mine", seed=5)
    path = save_scenario(sc, tmp_path / "mine.json")
    assert load_scenario(path) == sc
    d = json.loads(path.read_text())
    assert d["obstacles"][0]["class"] == "short"


def test_loading_a_bad_file_says_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="no scenario file"):
        load_scenario("no-such-scenario")
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ScenarioError, match="not a nanonav-scenario"):
        load_scenario(bad)
    d = world.scenario_to_dict(paper_scenario())
    del d["room"]
    bad.write_text(json.dumps(d))
    with pytest.raises(ScenarioError, match="malformed"):
        load_scenario(bad)
    d = world.scenario_to_dict(paper_scenario())
    d["waypoints"] = [[2.0, 0.0]]  # inside the obstacle
    bad.write_text(json.dumps(d))
    with pytest.raises(ScenarioError, match="inside obstacle 0"):
        load_scenario(bad)
    loop = tmp_path / "loop.json"
    loop.write_text(json.dumps({"alias": "loop"}))
    with pytest.raises(ScenarioError, match="alias chain"):
        load_scenario(loop)


def test_room_contains() -> None:
    assert ROOM.contains(0, 0) and not ROOM.contains(5.5, 0)
    assert not ROOM.contains(4.95, 0, margin=0.1)


def test_the_guard_keeps_to_the_room_less_the_inset_and_the_paper_mode_knows_no_fence() -> None:
    from ocu.firmware import PlannerConfig, PlannerMode
    from ocu.sim.world import (
        FENCE_INSET_M,
        PAPER_ROOM,
        fence_of,
        paper_scenario,
        with_known_map,
    )

    sc = paper_scenario()
    assert sc.room == PAPER_ROOM
    guard = with_known_map({"mode": int(PlannerMode.GUARD), "k_vel": 1.5}, sc)
    assert guard["fence_x_min"] == pytest.approx(PAPER_ROOM.x_min + FENCE_INSET_M)
    assert guard["fence_x_max"] == pytest.approx(PAPER_ROOM.x_max - FENCE_INSET_M)
    assert guard["fence_y_min"] == pytest.approx(PAPER_ROOM.y_min + FENCE_INSET_M)
    assert guard["fence_y_max"] == pytest.approx(PAPER_ROOM.y_max - FENCE_INSET_M)
    assert guard["k_vel"] == 1.5
    PlannerConfig.default().replace(**guard).to_c()  # a valid configuration
    paper = {"mode": int(PlannerMode.PAPER), "margin_px": 20.0}
    assert with_known_map(paper, sc) == paper
    own = {"mode": int(PlannerMode.GUARD), "fence_x_min": 0.0, "fence_x_max": 0.0}
    mine = with_known_map(own, sc, keepouts=False)
    assert mine == own  # a fence of its own (here: none) is kept
    assert fence_of(PAPER_ROOM, 0.0)["fence_x_max"] == PAPER_ROOM.x_max


def test_a_fence_config_out_of_range_is_refused() -> None:
    from ocu.firmware import PlannerConfig, PlannerMode

    base = PlannerConfig.default(PlannerMode.GUARD)
    for bad in (
        {"fence_m": 0.0},
        {"fence_m": 9.0},
        {"fence_x_min": float("nan")},
        {"fence_y_max": 1e6},
    ):
        with pytest.raises(ValueError, match="invalid planner configuration"):
            base.replace(**bad).to_c()


def _inside(box, x: float, y: float) -> bool:
    return box[0] <= x <= box[1] and box[2] <= y <= box[3]


@pytest.mark.parametrize("slots", [8, 4, 1])
def test_the_furniture_becomes_at_most_slots_keep_out_boxes_that_hold_every_piece(slots) -> None:
    from ocu.sim.world import FENCE_INSET_M, keepouts_of, paper_scenario

    sc = paper_scenario()
    assert len(sc.distractors) > slots  # merging has work to do
    boxes = keepouts_of(sc, slots=slots)
    assert len(boxes) == slots
    for fp in sc.distractor_footprints():
        # Each piece, grown by the inset, lies inside one box: nothing is lost.
        for cx, cy in fp.corners():
            for dx, dy in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
                x, y = cx + dx * FENCE_INSET_M * 0.999, cy + dy * FENCE_INSET_M * 0.999
                assert any(_inside(b, x, y) for b in boxes), (x, y)
    if slots > 1:
        # The start and the waypoints stay out of every box while a merge can avoid it.
        for x, y in [sc.start[:2], *sc.waypoints]:
            assert not any(_inside(b, x, y) for b in boxes)


def test_the_guard_gets_the_furniture_as_keep_outs_and_the_paper_mode_does_not() -> None:
    from ocu.firmware import PlannerConfig, PlannerMode
    from ocu.sim.world import (
        keepout_field,
        keepout_slots,
        keepouts_of,
        paper_scenario,
        with_known_map,
    )

    sc = paper_scenario()
    guard = with_known_map({"mode": int(PlannerMode.GUARD)}, sc)
    assert guard["keepout"] == keepout_field(keepouts_of(sc))
    assert len(guard["keepout"]) == 4 * keepout_slots()
    cfg = PlannerConfig.default().replace(**guard)
    cfg.to_c()  # valid
    assert cfg.keepout == pytest.approx(guard["keepout"])
    assert "keepout" not in with_known_map({"mode": int(PlannerMode.GUARD)}, sc, keepouts=False)
    paper = {"mode": int(PlannerMode.PAPER)}
    assert with_known_map(paper, sc) == paper
    own = {"mode": int(PlannerMode.GUARD), "keepout": (0.0,) * 32}
    assert with_known_map(own, sc)["keepout"] == own["keepout"]
    with pytest.raises(ValueError, match="at most"):
        keepout_field([(0.0, 1.0, 0.0, 1.0)] * (keepout_slots() + 1))


def test_a_keep_out_value_out_of_range_is_refused() -> None:
    from ocu.firmware import PlannerConfig, PlannerMode

    base = PlannerConfig.default(PlannerMode.GUARD)
    for bad in (math.nan, math.inf, 1e4):
        values = list(base.keepout)
        values[5] = bad
        with pytest.raises(ValueError, match="invalid planner configuration"):
            base.replace(keepout=tuple(values)).to_c()
