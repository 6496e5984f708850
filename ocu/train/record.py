"""``nanonav record``: AI-deck frames to a COCO folder ready for labelling,
and an 80/10/10 split of a labelled COCO folder (the paper's split).

``record`` saves every ``--every``-th greyscale frame of a live deck stream
(``ocu.deck.DeckClient``) as ``<out>/images/<prefix>_<n>.png`` and writes
``<out>/annotations.json`` with the images, the four obstacle categories and
no annotations: a labelling tool (CVAT, Label Studio, ...) fills them in.
Frame order is the image-id order, so a recorded flight can be scored with
the window mAP.

``split`` shuffles the images of a labelled COCO folder with a seed and
writes ``train/``, ``val/`` and ``test/`` annotation files next to it that
point at the same images (``info.image_root``), nothing copied.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

__all__ = ["cli", "get_args_parser", "main", "record_frames", "split_coco"]


def _categories() -> list[dict[str, Any]]:
    from ocu.sim.dataset import CATEGORIES

    return [dict(c) for c in CATEGORIES]


def _write_coco(out: Path, images: list[dict[str, Any]], info: dict[str, Any]) -> Path:
    coco = {
        "info": {"image_root": "images", **info},
        "licenses": [],
        "images": images,
        "annotations": [],
        "categories": _categories(),
    }
    path = out / "annotations.json"
    path.write_text(json.dumps(coco, indent=1) + "\n")
    return path


async def record_frames(
    frames: AsyncIterator[Any],
    out_dir: str | Path,
    max_frames: int,
    every: int = 1,
    prefix: str = "deck",
    duration_s: float | None = None,
) -> Path:
    """Saves frames (anything with ``to_gray()``, e.g. ``ocu.cpx.Frame``) from
    ``frames`` until ``max_frames`` are saved or ``duration_s`` passes; writes
    the COCO file (also when interrupted) and returns its path."""
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    images: list[dict[str, Any]] = []
    start = time.monotonic()
    seen = 0
    try:
        async for frame in frames:
            seen += 1
            if (seen - 1) % every:
                continue
            gray = np.ascontiguousarray(frame.to_gray())
            name = f"{prefix}_{len(images):06d}.png"
            cv2.imwrite(str(out / "images" / name), gray)
            images.append(
                {
                    "id": len(images) + 1,
                    "file_name": name,
                    "height": int(gray.shape[0]),
                    "width": int(gray.shape[1]),
                    "seq": int(getattr(frame, "seq", seen - 1)),
                }
            )
            if len(images) >= max_frames:
                break
            if duration_s is not None and time.monotonic() - start >= duration_s:
                break
    finally:
        path = _write_coco(
            out, images, {"description": "AI-deck frames recorded by nanonav", "every": every}
        )
    return path


def split_coco(
    path: str | Path,
    seed: int = 0,
    fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
) -> dict[str, Path]:
    """80/10/10 (by default) split of a labelled COCO folder by image, shuffled
    with ``seed``; writes ``<root>/<split>/annotations.json`` whose
    ``image_root`` points back at the folder's images. Returns split -> path."""
    from ocu.train.data import annotations_path

    if len(fractions) != 3 or abs(sum(fractions) - 1) > 1e-6 or min(fractions) < 0:
        raise ValueError(f"fractions must be three shares summing to 1, got {fractions}")
    ann = annotations_path(path)
    coco = json.loads(ann.read_text())
    images = sorted(coco["images"], key=lambda i: i["id"])
    random.Random(seed).shuffle(images)
    n = len(images)
    n_train = round(n * fractions[0])
    n_val = round(n * fractions[1])
    parts = {
        "train": images[:n_train],
        "val": images[n_train : n_train + n_val],
        "test": images[n_train + n_val :],
    }
    if min(len(v) for v in parts.values()) < 1:
        raise ValueError(f"{n} images leave a split empty")
    root = ann.parent
    image_root = coco.get("info", {}).get("image_root", "images")
    out: dict[str, Path] = {}
    for split, imgs in parts.items():
        ids = {i["id"] for i in imgs}
        sub = {
            **coco,
            "info": {
                **coco.get("info", {}),
                "split": split,
                "split_seed": seed,
                "image_root": f"../{image_root}",
            },
            # Keep each split's frames in recording order (window mAP needs it).
            "images": sorted(imgs, key=lambda i: i["id"]),
            "annotations": [a for a in coco["annotations"] if a["image_id"] in ids],
        }
        (root / split).mkdir(exist_ok=True)
        p = root / split / "annotations.json"
        p.write_text(json.dumps(sub, indent=1) + "\n")
        out[split] = p
    return out


def get_args_parser(add_help: bool = True) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Save live AI-deck frames as PNGs + an empty COCO file for labelling "
        "(or, with --split, split a labelled COCO folder 80/10/10)",
        add_help=add_help,
    )
    p.add_argument("out_dir", nargs="?", help="where to record (images/ + annotations.json)")
    p.add_argument(
        "--deck",
        metavar="HOST:PORT",
        default=None,
        help="the CPX stream to record, as for `nanonav fly` (default 192.168.4.1:5000, the "
        "deck's access point; 127.0.0.1:5000 for `nanonav sim`)",
    )
    p.add_argument("--host", default=None, help="deck address alone (--deck says both)")
    p.add_argument("--port", type=int, default=None)
    p.add_argument("--frames", type=int, default=1000, help="stop after this many saved")
    p.add_argument("--every", type=int, default=1, help="keep every n-th frame")
    p.add_argument("--duration", type=float, default=None, help="stop after this many s")
    p.add_argument("--prefix", default="deck")
    p.add_argument("--bayer", action="store_true", help="the camera is the colour module")
    p.add_argument(
        "--split",
        metavar="DATA",
        default=None,
        help="instead of recording: split this labelled COCO folder",
    )
    p.add_argument("--seed", type=int, default=0, help="--split's shuffle seed")
    p.add_argument("--fractions", type=float, nargs=3, default=[0.8, 0.1, 0.1])
    return p


class BadDeckAddress(ValueError):
    """--deck is not HOST:PORT."""


async def _record(args: argparse.Namespace) -> Path:
    from ocu.deck import DeckClient

    kw: dict[str, Any] = {"bayer": args.bayer}
    if args.deck:
        from ocu.server import parse_host_port

        try:
            kw["host"], kw["port"] = parse_host_port(args.deck)
        except ValueError as exc:  # before anything is opened or written
            raise BadDeckAddress(str(exc)) from None
    if args.host:
        kw["host"] = args.host
    if args.port:
        kw["port"] = args.port
    async with DeckClient(**kw) as client:
        return await record_frames(
            client.frames(), args.out_dir, args.frames, args.every, args.prefix, args.duration
        )


def main(args: argparse.Namespace) -> int:
    if args.split:
        for split, path in split_coco(args.split, args.seed, tuple(args.fractions)).items():
            n = len(json.loads(path.read_text())["images"])
            print(f"{split}: {n} images -> {path}")
        return 0
    if not args.out_dir:
        print("error: give OUT_DIR to record into (or --split DATA)", file=sys.stderr)
        return 2
    try:
        path = asyncio.run(_record(args))
    except BadDeckAddress as exc:
        print(f"error: --deck: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    n = len(json.loads(path.read_text())["images"])
    print(f"{n} frames -> {path}")
    return 0


def cli(argv: list[str] | None = None) -> int:
    return main(get_args_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(cli())
