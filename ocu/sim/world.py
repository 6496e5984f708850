"""The simulated world: a room, cardboard-box obstacles, clutter, lighting, waypoints.

Frames and units (shared by the whole simulator): world x, y on the floor and
z up, in metres, origin wherever the scenario puts it (the paper's experiment
puts waypoint A there); yaw in degrees, counter-clockwise from +x.

The obstacles are the paper's (Section III-B): 0.5 m cardboard boxes standing
on the floor, alone (cube), two stacked (short), two side by side (large) or
three stacked (column). An obstacle's own frame has x along its depth and y
along its width: "wide" is across the drone's straight path, so a large
obstacle with yaw 0 is 1.0 m along world y and 0.5 m along world x.

Scenarios live in small JSON files (`ocu/sim/scenarios/*.json`, package data);
`load_scenario("paper-large")` resolves a bare name there. A file may instead
hold `{"alias": "<other name>"}` (`paper.json` is the default experiment).

A `Scenario` is a plain value: construction only normalises types (lists
become tuples so that equal scenarios compare equal); `validate()` checks the
geometry (overlaps, room bounds, waypoints inside obstacles) and raises one
`ScenarioError` listing every problem. Loaders, `paper_scenario` and the camera
call it, so a bad scenario fails before anything flies or renders.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ocu.protocol import ObstacleClass

__all__ = [
    "BOX_EDGE",
    "DRONE_RADIUS",
    "MATERIALS",
    "OBSTACLE_CLASSES",
    "OBSTACLE_SIZES",
    "SCENARIO_DIR",
    "Box",
    "Footprint",
    "Lighting",
    "Obstacle",
    "Room",
    "Scenario",
    "ScenarioError",
    "list_scenarios",
    "load_scenario",
    "paper_clutter",
    "paper_scenario",
    "save_scenario",
    "scenario_from_dict",
    "scenario_to_dict",
]

BOX_EDGE = 0.5  # m, edge of one of the paper's cardboard boxes
# m, Crazyflie 2.1 with propellers (spec/sim.md): how close a waypoint may be to an obstacle.
DRONE_RADIUS = 0.065

# The four classes the detector knows, in protocol order (NONE is not an obstacle).
OBSTACLE_CLASSES: tuple[ObstacleClass, ...] = (
    ObstacleClass.CUBE,
    ObstacleClass.SHORT,
    ObstacleClass.LARGE,
    ObstacleClass.COLUMN,
)

# (depth along the obstacle's x, width along its y, height), m; and the box grid
# (boxes along x, along y, along z) that builds it.
OBSTACLE_SIZES: dict[ObstacleClass, tuple[float, float, float]] = {
    ObstacleClass.CUBE: (BOX_EDGE, BOX_EDGE, BOX_EDGE),
    ObstacleClass.SHORT: (BOX_EDGE, BOX_EDGE, 2 * BOX_EDGE),
    ObstacleClass.LARGE: (BOX_EDGE, 2 * BOX_EDGE, BOX_EDGE),
    ObstacleClass.COLUMN: (BOX_EDGE, BOX_EDGE, 3 * BOX_EDGE),
}
_BOX_GRID: dict[ObstacleClass, tuple[int, int, int]] = {
    cls: tuple(round(s / BOX_EDGE) for s in size)  # type: ignore[misc]
    for cls, size in OBSTACLE_SIZES.items()
}

# Surface kinds the camera knows how to texture.
MATERIALS = ("cardboard", "wood", "metal", "plastic", "fabric", "paint", "books")
FLOOR_MATERIALS = ("carpet", "tiles", "wood")

# Small per-box albedo offsets, so the boxes of one obstacle read as separate boxes.
_BOX_SHADE_JITTER = (0.0, -0.05, 0.035)

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
_FORMAT = "nanonav-scenario"
_VERSION = 1
_MAX_ALIAS_DEPTH = 8  # an alias chain longer than this is a loop


class ScenarioError(ValueError):
    """A scenario that cannot be flown or rendered; the message lists every problem."""


def _floats(values: Iterable[Any], n: int, what: str) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if len(out) != n:
        raise ScenarioError(f"{what} must have {n} numbers, got {len(out)}")
    if not all(math.isfinite(v) for v in out):
        raise ScenarioError(f"{what} must be finite, got {out}")
    return out


@dataclass(frozen=True)
class Footprint:
    """An oriented rectangle on the floor: what collision checks use."""

    cx: float  # m, centre, world x
    cy: float  # m, centre, world y
    sx: float  # m, full side along the rectangle's own x axis
    sy: float  # m, full side along its own y axis
    yaw_deg: float = 0.0  # deg, rotation of the rectangle's x axis from world x, CCW
    obstacle_id: int | None = None  # the obstacle it belongs to; None for clutter

    def corners(self) -> np.ndarray:
        """(4, 2) m, world; counter-clockwise from the (-x, -y) corner."""
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        hx, hy = self.sx / 2, self.sy / 2
        local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.array([self.cx, self.cy])

    def signed_distance(self, x: float, y: float) -> float:
        """m from the point to the rectangle; negative inside (depth to the nearest edge)."""
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        dx, dy = x - self.cx, y - self.cy
        qx = abs(c * dx + s * dy) - self.sx / 2
        qy = abs(-s * dx + c * dy) - self.sy / 2
        return math.hypot(max(qx, 0.0), max(qy, 0.0)) + min(max(qx, qy), 0.0)

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        """Whether the point is within `margin` m of the rectangle (or inside it)."""
        return self.signed_distance(x, y) <= margin

    def separating_axis(self, other: Footprint, margin: float = 0.0) -> np.ndarray | None:
        """A unit axis (2,) on which the two rectangles' projections are more than
        `margin` m apart, or None when they overlap (separating axis theorem:
        for two rectangles it is enough to try the four edge normals)."""
        a, b = self.corners(), other.corners()
        for fp in (self, other):
            t = math.radians(fp.yaw_deg)
            for axis in ((math.cos(t), math.sin(t)), (-math.sin(t), math.cos(t))):
                n = np.asarray(axis)
                pa, pb = a @ n, b @ n
                if pa.max() + margin < pb.min() or pb.max() + margin < pa.min():
                    return n
        return None

    def overlaps(self, other: Footprint, margin: float = 0.0) -> bool:
        """Whether the rectangles overlap or come closer than `margin` m."""
        return self.separating_axis(other, margin) is None


@dataclass(frozen=True)
class Box:
    """A solid box: one cardboard box of an obstacle, or a piece of clutter."""

    center: tuple[float, float, float]  # m, world; z is the box's mid-height
    size: tuple[float, float, float]  # m, full sides along the box's own x, y, z
    yaw_deg: float = 0.0  # deg, box x axis from world x, CCW (boxes stay upright)
    material: str = "cardboard"  # one of MATERIALS: how the camera textures it
    shade: float = 0.55  # albedo, 0 (black) .. 1 (white)
    obstacle_id: int | None = None  # the obstacle it belongs to; None for clutter

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _floats(self.center, 3, "Box.center"))
        object.__setattr__(self, "size", _floats(self.size, 3, "Box.size"))
        object.__setattr__(self, "yaw_deg", float(self.yaw_deg))
        object.__setattr__(self, "shade", float(self.shade))
        if self.obstacle_id is not None:
            object.__setattr__(self, "obstacle_id", int(self.obstacle_id))

    @property
    def bottom(self) -> float:
        """m, height of the box's lower face."""
        return self.center[2] - self.size[2] / 2

    @property
    def top(self) -> float:
        """m, height of the box's upper face."""
        return self.center[2] + self.size[2] / 2

    def footprint(self) -> Footprint:
        return Footprint(
            self.center[0],
            self.center[1],
            self.size[0],
            self.size[1],
            self.yaw_deg,
            self.obstacle_id,
        )

    def corners(self) -> np.ndarray:
        """(8, 3) m, world: the lower face's corners (as Footprint.corners), then the upper's."""
        xy = self.footprint().corners()
        lo = np.column_stack([xy, np.full(4, self.bottom)])
        hi = np.column_stack([xy, np.full(4, self.top)])
        return np.vstack([lo, hi])

    def problems(self) -> list[str]:
        """What is wrong with this box on its own (empty when nothing)."""
        out = []
        if min(self.size) <= 0:
            out.append(f"size must be positive, got {self.size}")
        if self.material not in MATERIALS:
            out.append(f"material {self.material!r} is not one of {MATERIALS}")
        if not 0.0 <= self.shade <= 1.0:
            out.append(f"shade (albedo) must be in [0, 1], got {self.shade}")
        return out


