"""Synthetic detection dataset for the obstacle detector, in COCO format.

What the paper trained on (spec/detector.md): greyscale AI-deck frames of the
four obstacle classes, in an office with a cluttered background, from ~3 m down
to ~0.2 m, under different lighting, with occlusions, split 80/10/10. Here
every frame is rendered by `ocu.sim.camera` in a freshly drawn scene:

- a random office room (size, floor, wall paint, lighting direction and
  strength) with clutter along the walls and a few small cardboard boxes of
  other sizes standing around (hard negatives);
- a target obstacle whose class is balanced over the split, seen from any
  bearing, 0.2 - 3 m from its nearest face, at flight height mostly (0.3 m)
  and sometimes higher, yawed so it sits anywhere across the image (now and
  then partly out of frame), with the roll and pitch jitter of a flying drone,
  sometimes turning fast enough to blur, with or without rolling-shutter skew;
- now and then a second obstacle between the camera and the target, hiding
  part of it (boxes are those of the visible part);
- about 10 % negatives: no obstacle in view;
- per-image sensor variation: exposure gain, noise, vignetting, tone, lens blur;
- with `DatasetConfig.randomisation` set (`nanonav dataset` sets it unless given
  --no-randomise), domain randomisation on top: an appearance family per image,
  wider lighting and sensor ranges, hard negatives (`ocu.sim.randomise`); each
  image's family is its COCO entry's "appearance".

Output (`generate`): ``out_dir/images/<split>_<index>.png`` and
``out_dir/annotations.json`` (COCO detection: images, annotations with bbox
[x, y, w, h] in pixels, area, iscrowd; categories). COCO category ids start at
1: **category_id = ObstacleClass + 1** (1 cube, 2 short, 3 large, 4 column).
Obstacles less visible than `min_visible_fraction` are dropped, or kept as
``iscrowd = 1`` ignore regions with `occluded="ignore"`.

Determinism: image k of a split depends only on (seed, k) and the class plan,
so the same arguments give byte-identical annotations and images, with any
number of workers. Splits get distinct seeds (`split_seed`): train 3s + 1,
val 3s + 2, test 3s + 3 for a base seed s, so no base seed ever trains on
another's test seed.
"""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ocu.protocol import ObstacleClass
from ocu.sim.camera import Camera, CameraConfig, CameraPose, Render
from ocu.sim.randomise import Randomisation, draw_family, family_rng, randomise
from ocu.sim.world import (
    DRONE_RADIUS,
    FLOOR_MATERIALS,
    OBSTACLE_CLASSES,
    Box,
    Footprint,
    Lighting,
    Obstacle,
    Room,
    Scenario,
)

__all__ = [
    "CATEGORIES",
    "SPLITS",
    "DatasetConfig",
    "category_id",
    "generate",
    "make_splits",
    "obstacle_class",
    "split_seed",
    "validate_coco",
]

CATEGORIES: list[dict[str, Any]] = [
    {"id": int(c) + 1, "name": c.name.lower(), "supercategory": "obstacle"}
    for c in OBSTACLE_CLASSES
]
SPLITS: dict[str, int] = {"train": 1, "val": 2, "test": 3}  # split -> seed offset
_FORMAT_VERSION = 1
_ROUND = 4  # decimals of the floats written: byte-identical output across machines


def category_id(cls: ObstacleClass) -> int:
    """COCO category id of an obstacle class (ids start at 1)."""
    return int(cls) + 1


def obstacle_class(cat_id: int) -> ObstacleClass:
    """The obstacle class of a COCO category id."""
    return ObstacleClass(cat_id - 1)


def split_seed(base_seed: int, split: str) -> int:
    """The seed of a split: 3 * base + 1 (train), + 2 (val), + 3 (test)."""
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {list(SPLITS)}")
    return 3 * int(base_seed) + SPLITS[split]


