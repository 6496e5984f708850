"""The AI-deck camera (Himax HM01B0, 324 x 244, 8-bit grey), rendered from a Scenario.

Geometry
--------
A pinhole looking along the drone's body x, at the drone's position and height:
horizontal field of view 87 deg, so f = (W / 2) / tan(43.5 deg) ~ 170.7 px, the
principal point at the image centre (W / 2, H / 2). Pixel coordinates are
continuous: pixel (i, j) covers u in [i, i + 1), v in [j, j + 1); u grows to
the right and v downwards. Truth boxes use the same coordinates, so a box's
xM - xm is its width in pixels (COCO's convention).

Attitude (the aviation convention, shared with `ocu.sim.drone`): yaw
counter-clockwise from world +x; **pitch > 0 is nose up** (the scene moves down
in the image); **roll > 0 is the right side down** (the scene turns
counter-clockwise in the image). The body-to-world rotation is
Rz(yaw) Ry(-pitch) Rx(roll) in the body's x-forward, y-left, z-up axes.

Rendering
---------
A painter's-algorithm rasteriser, because a per-pixel ray caster in numpy is
an order of magnitude too slow for >= 100 frames/s on one core:

1. The room's six faces (seen from inside they never overlap) are drawn
   first; then every solid (an obstacle is one cuboid of its boxes, clutter
   one cuboid each), back to front.
2. Back to front is exact, not a depth sort: solids have disjoint footprints
   (Scenario.validate checks it), so each pair is split by a vertical plane,
   precomputed here; the solid on the camera's side of it is drawn later. Only
   pairs whose screen boxes overlap constrain the order.
3. Each visible face is clipped to the near plane (Sutherland-Hodgman),
   projected, and filled with its texture through one `cv2.warpPerspective`
   into the face's screen rectangle, masked by `cv2.fillConvexPoly`. Each
   texture is made once, when its face is first seen, with the scenario's
   lighting baked in (Lambert per face, floor contact and cast shadows): the
   world is static. Every face draws from its own seeded stream, so a texture
   does not depend on the order in which faces come into view. An `Appearance`
   (given only by the data set's domain randomisation) swaps the obstacles',
   floor's and walls' textures for flat, noisy, taped or printed ones; without
   one the camera renders the project's look, as the flights see it.
4. The same polygons go into an id buffer (obstacle id + 1, 0 for the rest), so
   truth boxes are those of each obstacle's *visible* pixels.
5. A fixed pipeline of image stages, chosen once from the config: rolling
   shutter skew, motion blur from the yaw rate, lens softness, exposure with
   vignetting, sensor noise (precomputed banks, fixed-pattern columns), tone
   curve.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from ocu.protocol import ObstacleClass
from ocu.sim.world import BOX_EDGE, Box, Footprint, Lighting, Obstacle, Room, Scenario

__all__ = [
    "OBSTACLE_SURFACES",
    "ROOM_SURFACES",
    "Appearance",
    "Camera",
    "CameraConfig",
    "CameraPose",
    "Render",
    "TruthBox",
    "camera_rotation",
]

# DN per unit of radiance (albedo x illumination): a lit mid-grey wall lands near 150.
RADIANCE_SCALE = 300.0
# A face whose screen rectangle has fewer pixels than this is filled flat with
# its texture's mean: a warp costs more than it shows there.
FLAT_FACE_PX = 48
_SHIFT = 4  # fractional bits of the polygon vertices given to cv2.fillConvexPoly
_ONE = 1 << _SHIFT
_MAX_OBSTACLE_ID = 254  # the id buffer is uint8 and stores id + 1
_NOISE_ROWS_PAD = 64  # extra rows in each noise bank frame: a random row offset per frame
_R_BODY_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
# columns: the camera's x (right), y (down), z (forward) in body axes (x fwd, y left, z up)


@dataclass(frozen=True)
class CameraConfig:
    """The camera's sensor, lens and image effects."""

    width: int = 324  # px, HM01B0 window
    height: int = 244  # px
    hfov_deg: float = 87.0  # deg, horizontal field of view of the pinhole
    near: float = 0.05  # m, near clipping plane (in front of the lens)
    noise_sigma: float = 2.0  # DN, temporal read noise (std) at the output
    fixed_pattern_sigma: float = 1.0  # DN, column fixed-pattern offsets (std), per camera
    row_noise_sigma: float = 0.6  # DN, per-row offsets changing every frame (banding)
    vignetting: float = 0.3  # relative darkening at the image corners, 0 = none
    gamma: float = 1.0  # tone curve out = 255 (in / 255) ** gamma; 1 = linear sensor
    optics_blur_sigma: float = 0.6  # px, lens softness (Gaussian); 0 = sharp
    motion_blur: bool = True  # horizontal blur from the yaw rate over the exposure
    exposure_time_s: float = 0.01  # s, integration time: sets the motion blur length
    blur_px_per_dps: float | None = None  # px of blur per deg/s; None: f * t_exp * pi / 180
    rolling_shutter: bool = False  # skew rows by the yaw turned during the readout
    readout_time_s: float = 0.02  # s, top row to bottom row
    texture_ppm: float = 160.0  # texels per metre on obstacle faces
    clutter_ppm: float = 100.0  # texels per metre on clutter
    room_ppm: float = 64.0  # texels per metre on floor, walls and ceiling
    min_box_px: int = 2  # px, truth boxes narrower or lower than this are dropped
    noise_bank: int = 4  # noise frames precomputed

    def __post_init__(self) -> None:
        problems = []
        if not (16 <= self.width <= 4096 and 16 <= self.height <= 4096):
            problems.append(f"image size must be 16..4096 px, got {self.width} x {self.height}")
        if not 1.0 <= self.hfov_deg <= 170.0:
            problems.append(f"hfov_deg must be in [1, 170], got {self.hfov_deg}")
        if not self.near > 0:
            problems.append(f"near must be > 0 m, got {self.near}")
        for name in ("noise_sigma", "fixed_pattern_sigma", "row_noise_sigma", "optics_blur_sigma"):
            if not getattr(self, name) >= 0:
                problems.append(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.vignetting < 1.0:
            problems.append(f"vignetting must be in [0, 1), got {self.vignetting}")
        if not 0.1 <= self.gamma <= 10.0:
            problems.append(f"gamma must be in [0.1, 10], got {self.gamma}")
        if not self.exposure_time_s > 0 or not self.readout_time_s > 0:
            problems.append("exposure_time_s and readout_time_s must be > 0")
        if self.blur_px_per_dps is not None and not self.blur_px_per_dps >= 0:
            problems.append(f"blur_px_per_dps must be >= 0, got {self.blur_px_per_dps}")
        for name in ("texture_ppm", "clutter_ppm", "room_ppm"):
            if not 4.0 <= getattr(self, name) <= 2000.0:
                problems.append(f"{name} must be in [4, 2000] texels/m, got {getattr(self, name)}")
        if self.min_box_px < 1 or self.noise_bank < 1:
            problems.append("min_box_px and noise_bank must be >= 1")
        if problems:
            raise ValueError("bad CameraConfig: " + "; ".join(problems))

    @property
    def focal_px(self) -> float:
        """px, the pinhole's focal length (square pixels)."""
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg / 2))

    @property
    def cx(self) -> float:
        return self.width / 2

    @property
    def cy(self) -> float:
        return self.height / 2

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2 * math.atan(self.cy / self.focal_px))

    @property
    def blur_scale(self) -> float:
        """px of horizontal motion blur per deg/s of yaw rate."""
        if self.blur_px_per_dps is not None:
            return self.blur_px_per_dps
        return self.focal_px * self.exposure_time_s * math.pi / 180

    @property
    def K(self) -> np.ndarray:
        """(3, 3), intrinsics in continuous pixel coordinates."""
        f = self.focal_px
        return np.array([[f, 0.0, self.cx], [0.0, f, self.cy], [0.0, 0.0, 1.0]])


