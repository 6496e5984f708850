"""The offloading server: one process flying one or more drones.

Each drone is a (deck, radio) pair: its camera frames come over CPX/TCP from
the AI-deck, its DETECTION messages go out over its radio link, and its
mission is run by mission control. One detector serves every drone (an ONNX
Runtime session is safe to share between threads); inference runs in a thread
pool so the event loop only moves bytes.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from ocu.cpx import Frame
from ocu.deck import DeckClient
from ocu.detector import Detector
from ocu.mission import Mission, MissionResult, MissionTimeouts
from ocu.pipeline import DronePipeline, PipelineStats
from ocu.radio import CflibLink, RadioLink
from ocu.telemetry import EventKind, RunLog, RunSummary

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DroneSpec:
    """Where one drone's camera and radio are."""

    deck_host: str = "192.168.4.1"
    deck_port: int = 5000
    radio: str = "radio://0/80/2M/E7E7E7E7E7"
    bayer: bool = False  # a colour camera module (Bayer BG mosaic)
    # Hold each frame until the next packet proves where it ended (see
    # ocu.cpx.CPXParser). Off by default in flight: on the deck that costs a
    # whole frame interval (~120 ms) of reaction time, while TCP already keeps
    # the bytes intact; damage found late is still counted (frames_suspect).
    confirm_frames: bool = False


@dataclass
class DroneRun:
    spec: DroneSpec
    result: MissionResult | None = None
    pipeline: PipelineStats | None = None


@dataclass
class FlightReport:
    drones: list[DroneRun] = field(default_factory=list)
    summary: RunSummary | None = None
    folder: Path | None = None

    @property
    def completed(self) -> bool:
        return all(d.result is not None and d.result.completed for d in self.drones)


async def fly(
    drones: Sequence[DroneSpec],
    detector: Detector,
    waypoints: Sequence[tuple[float, float]],
    *,
    height: float = 0.0,
    runlog: RunLog | None = None,
    timeouts: MissionTimeouts | None = None,
    link_factory: Callable[[str], RadioLink] = CflibLink,
    capture_time: Callable[[Frame], float | None] | None = None,
) -> FlightReport:
    """Flies every drone's mission at once; each lands on its own failure."""
    report = FlightReport(folder=runlog.folder if runlog else None)
    executor = concurrent.futures.ThreadPoolExecutor(
        max_workers=max(len(drones), 1), thread_name_prefix="detector"
    )
    links: list[RadioLink] = []
    decks: list[DeckClient] = []
    tasks: list[asyncio.Task[None]] = []
    try:
        missions = []
        for i, spec in enumerate(drones):
            run = DroneRun(spec)
            report.drones.append(run)
            link = link_factory(spec.radio)
            links.append(link)
            await link.open()
            if runlog:
                runlog.event(EventKind.EVENT, f"radio {spec.radio} open", i)
            pipeline = DronePipeline(
                detector,
                link,
                executor=executor,
                runlog=runlog,
                drone_id=i,
                capture_time=capture_time,
            )
            run.pipeline = pipeline.stats
            deck = DeckClient(
                spec.deck_host,
                spec.deck_port,
                bayer=spec.bayer,
                confirm_frames=spec.confirm_frames,
                on_frame=pipeline.submit,
            )
            decks.append(deck)
            deck.start()
            tasks.append(asyncio.get_running_loop().create_task(pipeline.run()))
            mission = Mission(
                link, waypoints, height=height, timeouts=timeouts, runlog=runlog, drone_id=i
            )
            missions.append(mission)
        results = await asyncio.gather(*(m.run() for m in missions), return_exceptions=True)
        for run, result in zip(report.drones, results, strict=True):
            if isinstance(result, BaseException):
                raise result
            run.result = result
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        for deck in decks:
            await deck.close()
        for link in links:
            await link.close()
        executor.shutdown(wait=False, cancel_futures=True)
    if runlog:
        report.summary = runlog.summary()
    return report


def parse_waypoints(text: str) -> list[tuple[float, float]]:
    """'4,0; 4,2' -> [(4.0, 0.0), (4.0, 2.0)], with a clear error."""
    points = []
    for part in text.replace(" ", "").split(";"):
        if not part:
            continue
        try:
            x, y = (float(v) for v in part.split(","))
        except ValueError:
            raise ValueError(f"waypoint {part!r} is not 'x,y' in metres") from None
        points.append((x, y))
    if not points:
        raise ValueError("no waypoints given")
    return points


def parse_host_port(text: str, default_port: int = 5000) -> tuple[str, int]:
    """'192.168.4.1:5000' -> ('192.168.4.1', 5000); the port is optional."""
    host, sep, port = text.rpartition(":")
    if not sep:
        return text, default_port
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"{text!r} is not HOST:PORT")
    return host, int(port)
