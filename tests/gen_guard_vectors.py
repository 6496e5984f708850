#!/usr/bin/env python3
"""Writes tests/vectors/guard_vectors.json: worked vectors of the planner's
guard mode, computed by the float64 model in tests/guard_reference.py.

    python tests/gen_guard_vectors.py [out.json]

Each scenario is a configuration (the planner_config_t fields it changes from
planner_config_default, mode 1 included), a plan and a list of calls as the
state machine makes them: record_pose ("pose"), planner_observe ("observe",
t = capture_ms) and planner_tick ("tick", with every output expected).
Observations and ticks carry the expected status and, after an observation
(or a tick that expired a disc), the remembered discs in slot order.

Most scenarios are flown in closed loop: a drone follows the model's own
commands while a synthetic camera turns the obstacles into boxes from the
drone's pose at each frame's capture time. Everything is seeded, so the file
is reproducible (tests/test_guard.py checks it). A scenario is kept only if
float32 cannot take another decision than float64 (every decision's margin
at least MIN_MARGIN) and its outputs are well conditioned (inputs nudged by
NUDGE move no output by more than half the tolerance); the seeded
ones try the next seed otherwise.
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import math
import random
import struct
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.guard_reference import (
    CLASS_NONE,
    KEEPOUTS,
    MEMORY_SLOTS,
    MODE_GUARD,
    OK,
    GuardConfig,
    GuardPlanner,
    Output,
    u32,
    wrap_deg,
)

OUT = Path(__file__).resolve().parent / "vectors" / "guard_vectors.json"

# float32 has 24 bits (6e-8); the longest chain of float operations before a
# decision (pose interpolation, ranging, trigonometry, refinement, sweeps)
# loses well under 1e-5 of relative precision, so 1e-4 leaves a factor of 10.
MIN_MARGIN = 1e-4
# Conditioning: the inputs rounded to float32 as the C gets them, or nudged
# by float32's rounding (2^-24, relative) either way at random, may move an
# output by at most half the tolerance.
NUDGE = 2.0**-24
CONDITION_SHARE = 0.5
# The replay's tolerance (as the paper vectors'): rel 1e-3 or abs 1e-3.
REL_TOL = 1e-3
ABS_TOL = 1e-3
# Expected floats keep 6 significant digits, far below the tolerance.
DIGITS = 6
SEED_TRIES = 20

# The AI-deck's image, px.
IMG_W = 324.0
IMG_H = 244.0
# The synthetic camera: boxes on a quarter-pixel grid (exact in binary, so a
# centred box is centred in float32 too), obstacles seen within this range.
PX_GRID = 0.25
DETECT_MAX_M = 4.0
FLOAT_FIELDS = ("v_forward", "yaw_rate", "safety", "v_rep", "risk", "psi_r", "psi_rep")
INT_FIELDS = ("waypoint_index", "event", "done")


class Rejected(Exception):
    """A scenario whose decisions or outputs float32 may not reproduce."""


@dataclass(frozen=True)
class Obstacle:
    x: float
    y: float
    cls: int = 0


def sig(v: float, digits: int = DIGITS) -> float:
    if v == 0.0 or not math.isfinite(v):
        return v
    return float(f"{v:.{digits - 1}e}")


def grid(v: float, step: float) -> float:
    return round(v / step) * step


class Scenario:
    """Builds one scenario's calls while the reference runs them."""

    def __init__(
        self,
        name: str,
        waypoints: list[tuple[float, float]],
        config: dict[str, Any] | None = None,
        *,
        exact_ties: bool = False,
        t0: int = 1000,
        seed: int = 0,
        must: tuple[str, ...] = (),
    ) -> None:
        self.name = name
        self.must = set(must)  # behaviours it is for: a seed that misses one is dropped
        self.config = {"mode": MODE_GUARD, **(config or {})}
        if waypoints and "target_radius" not in self.config:
            # Near the target its bearing moves as 1 / distance: a waypoint
            # reached at 0.1 m amplifies float32's rounding of the pose 10
            # times in the yaw rate, right up to the tolerance.
            self.config["target_radius"] = 0.3
        self.waypoints = waypoints
        self.exact_ties = exact_ties
        self.ref = GuardPlanner(GuardConfig().with_overrides(self.config), exact_ties)
        if waypoints:
            assert self.ref.set_waypoints(waypoints) == OK
        self.calls: list[dict[str, Any]] = []
        self.t = u32(t0)
        self.rng = random.Random(seed)
        self.trail: list[tuple[int, float, float, float]] = []  # the true poses
        self.drone = (0.0, 0.0, 0.0)

    # ---- the calls ---------------------------------------------------------------

    def pose(self, t: int, x: float, y: float, yaw: float) -> None:
        self.ref.record_pose(t, x, y, yaw)
        self.calls.append({"op": "pose", "t": u32(t), "args": [x, y, yaw]})

    def observe(
        self,
        t: int,
        cls: int,
        box: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
        img: tuple[float, float] = (IMG_W, IMG_H),
        score: float = 0.9,  # a confident detection (1.0, nudged, would leave [0, 1])
    ) -> int:
        rc = self.ref.observe(cls, *box, *img, score, t)
        self.calls.append(
            {
                "op": "observe",
                "t": u32(t),
                "cls": cls,
                "args": [*box, *img, score],
                "rc": rc,
                "discs": self._discs(),
            }
        )
        return rc

    def tick(self, t: int, x: float, y: float, yaw: float) -> Output:
        before = self.ref.active_discs()
        rc, out = self.ref.tick(t, x, y, yaw)
        call: dict[str, Any] = {
            "op": "tick",
            "t": u32(t),
            "args": [x, y, yaw],
            "rc": rc,
            "expect": expect(out),
        }
        if self.ref.active_discs() != before:
            call["discs"] = self._discs()
        self.calls.append(call)
        return out

    def _discs(self) -> list[list[float]]:
        return [[sig(v) for v in d] for d in self.ref.active_discs()]

    # ---- a synthetic camera and a drone that follows the commands -------------------

    def true_pose(self, t: int) -> tuple[float, float, float]:
        """The drone's pose at t, linear between the flown ticks."""
        trail = self.trail
        if not trail or _before(t, trail[0][0]):
            return trail[0][1:] if trail else (0.0, 0.0, 0.0)
        for (t0, *p0), (t1, *p1) in itertools.pairwise(trail):
            if not _before(t, t0) and _before(t, t1):
                f = u32(t - t0) / u32(t1 - t0)
                yaw = wrap_deg(p0[2] + f * wrap_deg(p1[2] - p0[2]))
                return (p0[0] + f * (p1[0] - p0[0]), p0[1] + f * (p1[1] - p0[1]), yaw)
        return tuple(trail[-1][1:])

    def camera(
        self,
        obstacles: list[Obstacle],
        pose: tuple[float, float, float],
        noise_px: float = 0.0,
        detect_max_m: float = DETECT_MAX_M,
    ) -> tuple[int, tuple[float, float, float, float]]:
        """The best box of a frame from pose: the nearest obstacle in view,
        a pinhole's box of it as planner.h's model has it (its nearest edge
        (width + depth) / pi short of its centre, sized by its depth along
        the camera's axis)."""
        cfg = self.ref.cfg
        x, y, yaw = pose
        best = None
        for ob in obstacles:
            dist = math.hypot(ob.x - x, ob.y - y)
            rng = dist - (cfg.class_width[ob.cls] + cfg.class_depth[ob.cls]) / math.pi
            bearing = wrap_deg(math.degrees(math.atan2(ob.y - y, ob.x - x)) - yaw)
            if rng < 0.2 or rng > detect_max_m or abs(bearing) > 75.0:
                continue
            depth = rng * math.cos(math.radians(bearing))
            mid = 0.5 * IMG_W - cfg.focal_px * math.tan(math.radians(bearing))
            half_w = 0.5 * cfg.focal_px * cfg.class_width[ob.cls] / depth
            half_h = 0.5 * cfg.focal_px * cfg.class_height[ob.cls] / depth
            mid_v = 0.5 * IMG_H + 0.4 * half_h  # on the floor, below the horizon
            edges = [mid - half_w, mid_v - half_h, mid + half_w, mid_v + half_h]
            if noise_px > 0.0:
                edges = [e + self.rng.uniform(-noise_px, noise_px) for e in edges]
            xm, ym = max(edges[0], 0.0), max(edges[1], 0.0)
            xM, yM = min(edges[2], IMG_W), min(edges[3], IMG_H)
            if xM - xm < 2.0 or yM - ym < 2.0:
                continue
            box = tuple(grid(v, PX_GRID) for v in (xm, ym, xM, yM))
            if best is None or rng < best[0]:
                best = (rng, ob.cls, box)
        if best is None:
            return CLASS_NONE, (0.0, 0.0, 0.0, 0.0)
        return best[1], best[2]

    def fly(
        self,
        ticks: int,
        obstacles: list[Obstacle],
        start: tuple[float, float, float] | None = None,
        *,
        tick_ms: int = 100,
        frame_every: int = 2,
        latency_ms: int = 120,
        noise_px: float = 0.0,
        detect_max_m: float = DETECT_MAX_M,
        ticks_after_done: int = 0,
    ) -> None:
        """Closed loop: pose, frame (from the pose at its capture), tick, move.
        A first flight starts from a drone that has hovered there for
        latency_ms: its history holds the pose at the first frame's capture."""
        if start is not None:
            self.drone = start
        x, y, yaw = self.drone
        if not self.trail and latency_ms > 0:
            hovered = u32(self.t - latency_ms)
            self.trail.append((hovered, x, y, yaw))
            self.pose(hovered, x, y, yaw)
        for k in range(ticks):
            t = self.t
            self.trail.append((t, x, y, yaw))
            self.pose(t, x, y, yaw)
            if k % frame_every == 0:
                capture = u32(t - latency_ms)
                cls, box = self.camera(obstacles, self.true_pose(capture), noise_px, detect_max_m)
                self.observe(capture, cls, box)
            out = self.tick(t, x, y, yaw)
            dt = tick_ms / 1000.0
            x = round(x + out.v_forward * math.cos(math.radians(yaw)) * dt, 4)
            y = round(y + out.v_forward * math.sin(math.radians(yaw)) * dt, 4)
            yaw = round(wrap_deg(yaw + out.yaw_rate * dt), 3)
            self.t = u32(t + tick_ms)
            if out.done:
                if ticks_after_done == 0:
                    break
                ticks_after_done -= 1
        self.drone = (x, y, yaw)

    # ---- the result ----------------------------------------------------------------

    def finish(self) -> dict[str, Any]:
        m = self.ref.margins
        if m.smallest < MIN_MARGIN:
            raise Rejected(f"{self.name}: margin {m.smallest:.2e} at {m.where}")
        missing = self.must - self.ref.covers
        if missing:
            raise Rejected(f"{self.name}: does not show {sorted(missing)}")
        check_conditioning(self)
        return {
            "name": self.name,
            "config": self.config,
            "waypoints": [c for p in self.waypoints for c in p],
            "margin": sig(m.smallest, 3),
            "covers": sorted(self.ref.covers),
            "calls": self.calls,
        }


