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
import contextlib
import json
import logging
import os
import random
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ocu.aio import wait_for

__all__ = ["NoFrames", "cli", "get_args_parser", "main", "record_frames", "split_coco"]

log = logging.getLogger(__name__)

#: The COCO file is rewritten after this many saved frames (and at the end), so
#: a kill -9 loses at most this many frames' entries (their PNGs stay).
SAVE_EVERY = 10
#: How often the recorder looks at the deck client's failed connects.
_WATCH_PERIOD_S = 0.1


class NoFrames(RuntimeError):
    """Not one frame arrived: the deck is unreachable or silent."""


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
    # A temporary file renamed over the old one: a kill mid-write leaves the
    # previous complete file, never half of one.
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(coco, indent=1) + "\n")
    os.replace(tmp, path)
    return path


def _info(every: int) -> dict[str, Any]:
    return {"description": "AI-deck frames recorded by nanonav", "every": every}


def prepare_out(out_dir: str | Path, every: int = 1) -> Path:
    """Makes ``<out>/images`` and an empty COCO file; OSError where the folder
    cannot be written (a file, no permission), before any frame is awaited."""
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    return _write_coco(out, [], _info(every))


async def record_frames(
    frames: AsyncIterator[Any],
    out_dir: str | Path,
    max_frames: int,
    every: int = 1,
    prefix: str = "deck",
    duration_s: float | None = None,
    first_frame_timeout_s: float | None = None,
    save_every: int = SAVE_EVERY,
) -> Path:
    """Saves frames (anything with ``to_gray()``, e.g. ``ocu.cpx.Frame``) from
    ``frames`` until ``max_frames`` are saved, ``duration_s`` of wall clock pass
    or ``frames`` ends; writes the COCO file every ``save_every`` saved frames
    and at the end (also when interrupted) and returns its path. A frame that
    does not decode (a garbage JPEG) is logged and skipped. NoFrames if no
    frame at all came within ``first_frame_timeout_s`` (or ``duration_s``)."""
    if max_frames < 1 or every < 1 or save_every < 1:
        raise ValueError("max_frames, every and save_every must be >= 1")
    if duration_s is not None and duration_s < 0:
        raise ValueError(f"duration_s must be >= 0, got {duration_s}")
    out = Path(out_dir)
    prepare_out(out, every)
    images: list[dict[str, Any]] = []
    start = time.monotonic()
    end = None if duration_s is None else start + duration_s
    first_end = None if first_frame_timeout_s is None else start + first_frame_timeout_s
    seen = 0
    undecodable = 0
    iterator = frames.__aiter__()
    try:
        while len(images) < max_frames:
            limits = [t for t in (end, first_end if not seen else None) if t is not None]
            timeout = max(0.0, min(limits) - time.monotonic()) if limits else None
            try:
                frame = await wait_for(iterator.__anext__(), timeout)
            except StopAsyncIteration:
                break
            except asyncio.TimeoutError:
                if not seen:
                    waited = time.monotonic() - start
                    raise NoFrames(f"no frame arrived in {waited:.1f} s") from None
                break  # the wall-clock limit
            seen += 1
            if (seen - 1) % every:
                continue
            try:
                gray = np.ascontiguousarray(frame.to_gray())
            except Exception as exc:  # the peer's bytes (a bad JPEG): counted, skipped
                undecodable += 1
                log.warning("frame %s skipped (#%d undecodable): %s", frame.seq, undecodable, exc)
                continue
            name = f"{prefix}_{len(images):06d}.png"
            if not cv2.imwrite(str(out / "images" / name), gray):
                raise OSError(f"cannot write {out / 'images' / name}")
            images.append(
                {
                    "id": len(images) + 1,
                    "file_name": name,
                    "height": int(gray.shape[0]),
                    "width": int(gray.shape[1]),
                    "seq": int(getattr(frame, "seq", seen - 1)),
                }
            )
            if len(images) % save_every == 0:
                _write_coco(out, images, _info(every))
    finally:
        path = _write_coco(out, images, {**_info(every), "undecodable": undecodable})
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
    from ocu.cli import nonnegative_float, port_number, positive_float, positive_int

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
    p.add_argument("--port", type=port_number, default=None)
    p.add_argument("--frames", type=positive_int, default=1000, help="stop after this many saved")
    p.add_argument("--every", type=positive_int, default=1, help="keep every n-th frame")
    p.add_argument(
        "--duration", type=nonnegative_float, default=None, help="stop after this many s"
    )
    p.add_argument(
        "--connect-timeout",
        type=positive_float,
        default=10.0,
        help="give up (exit 1) if no frame at all arrives within this many s (10)",
    )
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


async def _watch_connects(client: Any) -> None:
    """One warning per failed connect: an unreachable deck is not silent."""
    reported = 0
    while True:
        failures = client.stats.connect_failures
        if failures > reported:
            reported = failures
            log.warning("%s: connect failed (attempt %d), retrying", client.label, failures)
        await asyncio.sleep(_WATCH_PERIOD_S)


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
        watch = asyncio.get_running_loop().create_task(_watch_connects(client))
        try:
            return await record_frames(
                client.frames(),
                args.out_dir,
                args.frames,
                args.every,
                args.prefix,
                args.duration,
                first_frame_timeout_s=getattr(args, "connect_timeout", None),
            )
        except NoFrames as exc:
            raise NoFrames(
                f"{client.label}: {exc} ({client.stats.connect_failures} failed connects)"
            ) from None
        finally:
            watch.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await watch


def _saved(out_dir: str | Path) -> int:
    with contextlib.suppress(OSError, ValueError, KeyError):
        return len(json.loads((Path(out_dir) / "annotations.json").read_text())["images"])
    return 0


def _error(message: str) -> None:
    print(f"nanonav record: {message}", file=sys.stderr)


def main(args: argparse.Namespace) -> int:
    from ocu.cli import OperatorStop, one_line, run_stoppable

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.split:
        try:
            paths = split_coco(args.split, args.seed, tuple(args.fractions))
        except (OSError, ValueError, KeyError) as exc:  # JSONDecodeError is a ValueError
            _error(f"--split {args.split}: {one_line(exc)}")
            return 2
        for split, path in paths.items():
            n = len(json.loads(path.read_text())["images"])
            print(f"{split}: {n} images -> {path}")
        return 0
    if not args.out_dir:
        _error("give OUT_DIR to record into (or --split DATA)")
        return 2
    if args.deck:
        from ocu.server import parse_host_port

        try:
            parse_host_port(args.deck)
        except ValueError as exc:  # before anything is opened or written
            _error(f"--deck: {exc}")
            return 2
    try:
        prepare_out(args.out_dir, args.every)
    except OSError as exc:
        _error(f"cannot record into {args.out_dir}: {exc.strerror or one_line(exc)}")
        return 2
    try:
        path = run_stoppable(_record(args))
    except BadDeckAddress as exc:
        _error(f"--deck: {exc}")
        return 2
    except NoFrames as exc:
        _error(one_line(exc))
        return 1
    except OSError as exc:
        _error(f"recording failed: {one_line(exc)}")
        return 1
    except OperatorStop as stop:
        _error(f"{stop}: {_saved(args.out_dir)} frames -> {args.out_dir}/annotations.json")
        return stop.exit_status
    except KeyboardInterrupt:
        _error("interrupted")
        return 130
    n = len(json.loads(path.read_text())["images"])
    print(f"{n} frames -> {path}")
    return 0


def cli(argv: list[str] | None = None) -> int:
    return main(get_args_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(cli())
