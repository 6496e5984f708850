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
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING
from urllib.parse import urlsplit

from ocu.cpx import Frame
from ocu.deck import DeckClient
from ocu.detector import Detector, batching_for
from ocu.firmware import SmConfig, planner_mode
from ocu.mission import Mission, MissionResult, MissionTimeouts
from ocu.pipeline import DronePipeline, PipelineStats, selection_for
from ocu.radio import CflibLink, RadioLink
from ocu.telemetry import EventKind, RunLog, RunSummary

if TYPE_CHECKING:
    from ocu.view.live import LiveHub

log = logging.getLogger(__name__)

#: Half the side of the square, centred on the take-off point, that waypoints
#: must lie in (m): the drone's own flight area (SmConfig.flight_area_m, read
#: from the C), so the OCU refuses a plan the drone would refuse.
DEFAULT_FLIGHT_AREA_M: float = SmConfig.default().flight_area_m
#: Seconds for each deck's first frame to come and its first DETECTION to go
#: out before the flight is given up: a drone never takes off blind.
DEFAULT_DECK_TIMEOUT_S = 10.0
#: cflib's URI schemes (cflib.crtp's drivers); the two that name a socket need
#: HOST:PORT.
RADIO_SCHEMES = ("radio", "usb", "udp", "tcp", "serial", "prrt")
_SOCKET_SCHEMES = ("udp", "tcp")
_DECK_POLL_S = 0.05


class FlightError(RuntimeError):
    """The flight cannot start (no camera stream, no detections): nothing flew."""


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
    # The onboard planner mode the drone flies ("guard" or "paper"): it picks
    # which box of a frame the DETECTION carries (ocu.pipeline.selection_for).
    planner: str = "guard"
    # The paper planner's box inflation the drone flies with, px, where known:
    # the live view draws the inflated box and the critical window with it.
    margin_px: float | None = None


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
    deck_timeout: float = DEFAULT_DECK_TIMEOUT_S,
    view: LiveHub | None = None,
    operator_gates: bool = False,
    batch: bool = False,
) -> FlightReport:
    """Flies every drone's mission at once; each lands on its own failure.

    No mission starts (so no drone takes off) before every drone's deck has
    sent a frame and its pipeline a DETECTION: FlightError after
    ``deck_timeout`` s otherwise. LinkError where a radio does not open.
    ``view``: the live view's hub (ocu.view.live), fed from the run log (so it
    needs ``runlog``) and from each drone's detector, deck and downlink.
    ``operator_gates``: each mission waits for the operator's takeoff and
    start (the live view's controls). ``batch``: the drones' frames that wait
    together share one inference call (``ocu.detector.batching_for``)."""
    if view is not None:
        if runlog is None:
            raise ValueError("the live view follows the run log: fly(view=...) needs runlog")
        runlog.add_listener(view.on_record)
    report = FlightReport(folder=runlog.folder if runlog else None)
    if batch:
        # Several drones share one inference call when their frames wait
        # together. Off by default: on a 2-core CPU a batch of n costs about n
        # single calls, and every frame in it waits for the whole batch
        # (docs/performance.md: release-to-send p99 55 ms batched, 37 ms not,
        # 8 decks at 8 frames/s); a GPU provider is where it pays.
        detector = batching_for(detector, len(drones))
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
                runlog.event(
                    EventKind.EVENT,
                    f"radio {spec.radio} open",
                    i,
                    planner=spec.planner,
                    margin_px=spec.margin_px,
                )
            drone_detector = detector
            if view is not None:
                from ocu.view.model import DroneInfo

                view.add_drone(
                    DroneInfo(
                        i,
                        f"drone {i} ({spec.radio})",
                        spec.planner,
                        spec.margin_px if spec.planner == "paper" else None,
                        tuple(waypoints),
                    )
                )
                drone_detector = view.tap(i, detector)
            pipeline = DronePipeline(
                drone_detector,
                link,
                executor=executor,
                runlog=runlog,
                drone_id=i,
                capture_time=capture_time,
                select=selection_for(planner_mode(spec.planner)),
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
                link,
                waypoints,
                height=height,
                timeouts=timeouts,
                runlog=runlog,
                drone_id=i,
                gated=operator_gates,
            )
            missions.append(mission)
            if view is not None:
                view.attach(i, deck=deck, stats=pipeline.stats, link=mission.drone, mission=mission)
        await _wait_for_detections(report.drones, decks, deck_timeout, runlog)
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
        if view is not None and runlog is not None:
            runlog.remove_listener(view.on_record)
    if runlog:
        report.summary = runlog.summary()
    return report