OBSTACLE_SURFACES = ("project", "flat", "noise", "seams", "tape", "patches")
ROOM_SURFACES = ("project", "plain", "noise")


@dataclass(frozen=True)
class Appearance:
    """Surface looks other than the project's, for domain randomisation of the data
    set (`ocu.sim.randomise`). A Camera given none renders as it always has: the
    flights, benchmarks and shipped-model tests never pass one.

    obstacle: how obstacle faces are textured: "project" (cardboard, seams, tape,
    labels), "flat" (one shade per box, nothing else), "noise" (cardboard noise, no
    seams), "seams" (flat with seams between boxes), "tape" (flat with tape strips),
    "patches" (noise with printed patches). floor, walls: "project" (the room's
    material, wall fixtures), "plain" (a flat shade), "noise" (blotchy noise of
    strength `room_noise`).
    """

    obstacle: str = "project"
    floor: str = "project"
    walls: str = "project"
    obstacle_noise: float = 0.05  # relative amplitude of the "noise"/"patches" surfaces
    room_noise: float = 0.15  # relative amplitude of the "noise" floor and walls

    def __post_init__(self) -> None:
        problems = []
        if self.obstacle not in OBSTACLE_SURFACES:
            problems.append(f"obstacle must be one of {OBSTACLE_SURFACES}, got {self.obstacle!r}")
        for name in ("floor", "walls"):
            if getattr(self, name) not in ROOM_SURFACES:
                problems.append(f"{name} must be one of {ROOM_SURFACES}")
        if not (0.0 <= self.obstacle_noise <= 0.5 and 0.0 <= self.room_noise <= 0.5):
            problems.append("obstacle_noise and room_noise must be in [0, 0.5]")
        if problems:
            raise ValueError("bad Appearance: " + "; ".join(problems))


@dataclass(frozen=True)
class CameraPose:
    """Where the camera is: the drone's truth pose (the camera sits at its front)."""

    x: float  # m, world
    y: float  # m, world
    z: float  # m, height above the floor
    yaw_deg: float  # deg, CCW from world +x
    pitch_deg: float = 0.0  # deg, > 0 nose up
    roll_deg: float = 0.0  # deg, > 0 right side down


@dataclass(frozen=True)
class TruthBox:
    """The ground-truth box of one obstacle's visible pixels (continuous px)."""

    obstacle_id: int
    cls: ObstacleClass
    xm: float  # px, left edge of the leftmost visible pixel
    ym: float  # px, top edge of the topmost visible pixel
    xM: float  # px, right edge of the rightmost visible pixel (xM - xm = width)
    yM: float  # px, bottom edge
    visible_fraction: float  # visible pixels / pixels it would cover in this image unoccluded
    pixels: int = 0  # visible pixels

    @property
    def width(self) -> float:
        return self.xM - self.xm

    @property
    def height(self) -> float:
        return self.yM - self.ym

    def xywh(self) -> tuple[float, float, float, float]:
        """COCO's [x, y, w, h]."""
        return (self.xm, self.ym, self.width, self.height)


@dataclass(frozen=True, eq=False)
class Render:
    """One frame: the image and the truth about what it shows."""

    image: np.ndarray  # (H, W) uint8
    boxes: list[TruthBox]  # visible obstacles, by obstacle id
    ids: np.ndarray  # (H, W) uint8, obstacle id + 1 of each pixel, 0 where none
    pose: CameraPose


def camera_rotation(pose: CameraPose) -> np.ndarray:
    """(3, 3) camera-to-world rotation: columns are the camera's right, down and
    forward axes in the world (see the module docstring for the signs)."""
    cy, sy = math.cos(math.radians(pose.yaw_deg)), math.sin(math.radians(pose.yaw_deg))
    # Nose up is a negative rotation about body y (which points left).
    cp, sp = math.cos(math.radians(-pose.pitch_deg)), math.sin(math.radians(-pose.pitch_deg))
    cr, sr = math.cos(math.radians(pose.roll_deg)), math.sin(math.radians(pose.roll_deg))
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx @ _R_BODY_CAM


# -- surfaces and solids ---------------------------------------------------------------


@dataclass
class _Surface:
    """A textured rectangle: one face of a solid, or of the room."""

    corners: np.ndarray  # (4, 3) m, world: top-left, top-right, bottom-right, bottom-left
    normal: np.ndarray  # (3,), outward (for the room: into the room)
    origin: np.ndarray  # (3,) m, world position of texel (0, 0)'s centre
    eu: np.ndarray  # (3,) m per texel along a texture row (left to right)
    ev: np.ndarray  # (3,) m per texel down a texture column (top to bottom)
    make: Callable[[_Textures], np.ndarray]  # -> (th, tw) uint8 radiance, lighting baked in
    seed: np.random.SeedSequence  # this face's own stream: textures do not depend on view order
    _texture: np.ndarray | None = None
    _mean: int = 0

    @property
    def texture(self) -> np.ndarray:
        """Made on first sight: most clutter faces are never seen in a short flight."""
        if self._texture is None:
            self._texture = self.make(_Textures(np.random.default_rng(self.seed)))
            self._mean = int(self._texture.mean())
        return self._texture

    @property
    def mean(self) -> int:
        """The texture's mean, for faces too small to warp."""
        return int(self.texture.mean()) if self._texture is None else self._mean


@dataclass
class _Solid:
    """A cuboid drawn as a unit: one obstacle, or one piece of clutter."""

    surfaces: list[_Surface]
    footprint: Footprint
    code: int  # id-buffer value: obstacle id + 1, 0 for clutter
    obstacle: Obstacle | None
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) m, world


def _rect(center, normal, up, half_w, half_h, ppm, texture_fn, seed) -> _Surface:
    """A rectangle seen from the side its normal points to: `up` is the texture's
    up, right = (-normal) x up, so row 0 of the texture is its top edge."""
    n, up = np.asarray(normal, float), np.asarray(up, float)
    right = np.cross(-n, up)
    c = np.asarray(center, float)
    tl = c - right * half_w + up * half_h
    tr = c + right * half_w + up * half_h
    br = c + right * half_w - up * half_h
    bl = c - right * half_w - up * half_h
    tw = max(2, round(2 * half_w * ppm))
    th = max(2, round(2 * half_h * ppm))
    eu, ev = (tr - tl) / tw, (bl - tl) / th
    return _Surface(
        np.array([tl, tr, br, bl]),
        n,
        tl + 0.5 * (eu + ev),
        eu,
        ev,
        lambda tex: texture_fn(tex, tw, th, tl, eu, ev, n),
        seed,
    )


