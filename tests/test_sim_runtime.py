"""The real-time simulator flown by the real OCU over loopback sockets."""

from __future__ import annotations

import asyncio
import contextlib
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

from ocu.cpx import FrameFormat
from ocu.detector import FakeDetector
from ocu.mission import MissionTimeouts
from ocu.protocol import ObstacleClass
from ocu.server import DroneSpec, fly
from ocu.sim.camera import TruthBox
from ocu.sim.drone import DroneParams
from ocu.sim.oracle import OracleDetector
from ocu.sim.runtime import SimConfig, SimRuntime
from ocu.sim.timing import LinkTiming

W, H = 324, 244
TIMEOUTS = MissionTimeouts(confirm=3.0, plan=3.0, takeoff=8.0, flight=20.0, landing=10.0)


@dataclass(frozen=True)
class Rect:
    cx: float
    cy: float
    sx: float
    sy: float
    yaw_deg: float = 0.0
    obstacle_id: int | None = 0


@dataclass(frozen=True)
class Walls:
    x_min: float = -2.0
    x_max: float = 6.0
    y_min: float = -3.0
    y_max: float = 3.0

    def contains(self, x: float, y: float) -> bool:
        return self.x_min <= x <= self.x_max and self.y_min <= y <= self.y_max


@dataclass(frozen=True)
class StandInScenario:
    """The parts of ocu.sim.world.Scenario the runtime uses."""

    start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    waypoints: tuple[tuple[float, float], ...] = ((1.0, 0.0),)
    room: Walls = field(default_factory=Walls)
    obstacles: tuple[Rect, ...] = ()

    def footprints(self) -> list[Rect]:
        return list(self.obstacles)


@dataclass
class Rendered:
    image: np.ndarray
    boxes: list[Any]


class FlatCamera:
    """A stand-in camera: a flat grey image whose one pixel counts the frames
    (so every frame has its own truth key) and no boxes; remembers the poses."""

    def __init__(self) -> None:
        self.poses: list[Any] = []

    def render(self, pose: Any, yaw_rate_dps: float) -> Rendered:
        self.poses.append((pose, yaw_rate_dps))
        image = np.full((H, W), 90, np.uint8)
        image.flat[:4] = np.frombuffer(len(self.poses).to_bytes(4, "little"), np.uint8)
        return Rendered(image, [])


def config(**changes: Any) -> SimConfig:
    base: dict[str, Any] = dict(
        scenario=StandInScenario(), deck_port=0, radio_port=0, seed=4, fmt=FrameFormat.JPEG
    )
    base.update(changes)
    return SimConfig(**base)


@pytest.mark.unit
def test_bad_configuration_fails_at_construction():
    with pytest.raises(ValueError, match="planner"):
        config(planner={"k_vel_typo": 1.0})
    with pytest.raises(ValueError, match="invalid planner"):
        config(planner={"v_max": -1.0})
    with pytest.raises(ValueError, match="deck_port"):
        config(deck_port=70000)
    with pytest.raises(ValueError, match="waypoints"):
        config(scenario=StandInScenario(waypoints=()))


@pytest.mark.unit
def test_builds_the_drone_at_the_scenario_start_with_the_planner_overrides():
    rt = SimRuntime(
        config(scenario=StandInScenario(start=(0.5, -1.0, 90.0)), planner={"k_vel": 0.7}),
        camera_factory=lambda c: FlatCamera(),
    )
    t = rt.drone.truth()
    assert (t.x, t.y, t.yaw_deg, t.z) == (0.5, -1.0, 90.0, 0.0)
    assert rt.sm.snapshot()  # the C was built
    assert rt.config.planner_config().k_vel == 0.7


@pytest.mark.integration
@pytest.mark.timeout(60)
async def test_the_ocu_flies_the_simulator_to_a_waypoint_and_lands():
    camera = FlatCamera()
    rt = SimRuntime(config(), camera_factory=lambda c: camera)
    await rt.start()
    try:
        host, port = rt.deck_address
        report = await fly(
            [DroneSpec(host, port, rt.radio_uri)], FakeDetector([]), [(1.0, 0.0)], timeouts=TIMEOUTS
        )
        outcome = await asyncio.wait_for(rt.run(until=lambda r: r.finished), 10.0)
    finally:
        await rt.stop()
    assert report.completed, report.drones[0].result
    assert outcome.reached_final and outcome.landed
    assert not outcome.collided and not outcome.crashed
    assert outcome.final_distance_m < 0.25  # the planner's 0.10 m on the estimate, plus drift
    assert 0.8 < outcome.path_length_m < 1.6
    assert outcome.completion_s is not None and 0.5 < outcome.completion_s < 10.0
    assert outcome.min_clearance_m == math.inf  # nothing to clear in an empty room
    names = [name for _, name in outcome.events]
    assert "hovering" in names and "final_reached" in names and names[-1] == "landed"
    # The camera saw the true pose, at the drone's height while flying.
    assert max(p.z for p, _ in camera.poses) == pytest.approx(0.3, abs=0.03)
    stats = report.drones[0].pipeline
    assert stats.processed > 10
    assert rt.deck.stats.frames_sent >= stats.processed
    assert len(rt.drone.history) > 30  # one sample per 10 ticks