@dataclass(frozen=True)
class DatasetConfig:
    """How the frames are drawn. Ranges are (low, high)."""

    camera: CameraConfig = field(default_factory=CameraConfig)  # base; varied per image
    negative_fraction: float = 0.10  # frames with no obstacle in view
    occluder_prob: float = 0.3  # positives with a second obstacle in front of the target
    min_visible_fraction: float = 0.15  # below it an obstacle is dropped (or ignored)
    occluded: str = "drop"  # "drop" or "ignore" (kept as iscrowd = 1)
    min_box_px: int = 4  # px, smaller boxes are not annotated
    distance_m: tuple[float, float] = (0.2, 3.0)  # camera to the target's nearest face
    close_prob: float = 0.35  # share of views drawn log-uniformly near the low end (< 1 m)
    flight_height_m: tuple[float, float] = (0.3, 0.08)  # (mean, std) of most views' height
    high_view_prob: float = 0.25  # views from anywhere in 0.1 - 1.2 m instead
    tilt_std_deg: float = 4.0  # roll and pitch jitter, clipped at 3 std
    out_of_frame_deg: float = 8.0  # how far past the image border the target may be aimed
    fast_turn_prob: float = 0.3  # views with a yaw rate up to max_yaw_rate_dps
    max_yaw_rate_dps: float = 150.0
    exposure: tuple[float, float] = (0.5, 1.8)  # gain, drawn log-uniformly
    noise_sigma: tuple[float, float] = (1.0, 5.0)  # DN
    gamma: tuple[float, float] = (0.8, 1.25)
    vignetting: tuple[float, float] = (0.1, 0.45)
    optics_blur: tuple[float, float] = (0.4, 1.0)  # px
    clutter_boxes: tuple[int, int] = (0, 4)  # free-standing small boxes (hard negatives)
    max_attempts: int = 40  # views tried per image before a new scene is drawn
    # Domain randomisation (ocu.sim.randomise); None: the frames as drawn above, unchanged.
    randomisation: Randomisation | None = None

    def __post_init__(self) -> None:
        problems = []
        if not 0.0 <= self.negative_fraction <= 1.0:
            problems.append("negative_fraction must be in [0, 1]")
        if not 0.0 <= self.occluder_prob <= 1.0:
            problems.append("occluder_prob must be in [0, 1]")
        if not 0.0 <= self.min_visible_fraction < 1.0:
            problems.append("min_visible_fraction must be in [0, 1)")
        if self.occluded not in ("drop", "ignore"):
            problems.append(f"occluded must be 'drop' or 'ignore', got {self.occluded!r}")
        if not 0.05 <= self.distance_m[0] < self.distance_m[1]:
            problems.append(f"distance_m must be (low >= 0.05, high > low), got {self.distance_m}")
        for name in ("exposure", "noise_sigma", "gamma", "vignetting", "optics_blur"):
            lo, hi = getattr(self, name)
            if not lo <= hi:
                problems.append(f"{name} must be (low, high) with low <= high")
        if self.exposure[0] <= 0:
            problems.append("exposure must be > 0")
        if self.max_attempts < 1 or self.min_box_px < 1:
            problems.append("max_attempts and min_box_px must be >= 1")
        if problems:
            raise ValueError("bad DatasetConfig: " + "; ".join(problems))


# -- scenes ----------------------------------------------------------------------------

_WALL_PIECES: list[tuple[str, tuple[float, float], tuple[float, float], tuple[float, float]]] = [
    # (material, length range, depth range, height range), m: desks, cabinets, shelves...
    ("wood", (1.2, 1.8), (0.6, 0.8), (0.7, 0.78)),
    ("metal", (0.4, 0.9), (0.4, 0.6), (0.7, 1.9)),
    ("books", (0.8, 1.6), (0.3, 0.45), (1.0, 2.0)),
    ("fabric", (1.4, 2.2), (0.7, 0.9), (0.7, 0.9)),
    ("plastic", (0.3, 0.5), (0.3, 0.5), (0.3, 0.9)),
    ("paint", (0.5, 1.2), (0.4, 0.8), (0.5, 1.2)),
    ("cardboard", (0.25, 0.6), (0.25, 0.6), (0.15, 0.45)),
]


def _uniform(rng: np.random.Generator, r: tuple[float, float]) -> float:
    return float(rng.uniform(r[0], r[1]))


def _room(rng: np.random.Generator) -> Room:
    lx, ly = rng.uniform(6.0, 10.0), rng.uniform(4.5, 8.0)
    return Room(
        x_min=0.0,
        x_max=round(float(lx), 2),
        y_min=0.0,
        y_max=round(float(ly), 2),
        height=round(float(rng.uniform(2.4, 3.2)), 2),
        floor=str(rng.choice(FLOOR_MATERIALS)),
        floor_shade=round(float(rng.uniform(0.18, 0.6)), 3),
        wall_shade=round(float(rng.uniform(0.45, 0.9)), 3),
    )


