"""Lockstep speed-up over real time (figures, no assertions).

Flies the paper's scenario (large obstacle, k_vel 1.5, RAW timing, oracle
detector) in lockstep and prints simulated flight time / wall time, median of
several runs, with the machine.

Run: .venv/bin/python benchmarks/bench_lockstep.py [--runs 7]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import cv2
from machine import cpu_model

from ocu.protocol import ObstacleClass
from ocu.sim.lockstep import RunConfig, run_lockstep
from ocu.sim.world import paper_scenario


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    print(f"machine: {cpu_model()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    scenario = paper_scenario(ObstacleClass.LARGE)
    speedups, walls, sims = [], [], []
    for seed in range(args.runs):
        t0 = time.perf_counter()
        out = run_lockstep(RunConfig(scenario=scenario, k_vel=1.5, seed=seed))
        wall = time.perf_counter() - t0
        simulated = out.sim_s
        speedups.append(simulated / wall)
        walls.append(wall)
        sims.append(simulated)
    print(
        f"lockstep, paper scenario (large, k_vel 1.5, RAW, oracle), {args.runs} flights: "
        f"median {statistics.median(sims):.1f} s simulated in {statistics.median(walls):.3f} s "
        f"wall; speed-up over real time median {statistics.median(speedups):.0f}x "
        f"(min {min(speedups):.0f}x, max {max(speedups):.0f}x)"
    )


if __name__ == "__main__":
    main()