@dataclass(frozen=True)
class Obstacle:
    """One of the paper's obstacles: cardboard boxes of BOX_EDGE standing on the floor."""

    id: int  # unique in its scenario, >= 0 (the camera's id buffer stores id + 1)
    cls: ObstacleClass
    x: float  # m, centre of the footprint, world
    y: float  # m
    yaw_deg: float = 0.0  # deg, the obstacle's depth axis from world x, CCW
    shade: float = 0.55  # albedo of its cardboard (each box varies slightly around it)

    def __post_init__(self) -> None:
        try:
            cls = ObstacleClass(self.cls)
        except ValueError:
            raise ScenarioError(f"obstacle {self.id}: unknown class {self.cls!r}") from None
        if cls not in OBSTACLE_SIZES:
            raise ScenarioError(f"obstacle {self.id}: {cls.name} is not an obstacle class")
        object.__setattr__(self, "cls", cls)
        object.__setattr__(self, "id", int(self.id))
        for name in ("x", "y", "yaw_deg", "shade"):
            object.__setattr__(self, name, float(getattr(self, name)))

    @property
    def size(self) -> tuple[float, float, float]:
        """m, (depth, width, height) of the whole obstacle."""
        return OBSTACLE_SIZES[self.cls]

    def boxes(self) -> list[Box]:
        """Its cardboard boxes, each BOX_EDGE on a side, bottom row first."""
        nx, ny, nz = _BOX_GRID[self.cls]
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        out = []
        for k in range(nz):
            for j in range(ny):
                for i in range(nx):
                    lx = (i - (nx - 1) / 2) * BOX_EDGE
                    ly = (j - (ny - 1) / 2) * BOX_EDGE
                    n = len(out)
                    shade = min(max(self.shade + _BOX_SHADE_JITTER[n % 3], 0.0), 1.0)
                    out.append(
                        Box(
                            center=(
                                self.x + c * lx - s * ly,
                                self.y + s * lx + c * ly,
                                (k + 0.5) * BOX_EDGE,
                            ),
                            size=(BOX_EDGE, BOX_EDGE, BOX_EDGE),
                            yaw_deg=self.yaw_deg,
                            material="cardboard",
                            shade=shade,
                            obstacle_id=self.id,
                        )
                    )
        return out

    def footprint(self) -> Footprint:
        depth, width, _ = self.size
        return Footprint(self.x, self.y, depth, width, self.yaw_deg, self.id)