def _lighting(rng: np.random.Generator) -> Lighting:
    az, el = rng.uniform(0, 2 * math.pi), rng.uniform(math.radians(30), math.radians(85))
    return Lighting(
        ambient=float(rng.uniform(0.25, 0.65)),
        key_dir=(math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)),
        key_intensity=float(rng.uniform(0.2, 0.8)),
        exposure=1.0,
    )


def _wall_clutter(rng: np.random.Generator, room: Room) -> list[Box]:
    """Furniture along the four walls, with gaps, none overlapping."""
    out: list[Box] = []
    gap = 0.02
    walls = [  # (start, end, along x?, fixed coordinate, direction into the room)
        (room.x_min, room.x_max, True, room.y_min, 1.0),
        (room.x_min, room.x_max, True, room.y_max, -1.0),
        (room.y_min, room.y_max, False, room.x_min, 1.0),
        (room.y_min, room.y_max, False, room.x_max, -1.0),
    ]
    corner = 0.95  # m kept free at each end, so pieces on two walls never meet
    for a, b, along_x, fixed, into in walls:
        s = a + corner + rng.uniform(0.0, 0.6)
        while True:
            mat, lr, dr, hr = _WALL_PIECES[int(rng.integers(len(_WALL_PIECES)))]
            length, depth = round(_uniform(rng, lr), 3), round(_uniform(rng, dr), 3)
            # Rounded first, so that the box's bottom is exactly at the floor.
            height = round(min(_uniform(rng, hr), room.height - 0.1), 3)
            if s + length > b - corner:
                break
            c_along = round(s + length / 2, 3)
            c_across = round(fixed + into * (gap + depth / 2), 3)
            if along_x:
                center, size = (c_along, c_across, height / 2), (length, depth, height)
            else:
                center, size = (c_across, c_along, height / 2), (depth, length, height)
            if rng.random() < 0.85:  # leave some wall bare
                out.append(Box(center, size, 0.0, mat, round(float(rng.uniform(0.2, 0.85)), 3)))
            s += length + rng.uniform(0.05, 0.8)
    return out


def _free_spot(
    fp: Footprint,
    taken: Sequence[Footprint],
    room: Room,
    points: Sequence[tuple[float, float]],
    margin: float,
) -> bool:
    """Whether a footprint fits: inside the room, clear of `taken` and of `points`."""
    if not room.contains_footprint(fp):
        return False
    if any(fp.overlaps(t, margin) for t in taken):
        return False
    return not any(fp.contains(x, y, margin) for x, y in points)


def _ray_exit(fp: Footprint, direction: float) -> float:
    """m from the footprint's centre to its boundary along world `direction` (rad)."""
    rel = direction - math.radians(fp.yaw_deg)
    ux, uy = abs(math.cos(rel)), abs(math.sin(rel))
    return min(fp.sx / 2 / ux if ux > 1e-9 else math.inf, fp.sy / 2 / uy if uy > 1e-9 else math.inf)


@dataclass(frozen=True)
class _View:
    """A drawn frame: its scene, pose and image settings."""

    scenario: Scenario
    pose: CameraPose
    yaw_rate_dps: float
    exposure: float
    camera: CameraConfig
    target: ObstacleClass | None
    distance_m: float | None  # m, camera to the target's nearest face (None: no obstacle)


def _camera_config(rng: np.random.Generator, cfg: DatasetConfig) -> CameraConfig:
    return replace(
        cfg.camera,
        noise_sigma=_uniform(rng, cfg.noise_sigma),
        fixed_pattern_sigma=float(rng.uniform(0.0, 1.5)),
        row_noise_sigma=float(rng.uniform(0.0, 1.0)),
        gamma=_uniform(rng, cfg.gamma),
        vignetting=_uniform(rng, cfg.vignetting),
        optics_blur_sigma=_uniform(rng, cfg.optics_blur),
        rolling_shutter=bool(rng.random() < 0.5),
    )


def _camera_height(rng: np.random.Generator, cfg: DatasetConfig) -> float:
    if rng.random() < cfg.high_view_prob:
        return float(rng.uniform(0.1, 1.2))
    mean, std = cfg.flight_height_m
    return float(np.clip(rng.normal(mean, std), 0.12, 0.6))


