"""Domain randomisation of the data set's frames (`nanonav dataset`, on by default).

A detector trained on frames of one renderer learns that renderer: its cardboard
seams and tape, its floors, its lighting. Here each frame of the data set is drawn
from one of a few named appearance *families*, so that a training run can hold
one family out entirely and be evaluated on it:

- ``project``: today's look (cardboard, the room's materials, today's lighting
  and sensor ranges);
- ``flat``: flat-shaded boxes (with or without seams), plain floors and walls,
  flat clutter: what an independent renderer without textures shows;
- ``textured``: noisy, taped or printed boxes, blotchy floors and walls;
- ``dark``: any surface, dim ambient light, low exposure, strong read noise.

Outside ``project`` the lighting and the HM01B0's sensor effects are drawn from
ranges wider than today's. In every family the frame gets hard negatives (box-like
furniture of other sizes than the four classes, dark cabinets, wall panels,
doorways, floor mats with their edges, at grey levels near the obstacles') and
extra roll, pitch and height jitter.

Everything here is drawn from its own stream, `rng(seed, k)`, after the view's
geometry: image k still depends only on (seed, k), and with randomisation off the
data set is byte for byte what it was. The camera renders the project's look
unless given an `Appearance`; only this module makes one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from ocu.sim.camera import Appearance, CameraConfig, CameraPose
from ocu.sim.world import DRONE_RADIUS, OBSTACLE_CLASSES, Box, Lighting, Obstacle, Scenario

__all__ = ["FAMILIES", "Randomisation", "RandomisedView", "draw_family", "randomise"]

FAMILIES = ("project", "flat", "textured", "dark")
_STREAM = 0xD0A1  # tags the randomisation's stream apart from the geometry's
# Sorted sides (m) of the four classes: a hard negative must not match one of them.
_CLASS_SIDES = [tuple(sorted(Obstacle(0, c, 0.0, 0.0).size)) for c in OBSTACLE_CLASSES]
_CLASS_SIDE_TOL = 0.12  # m, a piece with every side this close to a class's is redrawn
_PIECES = ("furniture", "cabinet", "panel", "doorway", "mat")


@dataclass(frozen=True)
class Randomisation:
    """The knobs of the domain randomisation. Ranges are (low, high), drawn uniformly."""

    families: tuple[str, ...] = FAMILIES  # drawn with equal odds per image; drop one to hold it out
    # Lighting outside "project" (today: ambient 0.25-0.65, key 0.2-0.8, elevation 30-85 deg).
    ambient: tuple[float, float] = (0.12, 0.85)
    key_intensity: tuple[float, float] = (0.05, 1.2)
    key_elevation_deg: tuple[float, float] = (8.0, 89.0)
    dark_ambient: tuple[float, float] = (0.06, 0.25)  # the "dark" family's ambient
    # The HM01B0 outside "project" (today: gain 0.5-1.8, noise 1-5 DN, gamma 0.8-1.25, ...).
    exposure: tuple[float, float] = (0.35, 2.6)  # gain, log-uniform
    dark_exposure: tuple[float, float] = (0.35, 1.0)  # the "dark" family's gain
    noise_sigma: tuple[float, float] = (0.5, 8.0)  # DN, temporal read noise
    dark_noise_sigma: tuple[float, float] = (4.0, 12.0)  # DN, the "dark" family's
    gamma: tuple[float, float] = (0.6, 1.7)
    vignetting: tuple[float, float] = (0.0, 0.6)
    optics_blur: tuple[float, float] = (0.3, 1.8)  # px, lens softness (Gaussian sigma)
    # Surfaces: relative amplitudes of the noisy looks (see camera.Appearance).
    obstacle_noise: tuple[float, float] = (0.03, 0.25)
    room_noise: tuple[float, float] = (0.05, 0.4)
    # Hard negatives: pieces placed in view, none of the four classes' sizes.
    hard_negatives: tuple[int, int] = (1, 5)  # pieces tried per frame
    distractor_shade_delta: float = 0.12  # their albedo within this of the obstacles' (0.35-0.7)
    # Attitude and height jitter added to the view's (flight: a few deg, a few cm).
    tilt_std_deg: float = 3.0  # deg, extra roll and pitch, clipped at 3 std
    height_std_m: float = 0.05  # m, extra height, the result kept in 0.1 - 1.2 m

    def __post_init__(self) -> None:
        problems = []
        if not self.families:
            problems.append("families must not be empty")
        unknown = [f for f in self.families if f not in FAMILIES]
        if unknown:
            problems.append(f"unknown families {unknown}; expected some of {list(FAMILIES)}")
        if len(set(self.families)) != len(self.families):
            problems.append("families must not repeat")
        for name in (
            "ambient",
            "key_intensity",
            "key_elevation_deg",
            "dark_ambient",
            "exposure",
            "dark_exposure",
            "noise_sigma",
            "dark_noise_sigma",
            "gamma",
            "vignetting",
            "optics_blur",
            "obstacle_noise",
            "room_noise",
            "hard_negatives",
        ):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi:
                problems.append(f"{name} must be (low, high) with 0 <= low <= high")
        if self.exposure[0] <= 0 or self.dark_exposure[0] <= 0:
            problems.append("exposure ranges must be > 0")
        if not (self.gamma[0] >= 0.1 and self.gamma[1] <= 10.0):
            problems.append("gamma must lie in [0.1, 10]")
        if self.vignetting[1] >= 1.0:
            problems.append("vignetting must be < 1")
        if not (self.obstacle_noise[1] <= 0.5 and self.room_noise[1] <= 0.5):
            problems.append("obstacle_noise and room_noise must be <= 0.5")
        if self.tilt_std_deg < 0 or self.height_std_m < 0:
            problems.append("tilt_std_deg and height_std_m must be >= 0")
        if problems:
            raise ValueError("bad Randomisation: " + "; ".join(problems))

    def without(self, family: str) -> Randomisation:
        """The same knobs with `family` never drawn (held out for evaluation)."""
        return replace(self, families=tuple(f for f in self.families if f != family))

    def only(self, family: str) -> Randomisation:
        """The same knobs, every image of `family`."""
        return replace(self, families=(family,))


@dataclass(frozen=True)
class RandomisedView:
    """A view after randomisation: what the camera is given, and what the COCO file records."""

    scenario: Scenario
    pose: CameraPose
    camera: CameraConfig
    exposure: float
    appearance: Appearance | None  # None: the project's surfaces
    record: dict[str, Any]  # the knobs drawn, for the image's COCO entry


def family_rng(seed: int, index: int) -> np.random.Generator:
    """The randomisation's stream of image `index`: apart from the geometry's."""
    return np.random.default_rng([seed, index, _STREAM])


def draw_family(rng: np.random.Generator, r: Randomisation) -> str:
    return str(r.families[int(rng.integers(len(r.families)))])


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def _log_u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(math.exp(rng.uniform(math.log(lo_hi[0]), math.log(lo_hi[1]))))


def _appearance(rng: np.random.Generator, family: str, r: Randomisation) -> Appearance | None:
    if family == "project":
        return None
    if family == "flat":
        obstacle, floor, walls = str(rng.choice(["flat", "seams"])), "plain", "plain"
    elif family == "textured":
        obstacle = str(rng.choice(["noise", "tape", "patches", "seams"]))
        floor, walls = str(rng.choice(["noise", "project"])), str(rng.choice(["noise", "project"]))
    else:  # dark: any surface
        obstacle = str(rng.choice(["project", "flat", "noise", "seams", "tape", "patches"]))
        floor = str(rng.choice(["project", "plain", "noise"]))
        walls = str(rng.choice(["project", "plain", "noise"]))
    return Appearance(
        obstacle=obstacle,
        floor=floor,
        walls=walls,
        obstacle_noise=round(_u(rng, r.obstacle_noise), 4),
        room_noise=round(_u(rng, r.room_noise), 4),
    )


def _lighting(rng: np.random.Generator, family: str, r: Randomisation) -> Lighting:
    az = rng.uniform(0, 2 * math.pi)
    el = math.radians(_u(rng, r.key_elevation_deg))
    ambient = _u(rng, r.dark_ambient if family == "dark" else r.ambient)
    key = _u(rng, r.key_intensity) * (0.4 if family == "dark" else 1.0)
    return Lighting(
        ambient=round(ambient, 4),
        key_dir=(math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)),
        key_intensity=round(key, 4),
        exposure=1.0,
    )


def _sensor(
    rng: np.random.Generator, family: str, r: Randomisation, base: CameraConfig
) -> tuple[CameraConfig, float]:
    dark = family == "dark"
    cam = replace(
        base,
        noise_sigma=round(_u(rng, r.dark_noise_sigma if dark else r.noise_sigma), 4),
        fixed_pattern_sigma=round(float(rng.uniform(0.0, 2.5)), 4),
        row_noise_sigma=round(float(rng.uniform(0.0, 1.5)), 4),
        gamma=round(_u(rng, r.gamma), 4),
        vignetting=round(_u(rng, r.vignetting), 4),
        optics_blur_sigma=round(_u(rng, r.optics_blur), 4),
    )
    gain = _log_u(rng, r.dark_exposure if dark else r.exposure)
    return cam, round(gain, 4)


def _class_like(size: tuple[float, float, float]) -> bool:
    s = sorted(size)
    return any(
        all(abs(a - b) < _CLASS_SIDE_TOL for a, b in zip(s, c, strict=True)) for c in _CLASS_SIDES
    )


def _shade_near_obstacles(rng: np.random.Generator, r: Randomisation) -> float:
    """An albedo in the obstacles' range (0.35 - 0.7), widened by the delta."""
    d = r.distractor_shade_delta
    return round(float(np.clip(rng.uniform(0.35 - d, 0.7 + d), 0.02, 0.98)), 3)


