"""``nanonav eval``: COCO mAP of the detector on a COCO folder, RAW and JPEG frames.

Metrics (spec/detector.md, the paper's Sec. III-C):

- COCO mAP@.5:.95 and mAP@.5 for one generic "obstacle" class (the paper's
  headline figure) and per class; all detections, up to 100 per image, go in
  (as TF's evaluator does). The generic detector is the class-wise one with
  its class names dropped: the boxes it gives one object under several names
  (per-class NMS keeps a "short" and a "column" on the same box) are one
  obstacle, so the merged detections pass a class-agnostic NMS at the
  detector's IoU before scoring; otherwise each extra name would count as a
  false positive of a detector that found the obstacle;
- recall at score 0.5: the share of frames with an obstacle whose top-1
  detection above 0.5 (Algorithm 1, what the planner gets) overlaps a true
  box with IoU >= 0.5, whatever the class; and the share of obstacle-free
  frames that still yield such a detection (false alarms);
- what the top-1 does per frame (``top1_outcomes``): right, wrong class,
  loose (IoU 0.1-0.5), missed, phantom (on nothing that is there), quiet
  (an obstacle-free frame left alone); with ``--out-dir`` a figure of typical
  errors, ``errors_raw.png`` and ``errors_jpeg.png``;
- window mAP: mAP@.5 (generic) over each run of ``window`` consecutive frames
  of an ordered sequence (image id order), averaged over the windows, with a
  plot ``window_map.png`` of the per-window values.

Each metric is computed on the RAW frames and on JPEG-degraded ones (encoded
at the deck's quality and decoded as the OCU decodes a JPEG stream). Frames
stored as JPEG files already went through an encoder: the JPEG column scores
them as stored, never encoded twice, and a set of JPEG files alone has no RAW
frames, so its RAW column is the stored frames too (the report says so).

Images are found as a standard COCO folder has them, ``file_name`` relative to
the JSON's folder, or to ``--image-root``; the project's own folders name
their image folder in ``info.image_root`` (`ocu.sim.dataset`, `ocu.train.record`).

COCO scoring is pycocotools (or faster-coco-eval, same API, if pycocotools
is missing); ``loadRes`` raises on an empty list, so that case is scored 0.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import io
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import ocu
from ocu.detector import DEFAULT_NMS_IOU, box_iou, nms

__all__ = [
    "CocoScores",
    "MissingImageError",
    "cli",
    "coco_map",
    "detect_all",
    "evaluate_folder",
    "get_args_parser",
    "image_paths",
    "jpeg_degrade",
    "main",
    "merge_classes",
    "plot_errors",
    "plot_window_map",
    "recall_at_threshold",
    "stored_as_jpeg",
    "top1_outcomes",
    "window_map",
]

#: The AI deck's JPEG quality setting in Bitcraze's streamer example.
DEFAULT_JPEG_QUALITY = 80
#: The paper's window: 10 consecutive frames.
DEFAULT_WINDOW = 10
GENERIC_CATEGORY = {"id": 1, "name": "obstacle", "supercategory": "obstacle"}
#: The shipped model, found from the package so that ``nanonav eval`` works
#: from any working directory.
DEFAULT_MODEL = Path(ocu.__file__).resolve().parent / "models" / "detector.onnx"
#: Every JPEG file starts with an SOI marker and the next marker's 0xFF.
_JPEG_MAGIC = b"\xff\xd8\xff"


class MissingImageError(FileNotFoundError):
    """An image the annotations name is not on disk."""


def _coco_api() -> tuple[Any, Any]:
    try:
        from pycocotools.coco import COCO
        from pycocotools.cocoeval import COCOeval
    except ImportError:  # same API, ~8x faster
        from faster_coco_eval import COCO  # type: ignore
        from faster_coco_eval import COCOeval_faster as COCOeval
    return COCO, COCOeval


def _coco_from_dict(d: dict[str, Any]) -> Any:
    COCO, _ = _coco_api()
    with contextlib.redirect_stdout(io.StringIO()):
        coco = COCO()
        coco.dataset = copy.deepcopy(d)
        coco.dataset.setdefault("info", {})
        coco.dataset.setdefault("licenses", [])
        coco.createIndex()
    return coco


def merge_classes(
    gt: dict[str, Any],
    dets: Sequence[dict[str, Any]],
    nms_iou: float | None = DEFAULT_NMS_IOU,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """GT and detections with every category mapped to one generic obstacle.
    ``nms_iou``: the detections of each image then pass a class-agnostic NMS
    at this IoU, by default the OnnxDetector's per-class one (None: every
    detection is kept, duplicates included)."""
    g = dict(gt)
    g["annotations"] = [{**a, "category_id": 1} for a in gt["annotations"]]
    g["categories"] = [GENERIC_CATEGORY]
    merged = [{**d, "category_id": 1} for d in dets]
    if nms_iou is None or not merged:
        return g, merged
    per_image: dict[int, list[dict[str, Any]]] = {}
    for d in merged:
        per_image.setdefault(d["image_id"], []).append(d)
    kept: list[dict[str, Any]] = []
    for ds in per_image.values():
        boxes = np.array([_xyxy(d["bbox"]) for d in ds], dtype=np.float64)
        scores = np.array([d["score"] for d in ds], dtype=np.float64)
        keep = nms(boxes, scores, np.zeros(len(ds), dtype=np.int64), nms_iou, len(ds))
        kept.extend(ds[int(k)] for k in keep)
    return g, kept


@dataclass
class CocoScores:
    """AP in [0, 1]; NaN where there is no ground truth to score against."""

    map: float  # mAP@.5:.95
    map50: float
    map75: float
    per_class: dict[str, float] = field(default_factory=dict)  # name -> mAP@.5:.95
    per_class_50: dict[str, float] = field(default_factory=dict)
    # COCO's object sizes -> mAP@.5:.95 (all classes): where the points go.
    by_size: dict[str, float] = field(default_factory=dict)


#: COCO's area ranges, px^2: small < 32^2 <= medium < 96^2 <= large.
SIZES: tuple[tuple[str, float, float], ...] = (
    ("small", 0.0, 32.0**2),
    ("medium", 32.0**2, 96.0**2),
    ("large", 96.0**2, math.inf),
)


def coco_map(
    gt: dict[str, Any], dets: Sequence[dict[str, Any]], image_ids: Sequence[int] | None = None
) -> CocoScores:
    """COCO AP of ``dets`` (COCO result dicts) against ``gt`` (a COCO dict),
    over ``image_ids`` (all images by default), maxDets 100."""
    _, COCOeval = _coco_api()
    ids = sorted(image_ids) if image_ids is not None else sorted(i["id"] for i in gt["images"])
    idset = set(ids)
    cats = sorted(gt["categories"], key=lambda c: c["id"])
    has_gt = any(a["image_id"] in idset and not a.get("iscrowd", 0) for a in gt["annotations"])
    nan = math.nan
    if not has_gt:
        return CocoScores(
            nan,
            nan,
            nan,
            {c["name"]: nan for c in cats},
            {c["name"]: nan for c in cats},
            {name: nan for name, _, _ in SIZES},
        )
    dets = [d for d in dets if d["image_id"] in idset]
    if not dets:
        # COCO.loadRes raises on an empty list; with ground truth to find and
        # nothing found, every AP is 0 (NaN for a size with nothing to find).
        zero = {c["name"]: 0.0 for c in cats}
        areas = [
            a.get("area", a["bbox"][2] * a["bbox"][3])
            for a in gt["annotations"]
            if a["image_id"] in idset and not a.get("iscrowd", 0)
        ]
        sizes = {name: 0.0 if any(lo <= v < hi for v in areas) else nan for name, lo, hi in SIZES}
        return CocoScores(0.0, 0.0, 0.0, dict(zero), dict(zero), sizes)
    coco_gt = _coco_from_dict(gt)
    with contextlib.redirect_stdout(io.StringIO()):
        coco_dt = coco_gt.loadRes(copy.deepcopy(list(dets)))
        ev = COCOeval(coco_gt, coco_dt, "bbox")
        ev.params.imgIds = ids
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    prec = ev.eval["precision"]  # (T IoU, R recall, K cat, A area, M maxDets)
    per_class, per_class_50 = {}, {}
    for k, cat in enumerate(cats):
        p = prec[:, :, k, 0, -1]
        per_class[cat["name"]] = float(p[p > -1].mean()) if (p > -1).any() else math.nan
        p50 = prec[0, :, k, 0, -1]
        per_class_50[cat["name"]] = float(p50[p50 > -1].mean()) if (p50 > -1).any() else math.nan
    s = ev.stats

    def fix(v: float) -> float:
        return math.nan if v < 0 else float(v)

    by_size = {name: fix(s[3 + i]) for i, (name, _, _) in enumerate(SIZES)}
    return CocoScores(fix(s[0]), fix(s[1]), fix(s[2]), per_class, per_class_50, by_size)


def _truth_by_image(gt: dict[str, Any]) -> dict[int, list[dict]]:
    """The non-crowd annotations of each image id."""
    by_img: dict[int, list[dict]] = {}
    for a in gt["annotations"]:
        if not a.get("iscrowd", 0):
            by_img.setdefault(a["image_id"], []).append(a)
    return by_img


def _top1_by_image(dets: Sequence[dict[str, Any]], threshold: float) -> dict[int, dict]:
    """Algorithm 1's choice per image id: the most confident detection above
    ``threshold`` (images without one are absent)."""
    best: dict[int, dict] = {}
    for d in dets:
        if threshold < d["score"] <= 1 and (
            d["image_id"] not in best or d["score"] > best[d["image_id"]]["score"]
        ):
            best[d["image_id"]] = d
    return best


def recall_at_threshold(
    gt: dict[str, Any],
    dets: Sequence[dict[str, Any]],
    threshold: float = 0.5,
    iou: float = 0.5,
) -> dict[str, float]:
    """Algorithm 1's view: per frame, the single best detection above
    ``threshold``. ``recall``: frames with an obstacle whose top-1 hits one
    (IoU >= ``iou``, any class); ``false_alarm``: obstacle-free frames with a
    top-1 at all; ``class_accuracy``: hits whose class is right."""
    by_img = _truth_by_image(gt)
    best = _top1_by_image(dets, threshold)
    pos = hits = right = neg = alarms = 0
    for img in gt["images"]:
        anns = by_img.get(img["id"], [])
        top = best.get(img["id"])
        if not anns:
            neg += 1
            alarms += top is not None
            continue
        pos += 1
        if top is None:
            continue
        tb = _xyxy(top["bbox"])
        matches = [a for a in anns if box_iou(tb, _xyxy(a["bbox"])) >= iou]
        if matches:
            hits += 1
            right += any(a["category_id"] == top["category_id"] for a in matches)
    return {
        "recall": hits / pos if pos else math.nan,
        "false_alarm": alarms / neg if neg else math.nan,
        "class_accuracy": right / hits if hits else math.nan,
        "positives": pos,
        "negatives": neg,
    }


#: What Algorithm 1's top-1 does in a frame, worst first in the figure.
TOP1_OUTCOMES: tuple[str, ...] = (
    "phantom",  # a top-1 on an obstacle-free frame, or on no obstacle at all (IoU < 0.1)
    "missed",  # an obstacle in the frame, no top-1
    "loose",  # a top-1 overlapping an obstacle, 0.1 <= IoU < 0.5
    "wrong class",  # a hit (IoU >= 0.5) under another class's name
    "right",  # a hit of the right class
    "quiet",  # an obstacle-free frame, no top-1
)
#: Below this IoU with every true box a top-1 is about nothing that is there.
PHANTOM_IOU = 0.1


def top1_outcomes(
    gt: dict[str, Any],
    dets: Sequence[dict[str, Any]],
    threshold: float = 0.5,
    iou: float = 0.5,
) -> dict[int, tuple[str, dict[str, Any] | None]]:
    """Per image id, what the top-1 above ``threshold`` does (one of
    ``TOP1_OUTCOMES``) and the top-1 itself (None if there is none)."""
    by_img = _truth_by_image(gt)
    best = _top1_by_image(dets, threshold)
    out: dict[int, tuple[str, dict[str, Any] | None]] = {}
    for img in gt["images"]:
        anns = by_img.get(img["id"], [])
        top = best.get(img["id"])
        if top is None:
            out[img["id"]] = ("missed" if anns else "quiet", None)
            continue
        tb = _xyxy(top["bbox"])
        ious = [(box_iou(tb, _xyxy(a["bbox"])), a) for a in anns]
        best_iou = max((v for v, _ in ious), default=0.0)
        if best_iou < PHANTOM_IOU:
            outcome = "phantom"
        elif best_iou < iou:
            outcome = "loose"
        elif any(v >= iou and a["category_id"] == top["category_id"] for v, a in ious):
            outcome = "right"
        else:
            outcome = "wrong class"
        out[img["id"]] = (outcome, top)
    return out


def count_outcomes(outcomes: dict[int, tuple[str, dict[str, Any] | None]]) -> dict[str, int]:
    counts = dict.fromkeys(TOP1_OUTCOMES, 0)
    for outcome, _ in outcomes.values():
        counts[outcome] += 1
    return counts


def plot_errors(
    gt: dict[str, Any],
    outcomes: dict[int, tuple[str, dict[str, Any] | None]],
    paths: Sequence[Path],
    path: str | Path,
    per_kind: int = 3,
    title: str = "",
) -> Path:
    """A figure of typical top-1 errors: up to ``per_kind`` frames of each
    wrong outcome (in image order, so the same frames for every model),
    true boxes in green, the top-1 in red with its class and score."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ocu.train.data import load_gray

    names = {c["id"]: c["name"] for c in gt.get("categories", [])}
    by_img: dict[int, list[dict]] = {}
    for a in gt["annotations"]:
        by_img.setdefault(a["image_id"], []).append(a)
    file_of = {img["id"]: p for img, p in zip(gt["images"], paths, strict=True)}
    kinds = [k for k in TOP1_OUTCOMES if k not in ("right", "quiet")]
    picked = {k: [i for i, (o, _) in outcomes.items() if o == k][:per_kind] for k in kinds}
    fig, axes = plt.subplots(
        len(kinds), per_kind, figsize=(3.0 * per_kind, 2.4 * len(kinds)), squeeze=False
    )
    for row, kind in enumerate(kinds):
        for col in range(per_kind):
            ax = axes[row][col]
            ax.set_xticks([])
            ax.set_yticks([])
            if col == 0:
                ax.set_ylabel(f"{kind}\n({sum(o == kind for o, _ in outcomes.values())})")
            if col >= len(picked[kind]):
                ax.set_frame_on(False)
                continue
            image_id = picked[kind][col]
            ax.imshow(load_gray(file_of[image_id]), cmap="gray", vmin=0, vmax=255)
            for a in by_img.get(image_id, []):
                x, y, w, h = a["bbox"]
                ax.add_patch(plt.Rectangle((x, y), w, h, fill=False, ec="lime", lw=1.2))
            top = outcomes[image_id][1]
            if top is not None:
                x, y, w, h = top["bbox"]
                ax.add_patch(plt.Rectangle((x, y), w, h, fill=False, ec="red", lw=1.2))
                label = f"{names.get(top['category_id'], top['category_id'])} {top['score']:.2f}"
                ax.text(x, max(y - 3, 8), label, color="red", fontsize=7)
    fig.suptitle(title or "top-1 errors (green: truth, red: top-1 above 0.5)", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _xyxy(b: Sequence[float]) -> tuple[float, float, float, float]:
    return (b[0], b[1], b[0] + b[2], b[1] + b[3])


def window_map(
    gt: dict[str, Any], dets: Sequence[dict[str, Any]], window: int = DEFAULT_WINDOW
) -> tuple[float, list[float]]:
    """The paper's window mAP: mAP@.5 of the generic class over each ``window``
    consecutive frames (by image id), then the mean over the windows.
    Windows without any obstacle have no AP and are left out of the mean
    (NaN in the per-window list)."""
    g, d = merge_classes(gt, dets)
    ids = sorted(i["id"] for i in g["images"])
    if len(ids) < window:
        window = len(ids)
    per_window = [coco_map(g, d, ids[s : s + window]).map50 for s in range(len(ids) - window + 1)]
    valid = [v for v in per_window if not math.isnan(v)]
    return (float(np.mean(valid)) if valid else math.nan), per_window


def plot_window_map(per_window: Sequence[float], path: str | Path, title: str = "") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3))
    x = np.arange(len(per_window))
    y = np.array(per_window, dtype=float) * 100
    ax.plot(x, y, lw=1.2)
    valid = y[~np.isnan(y)]
    if valid.size:
        ax.axhline(valid.mean(), color="k", ls="--", lw=0.8, label=f"mean {valid.mean():.1f}")
        ax.legend(loc="lower right")
    ax.set_xlabel("window start (frame)")
    ax.set_ylabel("mAP@0.5 (%)")
    ax.set_ylim(0, 105)
    ax.set_title(title or "window mAP")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def jpeg_degrade(gray: np.ndarray, quality: int = DEFAULT_JPEG_QUALITY) -> np.ndarray:
    """The frame as the OCU sees it from a JPEG stream: encoded on the deck,
    decoded to grey (``Frame.to_gray``)."""
    ok, buf = cv2.imencode(".jpg", gray, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)


