"""The planner's guard mode (firmware_app/planner.h) again, in float64.

An independent model for the guard vectors: written from the header's
contract, with the C's constants where the header leaves a number open, in
plain Python (the math module only), never calling the C. Beside the outputs
it keeps two things the generator needs:

- margins: for every discrete decision (a comparison whose two outcomes give
  different outputs), how close the compared values came, relative to their
  size. A decision closer than float32 can resolve may go the other way in
  the C, so the generator drops such a scenario. Comparisons of integer
  milliseconds (memory, release, history period) are exact in both and are
  not counted, nor are min, max and clamps, whose outcomes meet at the tie.
- covers: the behaviours a scenario exercised, by name, so that the tests can
  check the vectors reach every one of them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

RAD_TO_DEG = 180.0 / math.pi

# planner.h's constants (tests/test_guard.py checks them against the C).
OK = 0
ERR_INVALID = -1
EVENT_NONE = 0
EVENT_WAYPOINT_REACHED = 1
EVENT_FINAL_REACHED = 2
CLASS_NONE = 255
CLASSES = 4
MODE_GUARD = 1
MEMORY_SLOTS = 6
HISTORY = 16
HISTORY_PERIOD_MS = 40
MAX_WAYPOINTS = 16

# The C's constants (planner.c, guard section), for the details the header
# states only in words.
RISK_FAR_M = 2.5
RISK_NEAR_M = 0.5
EDGE_PX = 0.5  # a side edge this close to the border counts as cut
EDGE_V_PX = 4.0  # ... a top or bottom edge this close
NEAR_SIDE_PX = 8.0  # ranged by its width, a box with a side this close places nothing
SLIVER = 0.5  # a box in full view under this share of its narrowest side's width places nothing
FACE_ON = 0.9  # a box this share of its class's width across at its nearest edge is face-on
VIEW_INSET_DEG = 10.0  # "well inside the view"
VIEW_NEAR_M = 0.4
VIEW_FAR_M = 3.0
TARGET_GAP_M = 0.05
MIN_RADIUS_M = 0.1
SWITCH_DEG = 90.0
SWEEP_EPS_DEG = 0.5
FENCE_STOP_M = 0.1  # the speed stops this short of the fence
DISC_STOP_M = 0.1  # ... and of a disc's own radius
KNOWN_INSET_M = 0.1  # a box placed this deep in a keep-out is the furniture
ASSOCIATION_M = 0.3  # the association gate: 0.3 m + 0.15 x range
ASSOCIATION_PER_M = 0.15
MIN_BOX_PX = 1.0
MIN_IMAGE_PX = 1.0  # an image under a pixel is refused
RANGE_MIN_M = 0.05
RANGE_MAX_M = 20.0
DEPTH_FLOOR_M = 1e-3
ALL_ROUND = 360.0  # a sweep's result when no heading is free
KEEPOUTS = 8  # keep-out boxes a configuration holds
INSIDE_HALF_DEG = 100.0  # blocked about the normal from beyond a wall or inside a box


@dataclass(frozen=True)
class GuardConfig:
    """The fields the guard mode reads, with the C's defaults."""

    v_max: float = 1.0
    yaw_rate_max: float = 60.0
    dt: float = 0.2
    target_radius: float = 0.1
    focal_px: float = 170.7
    class_width: tuple[float, ...] = (0.5, 0.5, 1.0, 0.5)
    class_depth: tuple[float, ...] = (0.5, 0.5, 0.5, 0.5)
    class_height: tuple[float, ...] = (0.5, 1.0, 0.5, 1.5)
    clearance_m: float = 0.25
    gate_m: float = 0.3
    k_stop: float = 1.0
    memory_ms: int = 15000
    release_ms: int = 500
    forget_frames: int = 3
    new_score: float = 0.6
    fence_x_min: float = 0.0  # no fence
    fence_x_max: float = 0.0
    fence_y_min: float = 0.0
    fence_y_max: float = 0.0
    fence_m: float = 0.5
    # x_min, x_max, y_min, y_max per box; x_min >= x_max or y_min >= y_max: unused.
    keepout: tuple[float, ...] = (0.0,) * (4 * KEEPOUTS)

    def with_overrides(self, overrides: dict) -> GuardConfig:
        """The planner_config_t fields a scenario sets; paper-only ones ignored."""
        known = {k: v for k, v in overrides.items() if k in self.__dataclass_fields__}
        for name in ("class_width", "class_depth", "class_height", "keepout"):
            if name in known:
                known[name] = tuple(known[name])
        return replace(self, **known)


