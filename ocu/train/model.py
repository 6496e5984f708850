"""SSD(Lite) with a MobileNetV2 backbone on the single grey channel, its loss and decoding.

The network is what the paper flew (SSD MobileNetV2, Sec. III-C), rebuilt from
torchvision pieces with ``weights=None`` (no downloads: it trains from scratch):

- ``torchvision.models.mobilenet_v2`` with a 1-channel first conv, so the AI
  deck's greyscale frame goes in directly (no channel replication);
- taps at ``features[14].conv[0]`` (the expansion of block 14: 576 channels at
  width 1.0, stride 16) and ``features[18]`` (1280 channels, stride 32), plus
  four extra blocks of 512, 256, 256, 128 channels (stride 64 .. 512), as the
  TF Object Detection API's ``ssd_mobilenet_v2`` feature extractor; extra block
  and tap channels scale with the width multiplier;
- SSDLite heads (depthwise 3x3 + pointwise 1x1, ``SSDLiteHead``) rather than
  full 3x3 convolutions: on the 1280-channel tap a full 3x3 head alone costs
  more than the backbone at width 0.5, and the TF zoo's mobile SSD configs
  also use separable box predictors;
- anchors from ``DefaultBoxGenerator([[2, 3]] * 6, 0.2, 0.95)`` (SSDLite's)
  computed once for the fixed input size and kept as a buffer, so the export
  can emit them as a constant (the ONNX contract in ``ocu.detector``).

The forward pass returns raw ``cls_logits`` (N, A, C + 1) and
``bbox_regression`` (N, A, 4): exactly the ONNX outputs. Training uses
`DetectionLoss` (sigmoid focal + smooth L1, the paper's), inference uses
`postprocess`, which mirrors ``OnnxDetector.postprocess`` in torch.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
import torchvision
from torch import Tensor, nn
from torchvision.models.detection import _utils as det_utils
from torchvision.models.detection.anchor_utils import DefaultBoxGenerator
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.ssdlite import SSDLiteHead, _extra_block, _normal_init
from torchvision.ops import boxes as box_ops

from ocu.detector import BBOX_XFORM_CLIP, BOX_CODER_WEIGHTS, DEFAULT_CLASS_NAMES

__all__ = [
    "DetectionLoss",
    "ModelConfig",
    "NanoSSD",
    "build_model",
    "postprocess",
]

#: The TF extractor's extra-block depths at width 1.0.
EXTRA_CHANNELS: tuple[int, ...] = (512, 256, 256, 128)
#: Below this the depthwise blocks lose too much capacity to be worth scaling further.
MIN_CHANNELS = 16
#: Initial obstacle probability of every anchor (RetinaNet's 0.01).
PRIOR_PROBABILITY = 0.01


def _divisible(v: float, divisor: int = 8) -> int:
    # Same rounding as torchvision's MobileNet: channel counts that are
    # multiples of 8 vectorise well and match the backbone's own widths.
    new_v = max(divisor, int(v + divisor / 2) // divisor * divisor)
    if new_v < 0.9 * v:
        new_v += divisor
    return new_v


@dataclass(frozen=True)
class ModelConfig:
    """What defines the network; saved in checkpoints and the ONNX sidecar."""

    width_mult: float = 1.0  # MobileNetV2 width multiplier (paper: 1.0)
    input_height: int = 244  # px; the AI deck's native frame (no resize, no stretch)
    input_width: int = 324
    class_names: tuple[str, ...] = DEFAULT_CLASS_NAMES

    @property
    def num_classes(self) -> int:
        """torchvision's count: the classes plus the background."""
        return len(self.class_names) + 1

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["class_names"] = list(self.class_names)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        d = dict(d)
        d["class_names"] = tuple(d.get("class_names", DEFAULT_CLASS_NAMES))
        return cls(**d)


