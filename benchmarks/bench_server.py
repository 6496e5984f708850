"""Offloading-server benchmarks (figures, no assertions).

1. Server overhead per frame, excluding inference: frames from a fake deck on
   loopback TCP through the CPX parser, the pipeline and the radio link, with
   an instant detector; overhead = (sent - arrival) - inference.
2. One process serving 8 simulated decks at 8 frames/s each with a fast fake
   detector (2 ms): frames processed per deck, drops, and the age of each
   frame when inference took it (a stale frame would be older than a frame
   period).
3. The same 8 decks with the shipped model (``OnnxDetector.for_flight``, as
   ``nanonav fly`` serves it, one executor thread per drone as
   ``ocu.server.fly`` has them), with and without the server's batching
   (``ocu.detector.batching_for``), on frames rendered by the simulator's
   camera: per-deck processed frames/s, stale drops, the oldest frame's age at
   inference (from the parser's release, as in 2), release-to-send p99, and
   the batch sizes that ran.

Run: .venv/bin/python benchmarks/bench_server.py [--seconds 10] [--runs 3] [--decks 8]
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from machine import describe

from ocu.cpx import FrameFormat, encode_frame
from ocu.deck import DeckClient, FrameStreamer
from ocu.detector import BatchingDetector, Detector, FakeDetector, OnnxDetector, batching_for
from ocu.pipeline import DronePipeline
from ocu.radio import MemoryLink
from ocu.telemetry import RunLog, load_jsonl


def raw_frames(n: int = 8) -> list[bytes]:
    rng = np.random.default_rng(0)
    return [
        encode_frame(rng.integers(0, 255, (244, 324), dtype=np.uint8), 324, 244, FrameFormat.RAW)
        for _ in range(n)
    ]


def rendered_frames(n: int = 8) -> list[bytes]:
    """RAW frames of the paper's room from the simulator's camera, on the way
    to the obstacle: what a deck streams in flight."""
    from ocu.protocol import ObstacleClass
    from ocu.sim.camera import Camera, CameraConfig, CameraPose
    from ocu.sim.world import paper_scenario

    cam = Camera(CameraConfig(), paper_scenario(ObstacleClass.LARGE), seed=1)
    out = []
    for i in range(n):
        image = cam.render(CameraPose(0.15 * i, 0.05 * (i % 3), 0.3, 4.0 * (i % 5) - 8)).image
        out.append(encode_frame(image, 324, 244, FrameFormat.RAW))
    return out


async def serve_decks(
    n_decks: int,
    fps: float,
    seconds: float,
    delay_s: float,
    folder: Path,
    detector: Detector | None = None,
    frames: list[bytes] | None = None,
):
    frames = frames or raw_frames()
    streamers = [FrameStreamer(frames, fps=fps) for _ in range(n_decks)]
    for s in streamers:
        await s.start()
    runlog = RunLog(folder)
    pipelines, clients, tasks, links = [], [], [], []
    # One detector thread per drone, as ocu.server.fly has them.
    executor = concurrent.futures.ThreadPoolExecutor(max_workers=n_decks)
    for i, s in enumerate(streamers):
        ocu, drone = MemoryLink.pair()
        await ocu.open()
        await drone.open()
        links += [ocu, drone]
        det = detector if detector is not None else FakeDetector([], delay_s=delay_s)
        p = DronePipeline(det, ocu, runlog=runlog, drone_id=i, executor=executor)
        c = DeckClient(*s.address, on_frame=p.submit)
        c.start()
        pipelines.append(p)
        clients.append(c)
        tasks.append(asyncio.get_running_loop().create_task(p.run()))
    await asyncio.sleep(seconds)
    for t in tasks:
        t.cancel()
    for c in clients:
        await c.close()
    for s in streamers:
        await s.close()
    for link in links:
        await link.close()
    executor.shutdown(wait=True)
    runlog.close()
    return pipelines, load_jsonl(folder / "frames.jsonl")


def overhead_ms(records) -> list[float]:
    """From the parser's release of a frame to its DETECTION on the radio,
    less inference: what the server itself costs."""
    return [
        ((r["sent"] - r["delivered"]) - (r["infer_done"] - r["infer_start"])) * 1000
        for r in records
        if r["sent"] is not None
    ]


def confirm_wait_ms(records) -> list[float]:
    return [(r["delivered"] - r["arrival"]) * 1000 for r in records if r["sent"] is not None]


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--decks", type=int, default=8, help="decks for the shipped model (8)")
    parser.add_argument("--fps", type=float, default=8.0, help="each deck's frame rate (8)")
    parser.add_argument("--model-only", action="store_true", help="only part 3, the shipped model")
    args = parser.parse_args()
    if args.model_only:
        print(f"machine: {describe()}")
        model_decks(args)
        return 0
    print(f"machine: {describe()}")

    p50s, p99s, maxes, waits = [], [], [], []
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory() as tmp:
            _, recs = asyncio.run(serve_decks(1, 30.0, args.seconds, 0.0, Path(tmp)))
        ov = overhead_ms(recs)
        p50s.append(pct(ov, 50))
        p99s.append(pct(ov, 99))
        maxes.append(max(ov))
        waits.append(pct(confirm_wait_ms(recs), 50))
    print(
        f"server overhead per frame, excluding inference (1 deck, 30 fps RAW, {args.runs} runs "
        f"of {args.seconds:.0f} s, {len(ov)} frames in the last): median of runs p50 "
        f"{statistics.median(p50s):.3f} ms, p99 {statistics.median(p99s):.3f} ms, "
        f"max {statistics.median(maxes):.3f} ms; plus the wait for the next packet that "
        f"confirms a frame's end, p50 {statistics.median(waits):.1f} ms at 30 fps"
    )

    rows = []
    for _ in range(args.runs):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            pipelines, recs = asyncio.run(serve_decks(8, 8.0, args.seconds, 0.002, Path(tmp)))
            wall = time.perf_counter() - t0
        done = [r for r in recs if r["sent"] is not None]
        ages = [(r["infer_start"] - r["delivered"]) * 1000 for r in done]
        fps = [p.stats.processed / args.seconds for p in pipelines]
        dropped = sum(p.stats.dropped_stale for p in pipelines)
        rows.append(
            (min(fps), statistics.median(fps), dropped, max(ages), pct(overhead_ms(done), 99), wall)
        )
    best = min(rows, key=lambda r: r[0])
    print(
        "8 decks x 8 fps RAW, fake detector 2 ms, one process: "
        f"per-deck processed fps min {statistics.median(r[0] for r in rows):.2f} "
        f"median {statistics.median(r[1] for r in rows):.2f}; stale drops "
        f"{statistics.median(r[2] for r in rows):.0f}; oldest frame at inference "
        f"{statistics.median(r[3] for r in rows):.2f} ms (a frame period is 125 ms); "
        f"overhead p99 {statistics.median(r[4] for r in rows):.3f} ms "
        f"(median of {args.runs} runs; worst run min fps {best[0]:.2f})"
    )
    model_decks(args)
    return 0


def model_decks(args: argparse.Namespace) -> None:
    from ocu.cli import DEFAULT_MODEL

    frames = rendered_frames()
    period_ms = 1000 / args.fps
    for batched in (False, True):
        rows = []
        for _ in range(args.runs):
            det = OnnxDetector.for_flight(DEFAULT_MODEL)
            served = batching_for(det, args.decks) if batched else det
            with tempfile.TemporaryDirectory() as tmp:
                pipelines, recs = asyncio.run(
                    serve_decks(args.decks, args.fps, args.seconds, 0.0, Path(tmp), served, frames)
                )
            done = [r for r in recs if r["sent"] is not None]
            # Age from the parser's release, as part 2: before it, the frame
            # waits for the next packet that confirms its end (confirm_wait).
            ages = [(r["infer_start"] - r["delivered"]) * 1000 for r in done]
            latency = [(r["sent"] - r["delivered"]) * 1000 for r in done]
            wait = statistics.median(confirm_wait_ms(done)) if done else float("nan")
            fps = [p.stats.processed / args.seconds for p in pipelines]
            sizes = served.batch_sizes if isinstance(served, BatchingDetector) else {1: len(done)}
            mean_batch = sum(k * v for k, v in sizes.items()) / max(1, sum(sizes.values()))
            rows.append(
                (
                    min(fps),
                    statistics.median(fps),
                    sum(p.stats.dropped_stale for p in pipelines),
                    max(ages),
                    pct(latency, 99),
                    mean_batch,
                    sum(a > period_ms for a in ages),
                    wait,
                )
            )
        med = [statistics.median(r[i] for r in rows) for i in range(8)]
        print(
            f"{args.decks} decks x {args.fps:g} fps RAW, shipped model "
            f"({'batched' if batched else 'one call per frame'}), one process: per-deck "
            f"processed fps min {med[0]:.2f} median {med[1]:.2f}; stale drops {med[2]:.0f}; "
            f"oldest frame at inference {med[3]:.1f} ms after its release, {med[6]:.0f} "
            f"frames older than a frame period ({period_ms:.0f} ms); release-to-send p99 "
            f"{med[4]:.1f} ms (before release, the wait for the next packet: p50 "
            f"{med[7]:.0f} ms); "
            f"mean batch {med[5]:.2f} (median of {args.runs} runs; worst run min fps "
            f"{min(r[0] for r in rows):.2f})",
            flush=True,
        )


if __name__ == "__main__":
    sys.exit(main())