def _distance(rng: np.random.Generator, cfg: DatasetConfig) -> float:
    lo, hi = cfg.distance_m
    if rng.random() < cfg.close_prob:
        return float(math.exp(rng.uniform(math.log(lo), math.log(min(1.0, hi)))))
    return float(rng.uniform(max(lo, 0.5) if hi > 0.5 else lo, hi))


def _tilt(rng: np.random.Generator, cfg: DatasetConfig) -> float:
    s = cfg.tilt_std_deg
    return float(np.clip(rng.normal(0.0, s), -3 * s, 3 * s))


def _draw_view(rng: np.random.Generator, cfg: DatasetConfig, target: ObstacleClass | None) -> _View:
    """A scene and a camera pose from which the target is seen (or, for a negative
    with obstacles present, from which it is not): geometry only, no rendering."""
    hfov = cfg.camera.hfov_deg
    while True:
        room = _room(rng)
        clutter = _wall_clutter(rng, room)
        taken = [b.footprint() for b in clutter]
        obstacles: list[Obstacle] = []
        keep_obstacles = target is not None or rng.random() < 0.7
        cls = target if target is not None else OBSTACLE_CLASSES[int(rng.integers(4))]
        # The target, well inside the room.
        for _ in range(20):
            o = Obstacle(
                0,
                cls,
                float(rng.uniform(room.x_min + 1.3, room.x_max - 1.3)),
                float(rng.uniform(room.y_min + 1.3, room.y_max - 1.3)),
                float(rng.uniform(0.0, 360.0)),
                float(rng.uniform(0.35, 0.7)),
            )
            if _free_spot(o.footprint(), taken, room, (), 0.05):
                break
        else:
            continue
        fp = o.footprint()
        # The camera: a bearing around the target, a distance from its nearest face.
        # The distance is drawn once and only the bearing retried: retrying both would
        # favour the near views, which fit in the room more often.
        d = _distance(rng, cfg)
        for _ in range(cfg.max_attempts):
            bearing = float(rng.uniform(0, 2 * math.pi))
            r = _ray_exit(fp, bearing) + d
            cx, cy = fp.cx + r * math.cos(bearing), fp.cy + r * math.sin(bearing)
            if not room.contains(cx, cy, 0.1):
                continue
            if any(t.contains(cx, cy, 0.1) for t in taken):
                continue
            if fp.signed_distance(cx, cy) < 0.15:  # the camera must stay clear of the box
                continue
            break
        else:
            continue
        look = math.degrees(math.atan2(fp.cy - cy, fp.cx - cx))
        if target is None:
            # Away from the target: past the image border by a margin for its width.
            yaw = look + float(rng.choice([-1.0, 1.0])) * float(rng.uniform(hfov / 2 + 45, 180))
        else:
            yaw = look + float(rng.uniform(-1, 1)) * (hfov / 2 + cfg.out_of_frame_deg)
        pose = CameraPose(
            round(cx, _ROUND),
            round(cy, _ROUND),
            round(_camera_height(rng, cfg), _ROUND),
            round(yaw % 360.0, _ROUND),
            round(_tilt(rng, cfg), _ROUND),
            round(_tilt(rng, cfg), _ROUND),
        )
        if keep_obstacles:
            obstacles.append(o)
            taken.append(fp)
        # An occluder between the camera and the target.
        if target is not None and rng.random() < cfg.occluder_prob:
            occ_cls = OBSTACLE_CLASSES[int(rng.integers(4))]
            dist = math.hypot(fp.cx - cx, fp.cy - cy)
            ux, uy = (fp.cx - cx) / dist, (fp.cy - cy) / dist
            for _ in range(10):
                t, lat = rng.uniform(0.35, 0.75) * dist, rng.uniform(-0.6, 0.6)
                occ = Obstacle(
                    1,
                    occ_cls,
                    float(cx + t * ux - lat * uy),
                    float(cy + t * uy + lat * ux),
                    float(rng.uniform(0, 360)),
                    float(rng.uniform(0.35, 0.7)),
                )
                if _free_spot(occ.footprint(), taken, room, [(cx, cy)], 0.15):
                    obstacles.append(occ)
                    taken.append(occ.footprint())
                    break
        # Small cardboard boxes of other sizes standing around: hard negatives.
        for _ in range(int(rng.integers(cfg.clutter_boxes[0], cfg.clutter_boxes[1] + 1))):
            s = round(float(rng.uniform(0.18, 0.38)), 3)
            h = round(float(rng.uniform(0.12, 0.38)), 3)
            bx = round(float(rng.uniform(room.x_min + 0.5, room.x_max - 0.5)), 3)
            by = round(float(rng.uniform(room.y_min + 0.5, room.y_max - 0.5)), 3)
            size = (s, round(s * float(rng.uniform(0.8, 1.6)), 3), h)
            b = Box(
                (bx, by, h / 2),
                size,
                round(float(rng.uniform(0, 90)), 2),
                "cardboard",
                round(float(rng.uniform(0.3, 0.8)), 3),
            )
            if _free_spot(b.footprint(), taken, room, [(cx, cy)], 0.15):
                clutter.append(b)
                taken.append(b.footprint())
        sc = Scenario(
            name="dataset",
            start=(pose.x, pose.y, pose.yaw_deg),
            waypoints=((pose.x, pose.y),),
            obstacles=tuple(obstacles),
            room=room,
            distractors=tuple(clutter),
            lighting=_lighting(rng),
            seed=int(rng.integers(2**31)),
        )
        if sc.problems(margin=DRONE_RADIUS):
            continue
        fast = rng.random() < cfg.fast_turn_prob
        rate = rng.uniform(-1, 1) * cfg.max_yaw_rate_dps if fast else rng.normal(0.0, 8.0)
        lo, hi = cfg.exposure
        gain = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        return _View(
            sc,
            pose,
            round(float(rate), 2),
            round(float(gain), _ROUND),
            _camera_config(rng, cfg),
            target,
            round(d, _ROUND) if obstacles else None,
        )