def _before(a: int, b: int) -> bool:
    """a earlier than b on the wrapping millisecond clock."""
    d = u32(a - b)
    return d >= 1 << 31


def expect(out: Output) -> dict[str, Any]:
    d = asdict(out)
    return {k: (sig(d[k]) if k in FLOAT_FIELDS else d[k]) for k in FLOAT_FIELDS + INT_FIELDS}


def to_float32(v: float) -> float:
    return struct.unpack("<f", struct.pack("<f", v))[0] if math.isfinite(v) else v


def replay(sc: Scenario, change=None) -> list[Any]:
    """The scenario's calls through a fresh model, every input float
    optionally changed by change(v)."""
    n = change or (lambda v: v)
    ref = GuardPlanner(GuardConfig().with_overrides(sc.config), sc.exact_ties)
    if sc.waypoints:
        ref.set_waypoints([(n(x), n(y)) for x, y in sc.waypoints])
    results: list[Any] = []
    for call in sc.calls:
        args = [n(a) for a in call["args"]]
        if call["op"] == "pose":
            ref.record_pose(call["t"], *args)
        elif call["op"] == "observe":
            results.append((ref.observe(call["cls"], *args, call["t"]), ref.active_discs()))
        else:
            results.append((*ref.tick(call["t"], *args), ref.active_discs()))
    return results


