"""The navigation benchmark: scenario families generated from a seed, flown in lockstep.

A family is a pure function `family(seed) -> Scenario`: the same seed gives the
same scenario on any machine (the draws come from `random.Random` seeded with
a string, which does not depend on the process's hash seed). Every candidate
is checked by `layout_problems` (waypoints inside the room, the start and the
waypoints at least `WAYPOINT_CLEARANCE_M` from every obstacle and piece of
clutter, and a free path from the start through every waypoint on a coarse
occupancy grid); an invalid one is drawn again from the next sub-seed.

`run_bench` flies a list of `Job`s (a scenario and a seed) with one `BenchConfig`,
spread over worker processes ("spawn": each builds its own detector), and
returns one `FlightRecord` per flight, in the jobs' order. A flight is
deterministic for its config and seed, whichever process flies it, faults
included: the oracle's errors draw from the flight's seed, and a deck stall's
length from the scenario and the seed (not the planner, so two planners flown
on the same seed meet the same stall).
"""

from __future__ import annotations

import math
import os
import random
import statistics
from collections import Counter
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from itertools import pairwise
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ocu.cpx import FrameFormat
from ocu.detector import Detector
from ocu.protocol import ObstacleClass
from ocu.sim.lockstep import RunConfig, run_lockstep
from ocu.sim.oracle import PERFECT, OracleErrors
from ocu.sim.world import (
    DRONE_RADIUS,
    OBSTACLE_CLASSES,
    OBSTACLE_SIZES,
    PAPER_A,
    PAPER_B,
    PAPER_ROOM,
    Box,
    Footprint,
    Lighting,
    Obstacle,
    Room,
    Scenario,
    ScenarioError,
    paper_clutter,
)

__all__ = [
    "FAMILIES",
    "OUTCOMES",
    "PLANNERS",
    "BenchConfig",
    "Family",
    "FlightRecord",
    "Job",
    "TimeComparison",
    "compare_times",
    "family_jobs",
    "format_by_passage",
    "format_comparison",
    "format_summary",
    "format_table",
    "layout_problems",
    "passage_bin",
    "passage_width",
    "run_bench",
    "scenario_jobs",
    "stall_length",
    "wilson_interval",
]

#: m, how far the start and the waypoints stay from any obstacle or clutter.
WAYPOINT_CLEARANCE_M = 0.3
#: m, the occupancy grid's cell and how far its free cells stay from anything solid.
GRID_CELL_M = 0.05
GRID_INFLATION_M = DRONE_RADIUS + 0.1
#: Candidates tried before a family gives up on a seed. Most families need a few;
#: the field takes one candidate in about 50 (over seeds 0-99: mean 50, most 251),
#: and at 200 seeds 34 and 66 failed. 2000 fails one seed in 10^17.
MAX_ATTEMPTS = 2000
#: m, passage_width's cap and resolution (the grid's cell is coarser).
PASSAGE_MAX_M = 2.0
PASSAGE_STEP_M = 0.01
#: m, the edges of the passage bins of format_by_passage.
PASSAGE_BINS_M = (0.4, 0.5, 0.6, 0.7, 0.8)

#: The onboard C planner's modes (ocu.firmware.PlannerMode): the paper's
#: reactive planner, which inflates boxes in pixels (margin_px), and the guard,
#: which inflates them in metres and ignores margin_px.
PLANNERS = ("paper", "guard")
OUTCOMES = ("success", "collision", "crash", "timeout")


# -- validation ------------------------------------------------------------------------