@dataclass
class Disc:
    x: float = 0.0
    y: float = 0.0
    radius: float = 0.0
    score: float = 0.0  # of the trusted box that set its class; 0: none
    seen_ms: int = 0
    active: bool = False
    misses: int = 0
    cls: int = 0


@dataclass(frozen=True)
class Pose:
    t_ms: int
    x: float
    y: float
    yaw_deg: float


@dataclass(frozen=True)
class Output:
    v_forward: float
    yaw_rate: float
    safety: float
    v_rep: float
    risk: float
    psi_r: float
    psi_rep: float
    waypoint_index: int
    event: int
    done: int


@dataclass(frozen=True)
class View:
    """A disc as the steering sees it from the drone."""

    bearing: float  # deg, world
    half: float  # deg, half-width of the blocked interval
    dist: float  # m, to the centre
    radius: float  # m
    cx: float
    cy: float


def u32(v: int) -> int:
    return v & 0xFFFFFFFF


def s32(v: int) -> int:
    v = u32(v)
    return v - (1 << 32) if v >= 1 << 31 else v


def ms_since(now_ms: int, then_ms: int) -> int:
    """Wrap-safe; a time stamp from the future counts as now."""
    return max(s32(now_ms - then_ms), 0)


def wrap_deg(a: float) -> float:
    """(-180, 180]."""
    a = math.remainder(a, 360.0)
    return 180.0 if a <= -180.0 else a


def is_float32(v: float) -> bool:
    """v is exactly a (normal) float32 number."""
    if v == 0.0:
        return True
    mantissa, exponent = math.frexp(v)
    return -125 <= exponent <= 128 and (mantissa * 2**24).is_integer()