def nudger(seed: int):
    rng = random.Random(seed)
    return lambda v: v * (1.0 + rng.choice((-NUDGE, NUDGE)))


def _close(a: float, b: float, share: float) -> bool:
    return abs(a - b) <= share * (ABS_TOL + REL_TOL * abs(b))


def check_conditioning(sc: Scenario) -> None:
    """Inputs as float32 has them, or nudged, move no output by more than
    CONDITION_SHARE of the tolerance."""
    nominal = replay(sc)
    for change in (to_float32, nudger(1), nudger(2)):
        nudged = replay(sc, change)
        for i, (a, b) in enumerate(zip(nominal, nudged, strict=True)):
            if a[0] != b[0] or len(a[-1]) != len(b[-1]):
                raise Rejected(f"{sc.name}: result {i} decided differently when nudged")
            values_a = [v for d in a[-1] for v in d]
            values_b = [v for d in b[-1] for v in d]
            if len(a) == 3:
                values_a += [getattr(a[1], f) for f in FLOAT_FIELDS]
                values_b += [getattr(b[1], f) for f in FLOAT_FIELDS]
                if any(getattr(a[1], f) != getattr(b[1], f) for f in INT_FIELDS):
                    raise Rejected(f"{sc.name}: result {i} event or index differs when nudged")
            for va, vb in zip(values_a, values_b, strict=True):
                if not _close(vb, va, CONDITION_SHARE):
                    raise Rejected(f"{sc.name}: result {i} ill-conditioned ({va} vs {vb})")


# ---- the scenarios ---------------------------------------------------------------------


def hold(sc: Scenario, x: float, y: float, yaw: float, ticks: int, tick_ms: int = 100) -> None:
    """Poses and ticks at a fixed pose (a hovering drone)."""
    for _ in range(ticks):
        sc.pose(sc.t, x, y, yaw)
        sc.tick(sc.t, x, y, yaw)
        sc.t = u32(sc.t + tick_ms)


def see_from_the_origin(sc: Scenario, cls: int, boxes, frames: int = 1) -> None:
    """A drone hovering at the origin since before the first capture sees
    each box in turn, frames times, then holds for two ticks."""
    sc.pose(u32(sc.t - 50), 0.0, 0.0, 0.0)
    for box in boxes:
        for _ in range(frames):
            see(sc, cls, box, (0.0, 0.0, 0.0))
        hold(sc, 0.0, 0.0, 0.0, 2)


def see(sc: Scenario, cls: int, box, pose, lag_ms=50, score=0.9) -> None:
    """One control tick at a fixed pose with a frame's box, captured lag_ms
    before."""
    sc.pose(sc.t, *pose)
    sc.observe(u32(sc.t - lag_ms), cls, box, score=score)
    sc.tick(sc.t, *pose)
    sc.t = u32(sc.t + 100)


def look(
    sc: Scenario, obstacles: list[Obstacle], pose, noise_px=0.0, lag_ms=50, score=0.9, label=None
) -> None:
    """One control tick at a fixed pose with a frame of the obstacles (its
    box scored score, and called label when given, as a detector may call
    it another class); a first look finds the drone there since the frame's
    capture."""
    if not sc.ref.history:
        sc.pose(u32(sc.t - lag_ms), *pose)
    cls, box = sc.camera(obstacles, pose, noise_px)
    see(sc, cls if label is None else label, box, pose, lag_ms, score)


def head_on_far(seed: int) -> Scenario:
    """A cube 2.5 m ahead, a little left of the line: seen from afar, passed
    on the right, the side released once the target is clear. The clock wraps
    during the flight."""
    sc = Scenario(
        "head_on_far",
        [(4.5, 0.0)],
        t0=0xFFFFFFFF - 2500,
        seed=seed,
        must=("range_from_height", "side_chosen_right", "side_released", "final_reached"),
    )
    sc.fly(70, [Obstacle(2.5, 0.1)], (0.0, 0.0, 0.0), noise_px=1.0)
    return sc


def head_on_tie(seed: int) -> Scenario:
    """Everything on the x axis, boxes centred exactly: the sweeps tie and
    the tie goes left."""
    sc = Scenario(
        "head_on_tie",
        [(4.0, 0.0)],
        exact_ties=True,
        seed=seed,
        must=("side_tie_goes_left", "final_reached"),
    )
    sc.fly(60, [Obstacle(2.2, 0.0)], (0.0, 0.0, 0.0), latency_ms=0)
    return sc