def image_paths(ann: Path, gt: dict[str, Any], image_root: str | Path | None = None) -> list[Path]:
    """The file of each of ``gt``'s images, in order. ``file_name`` is relative
    to ``image_root`` if given, else to ``info.image_root`` under the JSON's
    folder (the project's folders), else to the JSON's folder (standard COCO;
    ``images/`` below it is tried too, where the project's folders kept their
    images before they named the folder). Raises MissingImageError naming the
    first image that is not there."""
    info_root = gt.get("info", {}).get("image_root")
    if image_root is not None:
        roots = [Path(image_root)]
    elif info_root is not None:
        roots = [ann.parent / info_root]
    else:
        roots = [ann.parent, ann.parent / "images"]
    paths = []
    for img in gt["images"]:
        candidates = [r / img["file_name"] for r in roots]
        found = next((c for c in candidates if c.is_file()), None)
        if found is None:
            raise MissingImageError(
                f"image {candidates[0]} (file_name {img['file_name']!r} of {ann.name}): "
                "no such file"
            )
        paths.append(found)
    return paths


def stored_as_jpeg(path: Path) -> bool:
    """Whether the file holds a JPEG, whatever its name says."""
    with open(path, "rb") as f:
        return f.read(len(_JPEG_MAGIC)) == _JPEG_MAGIC