def _signed_distance(fp: Footprint, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Footprint.signed_distance over arrays of points."""
    c, s = math.cos(math.radians(fp.yaw_deg)), math.sin(math.radians(fp.yaw_deg))
    dx, dy = x - fp.cx, y - fp.cy
    qx = np.abs(c * dx + s * dy) - fp.sx / 2
    qy = np.abs(-s * dx + c * dy) - fp.sy / 2
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    return outside + np.minimum(np.maximum(qx, qy), 0.0)


def clearance_grid(sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(clearance (ny, nx), and the cells' centres as (2, ny, nx) x, y), m: each
    cell centre's distance to the nearest wall, obstacle or piece of clutter
    (negative inside one)."""
    r = sc.room
    xs = np.arange(r.x_min + GRID_CELL_M / 2, r.x_max, GRID_CELL_M)
    ys = np.arange(r.y_min + GRID_CELL_M / 2, r.y_max, GRID_CELL_M)
    gx, gy = np.meshgrid(xs, ys)
    clearance = np.minimum.reduce([gx - r.x_min, r.x_max - gx, gy - r.y_min, r.y_max - gy])
    for fp in sc.footprints() + sc.distractor_footprints():
        clearance = np.minimum(clearance, _signed_distance(fp, gx, gy))
    return clearance, np.stack([gx, gy])


def free_grid(sc: Scenario, inflation: float = GRID_INFLATION_M) -> tuple[np.ndarray, np.ndarray]:
    """(free (ny, nx) bool, and the cells' centres as (2, ny, nx) x, y), m: a cell is
    free when its centre is more than `inflation` from every wall, obstacle and clutter."""
    clearance, centres = clearance_grid(sc)
    return clearance > inflation, centres


def _cell(sc: Scenario, x: float, y: float, shape: tuple[int, int]) -> tuple[int, int]:
    i = int((y - sc.room.y_min) / GRID_CELL_M)
    j = int((x - sc.room.x_min) / GRID_CELL_M)
    return min(max(i, 0), shape[0] - 1), min(max(j, 0), shape[1] - 1)


def _one_region(sc: Scenario, free: np.ndarray) -> bool:
    """Whether the start and every waypoint lie in one 4-connected region of free."""
    _, labels = cv2.connectedComponents(free.astype(np.uint8), connectivity=4)
    start = labels[_cell(sc, sc.start[0], sc.start[1], free.shape)]
    return bool(start) and all(
        labels[_cell(sc, x, y, free.shape)] == start for x, y in sc.waypoints
    )


def path_exists(sc: Scenario, inflation: float = GRID_INFLATION_M) -> bool:
    """Whether the start and every waypoint lie in one free region of the grid."""
    return _one_region(sc, free_grid(sc, inflation)[0])


@lru_cache(maxsize=512)
def passage_width(sc: Scenario, widest: float = PASSAGE_MAX_M) -> float:
    """m, the narrowest gap on the widest way from the start through the waypoints:
    twice the largest clearance that keeps them in one free region of the grid
    (to GRID_CELL_M or so; `widest` at most, 0 with no way at all). How near a
    waypoint itself stands to something does not count: the free disc about
    the start and about each waypoint is open at every clearance (a waypoint
    0.3 m from a box would otherwise cap every scenario at 0.6 m). Cached: each
    scenario is flown once per planner and condition."""
    clearance, (gx, gy) = clearance_grid(sc)
    endpoints = np.zeros(clearance.shape, dtype=bool)
    for x, y in (sc.start[:2], *sc.waypoints):
        own = clearance[_cell(sc, x, y, clearance.shape)]
        endpoints |= np.hypot(gx - x, gy - y) < own
    lo, hi = 0.0, widest / 2
    if not _one_region(sc, (clearance > lo) | endpoints):
        return 0.0
    if _one_region(sc, (clearance > hi) | endpoints):
        return widest
    while hi - lo > PASSAGE_STEP_M / 2:
        mid = (lo + hi) / 2
        if _one_region(sc, (clearance > mid) | endpoints):
            lo = mid
        else:
            hi = mid
    return round(2 * lo, 3)


def layout_problems(sc: Scenario) -> list[str]:
    """Why a generated scenario cannot be flown (empty when it can): world.py's own
    checks with WAYPOINT_CLEARANCE_M, then a free path through the waypoints."""
    out = sc.problems(margin=WAYPOINT_CLEARANCE_M)
    if not out and not path_exists(sc):
        out.append(
            f"no free path from the start through the waypoints "
            f"(grid {GRID_CELL_M} m, clearance {GRID_INFLATION_M:.3f} m)"
        )
    return out


# -- families --------------------------------------------------------------------------

Draw = Callable[[random.Random, str, int], Scenario]


def _generate(name: str, seed: int, draw: Draw) -> Scenario:
    """The first valid candidate of `draw`, sub-seeds 0, 1, ... of (name, seed)."""
    for attempt in range(MAX_ATTEMPTS):
        rng = random.Random(f"nanonav-bench:{name}:{seed}:{attempt}")
        sc = draw(rng, f"{name}-{seed}", seed)
        if not layout_problems(sc):
            return sc
    raise ScenarioError(f"family {name}: no valid scenario for seed {seed} in {MAX_ATTEMPTS}")


def _cls(rng: random.Random, classes: Sequence[ObstacleClass] = OBSTACLE_CLASSES) -> ObstacleClass:
    return classes[rng.randrange(len(classes))]


def _shade(rng: random.Random) -> float:
    return round(rng.uniform(0.4, 0.7), 3)


def _r(v: float) -> float:
    return round(v, 3)


def _lighting(rng: random.Random) -> Lighting:
    return Lighting(
        ambient=_r(rng.uniform(0.4, 0.5)),
        key_dir=(_r(rng.uniform(-0.4, 0.4)), _r(rng.uniform(-0.4, 0.4)), 0.9),
        key_intensity=_r(rng.uniform(0.45, 0.6)),
    )


def _room_for(x_end: float) -> Room:
    """The paper's room, made longer when the flight goes further than B."""
    return replace(PAPER_ROOM, x_max=max(PAPER_ROOM.x_max, round(x_end + 1.5, 2)))


def _scenario(
    name: str,
    seed: int,
    rng: random.Random,
    obstacles: Sequence[Obstacle],
    waypoints: Sequence[tuple[float, float]],
    room: Room,
    start: tuple[float, float, float] = (*PAPER_A, 0.0),
    clutter: bool | Sequence[Box] = True,
) -> Scenario:
    if clutter is True:
        clutter = paper_clutter(room)
    return Scenario(
        name=name,
        start=start,
        waypoints=tuple((_r(x), _r(y)) for x, y in waypoints),
        obstacles=tuple(obstacles),
        room=room,
        distractors=tuple(clutter or ()),
        lighting=_lighting(rng),
        seed=seed,
    )


def _side_clutter(room: Room) -> list[Box]:
    """The paper's clutter pieces that stand along the side walls (y_min, y_max) of
    `room`, inside it and clear of each other: a room too small for all of it."""
    kept: list[Box] = []
    for b in paper_clutter(room):
        fp = b.footprint()
        side = min(fp.cy - room.y_min, room.y_max - fp.cy) < 0.6
        if (
            side
            and room.contains_footprint(fp)
            and not any(fp.overlaps(k.footprint()) for k in kept)
        ):
            kept.append(b)
    return kept


def head_on(seed: int) -> Scenario:
    """The paper's flight A = (0, 0) -> B = (4, 0) in its room with clutter: one obstacle
    of a random class (cube, short, large, column) centred on the A-B line at
    x in [1.5, 2.5] m, yaw in [-20, 20] deg, shade in [0.4, 0.7]."""

    def draw(rng: random.Random, name: str, seed: int) -> Scenario:
        o = Obstacle(0, _cls(rng), _r(rng.uniform(1.5, 2.5)), 0.0, _r(rng.uniform(-20, 20)))
        o = replace(o, shade=_shade(rng))
        return _scenario(name, seed, rng, [o], [PAPER_B], PAPER_ROOM)

    return _generate("head-on", seed, draw)


def offset(seed: int) -> Scenario:
    """As head-on, the obstacle's centre 0-0.4 m off the A-B line on either side
    (x in [1.5, 2.5] m, yaw in [-20, 20] deg)."""

    def draw(rng: random.Random, name: str, seed: int) -> Scenario:
        y = rng.uniform(0.0, 0.4) * rng.choice((-1.0, 1.0))
        o = Obstacle(0, _cls(rng), _r(rng.uniform(1.5, 2.5)), _r(y), _r(rng.uniform(-20, 20)))
        return _scenario(name, seed, rng, [replace(o, shade=_shade(rng))], [PAPER_B], PAPER_ROOM)

    return _generate("offset", seed, draw)


def row(seed: int) -> Scenario:
    """Two or three obstacles of random classes in a row along the line from A = (0, 0)
    heading +x: the first at x in [1.2, 1.6] m, each next 1-1.5 m further, each
    0-0.3 m off the line (either side), yaw in [-15, 15] deg; the goal 1.2-1.8 m
    past the last, on the line; the paper's room, longer when needed, with clutter."""

    def draw(rng: random.Random, name: str, seed: int) -> Scenario:
        n = rng.choice((2, 3))
        x = rng.uniform(1.2, 1.6)
        obstacles = []
        for i in range(n):
            if i:
                x += rng.uniform(1.0, 1.5)
            o = Obstacle(i, _cls(rng), _r(x), _r(rng.uniform(-0.3, 0.3)), _r(rng.uniform(-15, 15)))
            obstacles.append(replace(o, shade=_shade(rng)))
        goal = (x + rng.uniform(1.2, 1.8), 0.0)
        return _scenario(name, seed, rng, obstacles, [goal], _room_for(goal[0]))

    return _generate("row", seed, draw)


def wall(seed: int) -> Scenario:
    """A = (0, 0) -> B = (4, 0) past one obstacle of a random class at x in [1.5, 2.5] m,
    0-0.2 m off the line, yaw in [-15, 15] deg, between bare walls (no clutter):
    half the seeds (by a draw) in a corridor 1.5-2 m wide centred 0-0.2 m off the
    line, the others in a wide room whose right wall (y_min) is 0.7-1.1 m from
    the line."""

    def draw(rng: random.Random, name: str, seed: int) -> Scenario:
        o = Obstacle(
            0,
            _cls(rng),
            _r(rng.uniform(1.5, 2.5)),
            _r(rng.uniform(-0.2, 0.2)),
            _r(rng.uniform(-15, 15)),
        )
        if rng.random() < 0.5:
            width, centre = rng.uniform(1.5, 2.0), rng.uniform(-0.2, 0.2)
            room = replace(PAPER_ROOM, y_min=_r(centre - width / 2), y_max=_r(centre + width / 2))
        else:
            d = rng.uniform(0.7, 1.1)
            room = replace(PAPER_ROOM, y_min=_r(-d), y_max=_r(5.0 - d))
        o = replace(o, shade=_shade(rng))
        return _scenario(name, seed, rng, [o], [PAPER_B], room, clutter=False)

    return _generate("wall", seed, draw)


def field(seed: int) -> Scenario:
    """A 6 x 4 m room (x in [-1, 5], y in [-2, 2]) with the paper's clutter that fits
    along its side walls and 3-6 obstacles of random classes, centres in x [0.6, 4.2]
    and y [-1.2, 1.2] m, yaw in [0, 90] deg; the start at x -0.4, y in [-1, 1] m,
    heading the first of
    2-4 waypoints, each in x [-0.3, 4.3] and y [-1.1, 1.1] m and at least 1.2 m from
    the previous point."""

    def draw(rng: random.Random, name: str, seed: int) -> Scenario:
        room = Room(-1.0, 5.0, -2.0, 2.0, 2.5)
        obstacles: list[Obstacle] = []
        for i in range(rng.randint(3, 6)):
            o = Obstacle(
                i,
                _cls(rng),
                _r(rng.uniform(0.6, 4.2)),
                _r(rng.uniform(-1.2, 1.2)),
                _r(rng.uniform(0.0, 90.0)),
            )
            obstacles.append(replace(o, shade=_shade(rng)))
        sx, sy = -0.4, _r(rng.uniform(-1.0, 1.0))
        points: list[tuple[float, float]] = [(sx, sy)]
        for _ in range(rng.randint(2, 4)):
            while True:
                p = (rng.uniform(-0.3, 4.3), rng.uniform(-1.1, 1.1))
                if math.dist(p, points[-1]) >= 1.2:
                    break
            points.append(p)
        yaw = math.degrees(math.atan2(points[1][1] - sy, points[1][0] - sx))
        return _scenario(
            name,
            seed,
            rng,
            obstacles,
            points[1:],
            room,
            start=(sx, sy, _r(yaw)),
            clutter=_side_clutter(room),
        )

    return _generate("field", seed, draw)


def gap(seed: int) -> Scenario:
    """A = (0, 0) -> B = (4, 0) through a gap between two obstacles (cube, short or
    column, yaw 0) at x in [1.8, 2.2] m, side by side across the line: the gap is
    2 * DRONE_RADIUS + 0.3 m plus 0.02-0.1 m wide, its centre 0-0.15 m off the line;
    the paper's room with clutter."""

    def draw(rng: random.Random, name: str, seed: int) -> Scenario:
        x = _r(rng.uniform(1.8, 2.2))
        width = 2 * DRONE_RADIUS + 0.3 + rng.uniform(0.02, 0.1)
        centre = rng.uniform(-0.15, 0.15)
        narrow = (ObstacleClass.CUBE, ObstacleClass.SHORT, ObstacleClass.COLUMN)
        a, b = _cls(rng, narrow), _cls(rng, narrow)
        half = width / 2 + OBSTACLE_SIZES[a][1] / 2
        left = Obstacle(0, a, x, _r(centre + half), 0.0, _shade(rng))
        half = width / 2 + OBSTACLE_SIZES[b][1] / 2
        right = Obstacle(1, b, x, _r(centre - half), 0.0, _shade(rng))
        return _scenario(name, seed, rng, [left, right], [PAPER_B], PAPER_ROOM)

    return _generate("gap", seed, draw)


def behind(seed: int) -> Scenario:
    """From A = (0, 0) heading +x: one obstacle of a random class at x in [1.5, 2.2] m,
    0-0.1 m off the line, yaw in [-15, 15] deg; the first waypoint 0.6-1 m behind its
    far face, 0-0.1 m off the line; the last waypoint 1-1.5 m further, 0-0.5 m off
    the line; the paper's room, longer when needed, with clutter."""

    def draw(rng: random.Random, name: str, seed: int) -> Scenario:
        cls = _cls(rng)
        x = rng.uniform(1.5, 2.2)
        o = Obstacle(0, cls, _r(x), _r(rng.uniform(-0.1, 0.1)), _r(rng.uniform(-15, 15)))
        w1 = (x + OBSTACLE_SIZES[cls][0] / 2 + rng.uniform(0.6, 1.0), rng.uniform(-0.1, 0.1))
        w2 = (w1[0] + rng.uniform(1.0, 1.5), rng.uniform(-0.5, 0.5))
        room = _room_for(w2[0])
        return _scenario(name, seed, rng, [replace(o, shade=_shade(rng))], [w1, w2], room)

    return _generate("behind", seed, draw)


@dataclass(frozen=True)
class Family:
    name: str
    summary: str  # one line, for --list
    build: Callable[[int], Scenario]


FAMILIES: dict[str, Family] = {
    f.name: f
    for f in (
        Family("head-on", "the paper's obstacle (any class) on the A-B line, 1.5-2.5 m", head_on),
        Family("offset", "one obstacle 0-0.4 m off the A-B line, either side", offset),
        Family("row", "two or three obstacles in a row along the path, 1-1.5 m apart", row),
        Family("wall", "one obstacle in a 1.5-2 m corridor or near a bare wall", wall),
        Family("field", "3-6 obstacles in a 6 x 4 m room, 2-4 waypoints", field),
        Family("gap", "two obstacles with a gap just wide enough across the line", gap),
        Family("behind", "a waypoint 0.6-1 m behind an obstacle, then one beyond", behind),
    )
}


# -- flights ---------------------------------------------------------------------------


@dataclass(frozen=True)
class BenchConfig:
    """What every flight of a bench run shares."""

    detector: str = "oracle"  # 'oracle', 'model' (the shipped ONNX model) or an ONNX file
    oracle: OracleErrors = PERFECT  # the oracle's errors (with detector 'oracle' only)
    fmt: FrameFormat = FrameFormat.RAW
    k_vel: float = 1.5
    # px, the paper planner's box inflation; None: the C's default (the paper's).
    # The guard inflates in metres, so it takes none.
    margin_px: float | None = None
    planner: str = "paper"  # one of PLANNERS
    # s, (shortest, longest): one deck outage per flight, its length drawn
    # uniformly in the range per flight (stall_length); None: no outage.
    deck_stall_s: tuple[float, float] | None = None
    max_time_s: float = 60.0
    # The guard keeps to the room (ocu.sim.world.with_known_map); False: no
    # fence and no keep-outs. keepouts False: the fence without the furniture.
    fence: bool = True
    keepouts: bool = True
    # Other planner_config_t fields by name, as the drone's PARAMs set them
    # (ocu.firmware.planner_params), e.g. (("clearance_m", 0.2),).
    params: tuple[tuple[str, int | float], ...] = ()

    def __post_init__(self) -> None:
        if self.planner not in PLANNERS:
            raise ValueError(f"unknown planner {self.planner!r} (known: {', '.join(PLANNERS)})")
        if self.params:
            from ocu.firmware import planner_mode, planner_params

            checked = planner_params(self.params, planner_mode(self.planner))
            # ints where the C has integers (frozen: set once, here)
            object.__setattr__(self, "params", tuple(checked.items()))
        if self.margin_px is not None and self.planner != "paper":
            raise ValueError(f"margin_px is the paper planner's; the {self.planner} takes none")
        if self.detector != "oracle" and self.oracle != PERFECT:
            raise ValueError(
                "box jitter, misses and false alarms imitate a detector on the oracle's "
                f"truth: not with detector {self.detector!r}"
            )
        if self.deck_stall_s is not None:
            lo, hi = self.deck_stall_s
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
                raise ValueError(
                    f"deck stall {lo:g}-{hi:g} s: need 0 < shortest <= longest, finite"
                )

    def condition(self) -> str:
        """What the flights see, in words (the planner aside): the detector, the link
        timing and the faults, e.g. 'oracle RAW, jitter 3 px, deck stall 0.5-2 s'."""
        parts = [f"{self.detector} {self.fmt.name}"]
        e = self.oracle
        if e.box_noise_px:
            parts.append(f"jitter {e.box_noise_px:g} px")
        if e.miss_rate:
            parts.append(f"misses {100 * e.miss_rate:g} %")
        if e.false_positive_rate:
            parts.append(f"false alarms {100 * e.false_positive_rate:g} %")
        if self.deck_stall_s:
            parts.append(f"deck stall {self.deck_stall_s[0]:g}-{self.deck_stall_s[1]:g} s")
        if not self.fence and self.planner != "paper":
            parts.append("no fence")
        elif not self.keepouts and self.planner != "paper":
            parts.append("no keep-outs")
        parts.extend(f"{name} {value:g}" for name, value in self.params)
        return ", ".join(parts)

    def header(self) -> dict[str, Any]:
        """The config as results.json's header has it (JSON types, the margin resolved)."""
        margin: float | None = None
        if self.planner == "paper":
            margin = self.margin_px if self.margin_px is not None else _paper_margin_px()
        return {
            "planner": self.planner,
            "detector": self.detector,
            "format": self.fmt.name.lower(),
            "k_vel": self.k_vel,
            "margin_px": margin,
            "oracle": asdict(self.oracle),
            "deck_stall_s": list(self.deck_stall_s) if self.deck_stall_s else None,
            "max_time_s": self.max_time_s,
            "fence": self.fence and self.planner != "paper",
            "keepouts": self.fence and self.keepouts and self.planner != "paper",
            "params": dict(self.params),
        }


def _paper_margin_px() -> float:
    from ocu.firmware import PlannerConfig

    return PlannerConfig.default().margin_px


@dataclass(frozen=True)
class Job:
    """One flight to fly: a scenario, the group it is reported in, and a seed."""

    scenario: Scenario
    family: str  # a family's name, or "scenario" for a named scenario or file
    seed: int


@dataclass(frozen=True)
class FlightRecord:
    """One flight, as results.json has it."""

    scenario: str
    family: str
    seed: int
    planner: str
    detector: str
    format: str
    outcome: str  # one of OUTCOMES
    # s: start command to the final waypoint when reached, else the simulated time flown
    time_s: float
    path_m: float  # true horizontal path length
    closest_m: float | None  # closest approach, drone disc to an obstacle (None: none)
    final_error_m: float  # true distance to the last waypoint at the end
    # m, the scenario's passage_width: the narrowest gap of its widest way
    passage_m: float
    # The class of the obstacle a collision touched ('cube', 'short', 'large',
    # 'column'); None without one (a crash touches the furniture or a wall).
    hit: str | None
    deck_stall_s: float  # s, the deck outage drawn for this flight (0: none)
    # Whether it happened: it starts at the first tick the planner reports
    # risk > 0, which a flight that never sees an obstacle close never has.
    deck_outage: bool
    truth_path: list[tuple[float, float]]  # every 10th tick's true (x, y), m


def family_jobs(names: Sequence[str], runs: int, seed0: int = 0) -> list[Job]:
    """Seeds seed0 .. seed0 + runs - 1 of each family; a seed picks both the scenario
    and the flight's own randomness."""
    return [Job(FAMILIES[n].build(s), n, s) for n in names for s in range(seed0, seed0 + runs)]


def scenario_jobs(scenarios: Sequence[Scenario], runs: int, seed0: int = 0) -> list[Job]:
    return [Job(sc, "scenario", s) for sc in scenarios for s in range(seed0, seed0 + runs)]


def planner_overrides(cfg: BenchConfig) -> tuple[tuple[str, float], ...]:
    """RunConfig.planner for cfg: the C planner's mode, the paper's margin and
    the other parameters set (ints where the C has integers)."""
    from ocu.firmware import planner_mode

    out: tuple[tuple[str, float], ...] = (("mode", int(planner_mode(cfg.planner))),)
    if cfg.planner == "paper" and cfg.margin_px is not None:
        out += (("margin_px", cfg.margin_px),)
    return out + cfg.params


def stall_length(job: Job, cfg: BenchConfig) -> float:
    """s, the deck outage of job's flight under cfg: uniform in cfg.deck_stall_s,
    drawn from the scenario's name and the seed (0 without a stall)."""
    if cfg.deck_stall_s is None:
        return 0.0
    rng = random.Random(f"nanonav-bench:deck-stall:{job.scenario.name}:{job.seed}")
    return round(rng.uniform(*cfg.deck_stall_s), 3)


def run_config(job: Job, cfg: BenchConfig) -> RunConfig:
    """The lockstep config of one flight (what a direct run_lockstep would fly)."""
    return RunConfig(
        scenario=job.scenario,
        k_vel=cfg.k_vel,
        planner=planner_overrides(cfg),
        fmt=cfg.fmt,
        seed=job.seed,
        oracle=cfg.oracle,
        max_time_s=cfg.max_time_s,
        outage_s=stall_length(job, cfg),
        fence=cfg.fence,
        keepouts=cfg.keepouts,
    )


def make_detector(choice: str) -> Detector | None:
    """None for the oracle (lockstep builds it from the truth), else an ONNX detector."""
    if choice == "oracle":
        return None
    from ocu.cli import DEFAULT_MODEL
    from ocu.detector import OnnxDetector

    return OnnxDetector.for_flight(DEFAULT_MODEL if choice == "model" else Path(choice))


def classify(out: Any) -> str:
    """success, collision (touched an obstacle), crash (touched the room's
    furniture or left the room), or timeout."""
    if out.success:
        return "success"
    if out.collided and out.collision_with is not None:
        return "collision"
    if out.crashed or out.collided:
        return "crash"
    return "timeout"


def _hit(sc: Scenario, obstacle_id: int | None) -> str | None:
    """The class name of the obstacle with that id, lower case (None: none)."""
    cls = next((o.cls for o in sc.obstacles if o.id == obstacle_id), None)
    return None if cls is None else cls.name.lower()


def fly(job: Job, cfg: BenchConfig, detector: Detector | None) -> FlightRecord:
    rc = run_config(job, cfg)
    out = run_lockstep(rc, detector)
    return FlightRecord(
        scenario=job.scenario.name,
        family=job.family,
        seed=job.seed,
        planner=cfg.planner,
        detector=cfg.detector if detector is None else detector.name,
        format=cfg.fmt.name.lower(),
        outcome=classify(out),
        time_s=out.completion_ms / 1000 if out.reached else out.sim_s,
        path_m=out.path_m,
        closest_m=out.min_clearance_m if math.isfinite(out.min_clearance_m) else None,
        final_error_m=out.final_error_m,
        passage_m=passage_width(job.scenario),
        hit=_hit(job.scenario, out.collision_with),
        deck_stall_s=rc.outage_s,
        deck_outage=any(name == "DECK_OUTAGE" for _, name in out.events),
        truth_path=[(round(x, 3), round(y, 3)) for x, y in out.truth_path[::10]],
    )


_worker: dict[str, Any] = {}


def _init_worker(cfg: BenchConfig) -> None:
    _worker["cfg"] = cfg
    _worker["detector"] = make_detector(cfg.detector)


def _fly_in_worker(job: Job) -> FlightRecord:
    return fly(job, _worker["cfg"], _worker["detector"])


def run_bench(
    jobs: Sequence[Job],
    cfg: BenchConfig,
    workers: int | None = None,
    on_record: Callable[[FlightRecord], None] | None = None,
) -> list[FlightRecord]:
    """Flies every job; records come back in the jobs' order. workers: processes
    (None: os.cpu_count()); 1 flies in this process."""
    workers = max(1, min(workers or os.cpu_count() or 1, len(jobs) or 1))
    if workers == 1:
        detector = make_detector(cfg.detector)
        records = []
        for job in jobs:
            records.append(fly(job, cfg, detector))
            if on_record:
                on_record(records[-1])
        return records
    with ProcessPoolExecutor(
        max_workers=workers,
        mp_context=get_context("spawn"),
        initializer=_init_worker,
        initargs=(cfg,),
    ) as pool:
        futures = [pool.submit(_fly_in_worker, job) for job in jobs]
        results = []
        for f in futures:
            results.append(f.result())
            if on_record:
                on_record(results[-1])
    return results


# -- results ---------------------------------------------------------------------------


def _group_key(r: FlightRecord) -> str:
    return r.family if r.family != "scenario" else r.scenario


def _groups(records: Sequence[FlightRecord]) -> list[tuple[str, list[FlightRecord]]]:
    """Records by family (or named scenario), in the order they first appear."""
    out: dict[str, list[FlightRecord]] = {}
    for r in records:
        out.setdefault(_group_key(r), []).append(r)
    return list(out.items())


def _planners(records: Sequence[FlightRecord]) -> list[str]:
    return list(dict.fromkeys(r.planner for r in records))


def _mean(values: Sequence[float | None]) -> str:
    vs = [v for v in values if v is not None]
    return f"{statistics.mean(vs):.2f}" if vs else "-"


_COLUMNS = (
    "| runs | success | collision | crash | timeout | time s | path m | closest m "
    "| final error m | success 95 % |"
)

#: The normal quantile of a two-sided 95 % interval.
_Z95 = 1.959964


def wilson_interval(successes: int, runs: int, z: float = _Z95) -> tuple[float, float]:
    """The Wilson score interval of a success rate, (low, high) in [0, 1]: where
    the rate of the flights' population lies at the confidence z stands for (95 %
    by default), given successes of runs. Unlike p +- z sqrt(p (1 - p) / n) it
    stays inside [0, 1] and is not empty at 0 or all successes: 20 of 20 gives
    0.84-1, so a table of 20 flights cannot show a 98 % target met."""
    if runs <= 0 or not 0 <= successes <= runs:
        raise ValueError(f"need 0 <= successes <= runs and runs > 0, not {successes} of {runs}")
    p = successes / runs
    z2 = z * z
    centre = (p + z2 / (2 * runs)) / (1 + z2 / runs)
    half = z / (1 + z2 / runs) * math.sqrt(p * (1 - p) / runs + z2 / (4 * runs * runs))
    return max(0.0, centre - half), min(1.0, centre + half)


def _row(leading: Sequence[str], rs: Sequence[FlightRecord]) -> str:
    """One table row: the leading cells, outcomes, then means of time and path over
    the successes, and of closest approach and final error over all."""
    ok = [r for r in rs if r.outcome == "success"]
    counts = [sum(r.outcome == o for r in rs) for o in OUTCOMES]
    return (
        "| "
        + "".join(f"{c} | " for c in leading)
        + f"{len(rs)} | {counts[0]} ({100 * counts[0] / len(rs):.0f} %) | "
        + " | ".join(str(c) for c in counts[1:])
        + f" | {_mean([r.time_s for r in ok])} | {_mean([r.path_m for r in ok])} "
        f"| {_mean([r.closest_m for r in rs])} | {_mean([r.final_error_m for r in rs])} "
        f"| {_percent_range(wilson_interval(counts[0], len(rs)))} |"
    )


def _percent_range(interval: tuple[float, float]) -> str:
    low, high = interval
    return f"{100 * low:.0f}-{100 * high:.0f} %"


def _header(leading: Sequence[str]) -> list[str]:
    cells = "".join(f"| {c} " for c in leading)
    return [cells + _COLUMNS, "|---" * (len(leading) + _COLUMNS.count("|") - 1) + "|"]


def format_summary(
    rows: Sequence[tuple[str, Sequence[FlightRecord]]], label: str = "configuration"
) -> str:
    """A Markdown table of one row per (name, records), e.g. per configuration of a
    matrix of bench runs; the columns as in format_table."""
    return "\n".join(_header([label]) + [_row([name], rs) for name, rs in rows if rs])


@dataclass(frozen=True)
class TimeComparison:
    """Completion times of two planners over the flights both complete."""

    pairs: int  # flights of the same family, scenario, seed, detector, format both completed
    baseline_s: float | None  # mean over the pairs (None: no pair)
    planner_s: float | None

    @property
    def ratio(self) -> float | None:
        """planner_s / baseline_s: below 1, the planner completes faster."""
        if self.baseline_s is None or self.planner_s is None:
            return None
        return self.planner_s / self.baseline_s


def _flight_key(r: FlightRecord) -> tuple[str, str, int, str, str]:
    return (r.family, r.scenario, r.seed, r.detector, r.format)


def compare_times(
    records: Sequence[FlightRecord], planner: str = "guard", baseline: str = "paper"
) -> TimeComparison:
    """Mean completion time of `planner` and of `baseline` over the flights both
    succeed, paired by family, scenario, seed, detector and format; a flight that
    only one completes says nothing about speed, so it is left out. ValueError
    when a planner has two records of one flight (records of different fault
    settings mixed: compare them one setting at a time)."""
    times: dict[str, dict[tuple[str, str, int, str, str], float | None]] = {
        planner: {},
        baseline: {},
    }
    for r in records:
        if r.planner not in times:
            continue
        key = _flight_key(r)
        if key in times[r.planner]:
            raise ValueError(f"two {r.planner} records of {r.scenario} seed {r.seed}")
        times[r.planner][key] = r.time_s if r.outcome == "success" else None
    both = [
        (b, p)
        for key, p in times[planner].items()
        if p is not None and (b := times[baseline].get(key)) is not None
    ]
    if not both:
        return TimeComparison(0, None, None)
    return TimeComparison(
        len(both), statistics.mean(b for b, _ in both), statistics.mean(p for _, p in both)
    )


def _fmt(v: float | None, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def format_comparison(
    rows: Sequence[tuple[str, Sequence[FlightRecord]]],
    planner: str = "guard",
    baseline: str = "paper",
    label: str = "family",
) -> str:
    """A Markdown table of compare_times's pairs, means and ratio, a row per (name,
    records): per family in format_table, per condition in a matrix of runs."""
    lines = [
        f"Completion time on the flights both complete, {planner} / {baseline} "
        "(same family, seed, detector and format):",
        "",
        f"| {label} | pairs | {baseline} s | {planner} s | {planner} / {baseline} |",
        "|---|---|---|---|---|",
    ]
    for name, rs in rows:
        c = compare_times(rs, planner, baseline)
        lines.append(
            f"| {name} | {c.pairs} | {_fmt(c.baseline_s)} | {_fmt(c.planner_s)} "
            f"| {_fmt(c.ratio, '.3f')} |"
        )
    return "\n".join(lines)


def format_table(records: Sequence[FlightRecord], title: str = "") -> str:
    """A Markdown table per planner and family (or named scenario): outcomes, then
    means of time and path over the successes, and of closest approach and final
    error over all; with records of both the paper planner and the guard, their
    completion times compared (format_comparison)."""
    lines = [title, ""] if title else []
    lines += _header(["planner", "family"])
    for planner in _planners(records):
        groups = _groups([r for r in records if r.planner == planner])
        if len(groups) > 1:
            groups.append(("all", [r for _, rs in groups for r in rs]))
        lines += [_row([planner, name], rs) for name, rs in groups]
    hits = [
        f"{planner} " + ", ".join(f"{name} {n}" for name, n in count.most_common())
        for planner in _planners(records)
        if (count := Counter(r.hit for r in records if r.planner == planner and r.hit))
    ]
    if hits:
        lines += ["", "Collisions by the class of the obstacle hit: " + "; ".join(hits) + "."]
    if {"paper", "guard"} <= set(_planners(records)):
        groups = _groups(records)
        if len(groups) > 1:
            groups.append(("all", list(records)))
        lines += ["", format_comparison(groups)]
    return "\n".join(lines)


def passage_bin(width: float, edges: Sequence[float] = PASSAGE_BINS_M) -> str:
    """The bin of a passage width, m, in words: '< 0.4', '0.4-0.5', ..., '>= 0.8'."""
    if width < edges[0]:
        return f"< {edges[0]:g}"
    for lo, hi in pairwise(edges):
        if width < hi:
            return f"{lo:g}-{hi:g}"
    return f">= {edges[-1]:g}"


def _by_passage(records: Sequence[FlightRecord]) -> list[tuple[str, list[FlightRecord]]]:
    """Records by passage bin, narrowest first (empty bins left out)."""
    names = [passage_bin(w) for w in (0.0, *PASSAGE_BINS_M)]
    out: dict[str, list[FlightRecord]] = {n: [] for n in names}
    for r in records:
        out[passage_bin(r.passage_m)].append(r)
    return [(n, rs) for n, rs in out.items() if rs]


def format_by_passage(records: Sequence[FlightRecord]) -> str:
    """A Markdown table per planner and passage bin: how the flights fare by the
    narrowest gap their scenario's widest way has to pass (passage_width)."""
    lines = [
        "By passage (the narrowest gap, m, on the scenario's widest way to its waypoints):",
        "",
        *_header(["planner", "passage m"]),
    ]
    for planner in _planners(records):
        mine = [r for r in records if r.planner == planner]
        lines += [_row([planner, name], rs) for name, rs in _by_passage(mine)]
    return "\n".join(lines)


def save(
    records: Sequence[FlightRecord], folder: Path, header: dict[str, Any] | None = None
) -> Path:
    """folder/results.json: {"header": what the run shared (its configs, seeds,
    families), "records": one per flight}."""
    import json

    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "results.json"
    doc = {"header": header or {}, "records": [asdict(r) for r in records]}
    path.write_text(json.dumps(doc, indent=1))
    return path


_COLOURS = {"success": "tab:green", "collision": "tab:red", "crash": "tab:purple"}
_MAX_PANELS = 12
#: Line styles of the planners' paths and colours of their bars, in the order
#: the records name the planners.
_LINES = ("-", "--", ":")
_LINE_NAMES = ("solid", "dashed", "dotted")
_BARS = ("tab:green", "tab:olive", "tab:cyan")


def _success_bars(
    plt: Any,
    groups: Sequence[tuple[str, Sequence[FlightRecord]]],
    planners: Sequence[str],
    path: Path,
    title: str,
    xlabel: str | None = None,
    counts: bool = False,
) -> Path:
    """path: a bar per planner and group, its success in %; with counts, the
    number of flights above each bar."""
    fig, ax = plt.subplots(figsize=(1.2 * len(groups) * len(planners) + 2, 3.5))
    width = 0.8 / len(planners)
    for k, planner in enumerate(planners):
        mine = [[r for r in rs if r.planner == planner] for _, rs in groups]
        rates = [100 * sum(r.outcome == "success" for r in m) / len(m) if m else 0.0 for m in mine]
        xs = [i + (k - (len(planners) - 1) / 2) * width for i in range(len(groups))]
        ax.bar(xs, rates, width, label=planner, color=_BARS[k % len(_BARS)])
        if counts:
            for x, m, rate in zip(xs, mine, rates, strict=True):
                ax.text(x, rate + 1, str(len(m)), ha="center", fontsize=6)
    ax.set_xticks(range(len(groups)), [n for n, _ in groups])
    if len(planners) > 1:
        ax.legend(fontsize=7)
    ax.set_ylim(0, 105 if counts else 100)  # room for the counts
    if xlabel:
        ax.set_xlabel(xlabel)
    ax.set_ylabel("success (%)")
    ax.set_title(title)
    ax.tick_params(axis="x", labelsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot(records: Sequence[FlightRecord], jobs: Sequence[Job], folder: Path) -> list[Path]:
    """paths_<family>.png (top views of the first scenarios of each family or named
    scenario, with the true paths coloured by outcome), success.png (per family)
    and success_by_passage.png (per passage bin)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    from ocu.sim.report import footprint_corners

    folder.mkdir(parents=True, exist_ok=True)
    scenarios = {j.scenario.name: j.scenario for j in jobs}
    planners = _planners(records)
    styles = ", ".join(f"{p} {n}" for p, n in zip(planners, _LINE_NAMES, strict=False))
    out = []
    for name, rs in _groups(records):
        names = list(dict.fromkeys(r.scenario for r in rs))[:_MAX_PANELS]
        cols = min(len(names), 4)
        nrows = math.ceil(len(names) / cols)
        fig, axes = plt.subplots(nrows, cols, figsize=(4 * cols, 2.8 * nrows), squeeze=False)
        for ax in axes.flat[len(names) :]:
            ax.axis("off")
        for ax, sc_name in zip(axes.flat, names, strict=False):
            sc = scenarios[sc_name]
            r0 = sc.room
            ax.add_patch(
                Polygon(
                    [
                        (r0.x_min, r0.y_min),
                        (r0.x_max, r0.y_min),
                        (r0.x_max, r0.y_max),
                        (r0.x_min, r0.y_max),
                    ],
                    fill=False,
                    color="grey",
                )
            )
            for fp in sc.distractor_footprints():
                ax.add_patch(Polygon(footprint_corners(fp), color="lightgrey"))
            for fp in sc.footprints():
                ax.add_patch(Polygon(footprint_corners(fp), color="tab:brown", alpha=0.6))
            for r in (r for r in rs if r.scenario == sc_name):
                if r.truth_path:
                    ax.plot(
                        *zip(*r.truth_path, strict=True),
                        lw=1.0,
                        ls=_LINES[planners.index(r.planner) % len(_LINES)],
                        color=_COLOURS.get(r.outcome, "tab:orange"),
                    )
            ax.plot([sc.start[0]], [sc.start[1]], "ko", ms=4)
            ax.plot(*zip(*sc.waypoints, strict=True), "g*", ms=9)
            ax.set_aspect("equal")
            ax.set_title(sc_name, fontsize=8)
            ax.tick_params(labelsize=6)
        fig.suptitle(
            f"{name}: true paths (green success, red collision, purple crash, orange timeout; "
            f"{styles})",
            fontsize=9,
        )
        fig.tight_layout()
        path = folder / f"paths_{name.replace('/', '_')}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        out.append(path)
    out.append(
        _success_bars(
            plt,
            _groups(records),
            planners,
            folder / "success.png",
            f"success per family ({len(records)} flights)",
        )
    )
    out.append(
        _success_bars(
            plt,
            _by_passage(records),
            planners,
            folder / "success_by_passage.png",
            "success by passage (the number of flights above each bar)",
            xlabel="passage (m): the narrowest gap on the scenario's widest way",
            counts=True,
        )
    )
    return out