def head_on_near(seed: int) -> Scenario:
    """The cube is first detected at 1 m: a hard turn, the speed capped by
    the free run."""
    sc = Scenario(
        "head_on_near",
        [(3.5, 0.2)],
        seed=seed,
        must=("speed_capped_by_free_run", "final_reached"),
    )
    sc.fly(55, [Obstacle(1.8, 0.1)], (0.0, 0.0, 0.0), noise_px=1.0, detect_max_m=1.0, latency_ms=80)
    return sc


def cut_by_edge(side: int, seed: int) -> Scenario:
    """A cube close at 40 deg to one side: its box is cut by that image edge,
    the range comes from its height and its centre from the visible edge.
    Turning towards it, it comes into view whole."""
    name = "cut_by_left_edge" if side > 0 else "cut_by_right_edge"
    sc = Scenario(name, [(3.0, 0.0)], seed=seed, must=(name, "range_from_height", "refined"))
    ob = Obstacle(1.0, side * 0.85)
    for _ in range(4):
        look(sc, [ob], (0.0, 0.0, 0.0), 0.5, lag_ms=60)
    sc.fly(16, [ob], (0.0, 0.0, 0.0), noise_px=0.5)
    return sc


def tall_column(seed: int) -> Scenario:
    """A column close ahead is taller than the view: its range comes from
    its width."""
    sc = Scenario("tall_column", [(3.0, 0.0)], seed=seed, must=("range_from_width",))
    column = Obstacle(1.2, -0.15, 3)
    for _ in range(3):
        look(sc, [column], (0.0, 0.0, 0.0), 0.5)
    hold(sc, 0.0, 0.0, 0.0, 2)
    return sc


def near_side(seed: int) -> Scenario:
    """A cube close ahead and to the right, its box cut by the image's bottom
    and so ranged by its width: with its right side 5 px short of the border
    it may be cut there too, and places nothing; 20 px short, it places the
    disc, which the drone then steers round."""
    sc = Scenario(
        "near_side",
        [(3.0, 0.0)],
        seed=seed,
        must=("near_side_ranges_nothing", "cut_box_places_nothing", "range_from_width"),
    )
    see_from_the_origin(sc, 0, [(233.0, 60.0, 319.0, 244.0), (218.0, 60.0, 304.0, 244.0)], 2)
    return sc


def sliver(seed: int) -> Scenario:
    """A cube ahead seen first as a sliver in full view (8 px wide, 50 px
    tall: a cube's narrowest side makes 50 px at that depth), the rest of it
    hidden as behind another obstacle: it places nothing. Then whole, which
    places the disc, and as a sliver again, which keeps the disc alive
    where it is."""
    sc = Scenario(
        "sliver",
        [(4.0, 0.0)],
        seed=seed,
        must=("sliver_ranges_nothing", "cut_box_places_nothing", "cut_box_keeps_disc"),
    )
    slivers = [(148.0, 97.0, 156.0, 147.0), (160.0, 97.0, 168.0, 147.0)]
    see_from_the_origin(sc, 0, [slivers[0], (127.0, 97.0, 177.0, 147.0), slivers[1]])
    return sc


def placed_twice(seed: int) -> Scenario:
    """A large box first ranged too far, then seen 0.5 m nearer: too far
    apart to refine the first disc, the new one holds the first's centre
    inside its radius, and the first is dropped."""
    sc = Scenario("placed_twice", [(4.0, 0.0)], seed=seed, must=("duplicate_dropped",))
    look(sc, [Obstacle(1.9, 0.1, 2)], (0.0, 0.0, 0.0))
    look(sc, [Obstacle(1.9, 0.1, 2)], (0.0, 0.0, 0.0))
    look(sc, [Obstacle(1.39, 0.08, 2)], (0.0, 0.0, 0.0))
    hold(sc, 0.0, 0.0, 0.0, 2)
    return sc


def wide_boxes(seed: int) -> Scenario:
    """A large face-on ahead: its disc is pulled in to hold the box's two
    front corners. Then one box over two cubes side by side, called a large
    (a detector does): too wide for one large, it is placed as before."""
    sc = Scenario(
        "wide_boxes",
        [(4.0, 0.0)],
        seed=seed,
        must=("front_corners_held", "two_side_by_side", "another_disc"),
    )
    for _ in range(3):
        look(sc, [Obstacle(1.6, 0.15, 2)], (0.0, 0.0, 0.0), 0.5)
    pose = (0.0, 0.0, 0.0)
    _, left = sc.camera([Obstacle(3.0, 0.8)], pose, 0.5)
    _, right = sc.camera([Obstacle(3.0, -0.3)], pose, 0.5)
    see(sc, 2, (*map(min, left[:2], right[:2]), *map(max, left[2:], right[2:])), pose)
    hold(sc, *pose, 2)
    return sc


def box_fills_view(cls: int, seed: int) -> Scenario:
    """A large box (or a tall column) filling the view: the drone is inside
    the inflated disc, so it turns away; the column's drone, deeper inside,
    turns in place towards the free side."""
    name = "box_fills_view" if cls == 2 else "column_fills_view"
    must = ("range_from_height",) if cls == 2 else ("range_smaller_of_both", "turn_in_place")
    sc = Scenario(name, [(3.0, 0.4)], seed=seed, must=("box_fills_view", "inside_inflated", *must))
    sc.fly(22, [Obstacle(1.0 if cls == 2 else 0.56, 0.0, cls)], (0.0, 0.0, 0.0), noise_px=0.5)
    return sc


