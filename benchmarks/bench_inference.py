"""Inference time per frame of the shipped detector, engine against engine, as ratios.

The engines run the same trained network at its input size (324 x 244 for
the shipped model) in one process, one frame at a time, as the OCU does:

- ``session``: the ONNX Runtime session alone (normalise + ``session.run``),
  the network's cost;
- ``onnx``: ``OnnxDetector.for_flight(...).detect``, what the OCU pays per
  frame in flight: the session, then decoding and NMS of the boxes above
  Algorithm 1's 0.5;
- ``onnx-eval``: ``OnnxDetector.detect`` at the evaluator's 0.01 threshold
  (every box COCO mAP needs);
- ``torch``: the training checkpoint ``--checkpoint`` (the shipped
  ``detector.pth`` by default), loaded as ``nanonav export`` loads it, its
  forward + ``postprocess`` at 0.5 under ``torch.inference_mode``: PyTorch
  eager doing the flight's job.

For each thread count (``--threads``, torch.set_num_threads and the ONNX
session's intra-op threads; onnxruntime fixes those when a session is made,
so there is one session per count) the engines take turns run by run, the
order rotated every round, so that whatever else loads the machine falls on
all alike. Each run is ``--frames`` frames; ``--rounds`` rounds. The figures:
each engine's median ms/frame over its runs, and the median of the per-round
ratios onnx / session (the post-processing's overhead), onnx-eval / session,
and torch / onnx, with their min-max and interquartile range.

Frames are a COCO folder's images (``--data``) or, by default,
``--images`` frames of the simulator's test split rendered into a temporary
folder (``ocu.sim.dataset.generate``). Prints figures; asserts nothing.

    python benchmarks/bench_inference.py [--threads 1,2] [--rounds 11] [--frames 30] [--data DIR]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from machine import cpu_model

import ocu
from ocu.detector import FLIGHT_SCORE_THRESHOLD, OnnxDetector
from ocu.train.export import load_model
from ocu.train.model import NanoSSD, postprocess
from ocu.train.presets import normalise

MODELS = Path(ocu.__file__).resolve().parent / "models"
#: Frames run through each engine before timing: the first calls allocate.
WARMUP_FRAMES = 5


def _frames(data: str | Path, n: int) -> list[np.ndarray]:
    """Up to ``n`` frames of a COCO folder, in image order (cycled if fewer)."""
    from ocu.train.data import CocoFolder

    ds = CocoFolder(data)
    return [ds.raw(i % len(ds))[0] for i in range(n)]


def _rendered_frames(n: int) -> list[np.ndarray]:
    """``n`` frames of the simulator's test split (seeded, so every run of the
    benchmark sees the same frames)."""
    from ocu.sim.dataset import generate, split_seed

    with tempfile.TemporaryDirectory() as tmp:
        ann = generate(tmp, n, split_seed(0, "test"), "test", progress=False)
        return _frames(ann, n)


def _ms_per_frame(fn: Callable[[np.ndarray], object], frames: list[np.ndarray]) -> float:
    t0 = time.perf_counter()
    for f in frames:
        fn(f)
    return (time.perf_counter() - t0) / len(frames) * 1000


def _torch_engine(model: NanoSSD, h: int, w: int) -> Callable[[np.ndarray], object]:
    @torch.inference_mode()
    def run(gray: np.ndarray) -> object:
        x = normalise(torch.from_numpy(gray))[None, None]
        cls_logits, deltas = model(x)
        return postprocess(
            cls_logits, deltas, model.anchors, (h, w), score_threshold=FLIGHT_SCORE_THRESHOLD
        )

    return run


ENGINES: tuple[str, ...] = ("session", "onnx", "onnx-eval", "torch")
#: (numerator, denominator) engines of the ratios printed.
RATIOS: tuple[tuple[str, str], ...] = (
    ("onnx", "session"),
    ("onnx-eval", "session"),
    ("torch", "onnx"),
)


@dataclass
class Result:
    threads: int
    ms: dict[str, list[float]]  # per engine, ms/frame of each run, one run per round

    def ratios(self, num: str, den: str) -> list[float]:
        """num / den of each round."""
        return [a / b for a, b in zip(self.ms[num], self.ms[den], strict=True)]


def measure(
    model_path: Path, model: NanoSSD, frames: list[np.ndarray], threads: int, rounds: int
) -> Result:
    torch.set_num_threads(threads)
    flight = OnnxDetector.for_flight(model_path, intra_op_threads=threads)
    full = OnnxDetector(model_path, intra_op_threads=threads)
    engines: dict[str, Callable[[np.ndarray], object]] = {
        "session": flight._run,
        "onnx": flight.detect,
        "onnx-eval": full.detect,
        "torch": _torch_engine(model, flight.input_height, flight.input_width),
    }
    for fn in engines.values():
        for f in frames[:WARMUP_FRAMES]:
            fn(f)
    times: dict[str, list[float]] = {name: [] for name in ENGINES}
    for i in range(rounds):
        # Rotated every round: no engine always runs just after the same one.
        order = ENGINES[i % len(ENGINES) :] + ENGINES[: i % len(ENGINES)]
        for name in order:
            times[name].append(_ms_per_frame(engines[name], frames))
    return Result(threads, times)


def _spread(xs: list[float]) -> str:
    q1, _, q3 = statistics.quantiles(xs, n=4, method="inclusive") if len(xs) > 1 else (xs[0],) * 3
    return (
        f"{statistics.median(xs):.2f} (min-max {min(xs):.2f}-{max(xs):.2f}, IQR {q1:.2f}-{q3:.2f})"
    )


def format_result(r: Result) -> str:
    lines = [f"  {r.threads} thread{'s' if r.threads > 1 else ''}:"]
    for name in ENGINES:
        ms = r.ms[name]
        lines.append(
            f"    {name:<10} median {statistics.median(ms):6.2f} ms/frame "
            f"({min(ms):.2f}-{max(ms):.2f})"
        )
    for num, den in RATIOS:
        lines.append(f"    {num + ' / ' + den:<20} {_spread(r.ratios(num, den))}x")
    return "\n".join(lines)


def _thread_counts(text: str) -> list[int]:
    counts = [int(t) for t in text.split(",") if t.strip()]
    if not counts or min(counts) < 1:
        raise argparse.ArgumentTypeError(f"--threads wants counts >= 1 like 1,2; got {text!r}")
    return counts


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, default=MODELS / "detector.onnx")
    p.add_argument(
        "--checkpoint",
        type=Path,
        default=MODELS / "detector.pth",
        help="training checkpoint for PyTorch (default: the shipped one, the ONNX model's source)",
    )
    p.add_argument("--data", default=None, help="COCO folder to take frames from")
    p.add_argument("--images", type=int, default=30, help="frames to render without --data")
    p.add_argument("--frames", type=int, default=30, help="frames per run")
    p.add_argument(
        "--rounds", type=int, default=11, help="rounds (one run of each engine) per count"
    )
    p.add_argument("--threads", type=_thread_counts, default=[1, 2])
    args = p.parse_args(argv)
    if args.frames < 1 or args.rounds < 1 or args.images < 1:
        p.error("--frames, --rounds and --images must be >= 1")

    model, _ = load_model(args.checkpoint)
    if args.data:
        frames = _frames(args.data, args.frames)
        source = str(args.data)
    else:
        rendered = _rendered_frames(args.images)
        frames = [rendered[i % len(rendered)] for i in range(args.frames)]
        source = f"{args.images} rendered test-split frames"
    h, w = frames[0].shape
    print(
        f"machine: {cpu_model()}, {os.cpu_count()} logical CPUs, {platform.system()} "
        f"{platform.release()}; onnxruntime {__import__('onnxruntime').__version__}, "
        f"torch {torch.__version__}, threads {','.join(map(str, args.threads))}"
    )
    print(
        f"model: {args.model.name} ({args.model.stat().st_size / 2**20:.1f} MiB) vs "
        f"{args.checkpoint.name}, input {w}x{h}; frames: {source}; "
        f"{args.rounds} rounds of {len(ENGINES)} engines x {args.frames} frames per thread count"
    )
    for threads in args.threads:
        print(format_result(measure(args.model, model, frames, threads, args.rounds)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
