"""Frames per second of the AI-deck camera renderer (`Camera.render`) on one core.

Flies the camera along the paper's avoidance path (A -> around the obstacle -> B,
at 0.3 m, with the yaw, yaw rate, roll and pitch of a manoeuvring drone) and
times N frames, several times; prints the median with the machine. OpenCV is
held to one thread, so the figure is per core. Asserts nothing (target: >= 100
frames/s at 324 x 244).

    python benchmarks/bench_render.py [--scenario paper-large] [--frames 300] [--runs 7]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time

import cv2
from machine import cpu_model

from ocu.sim.camera import Camera, CameraConfig, CameraPose
from ocu.sim.world import load_scenario


def flight_path(n: int) -> list[tuple[CameraPose, float]]:
    """(pose, yaw rate deg/s) along a swerve around an obstacle at (2, 0)."""
    out = []
    for k in range(n):
        s = k / max(1, n - 1)
        x = 4.0 * s
        y = 0.9 * math.sin(math.pi * s)  # out to the left and back
        heading = math.degrees(math.atan2(0.9 * math.pi * math.cos(math.pi * s), 4.0))
        yaw_rate = -60.0 * math.sin(math.pi * s)  # deg/s, turning back towards B
        roll = -6.0 * math.cos(math.pi * s)  # banking into the turn
        pitch = -4.0 + 2.0 * math.sin(5 * math.pi * s)  # nose down while flying forward
        out.append((CameraPose(x, y, 0.3, heading, pitch, roll), yaw_rate))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-large")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--rolling-shutter", action="store_true")
    args = ap.parse_args()

    cv2.setNumThreads(1)
    cfg = CameraConfig(rolling_shutter=args.rolling_shutter)
    sc = load_scenario(args.scenario)
    t0 = time.perf_counter()
    cam = Camera(cfg, sc, seed=0)
    build_s = time.perf_counter() - t0
    path = flight_path(args.frames)
    t0 = time.perf_counter()
    cam.render(*path[0])  # makes the textures of the faces in view
    first_s = time.perf_counter() - t0
    for pose, rate in path[:20]:  # warm-up
        cam.render(pose, rate)
    fps = []
    for _ in range(args.runs):
        t0 = time.perf_counter()
        for pose, rate in path:
            cam.render(pose, yaw_rate_dps=rate)
        fps.append(args.frames / (time.perf_counter() - t0))

    print(f"machine: {cpu_model()}, {os.cpu_count()} cores (OpenCV held to 1 thread)")
    print(
        f"python {platform.python_version()}, numpy {__import__('numpy').__version__}, "
        f"opencv {cv2.__version__}"
    )
    print(
        f"scenario {sc.name}: {len(sc.all_boxes())} boxes, {cfg.width} x {cfg.height} px, "
        f"rolling shutter {'on' if cfg.rolling_shutter else 'off'}"
    )
    print(
        f"camera construction: {build_s * 1000:.0f} ms; first frame (textures in view): "
        f"{first_s * 1000:.0f} ms"
    )
    print(
        f"render: median {statistics.median(fps):.0f} frames/s "
        f"({1000 / statistics.median(fps):.2f} ms/frame) over {args.runs} runs of "
        f"{args.frames} frames; min {min(fps):.0f}, max {max(fps):.0f}"
    )


if __name__ == "__main__":
    main()