def deck_problem(stats: PipelineStats, deck: DeckClient) -> str | None:
    """Why a drone may not take off yet (None: frames come, DETECTIONs go)."""
    if stats.sent:
        return None
    if not stats.received:
        d = deck.stats
        return (
            f"no frame from the deck at {deck.host}:{deck.port} "
            f"({d.connects} connections, {d.connect_failures} failed connects)"
        )
    return (
        f"{stats.received} frames from the deck at {deck.host}:{deck.port} but no DETECTION "
        f"sent ({stats.decode_errors} undecodable, {stats.detector_errors} detector errors, "
        f"{stats.send_errors} radio send errors)"
    )


async def _wait_for_detections(
    runs: Sequence[DroneRun],
    decks: Sequence[DeckClient],
    timeout: float,
    runlog: RunLog | None,
) -> None:
    """Returns once every pipeline has sent a DETECTION; FlightError after timeout."""
    deadline = time.monotonic() + timeout
    while True:
        problems = [
            (i, problem)
            for i, (run, deck) in enumerate(zip(runs, decks, strict=True))
            if run.pipeline is not None and (problem := deck_problem(run.pipeline, deck))
        ]
        if not problems:
            return
        if time.monotonic() >= deadline:
            i, problem = problems[0]
            message = f"drone {i} does not take off blind: {problem} within {timeout:g} s"
            if runlog:
                runlog.event(EventKind.ERROR, message, i)
            raise FlightError(message)
        await asyncio.sleep(_DECK_POLL_S)


def parse_waypoints(text: str, area_m: float = DEFAULT_FLIGHT_AREA_M) -> list[tuple[float, float]]:
    """'4,0; 4,2' -> [(4.0, 0.0), (4.0, 2.0)], with a clear error; every
    coordinate finite and within ``area_m`` of the take-off point."""
    points = []
    for part in text.replace(" ", "").split(";"):
        if not part:
            continue
        try:
            x, y = (float(v) for v in part.split(","))
        except ValueError:
            raise ValueError(f"waypoint {part!r} is not 'x,y' in metres") from None
        if not (math.isfinite(x) and math.isfinite(y)):
            raise ValueError(f"waypoint {part!r} is not finite")
        if abs(x) > area_m or abs(y) > area_m:
            raise ValueError(
                f"waypoint {part!r} is outside the flight area (|x|, |y| <= {area_m:g} m "
                "from the take-off point; --area)"
            )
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


def check_radio_uri(uri: str) -> str:
    """uri if it names a cflib link (radio://0/80/2M/E7E7E7E7E7, udp://HOST:PORT,
    ...), else a ValueError that says what is expected; whether the link opens
    is only known when it is opened."""
    expected = "a cflib URI such as radio://0/80/2M/E7E7E7E7E7 or udp://HOST:PORT"
    try:
        parts = urlsplit(uri)
    except ValueError:
        raise ValueError(f"radio {uri!r} is not {expected}") from None
    if parts.scheme not in RADIO_SCHEMES or not parts.netloc:
        raise ValueError(f"radio {uri!r} is not {expected}")
    if parts.scheme in _SOCKET_SCHEMES:
        try:
            port = parts.port  # ValueError outside 0..65535 or not a number
        except ValueError:
            port = None
        if not parts.hostname or not port:
            raise ValueError(f"radio {uri!r} needs HOST:PORT with a port in 1..65535")
    return uri