class MobileNetV2SSDBackbone(nn.Module):
    """MobileNetV2 cut into SSD feature maps (six maps, stride 16 .. 512 and beyond)."""

    def __init__(self, width_mult: float, norm_layer: type[nn.Module] = nn.BatchNorm2d) -> None:
        super().__init__()
        mnv2 = torchvision.models.mobilenet_v2(weights=None, width_mult=width_mult)
        features = mnv2.features
        # 1-channel first conv: the frame is greyscale; replicating it to RGB
        # would only triple the first layer's work.
        first: nn.Conv2d = features[0][0]
        features[0][0] = nn.Conv2d(
            1, first.out_channels, first.kernel_size, first.stride, first.padding, bias=False
        )
        nn.init.kaiming_normal_(features[0][0].weight, mode="fan_out")

        block14 = features[14].conv
        # Tap 1: after block 14's expansion conv (before its stride-2 depthwise).
        self.stage1 = nn.Sequential(*features[:14], block14[0])
        # The rest of block 14 (no residual: stride 2) and blocks 15 .. 18.
        self.stage2 = nn.Sequential(*block14[1:], *features[15:])
        c1 = block14[0].out_channels
        c2 = features[-1].out_channels
        extra = [max(MIN_CHANNELS, _divisible(c * width_mult)) for c in EXTRA_CHANNELS]
        ins = [c2, *extra[:-1]]
        self.extra = nn.ModuleList(
            _extra_block(i, o, norm_layer) for i, o in zip(ins, extra, strict=True)
        )
        for block in self.extra:
            _normal_init(block)
        self.out_channels: list[int] = [c1, c2, *extra]

    def forward(self, x: Tensor) -> list[Tensor]:
        f1 = self.stage1(x)
        f2 = self.stage2(f1)
        outs = [f1, f2]
        y = f2
        for block in self.extra:
            y = block(y)
            outs.append(y)
        return outs