def _annotate(render: Render, cfg: DatasetConfig) -> list[dict[str, Any]]:
    out = []
    for b in render.boxes:
        if b.width < cfg.min_box_px or b.height < cfg.min_box_px:
            continue
        crowd = 0
        if b.visible_fraction < cfg.min_visible_fraction:
            if cfg.occluded == "drop":
                continue
            crowd = 1
        x, y, w, h = (int(v) for v in b.xywh())
        out.append(
            {
                "category_id": category_id(b.cls),
                "bbox": [x, y, w, h],
                "area": w * h,
                "iscrowd": crowd,
                "visible_fraction": round(b.visible_fraction, _ROUND),
                "pixels": b.pixels,
            }
        )
    return out


def _make_image(args: tuple[int, int, ObstacleClass | None, DatasetConfig, str, str]) -> dict:
    """Renders and writes image `index`; returns its COCO entries (ids filled later)."""
    seed, index, target, cfg, split, images_dir = args
    rng = np.random.default_rng([seed, index])
    dr = cfg.randomisation
    # Its own stream, drawn after the geometry: randomisation off leaves `rng` untouched.
    dr_rng = family_rng(seed, index)
    family = draw_family(dr_rng, dr) if dr is not None else None
    record: dict[str, Any] | None = None
    for _ in range(100):
        view = _draw_view(rng, cfg, target)
        if dr is None or family is None:  # randomisation off
            cam = Camera(view.camera, view.scenario, seed=view.scenario.seed)
        else:
            rv = randomise(dr_rng, family, dr, view.scenario, view.pose, view.camera, view.exposure)
            view = replace(
                view, scenario=rv.scenario, pose=rv.pose, camera=rv.camera, exposure=rv.exposure
            )
            record = rv.record
            cam = Camera(
                view.camera, view.scenario, seed=view.scenario.seed, appearance=rv.appearance
            )
        render = cam.render(view.pose, yaw_rate_dps=view.yaw_rate_dps, exposure=view.exposure)
        anns = _annotate(render, cfg)
        if target is None:
            if not render.boxes:
                break
        elif _target_seen(render, cfg):
            break
    else:
        raise RuntimeError(
            f"could not draw a view for image {index} (seed {seed}); "
            "the DatasetConfig may be too strict"
        )
    name = f"{split}_{index:06d}.png"
    cv2.imwrite(str(Path(images_dir) / name), render.image)
    p = view.pose
    image = {
        "file_name": name,
        "width": int(render.image.shape[1]),
        "height": int(render.image.shape[0]),
        "camera": {
            "x": p.x,
            "y": p.y,
            "z": p.z,
            "yaw_deg": p.yaw_deg,
            "pitch_deg": p.pitch_deg,
            "roll_deg": p.roll_deg,
            "yaw_rate_dps": view.yaw_rate_dps,
            "exposure": view.exposure,
        },
        "target": None if target is None else target.name.lower(),
        "target_distance_m": view.distance_m,
        "negative": target is None,
    }
    if record is not None:  # only with randomisation: the file is unchanged without it
        image["appearance"] = record["family"]
        image["randomisation"] = record
    return {"image": image, "annotations": anns}


