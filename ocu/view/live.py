"""The live flight as the view sees it: a hub the OCU feeds at no cost to its
control path.

The OCU touches the hub in three cheap ways, all "store the latest" and none
waiting on anything:

- ``tap(drone_id, detector)`` wraps the detector: after each inference it
  keeps a reference to the frame and its boxes (a bounded deque of 2);
- ``on_record`` is a RunLog listener: each frame, pose, plan and event record
  is appended to a bounded deque;
- ``attach`` hands it the deck client, the pipeline's counters and the
  downlink's status, which the view only reads, at its own pace.

Everything else (JPEG encoding, JSON, sending to browsers) happens in the
view's own tasks (ocu.view.server), at a bounded rate, and only while a
browser is connected.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ocu.detector import BoxDetection, Detector
from ocu.pipeline import SCORE_THRESHOLD
from ocu.telemetry import (
    EVENTS_FILE,
    FRAMES_FILE,
    PLAN_FILE,
    POSE_FILE,
    EventRecord,
    FrameRecord,
)
from ocu.view.model import (
    LATENCY_WINDOW_S,
    SERIES_WINDOW_S,
    DroneInfo,
    DroneRecords,
    SeenFrame,
    drone_snapshot,
)

log = logging.getLogger(__name__)

#: Bounds of what the hub keeps per drone (it never grows past them, however
#: long the flight): frames for LATENCY_WINDOW_S at 30 frames/s with room;
#: plans for SERIES_WINDOW_S at PLAN's 25 Hz with room; poses for a 5-minute
#: path at 50 Hz (the page thins it); the truth for as long at 10 Hz.
MAX_FRAMES = int(LATENCY_WINDOW_S * 30 * 1.5)
MAX_PLANS = int(SERIES_WINDOW_S * 25 * 1.5)
MAX_POSES = 5 * 60 * 50
MAX_TRUTH = 5 * 60 * 10
MAX_EVENTS = 200
#: The simulator's true pose is sampled at most this often (s).
TRUTH_PERIOD_S = 0.1

#: Called with (seen frame, its record) for each processed frame: the recorder.
FrameSink = Callable[[SeenFrame, FrameRecord], None]


@dataclass
class LiveDrone:
    info: DroneInfo
    frames: collections.deque[FrameRecord] = field(
        default_factory=lambda: collections.deque(maxlen=MAX_FRAMES)
    )
    poses: collections.deque[Any] = field(
        default_factory=lambda: collections.deque(maxlen=MAX_POSES)
    )
    plans: collections.deque[Any] = field(
        default_factory=lambda: collections.deque(maxlen=MAX_PLANS)
    )
    events: collections.deque[tuple[float, EventRecord]] = field(
        default_factory=lambda: collections.deque(maxlen=MAX_EVENTS)
    )
    truth: collections.deque[tuple[float, float, float]] = field(
        default_factory=lambda: collections.deque(maxlen=MAX_TRUTH)
    )
    # The last two frames the detector returned (the newest may still be on
    # its way to the radio while the older one's record is written).
    seen: collections.deque[SeenFrame] = field(default_factory=lambda: collections.deque(maxlen=2))
    latest: tuple[SeenFrame, FrameRecord] | None = None
    obstacles: list[list[tuple[float, float]]] | None = None
    truth_source: Callable[[], tuple[float, float]] | None = None
    last_truth_t: float = -1.0
    # Read-only references, polled by the view: DeckClient, PipelineStats,
    # DroneLink, Mission (see LiveHub.attach).
    deck: Any = None
    stats: Any = None
    link: Any = None
    mission: Any = None
    version: int = 0  # bumped on every new processed frame


def _copy(items: collections.deque[Any]) -> list[Any]:
    """A list of a deque another thread appends to (the view builds its JSON
    in a worker thread): a copy that met an append is taken again."""
    for _ in range(10):
        try:
            return list(items)
        except RuntimeError:  # "deque mutated during iteration"
            continue
    return []


class TappedDetector:
    """A detector that keeps each frame and its boxes for the view."""

    def __init__(self, inner: Detector, drone: LiveDrone, hub: LiveHub) -> None:
        self.inner = inner
        self.name = inner.name
        self._drone = drone
        self._hub = hub

    def detect(self, gray: np.ndarray) -> list[BoxDetection]:
        boxes = self.inner.detect(gray)
        try:
            h, w = np.shape(gray)[:2]
            # A reference, no copy: the pipeline makes a new array for every frame.
            seen = SeenFrame(self._hub.clock(), int(w), int(h), tuple(boxes), gray)
            self._drone.seen.append(seen)
        except Exception:  # the view's trouble never costs a DETECTION
            log.exception("live view: a frame could not be kept")
        return boxes

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class LiveHub:
    """Per-drone latest state of a live flight (see the module docstring)."""

    mode = "live"

    def __init__(
        self,
        threshold: float = SCORE_THRESHOLD,
        clock: Callable[[], float] = time.monotonic,
        frame_sink: FrameSink | None = None,
    ) -> None:
        self.threshold = threshold
        self.clock = clock
        self.frame_sink = frame_sink
        self.drones: dict[int, LiveDrone] = {}
        self._frame_listeners: list[Callable[[], None]] = []
        self._worlds: dict[int, tuple[list[list[tuple[float, float]]], Any]] = {}

    # -- what the OCU calls

    def add_drone(self, info: DroneInfo) -> LiveDrone:
        drone = LiveDrone(info)
        if info.drone_id in self._worlds:
            drone.obstacles, drone.truth_source = self._worlds[info.drone_id]
        self.drones[info.drone_id] = drone
        return drone

    def tap(self, drone_id: int, detector: Detector) -> Detector:
        """``detector``, keeping each frame it sees for the view."""
        return TappedDetector(detector, self.drones[drone_id], self)  # type: ignore[return-value]

    def attach(
        self,
        drone_id: int,
        *,
        deck: Any = None,
        stats: Any = None,
        link: Any = None,
        mission: Any = None,
    ) -> None:
        """The objects whose counters the view reads (never writes)."""
        d = self.drones[drone_id]
        d.deck, d.stats, d.link, d.mission = deck, stats, link, mission

    def set_world(
        self,
        drone_id: int,
        obstacles: Sequence[Sequence[tuple[float, float]]],
        truth: Callable[[], tuple[float, float]] | None = None,
    ) -> None:
        """In simulation: the obstacles' corners and the drone's true (x, y);
        before or after the drone is added."""
        world = ([list(c) for c in obstacles], truth)
        self._worlds[drone_id] = world
        if drone_id in self.drones:
            self.drones[drone_id].obstacles, self.drones[drone_id].truth_source = world

    def on_record(self, file: str, record: Any) -> None:
        """A RunLog listener: O(1), never blocks."""
        drone = self.drones.get(getattr(record, "drone_id", None))  # type: ignore[arg-type]
        now = self.clock()
        if file == EVENTS_FILE:
            targets = [drone] if drone else list(self.drones.values())
            for d in targets:
                d.events.append((now, record))
            return
        if drone is None:
            return
        if file == FRAMES_FILE:
            drone.frames.append(record)
            if record.infer_done is not None:
                seen = next((s for s in reversed(drone.seen) if s.t <= record.infer_done), None)
                if seen is not None:
                    drone.latest = (seen, record)
                    drone.version += 1
                    if self.frame_sink is not None:
                        self.frame_sink(seen, record)
            if record.sent is not None:
                for listener in tuple(self._frame_listeners):
                    listener()
        elif file == POSE_FILE:
            drone.poses.append(record)
            if drone.truth_source is not None and now - drone.last_truth_t >= TRUTH_PERIOD_S:
                drone.last_truth_t = now
                x, y = drone.truth_source()
                drone.truth.append((now, float(x), float(y)))
        elif file == PLAN_FILE:
            drone.plans.append(record)

    # -- what the view calls

    def add_frame_listener(self, listener: Callable[[], None]) -> None:
        """``listener()`` after each DETECTION the OCU has sent, from the
        thread that logs it: O(1), it must not block."""
        self._frame_listeners.append(listener)

    def remove_frame_listener(self, listener: Callable[[], None]) -> None:
        with contextlib.suppress(ValueError):
            self._frame_listeners.remove(listener)

    def infos(self) -> list[DroneInfo]:
        return [d.info for d in self.drones.values()]

    def _live_counters(self, d: LiveDrone) -> dict[str, Any]:
        """The counters of the deck, the downlink and the pipeline. Read from
        the view's thread while the loop changes them: a read that meets a
        reconnection mid-way leaves the counters out of this state only."""
        try:
            return self._read_counters(d)
        except (AttributeError, RuntimeError, TypeError):
            return {}

    def _read_counters(self, d: LiveDrone) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if d.deck is not None:
            stats = d.deck.stats
            out["deck_reconnects"] = max(stats.connects - 1, 0)
        if d.link is not None:
            status = d.link.status
            state = status.state
            out["uplink_rejected"] = state.rx_errors if state is not None else None
            out["downlink_malformed"] = status.malformed
            radio = getattr(d.link.link, "stats", None)
            if radio is not None:
                out["radio_send_errors"] = radio.send_errors
        if d.stats is not None:
            out["frames_received"] = d.stats.received
            out["frames_processed"] = d.stats.processed
            out["frames_dropped"] = d.stats.dropped_stale
        return out

    def snapshot(
        self, drone_id: int, jpeg: bytes | None = None, now: float | None = None
    ) -> dict[str, Any]:
        """drone_snapshot() of one drone now. Copies the deques first (a few
        thousand references), so the OCU may append while the JSON is built."""
        d = self.drones[drone_id]
        now = self.clock() if now is None else now
        records = DroneRecords(
            frames=_copy(d.frames),
            poses=_copy(d.poses),
            plans=_copy(d.plans),
            events=_copy(d.events),
            truth=_copy(d.truth),
            obstacles=d.obstacles,
            frame=d.latest,
            live=self._live_counters(d),
        )
        snap = drone_snapshot(d.info, records, now, threshold=self.threshold, jpeg=jpeg)
        if d.link is not None and d.link.status.state is not None:
            s = d.link.status.state  # fresher than the last state event
            from ocu.firmware import State

            snap["state"] = State(s.state).name.lower()
            snap["waypoint_index"] = s.waypoint_index
        if d.mission is not None:
            snap["gated"] = bool(getattr(d.mission, "gated", False))
        return snap

    def command(self, drone_id: int | None, command: str) -> list[str]:
        """The operator's command for one drone (None: every drone); what was
        done, per drone. ValueError for an unknown drone or command."""
        targets = list(self.drones.values()) if drone_id is None else [self.drones.get(drone_id)]
        if any(d is None for d in targets):
            raise ValueError(f"no drone {drone_id}")
        out = []
        for d in targets:
            assert d is not None
            if d.mission is None:
                raise ValueError(f"drone {d.info.drone_id} has no mission to command")
            out.append(f"drone {d.info.drone_id}: {d.mission.operator(command)}")
        return out
