"""Inference time per frame of the shipped detector: onnxruntime beside PyTorch eager.

Both engines run the same network at its input size (324 x 244 for the
shipped model) in one process, one frame at a time, as the OCU does:

- ``onnx detect``: ``OnnxDetector.detect`` (normalise, onnxruntime, numpy
  decoding + NMS), what the OCU pays per frame;
- ``onnx net``: the onnxruntime session alone;
- ``torch eager``: the PyTorch model's forward + ``postprocess``, under
  ``torch.inference_mode``, with the same thread count.

The PyTorch side loads ``--checkpoint`` if given; otherwise it builds the
architecture from the ONNX file's ``model_config`` metadata with random
weights (the cost of dense inference does not depend on the weights' values,
only the detections do). Frames are a COCO folder's images (``--data``) or
random noise. Each engine: ``--runs`` runs of ``--frames`` frames after a
warm-up; the median of the runs' ms/frame is reported. Prints figures;
asserts nothing.

    python benchmarks/bench_inference.py [--model ocu/models/detector.onnx] [--data DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from machine import cpu_model

from ocu.detector import OnnxDetector
from ocu.train.model import ModelConfig, build_model, postprocess
from ocu.train.presets import normalise


def _frames(data: str | None, n: int, h: int, w: int) -> list[np.ndarray]:
    if data:
        from ocu.train.data import CocoFolder

        ds = CocoFolder(data)
        return [ds.raw(i % len(ds))[0] for i in range(n)]
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (h, w), dtype=np.uint8) for _ in range(n)]


def _time(fn: Callable[[np.ndarray], object], frames: list[np.ndarray], runs: int) -> list[float]:
    for f in frames[:5]:  # warm-up
        fn(f)
    per_run = []
    for _ in range(runs):
        t0 = time.perf_counter()
        for f in frames:
            fn(f)
        per_run.append((time.perf_counter() - t0) / len(frames) * 1000)
    return per_run


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default="ocu/models/detector.onnx")
    p.add_argument("--checkpoint", default=None, help="training checkpoint for PyTorch")
    p.add_argument("--data", default=None, help="COCO folder to take frames from")
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--runs", type=int, default=7)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)

    det = OnnxDetector(args.model, intra_op_threads=args.threads)
    h, w = det.input_height, det.input_width
    meta = det._session.get_modelmeta().custom_metadata_map
    if args.checkpoint:
        from ocu.train.export import load_model

        model, _ = load_model(args.checkpoint)
        weights = "checkpoint"
    else:
        model = build_model(ModelConfig.from_dict(json.loads(meta["model_config"]))).eval()
        weights = "random (same architecture)"
    torch.set_num_threads(args.threads)
    frames = _frames(args.data, args.frames, h, w)

    def onnx_net(gray: np.ndarray) -> object:
        return det._run(gray)

    @torch.inference_mode()
    def torch_eager(gray: np.ndarray) -> object:
        x = normalise(torch.from_numpy(gray))[None, None]
        cls_logits, deltas = model(x)
        return postprocess(cls_logits, deltas, model.anchors, (h, w))

    print(
        f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, {platform.system()} "
        f"{platform.release()}; onnxruntime {__import__('onnxruntime').__version__}, "
        f"torch {torch.__version__}, {args.threads} threads"
    )
    print(
        f"model: {args.model} ({Path(args.model).stat().st_size / 2**20:.1f} MiB), input "
        f"{w}x{h}, PyTorch weights: {weights}; frames: {args.data or 'random'}; "
        f"{args.runs} runs x {args.frames} frames"
    )
    for name, fn in (
        ("onnx detect", det.detect),
        ("onnx net", onnx_net),
        ("torch eager", torch_eager),
    ):
        runs = _time(fn, frames, args.runs)
        print(
            f"  {name:12s} median {statistics.median(runs):7.2f} ms/frame   "
            f"min {min(runs):7.2f}  max {max(runs):7.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