@dataclass(frozen=True)
class Room:
    """An axis-aligned room: floor z = 0, ceiling at `height`, four walls."""

    x_min: float  # m
    x_max: float  # m
    y_min: float  # m
    y_max: float  # m
    height: float = 2.5  # m, floor to ceiling
    floor: str = "carpet"  # one of FLOOR_MATERIALS
    floor_shade: float = 0.35  # albedo of the floor
    wall_shade: float = 0.75  # albedo of the walls' paint

    def __post_init__(self) -> None:
        for name in ("x_min", "x_max", "y_min", "y_max", "height", "floor_shade", "wall_shade"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if not (self.x_min < self.x_max and self.y_min < self.y_max and self.height > 0):
            raise ScenarioError(
                f"room must have x_min < x_max, y_min < y_max and height > 0, got {self}"
            )
        if self.floor not in FLOOR_MATERIALS:
            raise ScenarioError(f"room floor {self.floor!r} is not one of {FLOOR_MATERIALS}")
        for name in ("floor_shade", "wall_shade"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ScenarioError(f"room {name} must be in [0, 1], got {getattr(self, name)}")

    def contains(self, x: float, y: float, margin: float = 0.0) -> bool:
        """Whether (x, y) is inside the walls, at least `margin` m from each."""
        return (
            self.x_min + margin <= x <= self.x_max - margin
            and self.y_min + margin <= y <= self.y_max - margin
        )

    def contains_footprint(self, fp: Footprint) -> bool:
        return all(self.contains(float(x), float(y)) for x, y in fp.corners())


#: The flight area the guard planner keeps to in simulation: the room less
#: this much on every side, m: the drone's radius and what its position
#: estimate drifts in a flight (about 0.1 m in the benchmark's flights). On a
#: real drone the operator gives the area (``nanonav.fence_*`` PARAMs).
FENCE_INSET_M = 0.2
FENCE_FIELDS = ("fence_x_min", "fence_x_max", "fence_y_min", "fence_y_max")


def fence_of(room: Room, inset: float = FENCE_INSET_M) -> dict[str, float]:
    """planner_config_t's fence fields for ``room`` less ``inset`` each side."""
    return {
        "fence_x_min": room.x_min + inset,
        "fence_x_max": room.x_max - inset,
        "fence_y_min": room.y_min + inset,
        "fence_y_max": room.y_max - inset,
    }


def keepout_slots() -> int:
    """How many keep-out boxes the onboard planner holds (PLANNER_KEEPOUTS)."""
    from ocu.firmware import lib

    return int(lib.PLANNER_KEEPOUTS)


def _area(b: tuple[float, float, float, float]) -> float:
    return (b[1] - b[0]) * (b[3] - b[2])


def _union(
    a: tuple[float, float, float, float], b: tuple[float, float, float, float]
) -> tuple[float, float, float, float]:
    return (min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3]))


