"""ONNX Runtime session options for the detector, chosen by measurement (figures, no assertions).

The shipped model (or ``--model``) is loaded once per graph optimisation level
(``ORT_DISABLE_ALL``, ``ORT_ENABLE_BASIC``, ``ORT_ENABLE_EXTENDED``,
``ORT_ENABLE_ALL``) at each thread count, and each session is timed on the
same frames, the levels taking turns round by round (the order rotated) so
that the machine's load falls on all alike. Also printed: the graph each
level leaves (its node count, and how many shape operations remain: Shape,
Gather, Unsqueeze, Concat, Reshape on the hot path), from the optimised model
ONNX Runtime writes out, and the int8 model of ``--int8`` if given.

    python benchmarks/bench_session.py [--threads 1,2] [--rounds 9] [--frames 30] [--int8 FILE]
"""

from __future__ import annotations

import argparse
import collections
import statistics
import tempfile
import time
from pathlib import Path

import onnx
import onnxruntime as ort
from machine import describe

from ocu.cli import DEFAULT_MODEL
from ocu.detector import OnnxDetector

LEVELS = {
    "disable_all": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
    "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
    "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
    "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
}
SHAPE_OPS = {"Shape", "Gather", "Unsqueeze", "Concat", "Reshape", "Squeeze", "Slice"}


def session(path: Path, level: ort.GraphOptimizationLevel, threads: int, out: Path | None):
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = level
    if out is not None:
        options.optimized_model_filepath = str(out)
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def graph_summary(path: Path) -> str:
    nodes = onnx.load(str(path)).graph.node
    ops = collections.Counter(n.op_type for n in nodes)
    shape = sum(v for k, v in ops.items() if k in SHAPE_OPS)
    return f"{len(nodes)} nodes, {shape} shape ops, {ops.get('Conv', 0)} Conv"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", type=Path, default=Path(DEFAULT_MODEL))
    p.add_argument("--int8", type=Path, default=None, help="an int8 model to time beside")
    p.add_argument("--threads", default="1,2")
    p.add_argument("--rounds", type=int, default=9)
    p.add_argument("--frames", type=int, default=30)
    args = p.parse_args()
    threads = [int(t) for t in args.threads.split(",")]
    print(f"machine: {describe()}; onnxruntime {ort.__version__}")
    print(f"model {args.model.name}: {graph_summary(args.model)} as exported")

    from ocu.sim.dataset import generate, split_seed
    from ocu.train.data import CocoFolder

    with tempfile.TemporaryDirectory() as tmp:
        ann = generate(tmp, args.frames, split_seed(0, "test"), "test", progress=False)
        ds = CocoFolder(ann)
        det = OnnxDetector(args.model)
        images = [det._input(ds.raw(i)[0])[None, None] for i in range(len(ds))]
        for name, level in LEVELS.items():
            out = Path(tmp) / f"{name}.onnx"
            session(args.model, level, 1, out)
            print(f"  {name:<12} leaves {graph_summary(out)}")
        for n in threads:
            sessions = {name: session(args.model, level, n, None) for name, level in LEVELS.items()}
            if args.int8 is not None:
                sessions["int8 (all)"] = session(args.int8, LEVELS["all"], n, None)
            names = list(sessions)
            times: dict[str, list[float]] = {k: [] for k in names}
            for s in sessions.values():
                for x in images[:3]:
                    s.run(None, {"image": x})
            for r in range(args.rounds):
                order = names[r % len(names) :] + names[: r % len(names)]
                for name in order:
                    t0 = time.perf_counter()
                    for x in images:
                        sessions[name].run(None, {"image": x})
                    times[name].append((time.perf_counter() - t0) / len(images) * 1000)
            base = times["all"]
            plural = "s" if n > 1 else ""
            print(f"{n} thread{plural}, {args.rounds} rounds of {len(images)} frames:")
            for name in names:
                ratio = [a / b for a, b in zip(times[name], base, strict=True)]
                print(
                    f"  {name:<12} median {statistics.median(times[name]):6.2f} ms/frame "
                    f"({min(times[name]):.2f}-{max(times[name]):.2f}); "
                    f"/ all {statistics.median(ratio):.2f}x"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