# -- textures ------------------------------------------------------------------------


def _smooth(rng: np.random.Generator, th: int, tw: int, cell_px: float) -> np.ndarray:
    """Value noise with features of about `cell_px` texels, roughly unit variance."""
    gh, gw = max(2, int(th / cell_px) + 2), max(2, int(tw / cell_px) + 2)
    small = rng.standard_normal((gh, gw)).astype(np.float32)
    return cv2.resize(small, (tw, th), interpolation=cv2.INTER_CUBIC)


def _streaks(
    rng: np.random.Generator, th: int, tw: int, along_rows: bool, cells: int
) -> np.ndarray:
    """Noise stretched into stripes (wood grain, cardboard fibres, brushed metal)."""
    if along_rows:
        small = rng.standard_normal((max(2, th // 2), cells)).astype(np.float32)
    else:
        small = rng.standard_normal((cells, max(2, tw // 2))).astype(np.float32)
    return cv2.resize(small, (tw, th), interpolation=cv2.INTER_LINEAR)


def _band(
    img: np.ndarray,
    r0: float,
    r1: float,
    c0: float,
    c1: float,
    value: float | np.ndarray,
    mode: str = "set",
) -> None:
    """Paints the texel rectangle [r0, r1) x [c0, c1) (clipped); mode set or mul."""
    th, tw = img.shape
    a, b = max(0, round(r0)), min(th, round(r1))
    c, d = max(0, round(c0)), min(tw, round(c1))
    if a >= b or c >= d:
        return
    if mode == "mul":
        img[a:b, c:d] *= value
    else:
        img[a:b, c:d] = value


class _Textures:
    """Procedural albedo maps, one generator per material, from one seeded stream."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    # Cardboard: fibre streaks, darker crushed edges, packing tape, sometimes a label.
    def cardboard_tile(
        self,
        img: np.ndarray,
        r0: int,
        r1: int,
        c0: int,
        c1: int,
        shade: float,
        ppm: float,
        top: bool,
    ) -> None:
        rng = self.rng
        h, w = r1 - r0, c1 - c0
        if h < 2 or w < 2:
            return
        tile = np.full((h, w), shade, np.float32)
        tile *= 1 + 0.05 * _smooth(rng, h, w, 0.12 * ppm)
        tile *= 1 + 0.025 * _streaks(rng, h, w, along_rows=not top, cells=3)
        tile *= 1 + 0.02 * rng.standard_normal((h, w)).astype(np.float32)
        edge = max(1, int(0.015 * ppm))
        for sl in (np.s_[:edge, :], np.s_[-edge:, :], np.s_[:, :edge], np.s_[:, -edge:]):
            tile[sl] *= 0.85
        tape_w = 0.05 * ppm
        tape = min(1.0, shade * 1.3 + 0.05)
        if top:  # the flaps' seam, taped end to end
            if rng.random() < 0.5:
                _band(tile, 0, h, w / 2 - tape_w / 2, w / 2 + tape_w / 2, tape)
                _band(tile, 0, h, w / 2 - 0.5, w / 2 + 0.5, shade * 0.55)
            else:
                _band(tile, h / 2 - tape_w / 2, h / 2 + tape_w / 2, 0, w, tape)
                _band(tile, h / 2 - 0.5, h / 2 + 0.5, 0, w, shade * 0.55)
        elif rng.random() < 0.7:  # the tape's end folded over the top edge
            _band(
                tile, 0, rng.uniform(0.05, 0.12) * ppm, w / 2 - tape_w / 2, w / 2 + tape_w / 2, tape
            )
        if not top and rng.random() < 0.45:  # a shipping label or printed marks
            lw, lh = rng.uniform(0.07, 0.14) * ppm, rng.uniform(0.05, 0.1) * ppm
            y, x = rng.uniform(0.15, 0.75) * h, rng.uniform(0.1, 0.9) * w - lw / 2
            if rng.random() < 0.5:
                _band(tile, y, y + lh, x, x + lw, 0.85)
                for k in range(3):
                    yy = y + lh * (0.25 + 0.22 * k)
                    _band(tile, yy, yy + 1, x + 2, x + lw * rng.uniform(0.4, 0.9), 0.3)
            else:
                _band(tile, y, y + lh * 0.3, x, x + lw, shade * 0.45)
        img[r0:r1, c0:c1] = tile

    def styled_tile(
        self,
        img: np.ndarray,
        r0: int,
        r1: int,
        c0: int,
        c1: int,
        shade: float,
        ppm: float,
        top: bool,
        look: Appearance,
    ) -> None:
        """An obstacle box's face in one of the non-project looks (see Appearance)."""
        rng = self.rng
        h, w = r1 - r0, c1 - c0
        if h < 2 or w < 2:
            return
        tile = np.full((h, w), shade, np.float32)
        if look.obstacle in ("noise", "patches"):
            amp = look.obstacle_noise
            tile *= 1 + amp * _smooth(rng, h, w, rng.uniform(0.05, 0.2) * ppm)
            tile *= 1 + 0.5 * amp * rng.standard_normal((h, w)).astype(np.float32)
        if look.obstacle == "tape":
            tape_w = rng.uniform(0.03, 0.07) * ppm
            tone = float(np.clip(shade * rng.uniform(0.6, 1.5), 0.05, 1.0))
            if rng.random() < 0.5:
                _band(tile, 0, h, w / 2 - tape_w / 2, w / 2 + tape_w / 2, tone)
            else:
                _band(tile, h / 2 - tape_w / 2, h / 2 + tape_w / 2, 0, w, tone)
        if look.obstacle == "patches":
            for _ in range(int(rng.integers(1, 4))):
                pw, ph = rng.uniform(0.05, 0.25) * w, rng.uniform(0.05, 0.25) * h
                y, x = rng.uniform(0, h - ph), rng.uniform(0, w - pw)
                _band(tile, y, y + ph, x, x + pw, float(rng.uniform(0.1, 0.95)))
        img[r0:r1, c0:c1] = tile

    def wood(self, tw: int, th: int, shade: float, along_rows: bool = True) -> np.ndarray:
        img = np.full((th, tw), shade, np.float32)
        img *= 1 + 0.08 * _streaks(self.rng, th, tw, along_rows, cells=4)
        img *= 1 + 0.04 * _smooth(self.rng, th, tw, 12)
        return img

    def metal(self, tw: int, th: int, shade: float, h_m: float, ppm: float) -> np.ndarray:
        img = np.full((th, tw), shade, np.float32)
        img *= 1 + 0.02 * _streaks(self.rng, th, tw, along_rows=False, cells=3)
        if h_m > 0.6:  # a cabinet: drawer gaps and handles
            n = max(2, round(h_m / 0.35))
            for k in range(1, n):
                r = k * th / n
                _band(img, r - 1, r + 1, 0, tw, shade * 0.4)
                _band(img, r - th / n / 2 - 1, r - th / n / 2 + 2, tw * 0.4, tw * 0.6, shade * 0.5)
        return img

    def plain(self, tw: int, th: int, shade: float, amp: float, cell: float) -> np.ndarray:
        img = np.full((th, tw), shade, np.float32)
        img *= 1 + amp * _smooth(self.rng, th, tw, cell)
        return img

    def fabric(self, tw: int, th: int, shade: float, w_m: float, ppm: float) -> np.ndarray:
        img = np.full((th, tw), shade, np.float32)
        img *= 1 + 0.07 * self.rng.standard_normal((th, tw)).astype(np.float32)
        img *= 1 + 0.05 * _smooth(self.rng, th, tw, 10)
        n = max(1, round(w_m / 0.65))  # cushions
        for k in range(1, n):
            c = k * tw / n
            _band(img, 0, th, c - 1, c + 1, shade * 0.6)
        return img

    def books(self, tw: int, th: int, shade: float, ppm: float) -> np.ndarray:
        rng = self.rng
        img = self.wood(tw, th, shade)
        shelf = 0.38 * ppm
        board = max(2, int(0.025 * ppm))
        r = 0.0
        while r < th:
            top, bottom = r + board, min(th, r + shelf)
            c = board
            while c < tw - board:
                bw = rng.uniform(0.02, 0.06) * ppm
                if rng.random() < 0.85:
                    bh = (bottom - top) * rng.uniform(0.6, 0.95)
                    _band(
                        img, bottom - bh, bottom, c, min(c + bw, tw - board), rng.uniform(0.12, 0.8)
                    )
                c += bw
            _band(img, r, r + board, 0, tw, shade * 1.15)
            r += shelf
        _band(img, 0, th, 0, board, shade)
        _band(img, 0, th, tw - board, tw, shade)
        return img


def _lit(albedo: np.ndarray, normal: np.ndarray, lighting: Lighting) -> float:
    """The radiance factor of a face: ambient + key * Lambert."""
    return lighting.ambient + lighting.key_intensity * max(0.0, float(normal @ lighting.key_unit))


def _to_dn(radiance: np.ndarray) -> np.ndarray:
    return np.clip(radiance * RADIANCE_SCALE, 0, 255).astype(np.uint8)


# -- the camera ------------------------------------------------------------------------


class Camera:
    """Renders the AI-deck's view of a scenario (see the module docstring).

    `seed` drives the textures and the noise (a fresh noise draw per frame);
    None takes the scenario's seed. Two cameras with equal arguments render
    identical sequences of frames.
    """

    def __init__(
        self,
        config: CameraConfig,
        scenario: Scenario,
        seed: int | None = None,
        appearance: Appearance | None = None,
    ) -> None:
        self.config = cfg = config
        # None: the project's look, exactly as before Appearance existed.
        self.appearance = appearance
        self.scenario = scenario.validate()
        for o in scenario.obstacles:
            if o.id > _MAX_OBSTACLE_ID:
                raise ValueError(f"obstacle id {o.id} > {_MAX_OBSTACLE_ID}: the id buffer is uint8")
        self.seed = scenario.seed if seed is None else int(seed)
        tex_seq, noise_seq = np.random.SeedSequence([self.seed, 0x5EED]).spawn(2)
        self._tex_seq = tex_seq
        self._rng = np.random.default_rng(noise_seq)
        self.K = cfg.K
        self._build_scene()
        self._build_order()
        self._stages = self._build_stages()
        self.frames = 0

    # ---- construction: geometry and textures

    def _build_scene(self) -> None:
        sc, lighting = self.scenario, self.scenario.lighting
        self.solids: list[_Solid] = []
        for o in sc.obstacles:
            self.solids.append(self._obstacle_solid(o, lighting))
        for b in sc.distractors:
            self.solids.append(self._clutter_solid(b, lighting))
        self.room_surfaces = self._room_surfaces(sc.room, lighting)
        self._obstacle_solids = [s for s in self.solids if s.obstacle is not None]
        # Every solid face in one array, for one vectorised transform per frame.
        self._faces = np.array([f.corners for s in self.solids for f in s.surfaces]).reshape(
            -1, 4, 3
        )
        self._normals = np.array([f.normal for s in self.solids for f in s.surfaces]).reshape(-1, 3)
        self._face_solid = np.array(
            [i for i, s in enumerate(self.solids) for _ in s.surfaces], dtype=np.int64
        )
        self._room_faces = np.array([f.corners for f in self.room_surfaces])
        self._room_normals = np.array([f.normal for f in self.room_surfaces])
        # Shows only through cracks between faces, or when the camera leaves the room.
        self._background = int(min(255, sc.room.wall_shade * lighting.ambient * RADIANCE_SCALE))

    def _cuboid_faces(
        self,
        center: np.ndarray,
        size: Sequence[float],
        yaw_deg: float,
        ppm: float,
        texture_fn: Callable,
        floor_standing: bool,
    ) -> list[_Surface]:
        c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        ax, ay, az = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
        hx, hy, hz = (v / 2 for v in size)
        specs = [
            (ax, az, hy, hz, hx),
            (-ax, az, hy, hz, hx),
            (ay, az, hx, hz, hy),
            (-ay, az, hx, hz, hy),
            (az, ax, hy, hx, hz),
        ]
        if not floor_standing:  # the bottom face is visible only from below
            specs.append((-az, ax, hy, hx, hz))
        return [
            _rect(center + n * d, n, up, hw, hh, ppm, texture_fn, self._face_seed())
            for n, up, hw, hh, d in specs
        ]

    def _face_seed(self) -> np.random.SeedSequence:
        return self._tex_seq.spawn(1)[0]

    def _obstacle_solid(self, o: Obstacle, lighting: Lighting) -> _Solid:
        depth, width, height = o.size
        center = np.array([o.x, o.y, height / 2])
        boxes = o.boxes()
        ppm = self.config.texture_ppm
        look = self.appearance

        def texture(tex, tw, th, tl, eu, ev, n):
            img = np.empty((th, tw), np.float32)
            top = abs(n[2]) > 0.5
            w_m, h_m = np.linalg.norm(eu) * tw, np.linalg.norm(ev) * th
            nu, nv = max(1, round(w_m / BOX_EDGE)), max(1, round(h_m / BOX_EDGE))
            for i in range(nv):
                for j in range(nu):
                    r0, r1 = round(i * th / nv), round((i + 1) * th / nv)
                    c0, c1 = round(j * tw / nu), round((j + 1) * tw / nu)
                    # Which of the obstacle's boxes this tile is a face of.
                    p = tl + eu * (c0 + c1) / 2 + ev * (r0 + r1) / 2 - n * BOX_EDGE / 4
                    box = min(boxes, key=lambda b: float(np.sum((np.array(b.center) - p) ** 2)))
                    if look is None or look.obstacle == "project":
                        tex.cardboard_tile(img, r0, r1, c0, c1, box.shade, ppm, top)
                    else:
                        tex.styled_tile(img, r0, r1, c0, c1, box.shade, ppm, top, look)
                    if look is not None and look.obstacle not in ("project", "seams"):
                        continue  # these looks have no seams between the boxes
                    if i > 0:  # the seam between two stacked or adjacent boxes
                        _band(img, r0 - 1, r0 + 1, c0, c1, box.shade * 0.45)
                    if j > 0:
                        _band(img, r0, r1, c0 - 1, c0 + 1, box.shade * 0.45)
            return _to_dn(img * _lit(img, n, lighting) * _contact(th, ev, tl, n))

        faces = self._cuboid_faces(center, (depth, width, height), o.yaw_deg, ppm, texture, True)
        return _Solid(faces, o.footprint(), o.id + 1, o, center)

    def _clutter_solid(self, b: Box, lighting: Lighting) -> _Solid:
        ppm = self.config.clutter_ppm
        floor_standing = b.bottom <= 1e-6

        def texture(tex, tw, th, tl, eu, ev, n):
            top = abs(n[2]) > 0.5
            w_m, h_m = np.linalg.norm(eu) * tw, np.linalg.norm(ev) * th
            shade, mat = b.shade, b.material
            if mat == "cardboard":
                img = np.empty((th, tw), np.float32)
                tex.cardboard_tile(img, 0, th, 0, tw, shade, ppm, top)
            elif mat == "wood":
                img = tex.wood(tw, th, shade)
                # A desk: the knee space under its top on the long sides.
                if not top and w_m > 1.0 and 0.5 < h_m < 0.9:
                    _band(img, 0.06 * ppm, th, 0.45 * ppm, tw - 0.45 * ppm, shade * 0.45)
            elif mat == "metal":
                img = tex.metal(tw, th, shade, 0.0 if top else h_m, ppm)
            elif mat == "fabric":
                img = tex.fabric(tw, th, shade, w_m if not top else 0.0, ppm)
            elif mat == "books":
                img = (
                    tex.books(tw, th, shade, ppm)
                    if (not top and w_m >= 0.6)
                    else tex.wood(tw, th, shade)
                )
            elif mat == "plastic":
                img = tex.plain(tw, th, shade, 0.015, 20)
            else:  # paint
                img = tex.plain(tw, th, shade, 0.03, 15)
            contact = _contact(th, ev, tl, n) if floor_standing else 1.0
            return _to_dn(img * _lit(img, n, lighting) * contact)

        faces = self._cuboid_faces(
            np.array(b.center), b.size, b.yaw_deg, ppm, texture, floor_standing
        )
        return _Solid(faces, b.footprint(), 0, None, np.array(b.center))

    def _room_surfaces(self, room: Room, lighting: Lighting) -> list[_Surface]:
        ppm = self.config.room_ppm
        xc, yc = (room.x_min + room.x_max) / 2, (room.y_min + room.y_max) / 2
        hx, hy, hz = (room.x_max - room.x_min) / 2, (room.y_max - room.y_min) / 2, room.height / 2
        solids = self.solids

        look = self.appearance

        def floor_tex(tex, tw, th, tl, eu, ev, n):
            if look is None or look.floor == "project":
                img = _floor_albedo(tex, room, tw, th, ppm)
            else:
                img = _plain_albedo(tex, room.floor_shade, look.floor, look.room_noise, tw, th, ppm)
            ambient, key = _floor_shadows(solids, lighting, tw, th, tl, eu, ev)
            return _to_dn(img * (lighting.ambient * ambient + key))

        def ceiling_tex(tex, tw, th, tl, eu, ev, n):
            img = tex.plain(tw, th, 0.8, 0.02, 30)
            tile = 0.6 * ppm
            for r in np.arange(0, th, tile):
                _band(img, r - 0.5, r + 0.5, 0, tw, 0.55)
            for c in np.arange(0, tw, tile):
                _band(img, 0, th, c - 0.5, c + 0.5, 0.55)
            rad = img * (lighting.ambient * 1.1)
            for r in np.arange(tile, th - tile, 4 * tile):  # light panels, emissive
                for c in np.arange(tile, tw - tile, 3 * tile):
                    _band(rad, r, r + tile, c, c + tile, 1.0)
            return _to_dn(rad)

        def wall_tex(tex, tw, th, tl, eu, ev, n):
            if look is None or look.walls == "project":
                img = _wall_albedo(tex, tex.rng, room.wall_shade, tw, th, ppm)
            else:
                img = _plain_albedo(tex, room.wall_shade, look.walls, look.room_noise, tw, th, ppm)
            # Walls are lit from the ceiling: brighter near the top.
            grad = np.linspace(1.1, 0.85, th, dtype=np.float32)[:, None]
            return _to_dn(img * grad * _lit(img, n, lighting) * _contact(th, ev, tl, n))

        x, y, z = np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), np.array([0, 0, 1.0])
        return [
            _rect((xc, yc, 0.0), z, x, hy, hx, ppm, floor_tex, self._face_seed()),
            _rect((xc, yc, room.height), -z, x, hy, hx, ppm, ceiling_tex, self._face_seed()),
            _rect((room.x_min, yc, hz), x, z, hy, hz, ppm, wall_tex, self._face_seed()),
            _rect((room.x_max, yc, hz), -x, z, hy, hz, ppm, wall_tex, self._face_seed()),
            _rect((xc, room.y_min, hz), y, z, hx, hz, ppm, wall_tex, self._face_seed()),
            _rect((xc, room.y_max, hz), -y, z, hx, hz, ppm, wall_tex, self._face_seed()),
        ]

    def _build_order(self) -> None:
        """Pairwise vertical separating planes of the solids' footprints."""
        n = len(self.solids)
        self._sep_n = np.zeros((n, n, 2))
        self._sep_m = np.zeros((n, n))
        self._sep_side = np.zeros((n, n))  # side of solid i w.r.t. the plane between i and j
        corners = [s.footprint.corners() for s in self.solids]
        for i in range(n):
            for j in range(i + 1, n):
                axis = self.solids[i].footprint.separating_axis(self.solids[j].footprint)
                if axis is None:  # validate() forbids this; keep going with no constraint
                    continue
                pi, pj = corners[i] @ axis, corners[j] @ axis
                m = (pi.max() + pj.min()) / 2 if pi.max() < pj.min() else (pj.max() + pi.min()) / 2
                side = 1.0 if pi.mean() > m else -1.0
                self._sep_n[i, j] = self._sep_n[j, i] = axis
                self._sep_m[i, j] = self._sep_m[j, i] = m
                self._sep_side[i, j], self._sep_side[j, i] = side, -side

    # ---- construction: the image pipeline

    def _build_stages(self) -> list[Callable[[np.ndarray, float, float], np.ndarray]]:
        """The fixed chain of image stages for this config: fn(img, yaw_rate, gain) -> img."""
        cfg = self.config
        h, w = cfg.height, cfg.width
        stages: list[Callable[[np.ndarray, float, float], np.ndarray]] = []
        if cfg.motion_blur and cfg.blur_scale > 0:
            scale = cfg.blur_scale

            def motion_blur(img: np.ndarray, yaw_rate: float, gain: float) -> np.ndarray:
                n = round(abs(yaw_rate) * scale)
                return cv2.blur(img, (n, 1)) if n >= 2 else img

            stages.append(motion_blur)
        if cfg.optics_blur_sigma > 0:
            sigma = cfg.optics_blur_sigma
            k = 2 * max(1, math.ceil(2.5 * sigma)) + 1

            def optics(img: np.ndarray, yaw_rate: float, gain: float) -> np.ndarray:
                return cv2.GaussianBlur(img, (k, k), sigma)

            stages.append(optics)
        uu, vv = np.meshgrid(
            (np.arange(w) + 0.5 - cfg.cx) / cfg.cx, (np.arange(h) + 0.5 - cfg.cy) / cfg.cy
        )
        r2 = (uu**2 + vv**2) / 2  # 1 at the corners
        vignette = (1.0 - cfg.vignetting * r2).astype(np.float32)

        def expose(img: np.ndarray, yaw_rate: float, gain: float) -> np.ndarray:
            return cv2.multiply(img, vignette, scale=gain, dtype=cv2.CV_8U)

        stages.append(expose)
        if cfg.noise_sigma > 0 or cfg.fixed_pattern_sigma > 0 or cfg.row_noise_sigma > 0:
            rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0xB0A7]))
            rows = h + _NOISE_ROWS_PAD
            fpn = rng.normal(0.0, cfg.fixed_pattern_sigma, (1, w))
            bank = [
                np.round(
                    rng.standard_normal((rows, w), dtype=np.float32) * cfg.noise_sigma
                    + rng.normal(0.0, cfg.row_noise_sigma, (rows, 1))
                    + fpn
                ).astype(np.int16)
                for _ in range(cfg.noise_bank)
            ]
            draw = self._rng

            def noise(img: np.ndarray, yaw_rate: float, gain: float) -> np.ndarray:
                frame = bank[int(draw.integers(len(bank)))]
                r = int(draw.integers(_NOISE_ROWS_PAD + 1))
                return cv2.add(img, frame[r : r + h], dtype=cv2.CV_8U)

            stages.append(noise)
        if cfg.gamma != 1.0:
            lut = np.clip(255.0 * (np.arange(256) / 255.0) ** cfg.gamma + 0.5, 0, 255).astype(
                np.uint8
            )

            def tone(img: np.ndarray, yaw_rate: float, gain: float) -> np.ndarray:
                return cv2.LUT(img, lut)

            stages.append(tone)
        return stages

    # ---- per frame

    def project(self, pose: CameraPose, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) m -> (pixels (N, 2) continuous u, v; depth (N,) m along
        the optical axis). Points with depth <= 0 get meaningless pixels."""
        r_wc = camera_rotation(pose)
        pc = (np.asarray(points, float).reshape(-1, 3) - [pose.x, pose.y, pose.z]) @ r_wc
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pc[:, :2] / z[:, None] * self.config.focal_px + [self.config.cx, self.config.cy]
        return uv, z

    def render(
        self, pose: CameraPose, yaw_rate_dps: float = 0.0, exposure: float | None = None
    ) -> Render:
        """The frame seen from `pose`.

        yaw_rate_dps: deg/s, the drone's yaw rate during the exposure (motion blur,
            rolling-shutter skew). exposure: the camera's gain, dimensionless;
            None takes the scenario's lighting.exposure.
        """
        cfg = self.config
        gain = self.scenario.lighting.exposure if exposure is None else float(exposure)
        if not gain > 0 or not math.isfinite(gain):
            raise ValueError(f"exposure must be a finite gain > 0, got {exposure}")
        h, w = cfg.height, cfg.width
        cam = np.array([pose.x, pose.y, pose.z], float)
        r_wc = camera_rotation(pose)
        m_img = self.K @ r_wc.T  # world direction -> homogeneous pixel
        img = np.full((h, w), self._background, np.uint8)
        ids = np.zeros((h, w), np.uint8)

        # The room: seen from inside its faces partition the view, so any order.
        room = self._polygons(self._room_faces, self._room_normals, cam, r_wc)
        for k, (_pts, fixed, box) in room.items():
            self._paint(img, self.room_surfaces[k], fixed, box, m_img, cam)

        # The solids: visible faces, grouped by solid, then drawn back to front.
        polys = self._polygons(self._faces, self._normals, cam, r_wc)
        by_solid: dict[int, list[tuple[int, np.ndarray, tuple[int, int, int, int]]]] = {}
        for k, (_pts, fixed, box) in polys.items():
            by_solid.setdefault(int(self._face_solid[k]), []).append((k, fixed, box))
        order = self._draw_order(by_solid, cam)
        flat_faces = [f for s in self.solids for f in s.surfaces]
        for si in order:
            code = self.solids[si].code
            for k, fixed, box in by_solid[si]:
                cv2.fillConvexPoly(ids, fixed, code, shift=_SHIFT)
                self._paint(img, flat_faces[k], fixed, box, m_img, cam)

        if cfg.rolling_shutter and yaw_rate_dps:
            img, ids = self._rolling_shutter(img, ids, yaw_rate_dps)
        for stage in self._stages:
            img = stage(img, yaw_rate_dps, gain)
        boxes = self._truth(ids, by_solid)
        self.frames += 1
        return Render(img, boxes, ids, pose)

    def _polygons(
        self, faces: np.ndarray, normals: np.ndarray, cam: np.ndarray, r_wc: np.ndarray
    ) -> dict[int, tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]]:
        """Front faces, clipped and projected: index -> (pixels (k, 2), fixed-point
        int32 vertices for fillConvexPoly, screen rectangle x0, y0, x1, y1)."""
        cfg = self.config
        near, f, cx, cy, w, h = cfg.near, cfg.focal_px, cfg.cx, cfg.cy, cfg.width, cfg.height
        pc = (faces - cam) @ r_wc  # (F, 4, 3) camera frame
        # Front-facing: the camera is on the side the normal points to.
        facing = np.einsum("fj,fj->f", normals, cam - faces[:, 0, :]) > 1e-9
        zs = pc[:, :, 2]
        in_front = zs > near
        out: dict[int, tuple[np.ndarray, np.ndarray, tuple[int, int, int, int]]] = {}
        candidates = np.nonzero(facing & in_front.any(axis=1))[0]
        if candidates.size == 0:
            return out
        all_in = in_front[candidates].all(axis=1)
        sub = pc[candidates]
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = sub[:, :, :2] / sub[:, :, 2:3] * f + [cx, cy]
        for n, k in enumerate(candidates):
            if all_in[n]:
                pts = proj[n]
            else:
                clipped = _clip_near(pc[k], near)
                if len(clipped) < 3:
                    continue
                pts = clipped[:, :2] / clipped[:, 2:3] * f + [cx, cy]
            x0 = max(0, math.floor(pts[:, 0].min()))
            x1 = min(w, math.ceil(pts[:, 0].max()))
            y0 = max(0, math.floor(pts[:, 1].min()))
            y1 = min(h, math.ceil(pts[:, 1].max()))
            if x1 <= x0 or y1 <= y0:
                continue
            # Pixel (i, j) has its centre at (i + 0.5, j + 0.5): cv2 rasterises centres.
            fixed = np.round((pts - 0.5) * _ONE).astype(np.int32)
            out[int(k)] = (pts, fixed, (x0, y0, x1, y1))
        return out

    def _paint(
        self,
        img: np.ndarray,
        surf: _Surface,
        fixed: np.ndarray,
        box: tuple[int, int, int, int],
        m_img: np.ndarray,
        cam: np.ndarray,
    ) -> None:
        """Fills one face's polygon with its texture, warped by the plane's homography."""
        x0, y0, x1, y1 = box
        bw, bh = x1 - x0, y1 - y0
        if bw * bh < FLAT_FACE_PX:
            cv2.fillConvexPoly(img, fixed, surf.mean, shift=_SHIFT)
            return
        # texel (j, i) -> world origin + j eu + i ev -> continuous pixel -> this rectangle's index.
        hom = m_img @ np.column_stack([surf.eu, surf.ev, surf.origin - cam])
        hom = np.array([[1.0, 0.0, -0.5 - x0], [0.0, 1.0, -0.5 - y0], [0.0, 0.0, 1.0]]) @ hom
        warped = cv2.warpPerspective(
            surf.texture, hom, (bw, bh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        mask = np.zeros((bh, bw), np.uint8)
        cv2.fillConvexPoly(
            mask, fixed - np.array([x0 * _ONE, y0 * _ONE], np.int32), 255, shift=_SHIFT
        )
        cv2.copyTo(warped, mask, img[y0:y1, x0:x1])

    def _draw_order(self, by_solid: dict[int, list], cam: np.ndarray) -> list[int]:
        """Solids back to front (see the module docstring, step 2)."""
        vis = np.array(sorted(by_solid), dtype=np.int64)
        if vis.size <= 1:
            return [int(v) for v in vis]
        rects = np.array(
            [
                [
                    min(b[2][0] for b in by_solid[s]),
                    min(b[2][1] for b in by_solid[s]),
                    max(b[2][2] for b in by_solid[s]),
                    max(b[2][3] for b in by_solid[s]),
                ]
                for s in vis
            ]
        )
        overlap = (
            (rects[:, None, 0] < rects[None, :, 2])
            & (rects[None, :, 0] < rects[:, None, 2])
            & (rects[:, None, 1] < rects[None, :, 3])
            & (rects[None, :, 1] < rects[:, None, 3])
        )
        sub = np.ix_(vis, vis)
        cam_side = np.sign(self._sep_n[sub] @ cam[:2] - self._sep_m[sub])
        # after[i, j]: i is on the camera's side of the plane between i and j, so it
        # may hide j and must be drawn after it.
        after = overlap & (cam_side == self._sep_side[sub]) & (cam_side != 0)
        np.fill_diagonal(after, False)
        dist = np.hypot(*(np.array([self.solids[s].center[:2] for s in vis]) - cam[:2]).T)
        if not after.any():
            return [int(vis[i]) for i in np.argsort(-dist, kind="stable")]
        waiting = after.sum(axis=1).tolist()
        heap = [(-dist[i], i) for i in range(len(vis)) if waiting[i] == 0]
        heapq.heapify(heap)
        order: list[int] = []
        placed = np.zeros(len(vis), bool)
        while len(order) < len(vis):
            if not heap:  # a cycle: no exact order exists; take the farthest left
                i = int(np.argmax(np.where(placed, -np.inf, dist)))
            else:
                i = heapq.heappop(heap)[1]
                if placed[i]:
                    continue
            placed[i] = True
            order.append(int(vis[i]))
            for m in np.nonzero(after[:, i])[0]:
                waiting[m] -= 1
                if waiting[m] == 0 and not placed[m]:
                    heapq.heappush(heap, (-dist[m], int(m)))
        return order

    def _rolling_shutter(
        self, img: np.ndarray, ids: np.ndarray, yaw_rate_dps: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rows are read top to bottom over readout_time_s; while the drone turns
        left (yaw rate > 0) the scene moves right, so later rows see it further right."""
        cfg = self.config
        s = cfg.focal_px * math.radians(yaw_rate_dps) * cfg.readout_time_s / cfg.height  # px/row
        cy_idx = cfg.cy - 0.5
        m = np.array([[1.0, s, -s * cy_idx], [0.0, 1.0, 0.0]])
        size = (cfg.width, cfg.height)
        img = cv2.warpAffine(img, m, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        ids = cv2.warpAffine(ids, m, size, flags=cv2.INTER_NEAREST, borderValue=0)
        return img, ids

    def _truth(self, ids: np.ndarray, by_solid: dict[int, list]) -> list[TruthBox]:
        cfg = self.config
        out = []
        scratch = None
        for si, s in enumerate(self.solids):
            if s.obstacle is None or si not in by_solid:
                continue
            mask = cv2.compare(ids, s.code, cv2.CMP_EQ)
            pixels = cv2.countNonZero(mask)
            if pixels == 0:
                continue
            x, y, bw, bh = cv2.boundingRect(mask)
            if bw < cfg.min_box_px or bh < cfg.min_box_px:
                continue
            if scratch is None:
                scratch = np.zeros_like(ids)
            else:
                scratch.fill(0)
            for _, fixed, _ in by_solid[si]:
                cv2.fillConvexPoly(scratch, fixed, 1, shift=_SHIFT)
            alone = max(cv2.countNonZero(scratch), pixels)
            out.append(
                TruthBox(
                    s.obstacle.id,
                    s.obstacle.cls,
                    float(x),
                    float(y),
                    float(x + bw),
                    float(y + bh),
                    pixels / alone,
                    pixels,
                )
            )
        out.sort(key=lambda b: b.obstacle_id)
        return out


def _clip_near(poly: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman against the plane z = near (camera frame), keeping z >= near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out).reshape(-1, 3)


def _contact(th: int, ev: np.ndarray, tl: np.ndarray, n: np.ndarray) -> np.ndarray | float:
    """Darkening of a vertical face near the floor (ambient occlusion), per texel row."""
    if abs(n[2]) > 0.5:
        return 1.0
    z = tl[2] + ev[2] * (np.arange(th) + 0.5)
    return (1.0 - 0.35 * np.exp(-np.maximum(z, 0.0) / 0.04)).astype(np.float32)[:, None]


def _floor_albedo(tex: _Textures, room: Room, tw: int, th: int, ppm: float) -> np.ndarray:
    rng, shade = tex.rng, room.floor_shade
    img = np.full((th, tw), shade, np.float32)
    if room.floor == "carpet":  # 0.5 m carpet tiles, pile turned a quarter on alternate tiles
        tile = 0.5 * ppm
        for r in np.arange(0, th, tile):
            for c in np.arange(0, tw, tile):
                k = (int(r // tile) + int(c // tile)) % 2
                a, b, cc, d = int(r), int(min(th, r + tile)), int(c), int(min(tw, c + tile))
                hh, ww = b - a, d - cc
                if hh < 2 or ww < 2:
                    continue
                t = (
                    1
                    + rng.normal(0, 0.04)
                    + 0.05 * _streaks(rng, hh, ww, bool(k), cells=max(2, ww // 3))
                )
                img[a:b, cc:d] *= t
        img *= 1 + 0.08 * rng.standard_normal((th, tw)).astype(np.float32)
        for r in np.arange(0, th, tile):
            _band(img, r - 0.5, r + 0.5, 0, tw, 0.9, "mul")
        for c in np.arange(0, tw, tile):
            _band(img, 0, th, c - 0.5, c + 0.5, 0.9, "mul")
    elif room.floor == "tiles":  # 0.3 m vinyl tiles with grout and speckles
        tile = 0.3 * ppm
        img *= 1 + 0.05 * _smooth(rng, th, tw, 0.2 * ppm)
        img *= 1 + 0.06 * (rng.random((th, tw)) > 0.97).astype(np.float32)
        for r in np.arange(0, th, tile):
            _band(img, r - 0.5, r + 0.5, 0, tw, shade * 0.6)
        for c in np.arange(0, tw, tile):
            _band(img, 0, th, c - 0.5, c + 0.5, shade * 0.6)
    else:  # wooden planks, staggered
        plank_w, plank_l = 0.15 * ppm, 1.2 * ppm
        img = tex.wood(tw, th, shade, along_rows=False)
        for k, c in enumerate(np.arange(0, tw, plank_w)):
            _band(img, 0, th, c - 0.5, c + 0.5, shade * 0.5)
            off = (k * 0.37 % 1.0) * plank_l
            for r in np.arange(off, th, plank_l):
                _band(img, r - 0.5, r + 0.5, c, c + plank_w, shade * 0.5)
            _band(img, 0, th, c, c + plank_w, 1 + rng.normal(0, 0.06), "mul")
    return img


def _plain_albedo(
    tex: _Textures, shade: float, kind: str, amp: float, tw: int, th: int, ppm: float
) -> np.ndarray:
    """A floor or wall without the project's materials: "plain" is one shade (the
    featureless band an independent renderer shows), "noise" blotches of strength amp."""
    img = np.full((th, tw), shade, np.float32)
    if kind == "noise":
        img *= 1 + amp * _smooth(tex.rng, th, tw, tex.rng.uniform(0.1, 0.6) * ppm)
        img *= 1 + 0.4 * amp * tex.rng.standard_normal((th, tw)).astype(np.float32)
    return np.maximum(img, 0.0)


def _floor_shadows(
    solids: list[_Solid],
    lighting: Lighting,
    tw: int,
    th: int,
    tl: np.ndarray,
    eu: np.ndarray,
    ev: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(ambient occlusion factor, key-light radiance) per floor texel: soft contact
    darkening around every solid standing on the floor and its cast shadow."""

    # world (x, y) -> texel (col, row): solve tl + col eu + row ev (eu, ev orthogonal).
    def to_tex(xy: np.ndarray) -> np.ndarray:
        d = xy - tl[:2]
        col = d @ eu[:2] / (eu[:2] @ eu[:2])
        row = d @ ev[:2] / (ev[:2] @ ev[:2])
        return np.column_stack([col, row])

    ppm = 1.0 / float(np.linalg.norm(eu))
    occl = np.zeros((th, tw), np.float32)
    shadow = np.zeros((th, tw), np.float32)
    key = lighting.key_unit
    for s in solids:
        corners = s.footprint.corners()
        pts = np.round((to_tex(corners) - 0.5) * _ONE).astype(np.int32)
        cv2.fillConvexPoly(occl, pts, 1.0, shift=_SHIFT)
        if key[2] > 0.05:
            top = max(float(np.max(f.corners[:, 2])) for f in s.surfaces)
            shifted = corners - key[:2] / key[2] * top
            hull = cv2.convexHull(np.vstack([to_tex(corners), to_tex(shifted)]).astype(np.float32))
            hull = np.round((hull.reshape(-1, 2) - 0.5) * _ONE).astype(np.int32)
            cv2.fillConvexPoly(shadow, hull, 1.0, shift=_SHIFT)
    ao = 1.0 - 0.45 * cv2.GaussianBlur(occl, (0, 0), 0.06 * ppm + 0.5)
    soft = cv2.GaussianBlur(shadow, (0, 0), 0.04 * ppm + 0.5)
    key_rad = lighting.key_intensity * max(0.0, float(key[2])) * (1.0 - 0.85 * soft)
    return ao, key_rad * ao


def _wall_albedo(
    tex: _Textures, rng: np.random.Generator, shade: float, tw: int, th: int, ppm: float
) -> np.ndarray:
    """Paint with a skirting board and office fixtures: doors, windows, whiteboards, posters."""
    img = tex.plain(tw, th, shade, 0.035, 0.4 * ppm)
    img *= 1 + 0.01 * rng.standard_normal((th, tw)).astype(np.float32)
    w_m, h_m = tw / ppm, th / ppm

    def z_row(z: float) -> float:  # height above the floor -> texel row
        return (h_m - z) * ppm

    slots = np.arange(0.3, w_m - 1.6, 1.9)
    for x in slots:
        kind = rng.choice(
            ["door", "window", "whiteboard", "poster", "none"], p=[0.2, 0.2, 0.15, 0.3, 0.15]
        )
        x += rng.uniform(0, 0.3)
        c0 = x * ppm
        if kind == "door" and h_m > 2.1:
            dshade = rng.uniform(0.3, 0.6)
            _band(img, z_row(2.08), z_row(0), c0 - 3, c0 + 0.96 * ppm, dshade * 0.6)
            _band(img, z_row(2.05), z_row(0), c0, c0 + 0.9 * ppm, dshade)
            _band(img, z_row(1.07), z_row(1.02), c0 + 0.75 * ppm, c0 + 0.85 * ppm, 0.85)
        elif kind == "window":
            z0, z1 = 0.9, min(h_m - 0.2, 2.1)
            _band(img, z_row(z1), z_row(z0), c0, c0 + 1.2 * ppm, 0.4)
            _band(img, z_row(z1) + 3, z_row(z0) - 3, c0 + 3, c0 + 1.2 * ppm - 3, 1.3)
            _band(img, z_row(z1), z_row(z0), c0 + 0.6 * ppm - 1, c0 + 0.6 * ppm + 1, 0.4)
        elif kind == "whiteboard":
            z0 = 0.9
            _band(img, z_row(z0 + 1.0), z_row(z0), c0, c0 + 1.5 * ppm, 0.5)
            _band(img, z_row(z0 + 1.0) + 2, z_row(z0) - 2, c0 + 2, c0 + 1.5 * ppm - 2, 0.92)
            for _ in range(int(rng.integers(0, 6))):
                r = z_row(z0 + rng.uniform(0.2, 0.9))
                c = c0 + rng.uniform(0.1, 1.0) * ppm
                _band(img, r, r + 1, c, c + rng.uniform(0.1, 0.4) * ppm, rng.uniform(0.2, 0.5))
        elif kind == "poster":
            z0 = rng.uniform(1.0, 1.4)
            pw, ph = rng.uniform(0.4, 0.7), rng.uniform(0.5, 0.8)
            base = rng.uniform(0.2, 0.9)
            r0, r1 = z_row(z0 + ph), z_row(z0)
            patch = base * (1 + 0.25 * _smooth(rng, max(2, int(r1 - r0)), max(2, int(pw * ppm)), 6))
            a = round(r0)
            c = round(c0)
            ph_px, pw_px = patch.shape
            sl = img[a : a + ph_px, c : c + pw_px]
            sl[...] = patch[: sl.shape[0], : sl.shape[1]]
    # the skirting board and, now and then, a socket
    _band(img, z_row(0.08), th, 0, tw, shade * 0.45)
    for x in np.arange(rng.uniform(0.5, 2.0), w_m, rng.uniform(2.0, 4.0)):
        _band(img, z_row(0.35), z_row(0.27), x * ppm, (x + 0.08) * ppm, 0.9)
    return img