def _holds(b: tuple[float, float, float, float], x: float, y: float) -> bool:
    return b[0] <= x <= b[1] and b[2] <= y <= b[3]


def keepouts_of(
    sc: Scenario, inset: float = FENCE_INSET_M, slots: int | None = None
) -> list[tuple[float, float, float, float]]:
    """The furniture of ``sc`` as at most ``slots`` axis-aligned keep-out
    boxes, (x_min, x_max, y_min, y_max) m: each piece's bounding box grown by
    ``inset`` (the fence's: the drone's radius and its drift), then, while there
    are too many, the two whose union adds the least area merged into it. A
    union that would hold the start or a waypoint is merged only when no other
    is left (the planner leaves a box holding its target out, so such a box
    would not protect that leg). Every box holds what it replaced: merging
    only ever keeps the drone further away."""
    boxes: list[tuple[float, float, float, float]] = []
    for fp in sc.distractor_footprints():
        c = fp.corners()
        boxes.append(
            (
                float(c[:, 0].min()) - inset,
                float(c[:, 0].max()) + inset,
                float(c[:, 1].min()) - inset,
                float(c[:, 1].max()) + inset,
            )
        )
    slots = keepout_slots() if slots is None else slots
    points = [sc.start[:2], *sc.waypoints]
    while len(boxes) > slots:
        best: tuple[bool, float, int, int] | None = None
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                u = _union(boxes[i], boxes[j])
                covers = any(_holds(u, px, py) for px, py in points) and not any(
                    _holds(boxes[i], px, py) or _holds(boxes[j], px, py) for px, py in points
                )
                cost = _area(u) - _area(boxes[i]) - _area(boxes[j])
                key = (covers, cost, i, j)
                if best is None or key < best:
                    best = key
        assert best is not None
        _, _, i, j = best
        merged = _union(boxes[i], boxes[j])
        boxes = [b for k, b in enumerate(boxes) if k not in (i, j)] + [merged]
    return boxes


def keepout_field(boxes: Iterable[tuple[float, float, float, float]]) -> tuple[float, ...]:
    """planner_config_t.keepout for ``boxes`` (at most keepout_slots()), the
    unused slots zero."""
    slots = keepout_slots()
    flat = [float(v) for b in boxes for v in b]
    if len(flat) > 4 * slots:
        raise ValueError(f"at most {slots} keep-out boxes, got {len(flat) // 4}")
    return tuple(flat + [0.0] * (4 * slots - len(flat)))


def with_known_map(
    overrides: Mapping[str, Any], sc: Scenario, *, keepouts: bool = True
) -> dict[str, Any]:
    """PlannerConfig ``overrides`` plus what the operator knows of ``sc``'s room
    when they choose the guard mode: its fence (``fence_of``) unless they set
    one of their own, and its furniture as keep-outs (``keepouts_of``) unless
    they set ``keepout`` or ``keepouts`` is False. The paper mode knows
    neither, and is left as it is."""
    from ocu.firmware import PlannerMode

    out = dict(overrides)
    if out.get("mode") != PlannerMode.GUARD:
        return out
    if not any(k in out for k in FENCE_FIELDS):
        out.update(fence_of(sc.room))
    if keepouts and "keepout" not in out:
        out["keepout"] = keepout_field(keepouts_of(sc))
    return out