@pytest.mark.integration
@pytest.mark.timeout(60)
async def test_a_collision_is_recorded_and_ends_the_run():
    # A wall across the path and a blind detector: the drone flies into it.
    wall = Rect(0.6, 0.0, 0.2, 2.0, obstacle_id=7)
    rt = SimRuntime(
        config(
            scenario=StandInScenario(obstacles=(wall,)),
            timing=LinkTiming.instant(0.1),
            drone=DroneParams(drift=False),
        ),
        camera_factory=lambda c: FlatCamera(),
    )
    await rt.start()
    host, port = rt.deck_address
    flight = asyncio.get_running_loop().create_task(
        fly(
            [DroneSpec(host, port, rt.radio_uri)], FakeDetector([]), [(1.0, 0.0)], timeouts=TIMEOUTS
        )
    )
    outcome = await asyncio.wait_for(rt.run(until=lambda r: r.drone.crashed), 20.0)
    # The OCU may already have ended the mission on the drone's CRASHED.
    flight.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await flight
    assert outcome.collided and outcome.crashed and outcome.crash_reason == "collision"
    assert outcome.collision is not None and outcome.collision.obstacle_id == 7
    assert outcome.collision.x == pytest.approx(0.5 - 0.065, abs=0.02)
    assert outcome.min_clearance_m <= 0.0
    assert not outcome.landed


class SideBoxCamera(FlatCamera):
    """One box at the left edge: seen, but outside the critical field of view."""

    def render(self, pose: Any, yaw_rate_dps: float) -> Rendered:
        frame = super().render(pose, yaw_rate_dps)
        frame.boxes = [TruthBox(0, ObstacleClass(1), 5.0, 60.0, 60.0, 180.0, 1.0)]
        return frame


@pytest.mark.integration
@pytest.mark.timeout(60)
async def test_an_oracle_on_the_ocu_finds_the_truth_of_every_frame_it_gets():
    rt = SimRuntime(config(fmt=FrameFormat.RAW), camera_factory=lambda c: SideBoxCamera())
    oracle = OracleDetector(rt.deck.boxes_for)
    async with rt:
        host, port = rt.deck_address
        report = await fly(
            [DroneSpec(host, port, rt.radio_uri)], oracle, [(1.0, 0.0)], timeouts=TIMEOUTS
        )
    assert report.completed, report.drones[0].result
    stats = report.drones[0].pipeline
    assert stats.processed > 10
    assert oracle.unknown_frames == 0
    assert stats.obstacles_sent == stats.processed  # the side box, every time


@pytest.mark.integration
@pytest.mark.timeout(60)
async def test_the_real_camera_renders_the_paper_scenario_from_the_true_pose():
    from ocu.deck import DeckClient
    from ocu.protocol import ObstacleClass
    from ocu.sim.camera import TruthBox
    from ocu.sim.world import paper_scenario

    scenario = paper_scenario(ObstacleClass.LARGE)
    rt = SimRuntime(config(scenario=scenario, fmt=FrameFormat.JPEG))
    async with rt, DeckClient(*rt.deck_address) as client:
        frames = []
        async for frame in client.frames():
            frames.append(frame)
            if len(frames) == 3:
                break
    assert rt.deck.error is None
    for frame in frames:
        assert (frame.width, frame.height) == (W, H)
        truth = rt.deck.truth_for(frame.to_gray())
        assert truth is not None
        # On the floor at A, facing B: the large obstacle 2 m ahead, centred.
        assert truth.pose == rt.drone.truth()
        (box,) = truth.boxes
        assert isinstance(box, TruthBox) and box.obstacle_id == 0
        assert box.cls == ObstacleClass.LARGE
        assert box.xm < W / 2 < box.xM
    outcome = rt.outcome()
    assert not outcome.collided and not outcome.reached_final and not outcome.landed
    assert outcome.final_distance_m == pytest.approx(4.0)


async def test_a_collision_ends_the_mission_at_once_as_a_crash(tmp_path):
    # A detector that never sees the head-on obstacle: the drone hits it. The
    # simulated supervisor (the drone's crash) ends the flight onboard, and
    # the OCU's mission ends with the crash instead of its 120 s timeout.
    from ocu.detector import FakeDetector
    from ocu.firmware import Event
    from ocu.protocol import ObstacleClass
    from ocu.sim.demo import run_demo
    from ocu.sim.world import paper_scenario

    loop = asyncio.get_running_loop()
    t0 = loop.time()
    result = await run_demo(
        paper_scenario(ObstacleClass.LARGE), FakeDetector(), runs_root=tmp_path, name="blind"
    )
    took = loop.time() - t0
    o = result.outcome
    assert o.collided and o.crashed
    assert "crashed" in [name for _, name in o.events]
    run = result.report.drones[0].result
    assert run is not None and not run.completed and "crash" in (run.aborted or "")
    assert took < 30.0
    assert "CRASHED" in (result.folder / "summary.txt").read_text()
    assert Event.CRASHED.name.lower() in (result.folder / "events.jsonl").read_text()