def _piece(
    rng: np.random.Generator, kind: str, x: float, y: float, yaw: float, r: Randomisation
) -> Box:
    """One hard negative standing at (x, y): see _PIECES."""
    if kind == "cabinet":  # a dark cabinet, taller or wider than a column
        size = (_u(rng, (0.35, 0.6)), _u(rng, (0.6, 1.2)), _u(rng, (0.8, 1.9)))
        return Box((x, y, size[2] / 2), size, yaw, "metal", round(_u(rng, (0.04, 0.2)), 3))
    if kind == "panel":  # a thin panel, floor to some height, a box seen face on
        size = (_u(rng, (0.02, 0.05)), _u(rng, (0.4, 1.3)), _u(rng, (0.35, 1.2)))
        return Box((x, y, size[2] / 2), size, yaw, "paint", _shade_near_obstacles(rng, r))
    if kind == "doorway":  # a dark, door-sized opening standing in the room
        size = (0.04, _u(rng, (0.8, 1.0)), _u(rng, (1.95, 2.1)))
        return Box((x, y, size[2] / 2), size, yaw, "paint", round(_u(rng, (0.03, 0.25)), 3))
    if kind == "mat":  # a floor mat: edges on the featureless floor band
        size = (_u(rng, (0.6, 2.0)), _u(rng, (0.6, 2.0)), 0.01)
        mat = str(rng.choice(["fabric", "paint"]))
        return Box((x, y, 0.005), size, yaw, mat, round(_u(rng, (0.05, 0.9)), 3))
    while True:  # box-like furniture, of no class's size
        size = (_u(rng, (0.2, 1.4)), _u(rng, (0.2, 1.0)), _u(rng, (0.15, 1.3)))
        if not _class_like(size):
            break
    mat = str(rng.choice(["cardboard", "paint", "plastic", "wood"]))
    size = tuple(round(v, 3) for v in size)
    return Box((x, y, size[2] / 2), size, yaw, mat, _shade_near_obstacles(rng, r))


