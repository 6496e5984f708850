"""Live-view benchmark (figures, no assertions): the OCU's arrival-to-send
latency per frame without the view, with the view served and no browser, and
with two browsers attached; and, as a control, without the view but with two
Chromium processes open on a blank page (what the browsers cost the machine,
whatever they show).

One deck on loopback TCP streams RAW 324x244 frames at 30 frames/s (a room-like
gradient with noise, so the JPEGs are of a real frame's size) through the CPX
parser, the pipeline, a fake detector (two boxes, no delay) and an in-memory
radio link, with telemetry to a run folder; POSE (50 Hz) and PLAN (25 Hz)
records are logged beside, as a drone's downlink would, so the view's state is
a flight's. The browsers are real headless Chromium processes (--clients
chromium, the default where it is installed) or WebSocket clients in another
process that read and parse every state (--clients ws). A last condition
turns off the view's frame synchronisation (a state pushed on its own clock
rather than just after a DETECTION has gone out) to show what it is worth.
The conditions alternate run by run; the figures are medians over the runs.

Run: .venv/bin/python benchmarks/bench_view.py [--seconds 10] [--runs 3]
     [--clients chromium|ws] [--rate 10] [--fps 30]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from machine import describe

from ocu.cpx import FrameFormat, encode_frame
from ocu.deck import DeckClient, FrameStreamer
from ocu.detector import BoxDetection, FakeDetector
from ocu.pipeline import DronePipeline
from ocu.radio import MemoryLink
from ocu.telemetry import PlanRecord, PoseRecord, RunLog, load_jsonl
from ocu.view.live import LiveHub
from ocu.view.model import DroneInfo
from ocu.view.server import DEFAULT_RATE_HZ, ViewServer

BOXES = [
    BoxDetection(2, 0.9, 100.0, 60.0, 220.0, 200.0),
    BoxDetection(0, 0.6, 20.0, 120.0, 60.0, 160.0),
]
UNSYNC = "view, 2 browsers, ticks not frame-synced"
CONDITIONS = (
    "no view",
    "no view, 2 idle browsers",
    "view, no browser",
    "view, 2 browsers",
    UNSYNC,
)

WS_CLIENT = """
import asyncio, json, sys
import aiohttp

async def one(url):
    async with aiohttp.ClientSession() as s, s.ws_connect(url) as ws:
        async for msg in ws:
            json.loads(msg.data)  # what a page does first with every state

async def main():
    await asyncio.gather(*(one(sys.argv[1]) for _ in range(2)))