def _target_seen(render: Render, cfg: DatasetConfig) -> bool:
    """The target (obstacle 0) is annotated as a plain box."""
    for b in render.boxes:
        if b.obstacle_id == 0:
            return (
                b.visible_fraction >= cfg.min_visible_fraction
                and b.width >= cfg.min_box_px
                and b.height >= cfg.min_box_px
            )
    return False


def _class_plan(
    n: int, seed: int, negative_fraction: float, at_least: bool = False
) -> list[ObstacleClass | None]:
    """Targets of the n images: balanced over the classes, ~negative_fraction None
    (at_least: never fewer, rounding up, so a small randomised set keeps its share)."""
    if at_least:
        n_neg = min(n, math.ceil(n * negative_fraction - 1e-9))
    else:
        n_neg = round(n * negative_fraction) if n > 1 else 0
    plan: list[ObstacleClass | None] = [OBSTACLE_CLASSES[i % 4] for i in range(n - n_neg)]
    plan += [None] * n_neg
    order = np.random.default_rng([seed, 0xC1A55]).permutation(n)
    return [plan[i] for i in order]


def _progress(total: int, desc: str, enabled: bool) -> Any:
    try:
        from tqdm import tqdm
    except ImportError:  # a plain stderr counter
        return _SimpleBar(total, desc, enabled)
    return tqdm(total=total, desc=desc, unit="img", disable=not enabled)


class _SimpleBar:
    def __init__(self, total: int, desc: str, enabled: bool) -> None:
        self.total, self.desc, self.enabled, self.n = total, desc, enabled, 0

    def update(self, k: int = 1) -> None:
        self.n += k
        if self.enabled and (self.n == self.total or self.n % 10 == 0):
            print(f"\r{self.desc}: {self.n}/{self.total}", end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.enabled:
            print(file=sys.stderr)


def generate(
    out_dir: str | Path,
    n_images: int,
    seed: int,
    split_name: str = "train",
    config: DatasetConfig | None = None,
    workers: int = 1,
    progress: bool = True,
) -> Path:
    """Renders `n_images` frames into `out_dir/images/` and writes
    `out_dir/annotations.json` (COCO detection); returns the annotations' path.

    seed: the split's seed (see `split_seed`; never generate training data with
        a test split's seed). split_name: names the files and goes in "info".
    config: how frames are drawn (DatasetConfig()). workers: processes
        rendering in parallel (the output does not depend on it).
    progress: a progress bar on stderr.
    """
    if n_images < 1:
        raise ValueError(f"n_images must be >= 1, got {n_images}")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    cfg = config or DatasetConfig()
    out = Path(out_dir)
    images_dir = out / "images"
    images_dir.mkdir(parents=True, exist_ok=True)
    plan = _class_plan(
        n_images, seed, cfg.negative_fraction, at_least=cfg.randomisation is not None
    )
    jobs = [(seed, k, plan[k], cfg, split_name, str(images_dir)) for k in range(n_images)]
    bar = _progress(n_images, f"{split_name} ({n_images} images)", progress)
    results: list[dict] = []
    try:
        for r in _run(jobs, workers):
            results.append(r)
            bar.update(1)
    finally:
        bar.close()
    images, annotations = [], []
    for k, r in enumerate(results):
        image = {"id": k + 1, **r["image"]}
        images.append(image)
        for a in r["annotations"]:
            annotations.append({"id": len(annotations) + 1, "image_id": k + 1, **a})
    info = {
        "description": "nanonav synthetic AI-deck obstacle frames (ocu.sim.dataset)",
        "version": _FORMAT_VERSION,
        "split": split_name,
        "seed": int(seed),
        "config": _jsonable(asdict(cfg)),
    }
    return write_coco(out, images, annotations, info)


def write_coco(
    out: Path, images: list[dict], annotations: list[dict], info: dict[str, Any]
) -> Path:
    """Writes out/annotations.json (COCO detection, our categories, images
    under out/images); returns its path. The one writer of this layout."""
    coco = {
        "info": {
            **info,
            "category_mapping": "ObstacleClass = category_id - 1",
            "image_root": "images",
        },
        "licenses": [],
        "images": images,
        "annotations": annotations,
        "categories": CATEGORIES,
    }
    path = out / "annotations.json"
    path.write_text(json.dumps(coco, indent=1) + "\n")
    return path


def _run(jobs: list, workers: int) -> Iterator[dict]:
    if workers == 1:
        for j in jobs:
            yield _make_image(j)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        yield from pool.map(_make_image, jobs, chunksize=4)


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, float):
        return round(v, 6)
    return v