def latency(seed: int) -> Scenario:
    """A drone flying a curve at 1 m/s records a pose every 20 ms (one in two
    is kept); frames are placed from the pose at their capture, 130 ms
    before, between two records. Also: a frame before any pose, one older
    than the whole history (the oldest pose) and one captured now."""
    sc = Scenario(
        "latency",
        [(6.0, 3.0)],
        seed=seed,
        must=(
            "observe_without_pose",
            "pose_dropped",
            "pose_interpolated",
            "pose_oldest",
            "pose_newest",
        ),
    )
    obstacles = [Obstacle(2.5, 1.2), Obstacle(3.0, -0.6, 1)]
    sc.observe(sc.t, 0, (100.0, 80.0, 140.0, 120.0))  # no pose yet
    x, y, yaw = 0.0, 0.0, 10.0
    for k in range(40):
        t = sc.t
        sc.trail.append((t, x, y, yaw))
        sc.pose(t, x, y, yaw)
        if k % 5 == 4:
            lag = (130, 130, 900, 0)[(k // 5) % 4]
            capture = u32(t - lag)
            cls, box = sc.camera(obstacles, sc.true_pose(capture), 0.5)
            sc.observe(capture, cls, box)
        if k % 2 == 1:
            sc.tick(t, x, y, yaw)
        x = round(x + 0.02 * math.cos(math.radians(yaw)), 4)
        y = round(y + 0.02 * math.sin(math.radians(yaw)), 4)
        yaw = round(yaw + 0.4, 3)
        sc.t = u32(t + 20)
    return sc


def yaw_wrap(seed: int) -> Scenario:
    """Flying towards -x while yawing across +-180 deg: the pose history
    interpolates the short way round."""
    sc = Scenario("yaw_wrap", [(-5.0, 0.3)], seed=seed, must=("pose_interpolated", "blocked"))
    sc.fly(34, [Obstacle(-2.6, 0.5)], (0.0, 0.0, 176.0), latency_ms=150, noise_px=0.5)
    return sc


def association(seed: int) -> Scenario:
    """The same cube seen again and again with jittered boxes is one disc,
    refined; other obstacles are other discs; one more than the memory holds
    replaces the one seen least recently."""
    sc = Scenario(
        "association",
        [(4.0, 0.0)],
        seed=seed,
        must=("refined", "another_disc", "replaced_least_recent"),
    )
    same = Obstacle(2.0, 0.3)
    for _ in range(5):
        look(sc, [same], (0.0, 0.0, 0.0), 3.0)
    # Fanned out across the view, each 1 m nearer or farther than the last.
    others = []
    for k in range(MEMORY_SLOTS):
        bearing = math.radians(-36.0 + 72.0 * k / (MEMORY_SLOTS - 1))
        dist = (1.4, 2.4, 3.4)[k % 3]
        others.append(Obstacle(dist * math.cos(bearing), dist * math.sin(bearing), k % 4))
    for ob in others:
        for _ in range(2):
            look(sc, [ob], (0.0, 0.0, 0.0), 1.0)
    return sc


def kept_class(seed: int) -> Scenario:
    """A large box close on the left, cut by the image edge, is then called a
    cube (as a detector does): a cut box does not set the class, so the disc
    keeps the large class, and the cube's boxes are placed as the large box's."""
    sc = Scenario("kept_class", [(3.0, 0.0)], seed=seed, must=("kept_class",))
    large = Obstacle(0.95, 0.8, 2)
    pose = (0.0, 0.0, 0.0)
    for k in range(6):
        _, box = sc.camera([large], pose, 0.5)
        see(sc, 2 if k < 2 else 0, box, pose)
    return sc


def class_by_score(seed: int) -> Scenario:
    """A cube in full view, called a cube (0.7), then a large (0.9: its box
    is that of a large seen end-on), then a cube again (0.8): the disc takes
    the class of its most confident box, the large, and keeps it."""
    sc = Scenario(
        "class_by_score", [(4.0, 1.5)], seed=seed, must=("class_set_by_better_box", "kept_class")
    )
    cube = Obstacle(2.2, -0.1, 0)
    for label, score in ((0, 0.7), (0, 0.7), (2, 0.9), (0, 0.8), (0, 0.8)):
        look(sc, [cube], (0.0, 0.0, 0.0), 0.5, score=score, label=label)
    hold(sc, 0.0, 0.0, 0.0, 2)
    return sc


def nearer_kept(seed: int) -> Scenario:
    """A large close ahead, then a cube seen 0.54 m from its disc's centre, farther off:
    beyond the association gate, inside the large's radius, so one obstacle
    placed twice; the nearer disc, the large's, stays and the new one goes."""
    sc = Scenario("nearer_kept", [(4.0, 0.0)], seed=seed, must=("nearer_duplicate_kept",))
    large = Obstacle(1.3, 0.15, 2)
    for _ in range(2):
        look(sc, [large], (0.0, 0.0, 0.0))
    d = sc.ref.active_discs()[0]
    behind = Obstacle(d[0] + 0.54 * math.cos(1.2), d[1] + 0.54 * math.sin(1.2), 0)
    look(sc, [behind], (0.0, 0.0, 0.0))
    hold(sc, 0.0, 0.0, 0.0, 2)
    return sc


def weak_box(seed: int) -> Scenario:
    """Boxes scoring under new_score (0.6) place nothing: the drone flies on
    straight. A strong one places the disc; weak ones then refine it and keep
    it alive, so it is still avoided."""
    sc = Scenario("weak_box", [(4.0, 0.0)], seed=seed, must=("weak_box_places_nothing", "refined"))
    ob = Obstacle(2.6, 0.1)
    for k in range(12):
        look(sc, [ob], (0.02 * k, 0.0, 0.0), 0.5, score=0.9 if k == 4 else 0.3)
    return sc


def second_obstacle(seed: int) -> Scenario:
    """Two obstacles offset either side of the line: both are remembered and
    steered round."""
    sc = Scenario(
        "second_obstacle", [(5.0, 0.0)], seed=seed, must=("another_disc", "final_reached")
    )
    sc.fly(70, [Obstacle(1.8, -0.25), Obstacle(3.4, 0.35, 1)], (0.0, 0.0, 0.0), noise_px=1.0)
    return sc


def memory_expiry(seed: int) -> Scenario:
    """A cube seen, then the drone turns away from it: the empty frames do
    not see it, and it is forgotten memory_ms after it was last seen."""
    sc = Scenario(
        "memory_expiry",
        [(0.0, 3.0)],
        {"memory_ms": 1200},
        seed=seed,
        must=("expired", "empty_frame_out_of_view"),
    )
    ob = Obstacle(1.5, 0.8)
    for _ in range(3):
        look(sc, [ob], (0.0, 0.0, 0.0), 0.5, lag_ms=40)
    for _ in range(14):
        look(sc, [], (0.0, 0.0, -80.0), lag_ms=40)
    return sc


def forget_in_view(seed: int) -> Scenario:
    """A false alarm ahead: frames with no obstacle while its disc stands well
    inside the view drop it after forget_frames of them. A disc at the edge of
    the view, or too near, is not counted; a box elsewhere resets nothing of
    the others."""
    sc = Scenario(
        "forget_in_view",
        [(4.0, 0.0)],
        {"forget_frames": 3},
        exact_ties=True,
        seed=seed,
        must=("miss_in_view", "forgotten_in_view", "empty_frame_out_of_view"),
    )
    ghost = Obstacle(2.0, 0.05)
    edge = Obstacle(1.4, 1.05)  # about 37 deg left: inside the view, not well inside
    look(sc, [ghost], (0.0, 0.0, 0.0), lag_ms=30)
    look(sc, [edge], (0.0, 0.0, 0.0), lag_ms=30)
    look(sc, [], (0.0, 0.0, 0.0), lag_ms=30)
    # A box of something else far right: says nothing of the ghost.
    sc.pose(sc.t, 0.0, 0.0, 0.0)
    sc.observe(u32(sc.t - 30), 0, (300.0, 110.0, 310.0, 121.0))
    sc.tick(sc.t, 0.0, 0.0, 0.0)
    sc.t = u32(sc.t + 100)
    for _ in range(3):
        look(sc, [], (0.0, 0.0, 0.0), lag_ms=30)
    # Too near to count: 0.2 m from its surface.
    look(sc, [], (0.75, 0.8, 60.0), lag_ms=30)
    return sc


def side_jitter(seed: int) -> Scenario:
    """Hovering before a cube on the line, seen with 4 px of jitter: its disc
    crosses the line from frame to frame, and the side chosen first is held;
    then flown past, the side is released release_ms after the target's
    bearing is clear."""
    sc = Scenario(
        "side_commitment_jitter",
        [(4.5, 0.0)],
        seed=seed,
        must=("side_held_against_smaller_sweep", "side_released", "final_reached"),
    )
    ob = Obstacle(2.4, 0.0)
    for _ in range(8):
        look(sc, [ob], (0.0, 0.0, 0.0), 4.0)
    sc.fly(60, [ob], (0.0, 0.0, 0.0), noise_px=4.0)
    return sc


def side_switch(seed: int) -> Scenario:
    """Committed left of a cube, the drone learns of a large box close on its
    left: the left now needs more than 90 deg more sweep than the right, and
    the side switches."""
    sc = Scenario("side_switch", [(3.0, 0.0)], seed=seed, must=("side_switched",))
    cube, large = Obstacle(1.6, -0.12), Obstacle(0.1, 0.9, 2)
    look(sc, [cube], (0.0, 0.0, 0.0), lag_ms=40)
    look(sc, [large], (0.0, 0.0, 75.0), lag_ms=40)
    sc.fly(8, [cube, large], (0.0, 0.0, 75.0))
    return sc


def hemmed_in(seed: int) -> Scenario:
    """Four large boxes round the drone, seen one per frame as it turns: no
    heading is free on either side, and the drone backs away from the
    nearest."""
    sc = Scenario("hemmed_in", [(3.0, 0.5)], seed=seed, must=("hemmed_in_backs_away",))
    boxes = [
        Obstacle(1.0, 0.1, 2),
        Obstacle(-0.1, 1.05, 2),
        Obstacle(-1.1, 0.0, 2),
        Obstacle(0.05, -0.95, 2),
    ]
    for ob, yaw in zip(boxes, (0.0, 90.0, 180.0, -70.0), strict=True):
        look(sc, [ob], (0.0, 0.0, yaw), 0.5, lag_ms=0)
    sc.fly(6, boxes, (0.0, 0.0, -75.0))
    return sc


def gate(seed: int) -> Scenario:
    """A cube beyond the first waypoint is ignored (no steering) until the
    drone heads for the waypoint behind it."""
    sc = Scenario(
        "gate",
        [(1.8, 0.0), (4.5, 0.1)],
        seed=seed,
        must=("gated_beyond_target", "waypoint_reached", "blocked", "final_reached"),
    )
    sc.fly(70, [Obstacle(3.2, -0.05)], (0.0, 0.0, 0.0), noise_px=1.0)
    return sc


def target_behind(seed: int) -> Scenario:
    """A waypoint 0.45 m behind a cube's centre, inside its inflated disc:
    the disc shrinks to 5 cm short of it and the waypoint is reached. The
    next waypoint lies on the next cube: that cube is not avoided at all."""
    sc = Scenario(
        "target_behind_obstacle",
        [(2.45, 0.05), (3.3, 1.0)],
        seed=seed,
        must=("target_inside_shrinks", "target_on_disc", "final_reached"),
    )
    sc.fly(
        60,
        [Obstacle(2.0, 0.0), Obstacle(3.32, 1.0)],
        (0.0, 0.0, 0.0),
        noise_px=0.5,
        detect_max_m=2.5,
    )
    return sc


def waypoints_then_done(seed: int) -> Scenario:
    """Three waypoints and no obstacle: reached, reached, final, then zeros."""
    sc = Scenario(
        "waypoints",
        [(1.0, 0.0), (1.0, 1.0), (0.2, 1.2)],
        {"v_max": 1.5},
        seed=seed,
        must=("waypoint_reached", "final_reached", "tick_done"),
    )
    sc.fly(60, [], (0.0, 0.0, 0.0), ticks_after_done=2)
    return sc


def no_plan(seed: int) -> Scenario:
    """No plan: ticks output zeros; observations are still remembered."""
    sc = Scenario("no_plan", [], seed=seed, must=("tick_without_plan", "new_disc"))
    look(sc, [Obstacle(1.5, 0.0)], (0.0, 0.0, 0.0), lag_ms=0)
    hold(sc, 0.0, 0.0, 0.0, 2)
    return sc


def invalid_inputs(seed: int) -> Scenario:
    """Every kind of invalid call returns an error (or, for a pose, is
    ignored) and changes nothing: the valid calls around them see the same
    state."""
    sc = Scenario(
        "invalid_inputs",
        [(3.0, 0.5)],
        seed=seed,
        must=("observe_invalid", "pose_ignored_invalid", "tick_invalid"),
    )
    nan, inf = math.nan, math.inf
    ob = Obstacle(1.8, 0.2)
    look(sc, [ob], (0.0, 0.0, 0.0), lag_ms=20)
    _, box = sc.camera([ob], (0.0, 0.0, 0.0))
    bad = [
        (4, box, (IMG_W, IMG_H)),
        (-1, box, (IMG_W, IMG_H)),
        (254, box, (IMG_W, IMG_H)),
        (0, (nan, box[1], box[2], box[3]), (IMG_W, IMG_H)),
        (0, (box[0], box[1], inf, box[3]), (IMG_W, IMG_H)),
        (0, (box[2], box[1], box[0], box[3]), (IMG_W, IMG_H)),  # xM < xm
        (0, (box[0], box[3], box[2], box[1]), (IMG_W, IMG_H)),  # yM < ym
        (0, box, (0.0, IMG_H)),
        (0, box, (0.5, IMG_H)),  # under a pixel
        (0, box, (IMG_W, -1.0)),
        (0, box, (nan, IMG_H)),
        (0, box, (IMG_W, inf)),
    ]
    for cls_bad, box_bad, img in bad:
        sc.observe(u32(sc.t - 20), cls_bad, box_bad, img)
    for score in (nan, -0.01, 1.01, inf):
        sc.observe(u32(sc.t - 20), 0, box, (IMG_W, IMG_H), score)
    # An empty frame without an image size: nothing can be said of the view.
    sc.observe(u32(sc.t - 20), CLASS_NONE, (0.0, 0.0, 0.0, 0.0), (nan, nan))
    sc.observe(u32(sc.t - 20), CLASS_NONE, (0.0, 0.0, 0.0, 0.0), (0.0, IMG_H))
    # Non-finite poses: record_pose ignores them, tick refuses them.
    for pose in ((nan, 0.0, 0.0), (0.0, inf, 0.0), (0.0, 0.0, -inf)):
        sc.pose(sc.t, *pose)
        sc.tick(sc.t, *pose)
    sc.tick(sc.t, 0.3, 0.0, 5.0)
    sc.t = u32(sc.t + 100)
    look(sc, [ob], (0.3, 0.0, 5.0), lag_ms=20)
    return sc


def fence_side(seed: int) -> Scenario:
    """A cube a little right of the line, the fence close on the left: the
    drone starts past the cube on the left, the smaller sweep, and the wall's
    blocked headings widen as it nears the wall, until its side switches and
    it passes right."""
    fence = {"fence_x_min": -1.0, "fence_x_max": 6.0, "fence_y_min": -2.0, "fence_y_max": 0.45}
    sc = Scenario(
        "fence_side",
        [(4.0, 0.0)],
        fence,
        seed=seed,
        must=("fence_blocks", "final_reached"),
    )
    sc.fly(120, [Obstacle(2.0, -0.08)], (0.0, 0.0, 0.0), noise_px=0.5)
    return sc


def fence_stop(seed: int) -> Scenario:
    """Turned towards a wall 0.3 m away with the target along it: the speed
    is capped to stop short of the wall, and the drone turns along it. A
    waypoint outside the area leaves the fence out of that leg."""
    fence = {"fence_x_min": -1.0, "fence_x_max": 3.0, "fence_y_min": -1.0, "fence_y_max": 1.0}
    sc = Scenario(
        "fence_stop",
        [(2.0, 0.9), (3.5, 0.9)],
        fence,
        seed=seed,
        must=("speed_capped_by_fence", "waypoint_reached", "fence_off_target_outside"),
    )
    sc.fly(50, [], (0.0, 0.7, 80.0))
    return sc


def keepouts(*boxes: tuple[float, float, float, float]) -> list[float]:
    """planner_config_t.keepout with these boxes first, the rest unused."""
    flat = [v for b in boxes for v in b]
    return flat + [0.0] * (4 * KEEPOUTS - len(flat))


def keepout_detour(seed: int) -> Scenario:
    """A desk across the line, a little more to the right, a cube standing
    on it (seen, but wholly inside the keep-out: not remembered) and another
    beyond it: the drone sweeps past the desk's half-plane and reaches the
    target. A second box, never near, stays out."""
    sc = Scenario(
        "keepout_detour",
        [(4.0, 0.3)],
        {"keepout": keepouts((1.2, 2.4, -0.9, 0.4), (-3.0, -2.0, 2.0, 3.0))},
        seed=seed,
        must=("keepout_blocks", "known_ground_dropped", "final_reached"),
    )
    sc.fly(90, [Obstacle(1.8, -0.25), Obstacle(3.2, -1.1)], (0.0, 0.0, 0.0), noise_px=0.5)
    return sc


def keepout_inside(seed: int) -> Scenario:
    """The drone starts inside a keep-out, near its top side: the way out
    through that side is free. The first waypoint stands in another box,
    which is left out of that leg; the next leg is fenced by it again."""
    sc = Scenario(
        "keepout_inside",
        [(2.0, 1.5), (3.0, -0.5)],
        {"keepout": keepouts((-0.5, 0.5, -0.5, 0.1), (1.7, 2.4, 1.2, 1.9))},
        seed=seed,
        must=("inside_keepout", "keepout_off_target_inside", "keepout_blocks"),
    )
    sc.fly(70, [], (0.1, 0.0, 30.0))
    return sc


def field(seed: int) -> Scenario:
    """A seeded field of obstacles between two waypoints."""
    rng = random.Random(seed)
    obstacles: list[Obstacle] = []
    while len(obstacles) < 4:
        ob = Obstacle(
            round(rng.uniform(1.2, 4.5), 2), round(rng.uniform(-1.2, 1.2), 2), rng.randrange(4)
        )
        apart = all(math.hypot(ob.x - o.x, ob.y - o.y) > 1.3 for o in obstacles)
        if apart and math.hypot(ob.x - 5.5, ob.y) > 1.0:
            obstacles.append(ob)
    waypoints = [(3.0, round(rng.uniform(-1.5, 1.5), 2)), (5.5, 0.0)]
    sc = Scenario(f"field_{seed}", waypoints, seed=seed, must=("blocked", "final_reached"))
    sc.fly(70, obstacles, (0.0, 0.0, 0.0), noise_px=1.5, latency_ms=rng.choice((60, 120, 200)))
    return sc


SCENARIOS = [
    (head_on_far, 1),
    (head_on_tie, 2),
    (head_on_near, 3),
    (functools.partial(cut_by_edge, 1), 4),
    (functools.partial(cut_by_edge, -1), 5),
    (tall_column, 23),
    (placed_twice, 24),
    (near_side, 30),
    (sliver, 31),
    (wide_boxes, 29),
    (functools.partial(box_fills_view, 2), 6),
    (functools.partial(box_fills_view, 3), 7),
    (latency, 8),
    (yaw_wrap, 9),
    (association, 10),
    (kept_class, 21),
    (class_by_score, 41),
    (nearer_kept, 42),
    (weak_box, 40),
    (second_obstacle, 11),
    (memory_expiry, 12),
    (forget_in_view, 13),
    (side_jitter, 14),
    (side_switch, 15),
    (hemmed_in, 22),
    (gate, 16),
    (target_behind, 17),
    (waypoints_then_done, 18),
    (no_plan, 19),
    (invalid_inputs, 20),
    (fence_side, 25),
    (fence_stop, 26),
    (keepout_detour, 27),
    (keepout_inside, 28),
    (field, 1000),
    (field, 2000),
]


def build(log=None) -> dict[str, Any]:
    scenarios = []
    for make, seed in SCENARIOS:
        for attempt in range(SEED_TRIES):
            try:
                scenarios.append(make(seed + attempt).finish())
                break
            except Rejected as exc:
                if log:
                    log(f"rejected: {exc}")
        else:
            name = getattr(make, "func", make).__name__
            raise RuntimeError(f"no seed of {name} from {seed} passes")
    return {
        "about": (
            "planner guard mode (firmware_app/planner.h), computed in float64 by "
            "tests/guard_reference.py; written by tests/gen_guard_vectors.py; compare floats "
            f"with rel {REL_TOL:g} / abs {ABS_TOL:g}, ints and statuses exactly; every "
            f"decision's relative margin >= {MIN_MARGIN:g}"
        ),
        "scenarios": scenarios,
    }


def dumps(data: dict[str, Any]) -> str:
    """One scenario field per line, one call per line: small, and diffs read."""
    lines = ["{", f'"about": {json.dumps(data["about"])},', '"scenarios": [']
    for i, sc in enumerate(data["scenarios"]):
        lines.append("{")
        for key in ("name", "config", "waypoints", "margin", "covers"):
            lines.append(f'"{key}": {json.dumps(sc[key], separators=(",", ":"))},')
        lines.append('"calls": [')
        calls = [json.dumps(c, separators=(",", ":")) for c in sc["calls"]]
        lines.append(",\n".join(calls))
        lines.append("]")
        lines.append("}," if i + 1 < len(data["scenarios"]) else "}")
    lines.append("]")
    lines.append("}")
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="gen_guard_vectors.py",
        description="Writes the guard mode's worked vectors, computed by the float64 "
        "reference (tests/guard_reference.py), for tests/test_guard.py and the QEMU "
        "target test to replay.",
    )
    parser.add_argument(
        "out", nargs="?", type=Path, default=OUT, help="default: tests/vectors/guard_vectors.json"
    )
    out = parser.parse_args(argv[1:]).out
    data = build(log=lambda line: print(line, file=sys.stderr))
    out.write_text(dumps(data))
    calls = [c for s in data["scenarios"] for c in s["calls"]]
    counts = {op: sum(c["op"] == op for c in calls) for op in ("pose", "observe", "tick")}
    print(
        f"{out}: {len(data['scenarios'])} scenarios, {counts['tick']} ticks, "
        f"{counts['observe']} observations, {counts['pose']} poses, "
        f"{out.stat().st_size // 1024} KB"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