def _hard_negatives(
    rng: np.random.Generator, sc: Scenario, pose: CameraPose, hfov_deg: float, r: Randomisation
) -> list[Box]:
    """Pieces in (or near) the view, clear of everything else and of the camera."""
    taken = [b.footprint() for b in sc.all_boxes()] + sc.footprints()
    out: list[Box] = []
    lo, hi = r.hard_negatives
    wanted = int(rng.integers(lo, hi + 1))
    for _ in range(4 * wanted):  # most spots are taken by wall clutter: try a few
        if len(out) == wanted:
            break
        kind = str(rng.choice(_PIECES))
        bearing = math.radians(pose.yaw_deg + rng.uniform(-0.6, 0.6) * hfov_deg)
        dist = _u(rng, (0.8, 4.0))
        x, y = pose.x + dist * math.cos(bearing), pose.y + dist * math.sin(bearing)
        yaw = round(float(rng.uniform(0, 180)), 2)
        b = _piece(rng, kind, round(x, 3), round(y, 3), yaw, r)
        fp = b.footprint()
        if not sc.room.contains_footprint(fp) or b.top > sc.room.height - 0.05:
            continue
        if any(fp.overlaps(t, 0.08) for t in taken) or fp.contains(pose.x, pose.y, 0.3):
            continue
        out.append(b)
        taken.append(fp)
    return out


