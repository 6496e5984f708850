"""Throughput of the CPX parser on stock 324 x 244 RAW frames.

Prints figures only; it asserts nothing about time. A real RAW stream needs about
79 kB x 8 FPS = 0.65 MB/s.

    python benchmarks/bench_cpx.py [--frames 200] [--runs 7]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import numpy as np

from ocu.cpx import CPXParser, FrameReceived, encode_frame

WIDTH, HEIGHT = 324, 244
#: Chunk sizes fed per receive_data call: one Ethernet-MSS TCP segment, and a large
#: read as DeckClient does (64 KiB).
CHUNK_SIZES = (1460, 64 * 1024)


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=200, help="frames per run")
    p.add_argument("--runs", type=int, default=7, help="runs per chunk size (median)")
    return p


def make_stream(n_frames: int) -> bytes:
    rng = np.random.default_rng(0)
    distinct = [
        encode_frame(rng.integers(0, 256, (HEIGHT, WIDTH), dtype=np.uint8), WIDTH, HEIGHT)
        for _ in range(4)
    ]
    return b"".join(distinct[i % len(distinct)] for i in range(n_frames))


def one_run(stream: bytes, chunk: int) -> tuple[float, int]:
    pieces = [stream[i : i + chunk] for i in range(0, len(stream), chunk)]
    parser = CPXParser()
    frames = 0
    t0 = time.perf_counter()
    for piece in pieces:
        parser.receive_data(piece)
        for event in parser.events():
            if isinstance(event, FrameReceived):
                frames += 1
    parser.receive_eof()
    frames += sum(isinstance(e, FrameReceived) for e in parser.events())
    return time.perf_counter() - t0, frames


def main(args: argparse.Namespace) -> None:
    stream = make_stream(args.frames)
    print(f"machine: {platform.platform()} | {platform.processor() or platform.machine()}")
    print(f"cpus: {os.cpu_count()} | python {sys.version.split()[0]} | numpy {np.__version__}")
    print(
        f"stream: {args.frames} RAW frames {WIDTH}x{HEIGHT}, {len(stream) / 1e6:.2f} MB; "
        f"median of {args.runs} runs"
    )
    for chunk in CHUNK_SIZES:
        times = []
        for _ in range(args.runs):
            dt, frames = one_run(stream, chunk)
            if frames != args.frames:
                raise SystemExit(f"parser lost frames: {frames} of {args.frames}")
            times.append(dt)
        med = statistics.median(times)
        print(
            f"chunk {chunk:>6} B: {len(stream) / med / 1e6:8.1f} MB/s "
            f"({args.frames / med:8.0f} frames/s; min {min(times) * 1e3:.1f} ms, "
            f"median {med * 1e3:.1f} ms per run)"
        )


if __name__ == "__main__":
    main(get_args_parser().parse_args())