def detect_all(
    detect: Callable[[np.ndarray], Sequence[Any]],
    gt: dict[str, Any],
    paths: Sequence[Path],
    degrade: Callable[[np.ndarray], np.ndarray] | None = None,
    skip_degrade: Sequence[bool] | None = None,
) -> tuple[list[dict[str, Any]], float]:
    """COCO result dicts of ``detect`` (a ``Detector.detect``) on every image
    (``paths``: its file, from ``image_paths``), and the mean seconds per
    ``detect`` call. ``degrade`` applies to every frame but those flagged in
    ``skip_degrade``."""
    from ocu.train.data import load_gray

    out: list[dict[str, Any]] = []
    spent = 0.0
    skip = skip_degrade if skip_degrade is not None else [False] * len(paths)
    for img, path, as_stored in zip(gt["images"], paths, skip, strict=True):
        gray = load_gray(path)
        if degrade is not None and not as_stored:
            gray = degrade(gray)
        t0 = time.perf_counter()
        boxes = detect(gray)
        spent += time.perf_counter() - t0
        for b in boxes:
            out.append(
                {
                    "image_id": img["id"],
                    "category_id": int(b.class_id) + 1,
                    "bbox": [b.xm, b.ym, b.xM - b.xm, b.yM - b.ym],
                    "score": float(b.score),
                }
            )
    return out, spent / max(1, len(gt["images"]))