def _flat_clutter(b: Box) -> Box:
    """The flat family's clutter: one shade per piece, no texture."""
    return replace(b, material="paint") if b.material != "metal" else b


def _jitter(rng: np.random.Generator, pose: CameraPose, r: Randomisation) -> CameraPose:
    def tilt() -> float:
        s = r.tilt_std_deg
        return float(np.clip(rng.normal(0.0, s), -3 * s, 3 * s))

    z = float(np.clip(pose.z + rng.normal(0.0, r.height_std_m), 0.1, 1.2))
    return replace(
        pose,
        z=round(z, 4),
        pitch_deg=round(pose.pitch_deg + tilt(), 4),
        roll_deg=round(pose.roll_deg + tilt(), 4),
    )


def randomise(
    rng: np.random.Generator,
    family: str,
    r: Randomisation,
    scenario: Scenario,
    pose: CameraPose,
    camera: CameraConfig,
    exposure: float,
) -> RandomisedView:
    """The drawn view in `family`'s look, with hard negatives and attitude jitter."""
    appearance = _appearance(rng, family, r)
    sc, cam, gain = scenario, camera, exposure
    if family != "project":
        sc = replace(sc, lighting=_lighting(rng, family, r))
        cam, gain = _sensor(rng, family, r, camera)
    if family == "flat":
        sc = replace(sc, distractors=tuple(_flat_clutter(b) for b in sc.distractors))
    extra = _hard_negatives(rng, sc, pose, camera.hfov_deg, r)
    if family == "flat":
        extra = [_flat_clutter(b) for b in extra]
    candidate = replace(sc, distractors=sc.distractors + tuple(extra))
    if not candidate.problems(margin=DRONE_RADIUS):
        sc = candidate
    else:  # keep the view rather than lose it to a misplaced piece
        extra = []
    new_pose = _jitter(rng, pose, r)
    lt = sc.lighting
    record = {
        "family": family,
        "obstacle": "project" if appearance is None else appearance.obstacle,
        "floor": "project" if appearance is None else appearance.floor,
        "walls": "project" if appearance is None else appearance.walls,
        "ambient": round(lt.ambient, 4),
        "key_intensity": round(lt.key_intensity, 4),
        "noise_sigma": round(cam.noise_sigma, 4),
        "gamma": round(cam.gamma, 4),
        "vignetting": round(cam.vignetting, 4),
        "optics_blur": round(cam.optics_blur_sigma, 4),
        "hard_negatives": len(extra),
    }
    return RandomisedView(sc, new_pose, cam, gain, appearance, record)
