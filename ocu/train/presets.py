"""Augmentation presets; every transform takes and returns (image, target).

Training (the paper's): SSD random crop (``RandomIoUCrop``), random
horizontal flip, then resize to the model's input size, drop boxes the crop
made degenerate (``SanitizeBoundingBoxes``), normalise (img - 127.5) / 127.5.
Evaluation: resize (only if the frame is not at the input size) and normalise,
as ``OnnxDetector`` does.
"""

from __future__ import annotations

from typing import Any

from torch import Tensor, nn
from torchvision.transforms import v2

__all__ = ["DetectionPresetEval", "DetectionPresetTrain", "normalise"]

#: The paper's normalisation: pixels to [-1, 1].
MEAN = 127.5
STD = 127.5


def normalise(image: Tensor) -> Tensor:
    return (image.float() - MEAN) / STD


class _Normalise(nn.Module):
    def forward(self, image: Any, target: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
        return normalise(image.as_subclass(Tensor)), target


class _IoUCropIfBoxes(nn.Module):
    """RandomIoUCrop, skipped on frames with no box: there it can only sample
    "no crop" after many failed trials (its IoU constraints need a box)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__()
        self.crop = v2.RandomIoUCrop(**kwargs)

    def forward(self, image: Any, target: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
        if target["boxes"].numel() == 0:
            return image, target
        return self.crop(image, target)


class _Compose(nn.Module):
    def __init__(self, transforms: list[nn.Module]) -> None:
        super().__init__()
        self.transforms = nn.ModuleList(transforms)

    def forward(self, image: Any, target: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
        for t in self.transforms:
            image, target = t(image, target)
        return image, target


class DetectionPresetTrain(_Compose):
    def __init__(
        self, input_size: tuple[int, int], hflip_prob: float = 0.5, iou_crop: bool = True
    ) -> None:
        ts: list[nn.Module] = []
        if iou_crop:
            ts.append(_IoUCropIfBoxes())
        if hflip_prob > 0:
            ts.append(v2.RandomHorizontalFlip(p=hflip_prob))
        ts += [
            v2.Resize(input_size, antialias=True),
            v2.SanitizeBoundingBoxes(min_size=1.0),
            _Normalise(),
        ]
        super().__init__(ts)


class _ResizeIfNeeded(nn.Module):
    def __init__(self, input_size: tuple[int, int]) -> None:
        super().__init__()
        self.input_size = tuple(input_size)
        self.resize = v2.Resize(input_size, antialias=False)

    def forward(self, image: Any, target: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
        if tuple(image.shape[-2:]) == self.input_size:
            return image, target
        return self.resize(image, target)


class DetectionPresetEval(_Compose):
    def __init__(self, input_size: tuple[int, int]) -> None:
        super().__init__([_ResizeIfNeeded(input_size), _Normalise()])
