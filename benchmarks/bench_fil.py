"""Timing of the FIL bridge's 1 kHz loop (figures, no assertions).

Streams to a firmware for a few seconds and prints, median of several runs, the
IMU packets per wall second, the share of packets later than 1 ms and 5 ms after
their deadline, the worst gap between two packets, the steps skipped, and the
loop process's CPU. Each run is made quiet and under load (busy-loop processes
beside it, as many as the machine has CPUs), with and without SCHED_FIFO.

The firmware is a real SITL cf2 when NANONAV_CF2 names one (or --cf2), else a
stand-in process that answers every IMU packet with a motor packet, which times
the bridge alone.

Run: .venv/bin/python benchmarks/bench_fil.py [--runs 3] [--seconds 5] [--cf2 PATH]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import socket
import statistics
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from machine import describe

from ocu.sim.fil import sitl
from ocu.sim.fil.bridge import FilBridge, LoopTiming

BOOT_ATTEMPTS = 3
HOVER_PWM = 38_800


def busy_loop() -> None:
    while True:
        pass


def stand_in_firmware(port: int) -> None:
    """Handshake, then a motor packet per IMU packet and the calibration notice
    after 2000 of them, as cf2 does."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(0.1)
    server = ("127.0.0.1", port)
    while True:
        sock.sendto(sitl.HANDSHAKE, server)
        try:
            if sock.recv(64) == sitl.HANDSHAKE:
                break
        except TimeoutError:
            continue
    sock.settimeout(None)
    motors = sitl.encode_motors((HOVER_PWM,) * 4)
    imu = 0
    while True:
        data = sock.recv(64)
        if len(data) == 14 and data[1] == sitl.IMU_TYPE:
            imu += 1
            sock.sendto(motors, server)
            if imu == 2000:
                sock.sendto(sitl.encode_calibration_done(), server)


@dataclass
class Run:
    rate_hz: float
    late_1ms: float  # fraction of packets
    late_5ms: float
    worst_gap_ms: float
    skipped: int
    loop_cpu: float  # cores
    realtime: bool


def _start_firmware(cf2: Path | None, port: int) -> tuple[object, object]:
    if cf2 is None:
        proc = mp.get_context("spawn").Process(target=stand_in_firmware, args=(port,), daemon=True)
        proc.start()
        return proc, proc.terminate
    popen = subprocess.Popen(
        [str(cf2), str(port), "127.0.0.1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )

    def stop() -> None:
        popen.terminate()
        popen.wait()

    return popen, stop


async def one_run(cf2: Path | None, seconds: float, realtime: bool) -> Run:
    for _ in range(BOOT_ATTEMPTS):
        bridge = FilBridge(0, sim_port=0, radio_port=0, timing=LoopTiming(realtime=realtime))
        await bridge.start()
        _, stop = _start_firmware(cf2, bridge.sim_port)
        try:
            try:
                await asyncio.wait_for(bridge.calibrated.wait(), 10.0)
            except asyncio.TimeoutError:
                continue  # the FreeRTOS POSIX port's boot hang (spec/fil.md): again
            before = bridge.stats()
            t0 = time.perf_counter()
            await asyncio.sleep(seconds)
            after = bridge.stats()
            wall = time.perf_counter() - t0
            hist = [a - b for a, b in zip(after.late_hist, before.late_hist, strict=True)]
            sent = max(1, sum(hist))
            # LATE_BINS_S: ..., 0.001, 0.002, 0.005, 0.01 -> bins 4.. are > 1 ms, 6.. > 5 ms
            return Run(
                rate_hz=(after.imu_sent - before.imu_sent) / wall,
                late_1ms=sum(hist[4:]) / sent,
                late_5ms=sum(hist[6:]) / sent,
                worst_gap_ms=after.worst_gap_s * 1e3,
                skipped=after.skipped_steps - before.skipped_steps,
                loop_cpu=(after.cpu_s - before.cpu_s) / wall,
                realtime=bridge.realtime,
            )
        finally:
            stop()  # type: ignore[operator]
            await bridge.close()
    raise RuntimeError(f"the firmware did not calibrate in {BOOT_ATTEMPTS} boots")


def summary(label: str, runs: list[Run]) -> str:
    med = statistics.median
    return (
        f"{label:<28} IMU {med(r.rate_hz for r in runs):7.1f}/s  "
        f"late>1ms {100 * med(r.late_1ms for r in runs):5.2f}%  "
        f"late>5ms {100 * med(r.late_5ms for r in runs):5.2f}%  "
        f"worst gap {med(r.worst_gap_ms for r in runs):6.1f} ms "
        f"(max {max(r.worst_gap_ms for r in runs):6.1f})  "
        f"skipped {med(r.skipped for r in runs):4.0f}  "
        f"loop CPU {med(r.loop_cpu for r in runs):.2f} core  "
        f"fifo {'yes' if all(r.realtime for r in runs) else 'no'}"
    )


async def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--cf2", type=Path, default=os.environ.get("NANONAV_CF2") or None)
    args = parser.parse_args()
    print(f"machine: {describe()}")
    print(f"load average before: {os.getloadavg()[0]:.2f}")
    print(f"firmware: {args.cf2 or 'stand-in process (no NANONAV_CF2)'}")
    print(f"{args.runs} runs of {args.seconds:.0f} s each; median (worst gap: median and max)")
    ctx = mp.get_context("spawn")
    for loaded in (False, True):
        hogs = [ctx.Process(target=busy_loop, daemon=True) for _ in range(os.cpu_count() or 2)]
        if loaded:
            for hog in hogs:
                hog.start()
        try:
            for realtime in (True, False):
                runs = [await one_run(args.cf2, args.seconds, realtime) for _ in range(args.runs)]
                label = f"{'loaded' if loaded else 'quiet'}, {'fifo' if realtime else 'normal'}"
                print(summary(label, runs), flush=True)
        finally:
            for hog in hogs:
                if hog.is_alive():
                    hog.terminate()
    print(f"load average after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    asyncio.run(main())