def make_splits(
    out_root: str | Path,
    n_total: int,
    seed: int = 0,
    fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
    config: DatasetConfig | None = None,
    workers: int = 1,
    progress: bool = True,
) -> dict[str, Path]:
    """train/val/test under out_root/<split>/, 80/10/10 by default, each with its own
    seed (`split_seed(seed, split)`); returns split -> annotations path."""
    if len(fractions) != 3 or any(f < 0 for f in fractions) or abs(sum(fractions) - 1) > 1e-6:
        raise ValueError(f"fractions must be three shares summing to 1, got {fractions}")
    n_train = round(n_total * fractions[0])
    n_val = round(n_total * fractions[1])
    counts = {"train": n_train, "val": n_val, "test": n_total - n_train - n_val}
    if min(counts.values()) < 1:
        raise ValueError(f"n_total = {n_total} leaves a split empty: {counts}")
    root = Path(out_root)
    return {
        split: generate(root / split, n, split_seed(seed, split), split, config, workers, progress)
        for split, n in counts.items()
    }


def validate_coco(path: str | Path, check_files: bool = True) -> list[str]:
    """Problems with a COCO detection file (empty when none): unique ids, images
    that exist and have the size stated, boxes inside their images, known
    categories, area = w * h. A stand-in where pycocotools is not installed."""
    path = Path(path)
    d = json.loads(path.read_text())
    problems: list[str] = []
    for key in ("images", "annotations", "categories"):
        if not isinstance(d.get(key), list):
            problems.append(f"missing list {key!r}")
    if problems:
        return problems
    cats = {c["id"] for c in d["categories"]}
    if cats != {c["id"] for c in CATEGORIES}:
        problems.append(f"categories {sorted(cats)} are not {[c['id'] for c in CATEGORIES]}")
    images = {}
    for im in d["images"]:
        if im["id"] in images:
            problems.append(f"duplicate image id {im['id']}")
        images[im["id"]] = im
        if check_files:
            f = path.parent / d.get("info", {}).get("image_root", "images") / im["file_name"]
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
            if img is None:
                problems.append(f"image {im['id']}: cannot read {f.name}")
            elif img.shape != (im["height"], im["width"]):
                problems.append(
                    f"image {im['id']}: {img.shape} is not {im['height']} x {im['width']}"
                )
    seen = set()
    for a in d["annotations"]:
        if a["id"] in seen:
            problems.append(f"duplicate annotation id {a['id']}")
        seen.add(a["id"])
        im = images.get(a["image_id"])
        if im is None:
            problems.append(f"annotation {a['id']}: no image {a['image_id']}")
            continue
        if a["category_id"] not in cats:
            problems.append(f"annotation {a['id']}: unknown category {a['category_id']}")
        x, y, w, h = a["bbox"]
        if not (
            w > 0 and h > 0 and x >= 0 and y >= 0 and x + w <= im["width"] and y + h <= im["height"]
        ):
            problems.append(f"annotation {a['id']}: bbox {a['bbox']} outside its image")
        if abs(a["area"] - w * h) > 1e-6:
            problems.append(f"annotation {a['id']}: area {a['area']} != w * h")
        if a.get("iscrowd") not in (0, 1):
            problems.append(f"annotation {a['id']}: iscrowd must be 0 or 1")
    return problems
