"""COCO detection folders as training and evaluation data.

A COCO folder is ``<root>/annotations.json`` plus images under
``<root>/<image_root>/`` (``info.image_root``, ``images`` by default), as
`ocu.sim.dataset.generate` and `ocu.train.record` write them. Category ids
map to model labels by rank: the k-th category by id is label k (1-based,
0 is the background), which for the synthetic set is ``category_id`` itself
(1 cube .. 4 column), i.e. detector class ``category_id - 1``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset, Sampler
from torchvision import tv_tensors

__all__ = [
    "CocoFolder",
    "ConcatFolders",
    "StepBatchSampler",
    "annotations_path",
    "collate",
    "ensure_synthetic",
    "load_gray",
]

Transform = Callable[[Any, dict[str, Any]], tuple[Any, dict[str, Any]]]


def annotations_path(path: str | Path) -> Path:
    """A COCO folder or its JSON file -> the JSON file."""
    p = Path(path)
    return p / "annotations.json" if p.is_dir() else p


def load_gray(path: str | Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FileNotFoundError(f"cannot read image {path}")
    return img


@dataclass(frozen=True)
class _Item:
    image_id: int
    file: Path
    boxes: np.ndarray  # (K, 4) xyxy px
    labels: np.ndarray  # (K,) 1..C


class CocoFolder(Dataset):
    """(image, target) pairs: image a ``tv_tensors.Image`` (1, H, W) uint8,
    target ``boxes`` (``BoundingBoxes`` XYXY), ``labels`` (int64, 1..C),
    ``image_id``. Crowd (ignore) regions are left out of training targets."""

    def __init__(self, path: str | Path, transforms: Transform | None = None) -> None:
        self.ann_file = annotations_path(path)
        coco = json.loads(self.ann_file.read_text())
        self.coco = coco
        root = self.ann_file.parent / coco.get("info", {}).get("image_root", "images")
        cats = sorted(coco["categories"], key=lambda c: c["id"])
        self.cat_to_label = {c["id"]: k + 1 for k, c in enumerate(cats)}
        self.class_names = tuple(c["name"] for c in cats)
        per_image: dict[int, list[dict]] = {}
        for a in coco["annotations"]:
            if not a.get("iscrowd", 0):
                per_image.setdefault(a["image_id"], []).append(a)
        self.items: list[_Item] = []
        for img in sorted(coco["images"], key=lambda i: i["id"]):
            anns = per_image.get(img["id"], [])
            boxes = np.array(
                [
                    [
                        a["bbox"][0],
                        a["bbox"][1],
                        a["bbox"][0] + a["bbox"][2],
                        a["bbox"][1] + a["bbox"][3],
                    ]
                    for a in anns
                ],
                dtype=np.float32,
            ).reshape(-1, 4)
            labels = np.array([self.cat_to_label[a["category_id"]] for a in anns], dtype=np.int64)
            self.items.append(_Item(img["id"], root / img["file_name"], boxes, labels))
        self.transforms = transforms

    def __len__(self) -> int:
        return len(self.items)

    def raw(self, index: int) -> tuple[np.ndarray, _Item]:
        item = self.items[index]
        return load_gray(item.file), item

    def __getitem__(self, index: int | tuple[int, int]) -> tuple[Tensor, dict[str, Any]]:
        # A (index, seed) pair comes from StepBatchSampler: the augmentation
        # of each sample then depends only on that seed, so a resumed run (or
        # one with another number of loader workers) sees the same batches.
        seed = None
        if isinstance(index, tuple):
            index, seed = index
        gray, item = self.raw(index)
        h, w = gray.shape
        image = tv_tensors.Image(torch.from_numpy(gray)[None])
        target: dict[str, Any] = {
            "boxes": tv_tensors.BoundingBoxes(
                torch.from_numpy(item.boxes), format="XYXY", canvas_size=(h, w)
            ),
            "labels": torch.from_numpy(item.labels),
            "image_id": item.image_id,
        }
        if self.transforms is not None:
            if seed is None:
                image, target = self.transforms(image, target)
            else:
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(seed)
                    image, target = self.transforms(image, target)
        return image, target


class ConcatFolders(Dataset):
    """Several COCO folders as one training set (same classes, same order),
    indexed like `CocoFolder`, (index, seed) pairs included."""

    def __init__(self, parts: list[CocoFolder]) -> None:
        if not parts:
            raise ValueError("no COCO folder given")
        names = parts[0].class_names
        for part in parts[1:]:
            if part.class_names != names:
                raise ValueError(
                    f"{part.ann_file} has classes {part.class_names}, "
                    f"{parts[0].ann_file} has {names}"
                )
        self.parts, self.class_names = parts, names
        self.offsets = np.cumsum([0] + [len(p) for p in parts])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitem__(self, index: int | tuple[int, int]) -> tuple[Tensor, dict[str, Any]]:
        i, seed = index if isinstance(index, tuple) else (index, None)
        if not 0 <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} images")
        k = int(np.searchsorted(self.offsets, i, side="right")) - 1
        local = int(i - self.offsets[k])
        return self.parts[k][(local, seed) if seed is not None else local]


def collate(batch: list[tuple[Tensor, dict]]) -> tuple[Tensor, list[dict[str, Any]]]:
    images = torch.stack([torch.as_tensor(b[0]) for b in batch])
    targets = [
        {
            "boxes": b[1]["boxes"].as_subclass(Tensor).float(),
            "labels": b[1]["labels"],
            "image_id": b[1]["image_id"],
        }
        for b in batch
    ]
    return images, targets


class StepBatchSampler(Sampler[list[tuple[int, int]]]):
    """Batches indexed by the global step, for exact resumption.

    Epoch e is a permutation drawn from ``seed + e``; step s is batch
    ``s % batches_per_epoch`` of epoch ``s // batches_per_epoch`` (incomplete
    last batches are dropped). Each sample also carries its own augmentation
    seed, a function of (seed, step, position). Iterating yields the batches of
    steps ``start_step .. total_steps - 1``.
    """

    def __init__(
        self, n: int, batch_size: int, seed: int, start_step: int, total_steps: int
    ) -> None:
        if n < batch_size:
            raise ValueError(f"dataset has {n} images, fewer than the batch size {batch_size}")
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self.start_step, self.total_steps = start_step, total_steps
        self.per_epoch = n // batch_size

    def __len__(self) -> int:
        return max(0, self.total_steps - self.start_step)

    def _perm(self, epoch: int) -> list[int]:
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        return torch.randperm(self.n, generator=g).tolist()

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        epoch, perm = -1, []
        for step in range(self.start_step, self.total_steps):
            e, b = divmod(step, self.per_epoch)
            if e != epoch:
                epoch, perm = e, self._perm(e)
            idx = perm[b * self.batch_size : (b + 1) * self.batch_size]
            base = (self.seed * 1_000_003 + step) * 1024
            yield [(i, base + k) for k, i in enumerate(idx)]


def ensure_synthetic(cache_dir: str | Path, n_images: int, seed: int, split: str = "train") -> Path:
    """A synthetic COCO folder of ``n_images`` under ``cache_dir``, generated
    once (`ocu.sim.dataset.generate`) and reused when it is already there.
    ``seed`` is the base seed: the split's own seed is `split_seed(seed, split)`."""
    from ocu.sim.dataset import generate, split_seed

    s = split_seed(seed, split)
    out = Path(cache_dir) / f"synthetic-{split}-n{n_images}-seed{s}"
    ann = out / "annotations.json"
    if not ann.is_file():
        generate(out, n_images, s, split, workers=1)
    return ann