def _scores(gt: dict[str, Any], dets: list[dict[str, Any]], window: int) -> dict[str, Any]:
    per_class = coco_map(gt, dets)
    generic = coco_map(*merge_classes(gt, dets))
    wmap, per_window = window_map(gt, dets, window)
    return {
        "generic": {
            "map": generic.map,
            "map50": generic.map50,
            "map75": generic.map75,
            "by_size": generic.by_size,
        },
        "per_class_map": per_class.per_class,
        "per_class_map50": per_class.per_class_50,
        "mean_class_map": per_class.map,
        "recall_at_0.5": recall_at_threshold(gt, dets),
        "top1": count_outcomes(top1_outcomes(gt, dets)),
        "window_map50": wmap,
        "_per_window": per_window,
    }


def evaluate_folder(
    model: str | Path,
    data: str | Path,
    jpeg_quality: int = DEFAULT_JPEG_QUALITY,
    window: int = DEFAULT_WINDOW,
    out_dir: str | Path | None = None,
    image_root: str | Path | None = None,
) -> dict[str, Any]:
    """Every metric on RAW and JPEG frames of a COCO folder, for an ONNX model
    (served by ``OnnxDetector``, as on the OCU). ``image_root``: the folder
    the images' ``file_name`` is relative to (see ``image_paths``)."""
    from ocu.detector import OnnxDetector
    from ocu.train.data import annotations_path

    ann = annotations_path(data)
    gt = json.loads(ann.read_text())
    # Every image is looked for before the model loads: a missing one is
    # reported at once, not after minutes of detection.
    paths = image_paths(ann, gt, image_root)
    as_jpeg = [stored_as_jpeg(p) for p in paths]
    det = OnnxDetector(model)
    report: dict[str, Any] = {
        "model": Path(model).name,
        "data": str(data),
        "images": len(gt["images"]),
        "annotations": len(gt["annotations"]),
        "jpeg_quality": jpeg_quality,
        # Frames stored as JPEG: the JPEG column scores them as stored.
        "stored_as_jpeg": sum(as_jpeg),
        "window": window,
    }
    all_jpeg = bool(paths) and all(as_jpeg)
    runs: dict[str, tuple[list[dict[str, Any]], float]] = {}
    for mode, degrade in (("raw", None), ("jpeg", lambda g: jpeg_degrade(g, jpeg_quality))):
        if mode == "jpeg" and all_jpeg:
            # Nothing to encode: the JPEG column's frames are the RAW column's.
            runs[mode] = runs["raw"]
        else:
            runs[mode] = detect_all(det.detect, gt, paths, degrade, as_jpeg)
        dets, s_per_frame = runs[mode]
        scores = _scores(gt, dets, window)
        per_window = scores.pop("_per_window")
        scores["detect_ms_per_frame"] = s_per_frame * 1000
        report[mode] = scores
        if out_dir is not None:
            out = Path(out_dir)
            out.mkdir(parents=True, exist_ok=True)
            (out / f"detections_{mode}.json").write_text(json.dumps(dets) + "\n")
            name = "window_map.png" if mode == "raw" else f"window_map_{mode}.png"
            plot_window_map(per_window, out / name, f"window mAP@0.5 ({mode}, {window} frames)")
            plot_errors(
                gt,
                top1_outcomes(gt, dets),
                paths,
                out / f"errors_{mode}.png",
                title=f"{Path(model).name} on {Path(data).name} ({mode}): top-1 errors "
                "(green: truth, red: top-1 above 0.5)",
            )
    return report


