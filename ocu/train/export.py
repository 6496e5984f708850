"""``nanonav export``: a training checkpoint -> the ONNX file ``OnnxDetector`` serves.

Exported is backbone + head only, wrapped so the graph has exactly the
contract of ``ocu.detector``: input ``image`` (1, 1, H, W) float32, outputs
``cls_logits`` (1, A, C + 1), ``bbox_regression`` (1, A, 4) and ``anchors``
(A, 4) as a constant, metadata ``class_names`` and ``score_activation``
(sigmoid: the focal loss trains independent per-class probabilities).
Decoding and NMS stay in numpy on the OCU, so the legacy TorchScript exporter
(``dynamo=False``) sees no data-dependent ops.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ocu.train.engine import load_checkpoint
from ocu.train.model import ModelConfig, NanoSSD, build_model

__all__ = ["cli", "export_onnx", "get_args_parser", "load_model", "main", "save_weights"]

OPSET = 17


class _ContractWrapper(nn.Module):
    def __init__(self, model: NanoSSD) -> None:
        super().__init__()
        self.model = model

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor]:
        return self.model(image)


def load_model(checkpoint: str | Path) -> tuple[NanoSSD, dict[str, Any]]:
    """The model of a training checkpoint, in eval mode, and the checkpoint."""
    ckpt = load_checkpoint(checkpoint)
    model = build_model(ModelConfig.from_dict(ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, ckpt


def export_onnx(model: NanoSSD, path: str | Path, metadata: dict[str, str] | None = None) -> Path:
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cfg = model.config
    was_training = model.training
    # The wrapper is put in eval mode too: the exporter restores the mode of
    # the module it is given, recursively, which would flip a new (training
    # mode) wrapper's model back to training.
    wrapper = _ContractWrapper(model).eval()
    dummy = torch.zeros(1, 1, cfg.input_height, cfg.input_width)
    with warnings.catch_warnings():
        # The legacy exporter is chosen on purpose (spec: the dynamo exporter
        # fails on this graph's predecessors); its deprecation notices are noise.
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            wrapper,
            (dummy,),
            str(path),
            dynamo=False,
            opset_version=OPSET,
            input_names=["image"],
            output_names=["cls_logits", "bbox_regression"],
            # A free batch dimension, so that the OCU can run the frames of
            # several drones in one call (ocu.detector.BatchingDetector).
            dynamic_axes={
                name: {0: "batch"} for name in ("image", "cls_logits", "bbox_regression")
            },
            do_constant_folding=True,
        )
    model.train(was_training)
    proto = onnx.load(str(path))
    # The anchors do not depend on the input, and the tracer refuses an output
    # without data dependence: they are added afterwards as a Constant node,
    # so the file is self-contained.
    anchors = model.anchors.detach().cpu().numpy().astype(np.float32)
    proto.graph.node.append(
        helper.make_node("Constant", [], ["anchors"], value=numpy_helper.from_array(anchors))
    )
    proto.graph.output.append(
        helper.make_tensor_value_info("anchors", TensorProto.FLOAT, list(anchors.shape))
    )
    meta = {
        "class_names": ",".join(cfg.class_names),
        "score_activation": "sigmoid",
        "model_config": json.dumps(cfg.to_dict()),
        **(metadata or {}),
    }
    del proto.metadata_props[:]
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = k, v
    proto.producer_name = "nanonav"
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))
    return path


def get_args_parser(add_help: bool = True) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description="Export a detector checkpoint to ONNX", add_help=add_help
    )
    p.add_argument("checkpoint", help="training checkpoint (.pth)")
    p.add_argument("--output", "-o", default="ocu/models/detector.onnx")
    p.add_argument(
        "--weights",
        default="",
        help="also write the weights alone (no optimiser state): a small file that "
        "`nanonav train --init-from` fine-tunes and this command exports",
    )
    return p


def save_weights(ckpt: dict[str, Any], path: str | Path) -> Path:
    """A training checkpoint's model alone: config, weights, step (half its size)."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    keep = {k: ckpt[k] for k in ("model_config", "model", "step") if k in ckpt}
    torch.save(keep, path)
    return path


def main(args: argparse.Namespace) -> int:
    model, ckpt = load_model(args.checkpoint)
    out = export_onnx(model, args.output, {"training_step": str(ckpt.get("step", ""))})
    # Check the file against the OCU's own loader, so a bad export fails here.
    from ocu.detector import OnnxDetector

    det = OnnxDetector(out)
    if args.weights:
        w = save_weights(ckpt, args.weights)
        print(f"{w}: weights, {w.stat().st_size / 1024:.0f} KiB")
    size_kb = out.stat().st_size / 1024
    print(
        f"{out}: {det.input_height}x{det.input_width}, {det.num_classes} classes "
        f"{det.class_names}, step {ckpt.get('step')}, {size_kb:.0f} KiB"
    )
    return 0


def cli(argv: list[str] | None = None) -> int:
    return main(get_args_parser().parse_args(argv))


if __name__ == "__main__":
    sys.exit(cli())