@dataclass(frozen=True)
class Lighting:
    """A key light (directional, e.g. the windows or the ceiling panels) plus ambient."""

    ambient: float = 0.45  # radiance factor on every face, 0 .. 1
    key_dir: tuple[float, float, float] = (0.35, -0.25, 0.9)  # (3,), towards the light, world
    key_intensity: float = 0.55  # radiance factor of a face squarely lit by the key
    exposure: float = 1.0  # camera gain, dimensionless (1 = nominal; the renderer's default)

    def __post_init__(self) -> None:
        object.__setattr__(self, "key_dir", _floats(self.key_dir, 3, "Lighting.key_dir"))
        for name in ("ambient", "key_intensity", "exposure"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if math.hypot(*self.key_dir) < 1e-9:
            raise ScenarioError("Lighting.key_dir must not be the zero vector")
        if self.ambient < 0 or self.key_intensity < 0:
            raise ScenarioError(f"lighting ambient and key_intensity must be >= 0, got {self}")
        if self.exposure <= 0:
            raise ScenarioError(f"lighting exposure must be > 0, got {self.exposure}")

    @property
    def key_unit(self) -> np.ndarray:
        """(3,), unit vector towards the key light."""
        v = np.asarray(self.key_dir)
        return v / np.linalg.norm(v)


@dataclass(frozen=True)
class Scenario:
    """Everything a simulated flight needs to know about the world."""

    name: str
    start: tuple[float, float, float]  # (x m, y m, yaw deg): waypoint A and the heading
    waypoints: tuple[tuple[float, float], ...]  # ((x, y), ...) m, flown in order
    obstacles: tuple[Obstacle, ...]
    room: Room
    distractors: tuple[Box, ...] = ()  # clutter, standing at the walls
    lighting: Lighting = field(default_factory=Lighting)
    seed: int = 0  # textures and other appearance randomness

    def __post_init__(self) -> None:
        object.__setattr__(self, "start", _floats(self.start, 3, "start"))
        wps = tuple(_floats(w, 2, f"waypoint {i}") for i, w in enumerate(self.waypoints))
        object.__setattr__(self, "waypoints", wps)
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        object.__setattr__(self, "distractors", tuple(self.distractors))
        object.__setattr__(self, "seed", int(self.seed))

    def all_boxes(self) -> list[Box]:
        """Every box: the obstacles' cardboard boxes, then the clutter."""
        return [b for o in self.obstacles for b in o.boxes()] + list(self.distractors)

    def footprints(self) -> list[Footprint]:
        """The obstacles' footprints (what the drone must not touch)."""
        return [o.footprint() for o in self.obstacles]

    def distractor_footprints(self) -> list[Footprint]:
        """The clutter's footprints (at the walls, out of the flight's way)."""
        return [b.footprint() for b in self.distractors]

    def obstacle(self, obstacle_id: int) -> Obstacle:
        for o in self.obstacles:
            if o.id == obstacle_id:
                return o
        raise KeyError(f"scenario {self.name!r} has no obstacle {obstacle_id}")

    def problems(self, margin: float = DRONE_RADIUS) -> list[str]:
        """Every geometric problem, as sentences (empty when the scenario is sound).

        `margin` (m) is how far the start and the waypoints must stay from any
        obstacle or clutter footprint: the drone's collision radius by default.
        """
        out: list[str] = []
        room = self.room
        if not self.waypoints:
            out.append("no waypoints")
        points = [("start", self.start[0], self.start[1])] + [
            (f"waypoint {i} {w}", w[0], w[1]) for i, w in enumerate(self.waypoints)
        ]
        for what, x, y in points:
            if not room.contains(x, y, margin):
                out.append(f"{what} is not inside the room (keeping {margin} m from the walls)")
        ids = [o.id for o in self.obstacles]
        if len(set(ids)) != len(ids):
            out.append(f"obstacle ids must be unique, got {ids}")
        for o in self.obstacles:
            if o.id < 0:
                out.append(f"obstacle {o.id}: id must be >= 0")
        fps = self.footprints()
        for o, fp in zip(self.obstacles, fps, strict=True):
            if not room.contains_footprint(fp):
                out.append(
                    f"obstacle {o.id} ({o.cls.name.lower()}) at ({o.x}, {o.y}) "
                    "is not inside the room"
                )
            if o.size[2] > room.height:
                out.append(f"obstacle {o.id} is taller than the room")
            for what, x, y in points:
                if fp.contains(x, y, margin):
                    out.append(f"{what} is inside obstacle {o.id} (or within {margin} m of it)")
        for i in range(len(fps)):
            for j in range(i + 1, len(fps)):
                if fps[i].overlaps(fps[j]):
                    out.append(
                        f"obstacles {self.obstacles[i].id} and {self.obstacles[j].id} overlap"
                    )
        dfps = self.distractor_footprints()
        for k, (b, fp) in enumerate(zip(self.distractors, dfps, strict=True)):
            what_b = f"distractor {k} at {b.center[:2]}"
            out += [f"{what_b}: {p}" for p in b.problems()]
            if not room.contains_footprint(fp):
                out.append(f"{what_b} is not inside the room")
            if b.bottom < -1e-6 or b.top > room.height + 1e-6:
                out.append(f"{what_b} is not between the floor and the ceiling")
            if b.obstacle_id is not None:
                out.append(f"{what_b} has an obstacle_id; clutter must have None")
            for o, ofp in zip(self.obstacles, fps, strict=True):
                if fp.overlaps(ofp):
                    out.append(f"{what_b} overlaps obstacle {o.id}")
            for what, x, y in points:
                if fp.contains(x, y, margin):
                    out.append(f"{what} is inside {what_b}")
            # The renderer orders solids by their footprints, which must not overlap.
            for m in range(k + 1, len(dfps)):
                if fp.overlaps(dfps[m]):
                    out.append(f"distractors {k} and {m} overlap")
        return out

    def validate(self, margin: float = DRONE_RADIUS) -> Scenario:
        """Raises ScenarioError listing every problem; returns self when sound."""
        problems = self.problems(margin)
        if problems:
            lines = "\n  - ".join(problems)
            raise ScenarioError(f"scenario {self.name!r} is not valid:\n  - {lines}")
        return self


# -- the paper's experiment ------------------------------------------------------------

PAPER_ROOM = Room(-1.5, 5.5, -2.5, 2.5, 2.5)
PAPER_A = (0.0, 0.0)  # m, the start (waypoint A)
PAPER_B = (4.0, 0.0)  # m, the goal (waypoint B)
PAPER_OBSTACLE_XY = (2.0, 0.0)  # m, 2 m from A, on the straight path


def paper_clutter(room: Room = PAPER_ROOM) -> list[Box]:
    """An office along the walls of `room`: desks, cabinets, shelves, a sofa, bins
    and a few other cardboard boxes (of other sizes: the detector's hard negatives).

    A fixed layout, written out rather than drawn from a generator, so the files
    in scenarios/ stay equal to what `paper_scenario` builds on any numpy.
    Positions are relative to the walls, so any room at least 6 x 4 m works.
    """
    x0, x1, y0, y1 = room.x_min, room.x_max, room.y_min, room.y_max
    gap = 0.02  # m, between a piece of furniture and its wall

    def at_left(depth: float) -> float:  # y of a piece against the y_max wall
        return y1 - gap - depth / 2

    def at_right(depth: float) -> float:  # ... against the y_min wall
        return y0 + gap + depth / 2

    # (centre x, centre y, size x, size y, size z, material, shade); z from the floor.
    rows: list[tuple[float, float, float, float, float, str, float]] = [
        # the wall on the drone's left (y_max): desks and a cabinet
        (x0 + 1.3, at_left(0.75), 1.6, 0.75, 0.74, "wood", 0.55),
        (x0 + 2.6, at_left(0.5), 0.45, 0.5, 1.1, "metal", 0.62),
        (x0 + 3.9, at_left(0.75), 1.6, 0.75, 0.74, "wood", 0.5),
        (x0 + 5.1, at_left(0.45), 0.4, 0.45, 0.45, "plastic", 0.3),
        (x0 + 5.8, at_left(0.38), 0.38, 0.38, 0.3, "cardboard", 0.5),
        # the wall on the drone's right (y_min): shelves, boxes, a sofa
        (x0 + 0.9, at_right(0.4), 1.2, 0.4, 1.9, "books", 0.45),
        (x0 + 2.0, at_right(0.6), 0.6, 0.6, 0.35, "cardboard", 0.6),
        (x0 + 2.75, at_right(0.35), 0.45, 0.35, 0.3, "cardboard", 0.48),
        (x0 + 4.3, at_right(0.85), 1.9, 0.85, 0.8, "fabric", 0.35),
        (x0 + 5.9, at_right(0.5), 0.8, 0.5, 1.2, "metal", 0.7),
        # the far wall (x_max): a cabinet and a plant stand; the near wall (x_min): a bin
        (x1 - gap - 0.25, y0 + 1.6, 0.5, 0.9, 1.5, "wood", 0.42),
        (x1 - gap - 0.2, y1 - 1.9, 0.4, 0.4, 0.9, "plastic", 0.7),
        (x0 + gap + 0.2, y1 - 1.5, 0.4, 0.4, 0.6, "plastic", 0.25),
        (x0 + gap + 0.3, y0 + 1.8, 0.6, 1.0, 0.75, "paint", 0.8),
    ]
    return [
        Box((round(cx, 3), round(cy, 3), round(sz / 2, 3)), (sx, sy, sz), 0.0, mat, shade)
        for cx, cy, sx, sy, sz, mat, shade in rows
    ]


def paper_scenario(cls: ObstacleClass = ObstacleClass.LARGE, seed: int = 0) -> Scenario:
    """The paper's field experiment (Section IV-C): from A = (0, 0) heading +x to
    B = (4, 0), one obstacle of `cls` centred 2 m from A squarely across the path,
    in an office-like room with clutter along the walls."""
    cls = ObstacleClass(cls)
    return Scenario(
        name=f"paper-{cls.name.lower()}",
        start=(*PAPER_A, 0.0),
        waypoints=(PAPER_B,),
        obstacles=(Obstacle(0, cls, *PAPER_OBSTACLE_XY, 0.0),),
        room=PAPER_ROOM,
        distractors=tuple(paper_clutter(PAPER_ROOM)),
        lighting=Lighting(),
        seed=seed,
    ).validate()


def slalom_scenario(seed: int = 0) -> Scenario:
    """Two obstacles on alternate sides of the line, two waypoints: a longer flight."""
    room = Room(-1.5, 7.5, -2.5, 2.5, 2.5)
    return Scenario(
        name="slalom",
        start=(0.0, 0.0, 0.0),
        waypoints=((3.0, 0.0), (6.0, 0.0)),
        obstacles=(
            Obstacle(0, ObstacleClass.SHORT, 1.5, 0.15, 0.0),
            Obstacle(1, ObstacleClass.COLUMN, 4.5, -0.15, 0.0),
        ),
        room=room,
        distractors=tuple(paper_clutter(room)),
        lighting=Lighting(ambient=0.5, key_dir=(-0.3, 0.4, 0.85), key_intensity=0.5),
        seed=seed,
    ).validate()


# -- files ---------------------------------------------------------------------------


def scenario_to_dict(sc: Scenario) -> dict[str, Any]:
    """The JSON-ready form of a scenario (what save_scenario writes)."""
    return {
        "format": _FORMAT,
        "version": _VERSION,
        "name": sc.name,
        "seed": sc.seed,
        "start": {"x": sc.start[0], "y": sc.start[1], "yaw_deg": sc.start[2]},
        "waypoints": [list(w) for w in sc.waypoints],
        "room": {
            "x_min": sc.room.x_min,
            "x_max": sc.room.x_max,
            "y_min": sc.room.y_min,
            "y_max": sc.room.y_max,
            "height": sc.room.height,
            "floor": sc.room.floor,
            "floor_shade": sc.room.floor_shade,
            "wall_shade": sc.room.wall_shade,
        },
        "lighting": {
            "ambient": sc.lighting.ambient,
            "key_dir": list(sc.lighting.key_dir),
            "key_intensity": sc.lighting.key_intensity,
            "exposure": sc.lighting.exposure,
        },
        "obstacles": [
            {
                "id": o.id,
                "class": o.cls.name.lower(),
                "x": o.x,
                "y": o.y,
                "yaw_deg": o.yaw_deg,
                "shade": o.shade,
            }
            for o in sc.obstacles
        ],
        "distractors": [
            {
                "center": list(b.center),
                "size": list(b.size),
                "yaw_deg": b.yaw_deg,
                "material": b.material,
                "shade": b.shade,
            }
            for b in sc.distractors
        ],
    }


def _class_of(value: Any) -> ObstacleClass:
    if isinstance(value, str):
        try:
            return ObstacleClass[value.upper()]
        except KeyError:
            raise ScenarioError(f"unknown obstacle class {value!r}") from None
    return ObstacleClass(int(value))


def scenario_from_dict(d: dict[str, Any]) -> Scenario:
    """Builds (without validating) the scenario a JSON file describes."""
    if d.get("format") != _FORMAT or d.get("version") != _VERSION:
        raise ScenarioError(
            f"not a {_FORMAT} version {_VERSION} file (format={d.get('format')!r}, "
            f"version={d.get('version')!r})"
        )
    try:
        start = d["start"]
        return Scenario(
            name=str(d["name"]),
            start=(start["x"], start["y"], start.get("yaw_deg", 0.0)),
            waypoints=d["waypoints"],
            obstacles=[
                Obstacle(
                    o["id"],
                    _class_of(o["class"]),
                    o["x"],
                    o["y"],
                    o.get("yaw_deg", 0.0),
                    o.get("shade", 0.55),
                )
                for o in d.get("obstacles", [])
            ],
            room=Room(**d["room"]),
            distractors=[
                Box(
                    b["center"],
                    b["size"],
                    b.get("yaw_deg", 0.0),
                    b.get("material", "cardboard"),
                    b.get("shade", 0.55),
                )
                for b in d.get("distractors", [])
            ],
            lighting=Lighting(**d.get("lighting", {})),
            seed=d.get("seed", 0),
        )
    except (KeyError, TypeError) as e:
        raise ScenarioError(f"malformed scenario file: {type(e).__name__}: {e}") from None


def _resolve(path_or_name: str | Path) -> Path:
    p = Path(path_or_name)
    if p.suffix == ".json" or p.parent != Path("."):
        return p
    return SCENARIO_DIR / f"{p.name}.json"


def load_scenario(path_or_name: str | Path) -> Scenario:
    """Loads and validates a scenario file; a bare name ("paper-short") means
    ocu/sim/scenarios/<name>.json. Files holding {"alias": name} are followed."""
    path = _resolve(path_or_name)
    for _ in range(_MAX_ALIAS_DEPTH):
        if not path.is_file():
            raise ScenarioError(f"no scenario file {path} (known: {', '.join(list_scenarios())})")
        d = json.loads(path.read_text())
        if "alias" not in d:
            return scenario_from_dict(d).validate()
        alias = Path(str(d["alias"]))
        # An alias names a sibling file: "paper-large" or "paper-large.json".
        path = path.parent / (alias.name if alias.suffix == ".json" else f"{alias.name}.json")
    raise ScenarioError(f"alias chain from {path_or_name} is longer than {_MAX_ALIAS_DEPTH}")


def save_scenario(sc: Scenario, path: str | Path) -> Path:
    """Validates and writes a scenario as JSON; returns the path written."""
    sc.validate()
    path = Path(path)
    path.write_text(_dumps(scenario_to_dict(sc)))
    return path


def _dumps(d: dict[str, Any]) -> str:
    """JSON with one top-level key per line and one obstacle or box per line:
    diffs of a scenario file then read like the change made."""
    lines = []
    for key, value in d.items():
        if isinstance(value, list) and value and isinstance(value[0], dict):
            items = ",\n".join(f"    {json.dumps(v)}" for v in value)
            lines.append(f"  {json.dumps(key)}: [\n{items}\n  ]")
        else:
            lines.append(f"  {json.dumps(key)}: {json.dumps(value)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def list_scenarios() -> list[str]:
    """Names of the scenario files shipped in ocu/sim/scenarios/."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.json"))


def builtin_scenarios() -> dict[str, Scenario]:
    """What each shipped file (other than aliases) must equal: name -> scenario."""
    out = {f"paper-{c.name.lower()}": paper_scenario(c) for c in OBSTACLE_CLASSES}
    out["slalom"] = slalom_scenario()
    return out


def write_builtin_scenarios(directory: str | Path = SCENARIO_DIR) -> list[Path]:
    """(Re)writes the shipped scenario files from the code that defines them."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = [save_scenario(sc, directory / f"{n}.json") for n, sc in builtin_scenarios().items()]
    alias = directory / "paper.json"
    alias.write_text(json.dumps({"alias": "paper-large"}, indent=2) + "\n")
    return [*paths, alias]