def _pct(v: float) -> str:
    return "  n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{100 * v:5.1f}"


def format_report(r: dict[str, Any]) -> str:
    lines = [f"{r['model']} on {r['data']}: {r['images']} images, {r['annotations']} boxes"]
    n_jpeg = r.get("stored_as_jpeg", 0)
    if n_jpeg and n_jpeg == r["images"]:
        lines.append(
            "  frames stored as JPEG files: jpeg is the frames as stored, not encoded again; "
            "no RAW frames, so raw is the same frames"
        )
    elif n_jpeg:
        lines.append(
            f"  {n_jpeg} of {r['images']} frames stored as JPEG files: jpeg scores them as "
            f"stored, the others encoded at quality {r['jpeg_quality']}"
        )
    for mode in ("raw", "jpeg"):
        s = r[mode]
        g = s["generic"]
        rc = s["recall_at_0.5"]
        lines.append(
            f"  {mode:4s} generic mAP@.5:.95 {_pct(g['map'])}  mAP@.5 {_pct(g['map50'])}  "
            f"mAP@.75 {_pct(g['map75'])}  window mAP@.5 {_pct(s['window_map50'])}  "
            f"recall@0.5 {_pct(rc['recall'])}  false alarms {_pct(rc['false_alarm'])}  "
            f"({s['detect_ms_per_frame']:.1f} ms/frame)"
        )
        if "top1" in s:
            counts = "  ".join(f"{k} {v}" for k, v in s["top1"].items())
            lines.append(f"       top-1 per frame: {counts}")
        per = "  ".join(f"{k} {_pct(v)}" for k, v in s["per_class_map"].items())
        lines.append(f"       per class mAP@.5:.95: {per}  (mean {_pct(s['mean_class_map'])})")
        sizes = "  ".join(f"{k} {_pct(v)}" for k, v in g.get("by_size", {}).items())
        lines.append(f"       generic mAP@.5:.95 by size (COCO's px^2 ranges): {sizes}")
    return "\n".join(lines)