asyncio.run(main())
"""


def frames(n: int = 8) -> list[bytes]:
    rng = np.random.default_rng(0)
    base = np.add.outer(np.linspace(40, 160, 244), np.linspace(0, 60, 324))
    return [
        encode_frame(
            np.clip(base + rng.normal(0, 6, base.shape), 0, 255).astype(np.uint8),
            324,
            244,
            FrameFormat.RAW,
        )
        for _ in range(n)
    ]


async def downlink(runlog: RunLog) -> None:
    """POSE every 20 ms and PLAN every 40 ms, as the drone sends them."""
    i = 0
    while True:
        now = time.monotonic()
        runlog.pose(PoseRecord(0, i * 20, 0.01 * i, 0.0, 0.3, 0.0, now))
        if i % 2 == 0:
            runlog.plan(PlanRecord(0, i * 20, i, 0.3, 5.0, 0.5, 0.2, 0.4, now))
        i += 1
        await asyncio.sleep(0.02)


def browsers(url: str, kind: str) -> list[subprocess.Popen[bytes]]:
    """Two browsers on url (None: Chromium on a blank page, the control)."""
    if kind == "ws":
        ws_url = url.replace("http://", "ws://") + "ws"
        return [subprocess.Popen([sys.executable, "-c", WS_CLIENT, ws_url], start_new_session=True)]
    chromium = shutil.which("chromium") or "chromium"
    return [
        subprocess.Popen(
            [
                chromium,
                "--headless=new",
                "--no-sandbox",
                "--disable-gpu",
                "--window-size=1400,1200",
                f"--user-data-dir={tempfile.mkdtemp(prefix='bench-view-')}",
                "--remote-debugging-port=0",  # keeps the page open until killed
                url or "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            # Debian's chromium is a shell script that starts the browser: a
            # session of its own lets stop() end the browser with the script.
            start_new_session=True,
        )
        for _ in range(2)
    ]


def stop(procs: list[subprocess.Popen[bytes]]) -> None:
    """Ends each browser started here and everything it started."""
    for p in procs:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        p.wait(timeout=10)


async def run(
    condition: str, seconds: float, folder: Path, clients: str, rate_hz: float, fps: float
) -> dict[str, float]:
    streamer = FrameStreamer(frames(), fps=fps)
    await streamer.start()
    ocu, drone = MemoryLink.pair()
    await ocu.open()
    await drone.open()
    runlog = RunLog(folder)
    detector = FakeDetector(BOXES)
    server = None
    procs: list[subprocess.Popen[bytes]] = []
    if condition.startswith("view"):
        hub = LiveHub()
        hub.add_drone(DroneInfo(0, "drone 0 (bench)", "paper", 20.0, ((4.0, 0.0),)))
        runlog.add_listener(hub.on_record)
        detector = hub.tap(0, detector)
        server = ViewServer(hub, "127.0.0.1", 0, rate_hz=rate_hz, frame_sync=condition != UNSYNC)
        url = await server.start()
    pipeline = DronePipeline(detector, ocu, runlog=runlog)
    # As in flight (DroneSpec.confirm_frames): no wait for the next packet.
    client = DeckClient(*streamer.address, on_frame=pipeline.submit, confirm_frames=False)
    client.start()
    loop = asyncio.get_running_loop()
    tasks = [loop.create_task(pipeline.run()), loop.create_task(downlink(runlog))]
    if condition == "no view, 2 idle browsers":
        if clients != "chromium":
            return {
                "p50": float("nan"),
                "p99": float("nan"),
                "frames": 0,
                "attached": 0,
                "states": 0,
            }
        procs = browsers("", clients)
        await asyncio.sleep(3.0)  # started and idle
    if server is not None and "2 browsers" in condition:
        procs = browsers(url, clients)
        deadline = time.monotonic() + 20.0  # until both are attached
        while len(server.clients) < 2 and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        if len(server.clients) < 2:
            raise RuntimeError(f"only {len(server.clients)} browsers attached")
    start = time.monotonic()
    await asyncio.sleep(seconds)
    attached = len(server.clients) if server is not None else 0
    sent_states = sum(c.stats.sent for c in server.clients) if server is not None else 0
    for t in tasks:
        t.cancel()
    for t in tasks:
        with contextlib.suppress(asyncio.CancelledError):
            await t
    stop(procs)
    await client.close()
    if server is not None:
        await server.stop()
    await streamer.close()
    await ocu.close()
    await drone.close()
    runlog.close()
    recs = [r for r in load_jsonl(folder / "frames.jsonl") if r["sent"] is not None]
    recs = [r for r in recs if r["arrival"] >= start]  # the browsers attached throughout
    ms = [(r["sent"] - r["arrival"]) * 1000 for r in recs]
    return {
        "p50": float(np.percentile(ms, 50)),
        "p99": float(np.percentile(ms, 99)),
        "frames": len(ms),
        "attached": attached,
        "states": sent_states,
    }


def main() -> int:
    parser = argparse.ArgumentParser(
        description="Live-view benchmark: the OCU's arrival-to-send latency per frame "
        "without the view, with it and no browser, and with two browsers attached "
        "(figures, no assertions; see the module docstring)."
    )
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each run, s (10)")
    parser.add_argument(
        "--runs", type=int, default=3, help="runs per condition, alternating (3); medians"
    )
    parser.add_argument(
        "--clients",
        choices=["chromium", "ws"],
        default="chromium" if shutil.which("chromium") else "ws",
        help="the browsers: headless Chromium showing the page (the default where "
        "installed) or WebSocket clients in another process that parse every state",
    )
    parser.add_argument(
        "--rate",
        type=float,
        default=DEFAULT_RATE_HZ,
        help=f"states per second to each browser ({DEFAULT_RATE_HZ:g}, the view's default)",
    )
    parser.add_argument("--fps", type=float, default=30.0, help="the deck's frames per second (30)")
    args = parser.parse_args()
    print(f"machine: {describe()}")
    print(
        f"browsers: {args.clients}, {args.rate:g} states/s, {args.fps:g} frames/s; "
        f"{args.runs} runs of {args.seconds:g} s per condition"
    )
    results: dict[str, list[dict[str, float]]] = {c: [] for c in CONDITIONS}
    for i in range(args.runs):
        order = CONDITIONS if i % 2 == 0 else tuple(reversed(CONDITIONS))
        for condition in order:
            with tempfile.TemporaryDirectory() as tmp:
                r = asyncio.run(
                    run(condition, args.seconds, Path(tmp), args.clients, args.rate, args.fps)
                )
            results[condition].append(r)
            print(
                f"  run {i + 1} {condition:40s} p50 {r['p50']:.3f} ms  p99 {r['p99']:.3f} ms  "
                f"({r['frames']} frames, {r['attached']} browsers, {r['states']} states sent)",
                flush=True,
            )
    base = statistics.median(r["p99"] for r in results["no view"])
    print("arrival-to-send per frame (median over runs):")
    for condition in CONDITIONS:
        if not results[condition][0]["frames"]:
            continue  # the idle-browser control is Chromium's
        p50 = statistics.median(r["p50"] for r in results[condition])
        p99 = statistics.median(r["p99"] for r in results[condition])
        print(f"  {condition:40s} p50 {p50:.3f} ms  p99 {p99:.3f} ms  (p99 {p99 - base:+.3f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