def clamp(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else (hi if v > hi else v)


@dataclass
class Margins:
    """The closest call among the decisions of a run."""

    smallest: float = math.inf
    where: str = ""
    exact_ties: int = 0  # equal operands accepted as such (symmetric scenarios)

    def note(self, a: float, b: float, what: str) -> None:
        if math.isinf(a) or math.isinf(b):
            return  # inf compares the same in any precision
        rel = abs(a - b) / max(1.0, abs(a), abs(b))
        if rel < self.smallest:
            self.smallest = rel
            self.where = what

    def note_input(self, a: float, b: float, what: str) -> None:
        """An input against a constant: exact, and so decided alike, when
        both are float32 numbers (a box on a quarter-pixel grid)."""
        if not (is_float32(a) and is_float32(b)):
            self.note(a, b, what)

    def lt(self, a: float, b: float, what: str) -> bool:
        self.note(a, b, what)
        return a < b

    def gt(self, a: float, b: float, what: str) -> bool:
        self.note(a, b, what)
        return a > b

    def le(self, a: float, b: float, what: str) -> bool:
        self.note(a, b, what)
        return a <= b

    def ge(self, a: float, b: float, what: str) -> bool:
        self.note(a, b, what)
        return a >= b

    def wrap_edge(self, a: float, what: str) -> float:
        """wrap_deg(a) where the jump at +-180 deg changes an output."""
        w = wrap_deg(a)
        self.note(abs(w), 180.0, what)
        return w


@dataclass
class GuardPlanner:
    """planner_t in guard mode: the same state, the same four calls."""

    cfg: GuardConfig = field(default_factory=GuardConfig)
    # Accept an exact tie of the two sweeps (ties go left) as a decision:
    # right only where every lateral quantity is exactly zero in any
    # precision (a drone, obstacle and target on the x axis, yaw 0).
    exact_ties: bool = False
    waypoints: list[tuple[float, float]] = field(default_factory=list)
    waypoint_index: int = 0
    done: int = 0
    safety: float = 1.0
    v_rep: float = 0.0
    risk: float = 0.0
    discs: list[Disc] = field(default_factory=lambda: [Disc() for _ in range(MEMORY_SLOTS)])
    history: list[Pose] = field(default_factory=list)  # oldest first
    side: int = 0
    have_free: bool = False
    free_since_ms: int = 0
    margins: Margins = field(default_factory=Margins)
    covers: set[str] = field(default_factory=set)

    # ---- the plan ------------------------------------------------------------

    def set_waypoints(self, points: list[tuple[float, float]]) -> int:
        if not 1 <= len(points) <= MAX_WAYPOINTS or not all(
            math.isfinite(c) for p in points for c in p
        ):
            return ERR_INVALID
        self.waypoints = list(points)
        self.waypoint_index = 0
        self.done = 0
        return OK

    def active_discs(self) -> list[tuple[float, float, float]]:
        return [(d.x, d.y, d.radius) for d in self.discs if d.active]

    # ---- poses -----------------------------------------------------------------

    def record_pose(self, now_ms: int, x: float, y: float, yaw_deg: float) -> None:
        if not all(math.isfinite(v) for v in (x, y, yaw_deg)):
            self.covers.add("pose_ignored_invalid")
            return
        if self.history and ms_since(now_ms, self.history[-1].t_ms) < HISTORY_PERIOD_MS:
            self.covers.add("pose_dropped")
            return
        self.history.append(Pose(u32(now_ms), x, y, yaw_deg))
        del self.history[:-HISTORY]

    def pose_at(self, t_ms: int) -> Pose | None:
        """Interpolated between the recorded poses around t_ms; the oldest or
        the newest outside the history."""
        if not self.history:
            return None
        newer: Pose | None = None
        for h in reversed(self.history):
            if s32(t_ms - h.t_ms) >= 0:
                if newer is None:
                    self.covers.add("pose_newest")
                    return h
                span = u32(newer.t_ms - h.t_ms)
                f = u32(t_ms - h.t_ms) / span if span > 0 else 0.0
                turn = newer.yaw_deg - h.yaw_deg
                # The shorter way round: which one is a decision once f > 0.
                turn = self.margins.wrap_edge(turn, "yaw interpolation") if f > 0 else turn
                self.covers.add("pose_interpolated")
                return Pose(
                    u32(t_ms),
                    h.x + f * (newer.x - h.x),
                    h.y + f * (newer.y - h.y),
                    wrap_deg(h.yaw_deg + f * turn),
                )
            newer = h
        self.covers.add("pose_oldest")
        return newer

    # ---- observations ------------------------------------------------------------

    def observe(
        self,
        cls: int,
        xm: float,
        ym: float,
        xM: float,
        yM: float,
        img_w: float,
        img_h: float,
        score: float,
        capture_ms: int,
    ) -> int:
        if cls == CLASS_NONE:
            # Without an image size the view is unknown: nothing is forgotten.
            if math.isfinite(img_w) and img_w >= MIN_IMAGE_PX:
                cam = self.pose_at(capture_ms)
                if cam is not None:
                    self._observe_none(img_w, cam)
            return OK
        values = (xm, ym, xM, yM, img_w, img_h)
        if (
            not 0 <= cls < CLASSES
            or not all(math.isfinite(v) for v in values)
            or xM < xm
            or yM < ym
            or not img_w >= MIN_IMAGE_PX
            or not img_h >= MIN_IMAGE_PX
            or not 0.0 <= score <= 1.0
        ):
            self.covers.add("observe_invalid")
            return ERR_INVALID
        cam = self.pose_at(capture_ms)
        if cam is None:
            self.covers.add("observe_without_pose")
            return OK
        self._observe_box(cls, xm, ym, xM, yM, img_w, img_h, score, capture_ms, cam)
        return OK

    def _observe_none(self, img_w: float, cam: Pose) -> None:
        m = self.margins
        half_view = math.atan(0.5 * img_w / self.cfg.focal_px) * RAD_TO_DEG - VIEW_INSET_DEG
        for d in self.discs:
            if not d.active:
                continue
            dx, dy = d.x - cam.x, d.y - cam.y
            surface = math.hypot(dx, dy) - d.radius
            bearing = wrap_deg(math.atan2(dy, dx) * RAD_TO_DEG - cam.yaw_deg)
            if (
                m.lt(abs(bearing), half_view, "in view: bearing")
                and m.gt(surface, VIEW_NEAR_M, "in view: near")
                and m.lt(surface, VIEW_FAR_M, "in view: far")
            ):
                d.misses += 1
                if d.misses >= self.cfg.forget_frames:
                    d.active = False
                    self.covers.add("forgotten_in_view")
                else:
                    self.covers.add("miss_in_view")
            else:
                self.covers.add("empty_frame_out_of_view")

    def _disc_radius(self, cls: int) -> float:
        """Half the class's footprint diagonal."""
        return 0.5 * math.hypot(self.cfg.class_width[cls], self.cfg.class_depth[cls])

    def _place(self, cls, xm, ym, xM, yM, img_w, img_h, cam) -> tuple[float, float, float]:
        """Where a box puts an obstacle of class cls: centre x, y and range."""
        cfg, m = self.cfg, self.margins
        f = cfg.focal_px
        c = 0.5 * img_w
        width = cfg.class_width[cls]
        bw = max(xM - xm, MIN_BOX_PX)
        bh = max(yM - ym, MIN_BOX_PX)
        for value, edge, what in (
            (xm, EDGE_PX, "cut left"),
            (xM, img_w - EDGE_PX, "cut right"),
            (ym, EDGE_V_PX, "cut top"),
            (yM, img_h - EDGE_V_PX, "cut bottom"),
        ):
            m.note_input(value, edge, what)
        cut_left = xm <= EDGE_PX
        cut_right = xM >= img_w - EDGE_PX
        cut_vertical = ym <= EDGE_V_PX or yM >= img_h - EDGE_V_PX
        range_w = f * width / bw
        range_h = f * cfg.class_height[cls] / bh
        # The height first: a box's width changes with the obstacle's turn.
        if not cut_vertical:
            rng = range_h
            self.covers.add("range_from_height")
        elif not cut_left and not cut_right:
            rng = range_w
            self.covers.add("range_from_width")
        else:
            rng = min(range_w, range_h)
            self.covers.add("range_smaller_of_both")
        # A depth along the camera's axis: the distance is it over cos of the
        # bearing of what is seen.
        seen = math.atan((c - 0.5 * (xm + xM)) / f)
        rng = clamp(rng / math.cos(seen), RANGE_MIN_M, RANGE_MAX_M)

        half_angle = math.atan(0.5 * width / rng) * RAD_TO_DEG
        if cut_left and not cut_right:
            bearing = math.atan((c - xM) / f) * RAD_TO_DEG + half_angle
            self.covers.add("cut_by_left_edge")
        elif cut_right and not cut_left:
            bearing = math.atan((c - xm) / f) * RAD_TO_DEG - half_angle
            self.covers.add("cut_by_right_edge")
        else:
            bearing = seen * RAD_TO_DEG
            if cut_left:
                self.covers.add("box_fills_view")
        # The nearest edge ranged; the centre beyond it by the mean over the
        # rotations of half the footprint's extent along the line of sight.
        behind = (width + cfg.class_depth[cls]) / math.pi
        if not cut_left and not cut_right and width > cfg.class_depth[cls]:
            # Wider than deep: no farther than keeps the front corners, the
            # box's edges at the nearest edge's depth, inside the disc.
            h = 0.5 * rng * math.cos(seen) * (xM - xm) / f
            r = self._disc_radius(cls)
            q = r * r - (h * math.cos(seen)) ** 2
            face_on = m.ge(h, FACE_ON * 0.5 * width, "face-on")
            if not face_on:
                self.covers.add("askew_average")
            elif m.gt(q, 0.0, "front corners in reach"):
                hold = math.sqrt(q) - h * abs(math.sin(seen))
                m.note(hold, behind, "front corners held")
                m.note(hold, 0.0, "front corners at the edge")
                if hold < behind:
                    behind = max(hold, 0.0)
                    self.covers.add("front_corners_held")
            else:
                self.covers.add("two_side_by_side")
        centre = rng + behind
        heading = (cam.yaw_deg + bearing) / RAD_TO_DEG
        return cam.x + centre * math.cos(heading), cam.y + centre * math.sin(heading), rng

    def _associate(self, ox: float, oy: float, gate: float) -> int:
        """The remembered disc nearest (ox, oy) within the gate, or -1."""
        match, best = -1, gate
        for i, d in enumerate(self.discs):
            if d.active:
                dist = math.hypot(d.x - ox, d.y - oy)
                if self.margins.lt(dist, best, "association"):
                    best, match = dist, i
        return match

    def _observe_box(self, cls, xm, ym, xM, yM, img_w, img_h, score, capture_ms, cam) -> None:
        cfg = self.cfg
        box = (xm, ym, xM, yM, img_w, img_h)
        ox, oy, rng = self._place(cls, *box, cam)
        match = self._associate(ox, oy, ASSOCIATION_M + ASSOCIATION_PER_M * rng)
        # The class of a disc is that of its most confident box in full view;
        # any other box is placed as the disc's class.
        in_full_view = not (
            xm <= EDGE_PX or xM >= img_w - EDGE_PX or ym <= EDGE_V_PX or yM >= img_h - EDGE_V_PX
        )
        sets_class = in_full_view
        if in_full_view and match >= 0:
            best = self.discs[match].score
            # The same score again is no closer call in float32 than here.
            sets_class = False if score == best else self.margins.gt(score, best, "class score")
        keep = cls
        if match >= 0 and not sets_class and self.discs[match].cls != cls:
            keep = self.discs[match].cls
            ox, oy, rng = self._place(keep, *box, cam)
            self.covers.add("kept_class")
        elif match >= 0 and sets_class and self.discs[match].cls != cls:
            self.covers.add("class_set_by_better_box")
        radius = self._disc_radius(keep)
        if self._known_ground(ox, oy, KNOWN_INSET_M):
            self.covers.add("known_ground_dropped")
            return
        # Ranged by its width (cut at the top or bottom), a box with a side
        # near the border may be cut there too: its width is no measure.
        self.margins.note_input(xm, NEAR_SIDE_PX, "near left")
        self.margins.note_input(xM, img_w - NEAR_SIDE_PX, "near right")
        near_left = xm <= NEAR_SIDE_PX
        near_right = xM >= img_w - NEAR_SIDE_PX
        near_side = near_left or near_right
        cut_vertical = ym <= EDGE_V_PX or yM >= img_h - EDGE_V_PX
        fills_view = near_left and near_right
        if cut_vertical and near_side and not (xm <= EDGE_PX or xM >= img_w - EDGE_PX):
            self.covers.add("near_side_ranges_nothing")
        # In full view, a box narrower than half what the class's narrowest
        # side makes at the depth its height gives is a sliver of an obstacle
        # mostly hidden behind another: it ranges nothing well either.
        sliver = False
        if in_full_view:
            narrowest = min(cfg.class_width[keep], cfg.class_depth[keep])
            wide_enough = SLIVER * (yM - ym) * narrowest / cfg.class_height[keep]
            sliver = self.margins.lt(xM - xm, wide_enough, "sliver")
        if sliver:
            self.covers.add("sliver_ranges_nothing")
        if match < 0 and (sliver or (near_side and cut_vertical)) and not fills_view:
            # Beside an obstacle, or mostly hidden: ranges nothing well, places nothing.
            self.covers.add("cut_box_places_nothing")
            return
        if match >= 0 and (sliver or (near_side and cut_vertical)):
            # Ranges nothing well: keeps the disc it matches alive, in place.
            d = self.discs[match]
            d.seen_ms = u32(capture_ms)
            d.misses = 0
            self.covers.add("cut_box_keeps_disc")
            return
        self.margins.note_input(score, cfg.new_score, "new score")
        if match < 0 and score < cfg.new_score:
            # A weak box (the detector's false alarms score low) only refines.
            self.covers.add("weak_box_places_nothing")
            return
        refined = match >= 0
        if refined:
            d = self.discs[match]
            d.x += 0.5 * (ox - d.x)
            d.y += 0.5 * (oy - d.y)
            self.covers.add("refined")
        else:
            free = [i for i, d in enumerate(self.discs) if not d.active]
            if free:
                d = self.discs[free[0]]
                self.covers.add("another_disc" if len(free) < MEMORY_SLOTS else "new_disc")
            else:
                # The one seen least recently; of equal ages, the last.
                ages = [ms_since(capture_ms, d.seen_ms) for d in self.discs]
                oldest = max(i for i, age in enumerate(ages) if age == max(ages))
                d = self.discs[oldest]
                self.covers.add("replaced_least_recent")
            d.x, d.y = ox, oy
        d.radius = radius
        if sets_class:
            d.score = score
        elif not refined:
            d.score = 0.0  # placed by a box filling the view: any trusted one sets it
        d.seen_ms = u32(capture_ms)
        d.active = True
        d.misses = 0
        d.cls = keep
        # A disc whose centre lies inside this one's radius (or it inside
        # that one's) is the same obstacle placed twice: of the two, the one
        # farther from the drone goes.
        d_near = (d.x - cam.x) ** 2 + (d.y - cam.y) ** 2
        for o in self.discs:
            if o is not d and o.active:
                apart = math.hypot(o.x - d.x, o.y - d.y)
                if self.margins.lt(apart, max(d.radius, o.radius), "same obstacle twice"):
                    o_near = (o.x - cam.x) ** 2 + (o.y - cam.y) ** 2
                    if self.margins.lt(o_near, d_near, "nearer of the two"):
                        o.seen_ms = u32(capture_ms)
                        o.misses = 0
                        d.active = False
                        self.covers.add("nearer_duplicate_kept")
                        return
                    o.active = False
                    self.covers.add("duplicate_dropped")

    def _known_ground(self, x: float, y: float, r: float) -> bool:
        """(x, y) lies r or more inside a keep-out box or beyond the fence:
        the furniture or the wall, which the map has already."""
        cfg, m = self.cfg, self.margins
        fenced = cfg.fence_x_min < cfg.fence_x_max and cfg.fence_y_min < cfg.fence_y_max
        if fenced and (
            m.lt(x, cfg.fence_x_min - r, "beyond the fence")
            or m.gt(x, cfg.fence_x_max + r, "beyond the fence")
            or m.lt(y, cfg.fence_y_min - r, "beyond the fence")
            or m.gt(y, cfg.fence_y_max + r, "beyond the fence")
        ):
            return True
        for k in range(KEEPOUTS):
            x0, x1, y0, y1 = cfg.keepout[4 * k : 4 * k + 4]
            if x0 + r > x1 - r or y0 + r > y1 - r:
                continue  # too small to hold the point (an unused box among them)
            if (
                m.ge(x, x0 + r, "inside a keep-out")
                and m.le(x, x1 - r, "inside a keep-out")
                and m.ge(y, y0 + r, "inside a keep-out")
                and m.le(y, y1 - r, "inside a keep-out")
            ):
                return True
        return False

    # ---- the control tick ----------------------------------------------------------

    def _output(self, v=0.0, yaw_rate=0.0, psi_r=0.0, psi_rep=0.0, event=EVENT_NONE) -> Output:
        return Output(
            v,
            yaw_rate,
            self.safety,
            self.v_rep,
            self.risk,
            psi_r,
            psi_rep,
            self.waypoint_index,
            event,
            self.done,
        )

    def _sweep(self, views: list[View], goal: float, side: int) -> tuple[float, float, bool]:
        """Sweeps the heading from goal past every blocked interval towards
        side: (swept angle, heading, False), or (ALL_ROUND, heading, True)
        when no heading is free."""
        m = self.margins
        swept, h = 0.0, goal
        for _ in range(len(views) + 1):
            moved = False
            for v in views:
                off = wrap_deg(h - v.bearing)
                if m.lt(abs(off), v.half, "sweep: inside an interval"):
                    step = v.half + SWEEP_EPS_DEG - side * off
                    swept += step
                    h = wrap_deg(h + side * step)
                    moved = True
            if not moved:
                return swept, h, False
        return ALL_ROUND, h, True

    def tick(self, now_ms: int, x: float, y: float, yaw_deg: float) -> tuple[int, Output]:
        if not all(math.isfinite(v) for v in (x, y, yaw_deg)):
            self.covers.add("tick_invalid")
            return ERR_INVALID, self._output()
        cfg, m = self.cfg, self.margins
        for d in self.discs:
            if d.active and ms_since(now_ms, d.seen_ms) > cfg.memory_ms:
                d.active = False
                self.covers.add("expired")
        if self.done or not self.waypoints:
            self.covers.add("tick_done" if self.done else "tick_without_plan")
            return OK, self._output()
        tx, ty = self.waypoints[self.waypoint_index]
        dist = math.hypot(tx - x, ty - y)
        if m.lt(dist, cfg.target_radius, "waypoint radius"):
            if self.waypoint_index + 1 < len(self.waypoints):
                self.waypoint_index += 1
                self.covers.add("waypoint_reached")
                return OK, self._output(event=EVENT_WAYPOINT_REACHED)
            self.done = 1
            self.covers.add("final_reached")
            return OK, self._output(event=EVENT_FINAL_REACHED)
        goal = math.atan2(ty - y, tx - x) * RAD_TO_DEG

        views: list[View] = []
        surfaces: list[float] = []  # of the views' discs
        for d in self.discs:
            if not d.active:
                continue
            dx, dy = d.x - x, d.y - y
            dd = math.hypot(dx, dy)
            if m.gt(dd - d.radius, dist + cfg.gate_m, "gate"):
                self.covers.add("gated_beyond_target")
                continue
            inflated = d.radius + cfg.clearance_m
            to_target = math.hypot(tx - d.x, ty - d.y)
            if m.lt(to_target, inflated + TARGET_GAP_M, "target inside the disc"):
                inflated = to_target - TARGET_GAP_M
                if m.lt(inflated, MIN_RADIUS_M, "target on the disc"):
                    self.covers.add("target_on_disc")
                    continue
                self.covers.add("target_inside_shrinks")
            radius = min(d.radius + DISC_STOP_M, inflated)
            if m.gt(dd, inflated, "outside the inflated disc"):
                half = math.asin(inflated / dd) * RAD_TO_DEG
            else:
                depth = clamp((inflated - dd) / max(inflated - radius, DEPTH_FLOOR_M), 0.0, 1.0)
                half = 90.0 + 45.0 * depth
                self.covers.add("inside_inflated")
            views.append(View(math.atan2(dy, dx) * RAD_TO_DEG, half, dd, radius, d.x, d.y))
            surfaces.append(dd - d.radius)
        nearest = min(surfaces, default=math.inf)

        # The fence: a wall nearer than the look-ahead (never beyond the
        # target) blocks the headings reaching it within it. Walls +x, -y,
        # -x, +y, as the C orders them. Then the keep-outs.
        planes: list[tuple[float, float, float]] = []  # (distance, unit normal x, y)
        look_m = min(cfg.fence_m, dist)
        fenced = cfg.fence_x_min < cfg.fence_x_max and cfg.fence_y_min < cfg.fence_y_max
        if fenced:
            inside = (
                m.ge(tx, cfg.fence_x_min, "target in the fence")
                and m.le(tx, cfg.fence_x_max, "target in the fence")
                and m.ge(ty, cfg.fence_y_min, "target in the fence")
                and m.le(ty, cfg.fence_y_max, "target in the fence")
            )
            if not inside:
                self.covers.add("fence_off_target_outside")
            else:
                for d, normal, nx, ny in (
                    (cfg.fence_x_max - x, 0.0, 1.0, 0.0),
                    (y - cfg.fence_y_min, -90.0, 0.0, -1.0),
                    (x - cfg.fence_x_min, 180.0, -1.0, 0.0),
                    (cfg.fence_y_max - y, 90.0, 0.0, 1.0),
                ):
                    planes.append((d, nx, ny))
                    if not m.lt(d, look_m, "wall within the look-ahead"):
                        continue
                    if m.gt(d, 0.0, "inside the fence"):
                        half = math.acos(d / look_m) * RAD_TO_DEG
                    else:
                        half = INSIDE_HALF_DEG
                        self.covers.add("outside_the_fence")
                    views.append(View(normal, half, 0.0, -1.0, x, y))
                    self.covers.add("fence_blocks")
        for k in range(KEEPOUTS):
            x0, x1, y0, y1 = cfg.keepout[4 * k : 4 * k + 4]
            if not (x0 < x1 and y0 < y1):
                continue  # unused: the configuration's own values, no decision
            if (
                m.ge(tx, x0, "target in a keep-out")
                and m.le(tx, x1, "target in a keep-out")
                and m.ge(ty, y0, "target in a keep-out")
                and m.le(ty, y1, "target in a keep-out")
            ):
                self.covers.add("keepout_off_target_inside")
                continue
            dx = clamp(x, x0, x1) - x
            dy = clamp(y, y0, y1) - y
            d = math.hypot(dx, dy)
            # Outside (d > 0) or not: the clamps decide it, on the box's edges.
            outside = not (
                m.ge(x, x0, "inside a keep-out")
                and m.le(x, x1, "inside a keep-out")
                and m.ge(y, y0, "inside a keep-out")
                and m.le(y, y1, "inside a keep-out")
            )
            if outside:
                nx, ny = dx / d, dy / d
                bearing = math.atan2(dy, dx) * RAD_TO_DEG
            else:
                # The side least deep (the first of equals); the normal points
                # into the box, away from it.
                sides = (
                    (x - x0, 1.0, 0.0, 0.0),
                    (x1 - x, -1.0, 0.0, 180.0),
                    (y - y0, 0.0, 1.0, 90.0),
                    (y1 - y, 0.0, -1.0, -90.0),
                )
                best = sides[0]
                for side in sides[1:]:
                    if m.lt(side[0], best[0], "nearest side of a keep-out"):
                        best = side
                d, nx, ny, bearing = -best[0], best[1], best[2], best[3]
                self.covers.add("inside_keepout")
            planes.append((d, nx, ny))
            if not m.lt(d, look_m, "keep-out within the look-ahead"):
                continue
            half = math.acos(d / look_m) * RAD_TO_DEG if outside else INSIDE_HALF_DEG
            views.append(View(bearing, half, 0.0, -1.0, x, y))
            self.covers.add("keepout_blocks")

        heading = goal
        blocked = False
        for v in views:
            # The C's `blocked = blocked || ...`: nothing decided past the first.
            if m.lt(abs(wrap_deg(goal - v.bearing)), v.half, "target bearing blocked"):
                blocked = True
                break
        if blocked:
            self.covers.add("blocked")
            self.have_free = False
            left, h_left, left_all_round = self._sweep(views, goal, 1)
            right, h_right, right_all_round = self._sweep(views, goal, -1)
            if self.side == 0:
                self.side = self._choose_side(left, right)
                self.covers.add("side_chosen_left" if self.side > 0 else "side_chosen_right")
            elif self.side > 0 and m.gt(left, right + SWITCH_DEG, "side switch"):
                self.side = -1
                self.covers.add("side_switched")
            elif self.side < 0 and m.gt(right, left + SWITCH_DEG, "side switch"):
                self.side = 1
                self.covers.add("side_switched")
            elif (right < left) != (self.side < 0):
                # Not a decision of the C (the side is kept either way).
                self.covers.add("side_held_against_smaller_sweep")
            heading = h_left if self.side > 0 else h_right
            if self._all_round(left, left_all_round) and self._all_round(right, right_all_round):
                # Hemmed in: away from the nearest disc (of equal ones, the first).
                nearest_i = 0
                for i in range(1, len(surfaces)):
                    if m.lt(surfaces[i], surfaces[nearest_i], "nearest disc"):
                        nearest_i = i
                heading = wrap_deg(views[nearest_i].bearing + 180.0)
                self.covers.add("hemmed_in_backs_away")
        elif self.side != 0:
            if not self.have_free:
                self.have_free = True
                self.free_since_ms = u32(now_ms)
                self.covers.add("bearing_free")
            if ms_since(now_ms, self.free_since_ms) >= cfg.release_ms:
                self.side = 0
                self.have_free = False
                self.covers.add("side_released")

        error = m.wrap_edge(heading - yaw_deg, "heading error")
        yaw = yaw_deg / RAD_TO_DEG
        ux, uy = math.cos(yaw), math.sin(yaw)
        run = math.inf
        for v in views:
            if v.radius < 0.0:
                continue  # a wall: below
            b = (v.cx - x) * ux + (v.cy - y) * uy
            c2 = v.dist * v.dist - v.radius * v.radius
            if m.gt(b, 0.0, "disc ahead") and m.ge(b * b, c2, "heading hits the disc"):
                run = min(run, b - math.sqrt(b * b - c2) if c2 > 0.0 else 0.0)
        disc_run = run
        for d, nx, ny in planes:
            # Continuous in the heading: no decision where it runs along a plane.
            c = ux * nx + uy * ny
            run = min(run, max(max(d, 0.0) - FENCE_STOP_M * c, 0.0) / max(c, 1e-6))
        align = max(0.0, math.cos(error / RAD_TO_DEG))
        v_d = min(cfg.v_max, dist) * align * align
        if cfg.k_stop * run < v_d and run < disc_run:
            self.covers.add("speed_capped_by_fence")
        if cfg.k_stop * run < v_d:
            self.covers.add("speed_capped_by_free_run")
        v_d = min(v_d, cfg.k_stop * run)
        yaw_rate = clamp(error / cfg.dt, -cfg.yaw_rate_max, cfg.yaw_rate_max)
        if v_d == 0.0 and yaw_rate != 0.0:
            self.covers.add("turn_in_place")
        psi_r = m.wrap_edge(goal - yaw_deg, "target bearing")
        psi_rep = m.wrap_edge(heading - goal, "repulsive yaw")
        self.risk = clamp((RISK_FAR_M - nearest) / (RISK_FAR_M - RISK_NEAR_M), 0.0, 1.0)
        self.safety = 1.0 - self.risk
        self.v_rep = float(self.side)
        return OK, self._output(v_d, yaw_rate, psi_r, psi_rep)

    def _all_round(self, swept: float, exact: bool) -> bool:
        """The C's swept >= 360: exact for a sweep that found no heading, a
        decision for one that found it that far round."""
        return exact or self.margins.ge(swept, ALL_ROUND, "swept all round")

    def _choose_side(self, left: float, right: float) -> int:
        """The side a first blocking chooses: the smaller sweep, ties left."""
        if left == right and self.exact_ties:
            self.margins.exact_ties += 1
            self.covers.add("side_tie_goes_left")
            return 1
        return -1 if self.margins.lt(right, left, "side choice") else 1