def get_args_parser(add_help: bool = True) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="COCO mAP of the detector on a COCO folder", add_help=add_help
    )
    p.add_argument("data", help="COCO folder (or its annotations.json)")
    p.add_argument(
        "--image-root",
        default=None,
        help="folder the images' file_name is relative to (default: the JSON's folder, "
        "or its info.image_root)",
    )
    p.add_argument(
        "--model",
        type=Path,
        default=DEFAULT_MODEL,
        help="the detector, an ONNX file (default: the shipped ocu/models/detector.onnx)",
    )
    p.add_argument("--jpeg-quality", type=int, default=DEFAULT_JPEG_QUALITY)
    p.add_argument("--window", type=int, default=DEFAULT_WINDOW)
    p.add_argument("--out-dir", default=None, help="write metrics.json, detections, plots here")
    return p


def main(args: argparse.Namespace) -> int:
    from ocu.train.data import annotations_path

    # Checked here, not deep inside pycocotools: a mistyped path is one line.
    for what, path in (("data", annotations_path(args.data)), ("--model", Path(args.model))):
        if not path.is_file():
            print(f"nanonav eval: {what} {path}: no such file", file=sys.stderr)
            return 2
    if args.image_root is not None and not Path(args.image_root).is_dir():
        print(f"nanonav eval: --image-root {args.image_root}: no such folder", file=sys.stderr)
        return 2
    try:
        report = evaluate_folder(
            args.model,
            args.data,
            jpeg_quality=args.jpeg_quality,
            window=args.window,
            out_dir=args.out_dir,
            image_root=args.image_root,
        )
    except MissingImageError as exc:
        print(f"nanonav eval: {exc}", file=sys.stderr)
        return 2
    print(format_report(report))
    if args.out_dir:
        (Path(args.out_dir) / "metrics.json").write_text(json.dumps(report, indent=1) + "\n")
    return 0


def cli(argv: list[str] | None = None) -> int:
    return main(get_args_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(cli())