class NanoSSD(nn.Module):
    """Backbone + SSDLite head; ``forward(image) -> (cls_logits, bbox_regression)``.

    ``image`` is (N, 1, H, W) float, normalised (img - 127.5) / 127.5, at the
    configured input size. ``anchors`` (A, 4) xyxy pixels is a buffer.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = MobileNetV2SSDBackbone(config.width_mult)
        self.anchor_generator = DefaultBoxGenerator(
            [[2, 3] for _ in range(6)], min_ratio=0.2, max_ratio=0.95
        )
        num_anchors = self.anchor_generator.num_anchors_per_location()
        self.head = SSDLiteHead(
            self.backbone.out_channels,
            num_anchors,
            config.num_classes,
            nn.BatchNorm2d,
        )
        self._init_class_prior(PRIOR_PROBABILITY)
        self.register_buffer("anchors", self._make_anchors(), persistent=False)

    @torch.no_grad()
    def _init_class_prior(self, prior: float) -> None:
        # RetinaNet's prior: every obstacle logit starts at p = 0.01, not 0.5.
        # With ~11,000 sigmoid outputs per frame and a handful of positives,
        # a 0.5 start makes the first focal-loss steps huge, which is what
        # destabilises training from scratch.
        bias_value = -math.log((1 - prior) / prior)
        c1 = self.config.num_classes
        for block in self.head.classification_head.module_list:
            conv = block[-1]
            bias = conv.bias.view(-1, c1)  # channels are (anchor, class)
            bias[:, 1:] = bias_value

    @torch.no_grad()
    def _make_anchors(self) -> Tensor:
        # A dummy pass finds the feature-map sizes for this input size (odd
        # sizes such as 244 make the arithmetic error-prone). Eval mode, so the
        # BatchNorm running statistics are not touched.
        h, w = self.config.input_height, self.config.input_width
        was_training = self.training
        self.eval()
        x = torch.zeros(1, 1, h, w)
        feats = self.backbone(x)
        anchors = self.anchor_generator(ImageList(x, [(h, w)]), feats)[0]
        self.train(was_training)
        return anchors.float()

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor]:
        feats = self.backbone(image)
        out = self.head(feats)
        return out["cls_logits"], out["bbox_regression"]


def build_model(config: ModelConfig | None = None) -> NanoSSD:
    return NanoSSD(config or ModelConfig())


class DetectionLoss(nn.Module):
    """The paper's loss: sigmoid focal loss (alpha 0.75, gamma 2) for the
    classes, smooth L1 for the boxes, both normalised by the matched anchors.

    Matching is torchvision SSD's (``SSDMatcher``: IoU >= 0.5, and each ground
    truth also takes its best anchor). The focal loss runs over the C obstacle
    columns only (one-hot targets, all zero for a background anchor), as TF's
    sigmoid SSD does: logit column 0 (background) is kept for the ONNX
    contract's layout but not trained, and ignored by sigmoid scoring.
    ``alpha`` weighs positives, ``1 - alpha`` negatives, as TF and
    ``torchvision.ops.sigmoid_focal_loss`` both do.
    """

    def __init__(
        self,
        alpha: float = 0.75,
        gamma: float = 2.0,
        iou_threshold: float = 0.5,
        box_weight: float = 1.0,
        cls_weight: float = 1.0,
    ) -> None:
        super().__init__()
        self.alpha = alpha
        self.gamma = gamma
        self.box_weight = box_weight
        self.cls_weight = cls_weight
        self.matcher = det_utils.SSDMatcher(iou_threshold)
        self.box_coder = det_utils.BoxCoder(weights=BOX_CODER_WEIGHTS)

    def forward(
        self,
        cls_logits: Tensor,
        bbox_regression: Tensor,
        anchors: Tensor,
        targets: Sequence[dict[str, Tensor]],
    ) -> dict[str, Tensor]:
        """targets[i]: ``boxes`` (K, 4) xyxy px, ``labels`` (K,) in 1..C."""
        n, a, c1 = cls_logits.shape
        cls_targets = torch.zeros(n, a, c1 - 1, dtype=cls_logits.dtype, device=cls_logits.device)
        box_losses = []
        num_pos = 0
        for i, t in enumerate(targets):
            boxes, labels = t["boxes"], t["labels"]
            if boxes.numel() == 0:
                continue  # a negative frame: every anchor is background
            iou = box_ops.box_iou(boxes, anchors)
            matched = self.matcher(iou)  # (A,), -1 = background
            pos = torch.nonzero(matched >= 0).squeeze(1)
            if pos.numel() == 0:
                continue
            gt = matched[pos]
            cls_targets[i, pos, labels[gt] - 1] = 1.0
            target_deltas = self.box_coder.encode_single(boxes[gt], anchors[pos])
            box_losses.append(
                F.smooth_l1_loss(bbox_regression[i, pos], target_deltas, reduction="sum")
            )
            num_pos += pos.numel()
        norm = max(1, num_pos)
        cls_loss = torchvision.ops.sigmoid_focal_loss(
            cls_logits[..., 1:], cls_targets, alpha=self.alpha, gamma=self.gamma, reduction="sum"
        )
        box_loss = torch.stack(box_losses).sum() if box_losses else bbox_regression.sum() * 0.0
        return {
            "classification": self.cls_weight * cls_loss / norm,
            "bbox_regression": self.box_weight * box_loss / norm,
        }


@dataclass(frozen=True)
class Detections:
    """One image's detections, best first: boxes (K, 4) xyxy px, scores (K,),
    labels (K,) as detector class ids (0 cube .. 3 column)."""

    boxes: Tensor
    scores: Tensor
    labels: Tensor


@torch.no_grad()
def postprocess(
    cls_logits: Tensor,
    bbox_regression: Tensor,
    anchors: Tensor,
    image_size: tuple[int, int],
    score_threshold: float = 0.01,
    nms_iou: float = 0.6,
    max_detections: int = 100,
    pre_nms_top_k: int = 400,
) -> list[Detections]:
    """Decoding as ``OnnxDetector.postprocess`` does it (same defaults), in torch:
    sigmoid scores, per-class threshold and top-k, decoding with the dw/dh
    clamp, clipping, per-class NMS."""
    h, w = image_size
    box_coder = det_utils.BoxCoder(weights=BOX_CODER_WEIGHTS, bbox_xform_clip=BBOX_XFORM_CLIP)
    results = []
    for logits, deltas in zip(cls_logits, bbox_regression, strict=True):
        scores = torch.sigmoid(logits)[:, 1:]
        boxes = box_coder.decode_single(deltas, anchors)
        boxes[:, 0::2] = boxes[:, 0::2].clamp(0, w)
        boxes[:, 1::2] = boxes[:, 1::2].clamp(0, h)
        all_boxes, all_scores, all_labels = [], [], []
        for c in range(scores.shape[1]):
            s = scores[:, c]
            idx = torch.nonzero(s > score_threshold).squeeze(1)
            if idx.numel() > pre_nms_top_k:
                idx = idx[s[idx].topk(pre_nms_top_k).indices]
            all_boxes.append(boxes[idx])
            all_scores.append(s[idx])
            all_labels.append(torch.full((idx.numel(),), c, dtype=torch.int64))
        b = torch.cat(all_boxes)
        s = torch.cat(all_scores)
        lab = torch.cat(all_labels)
        nonempty = (b[:, 2] > b[:, 0]) & (b[:, 3] > b[:, 1])
        b, s, lab = b[nonempty], s[nonempty], lab[nonempty]
        keep = box_ops.batched_nms(b, s, lab, nms_iou)[:max_detections]
        results.append(Detections(b[keep], s[keep], lab[keep]))
    return results


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
