"""``nanonav view RUN_DIR``: a run folder as the live view would have shown it.

Reads frames.jsonl, pose.jsonl, plan.jsonl, events.jsonl (placed on the
monotonic clock with clock.json), the recorded frames (``--record-frames``:
frames/index.jsonl and its JPEG files) and, for a simulated run, world.json
(the obstacles and the true path). ``snapshot(drone_id, t)`` gives the same
dict as the live view's at any time t of the run.
"""

from __future__ import annotations

import bisect
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ocu.detector import BoxDetection
from ocu.pipeline import SCORE_THRESHOLD
from ocu.telemetry import (
    CLOCK_FILE,
    EVENTS_FILE,
    FRAMES_FILE,
    PLAN_FILE,
    POSE_FILE,
    EventRecord,
    FrameRecord,
    PlanRecord,
    PoseRecord,
    load_jsonl,
)
from ocu.view.model import DroneInfo, DroneRecords, SeenFrame, drone_snapshot
from ocu.view.record import FRAMES_DIR, INDEX_FILE

#: A simulated run's world: written by `nanonav demo` (ocu.sim.demo).
WORLD_FILE = "world.json"
#: The AI-deck's frame, for a run recorded without its frames.
DEFAULT_SIZE = (324, 244)
#: A recorded frame is shown until a processed frame is this much newer (s):
#: a recording at 10 frames/s of a 30 frames/s stream skips frames between.
RECORDED_STALE_S = 0.5


class ReplayError(ValueError):
    """The folder is not a run folder that can be replayed."""


@dataclass
class _Drone:
    info: DroneInfo
    frames: list[FrameRecord] = field(default_factory=list)
    processed: list[FrameRecord] = field(default_factory=list)  # infer_done set, sorted
    poses: list[PoseRecord] = field(default_factory=list)
    plans: list[PlanRecord] = field(default_factory=list)
    events: list[tuple[float, EventRecord]] = field(default_factory=list)
    images: list[dict[str, Any]] = field(default_factory=list)  # index lines, by infer_done
    truth: list[tuple[float, float, float]] = field(default_factory=list)
    obstacles: list[list[tuple[float, float]]] | None = None
    times: dict[str, list[float]] = field(default_factory=dict)  # per list, for bisect
    by_key: dict[tuple[int, float], FrameRecord] = field(default_factory=dict)  # (seq, arrival)

    def index(self) -> None:
        self.by_key = {(f.seq, round(f.arrival, 6)): f for f in self.processed}
        self.times = {
            "frames": [f.arrival for f in self.frames],
            "processed": [f.infer_done or 0.0 for f in self.processed],
            "poses": [p.arrival or 0.0 for p in self.poses],
            "plans": [p.arrival or 0.0 for p in self.plans],
            "events": [e[0] for e in self.events],
            "images": [line["infer_done"] for line in self.images],
            "truth": [p[0] for p in self.truth],
        }


def _upto(items: list[Any], times: list[float], t: float) -> list[Any]:
    return items[: bisect.bisect_right(times, t)]


class RunReplay:
    """A run folder, indexed by time (see the module docstring)."""

    mode = "replay"

    def __init__(self, folder: str | Path, threshold: float = SCORE_THRESHOLD) -> None:
        self.folder = Path(folder)
        self.threshold = threshold
        if not self.folder.is_dir():
            raise ReplayError(f"{self.folder}: no such folder")
        if not (self.folder / FRAMES_FILE).is_file() and not (self.folder / POSE_FILE).is_file():
            raise ReplayError(
                f"{self.folder}: not a run folder (no {FRAMES_FILE} or {POSE_FILE}; "
                "nanonav fly and nanonav demo write them)"
            )
        self.drones: dict[int, _Drone] = {}
        self._load()
        if not self.drones:
            raise ReplayError(f"{self.folder}: the run has no frames and no poses to replay")
        starts, ends = [], []
        for d in self.drones.values():
            if d.frames:
                starts.append(d.frames[0].arrival)
                ends.append(max(f.sent or f.infer_done or f.arrival for f in d.frames[-3:]))
            if d.poses:
                starts.append(d.poses[0].arrival or 0.0)
                ends.append(d.poses[-1].arrival or 0.0)
        self.t_start = min(starts)
        self.t_end = max(ends)
        self.has_images = any(d.images for d in self.drones.values())

    def _read(self, name: str) -> list[dict[str, Any]]:
        path = self.folder / name
        return load_jsonl(path) if path.is_file() else []

    def _drone(self, drone_id: int) -> _Drone:
        if drone_id not in self.drones:
            self.drones[drone_id] = _Drone(DroneInfo(drone_id, f"drone {drone_id}"))
        return self.drones[drone_id]

    def _load(self) -> None:
        try:
            frames = [FrameRecord.from_dict(d) for d in self._read(FRAMES_FILE)]
            poses = [PoseRecord(**d) for d in self._read(POSE_FILE)]
            plans = [PlanRecord(**d) for d in self._read(PLAN_FILE)]
            events = [EventRecord(**d) for d in self._read(EVENTS_FILE)]
        except (TypeError, ValueError) as exc:
            raise ReplayError(f"{self.folder}: a record does not read: {exc}") from None
        for f in frames:
            self._drone(f.drone_id).frames.append(f)
        for p in poses:
            if p.arrival is not None:
                self._drone(p.drone_id).poses.append(p)
        for p in plans:
            if p.arrival is not None:
                self._drone(p.drone_id).plans.append(p)
        offset = self._wall_to_monotonic(frames, events)
        for e in events:
            t = e.wall + offset
            targets = [self._drone(e.drone_id)] if e.drone_id is not None else self.drones.values()
            for d in list(targets):
                d.events.append((t, e))
        index_path = self.folder / FRAMES_DIR / INDEX_FILE
        if index_path.is_file():
            for line in load_jsonl(index_path):
                if line.get("infer_done") is not None:
                    self._drone(int(line["drone_id"])).images.append(line)
        world = self._read_world()
        for d in self.drones.values():
            d.frames.sort(key=lambda f: f.arrival)
            d.processed = sorted(
                (f for f in d.frames if f.infer_done is not None and not f.dropped),
                key=lambda f: f.infer_done or 0.0,
            )
            d.poses.sort(key=lambda p: p.arrival or 0.0)
            d.plans.sort(key=lambda p: p.arrival or 0.0)
            d.events.sort(key=lambda te: te[0])
            d.images.sort(key=lambda line: line["infer_done"])
            d.info = self._info(d, world)
            if world:
                d.obstacles = [[tuple(c) for c in o] for o in world.get("obstacles", [])]
                d.truth = [tuple(p) for p in world.get("truth", [])]
            d.index()

    def _wall_to_monotonic(self, frames: list[FrameRecord], events: list[EventRecord]) -> float:
        """What to add to an event's wall time to place it on the monotonic clock."""
        clock = self.folder / CLOCK_FILE
        if clock.is_file():
            c = json.loads(clock.read_text())
            return float(c["monotonic"]) - float(c["wall"])
        # An older run folder: its first event and its first frame taken as one
        # moment (events then show up to a second early).
        if events and frames:
            return frames[0].arrival - events[0].wall
        return 0.0

    def _read_world(self) -> dict[str, Any] | None:
        path = self.folder / WORLD_FILE
        if not path.is_file():
            return None
        try:
            return json.loads(path.read_text())
        except ValueError as exc:
            raise ReplayError(f"{path}: not JSON: {exc}") from None

    def _info(self, d: _Drone, world: dict[str, Any] | None) -> DroneInfo:
        waypoints: tuple[tuple[float, float], ...] = ()
        planner, margin, label = "unknown", None, f"drone {d.info.drone_id}"
        for _, e in d.events:
            if e.message == "plan uploaded" and "waypoints" in e.data:
                waypoints = tuple(tuple(w) for w in e.data["waypoints"])
            if e.message.startswith("radio ") and e.drone_id == d.info.drone_id:
                label = f"drone {d.info.drone_id} ({e.message.split()[1]})"
                planner = e.data.get("planner", planner)
                margin = e.data.get("margin_px", margin)
        start = (0.0, 0.0)
        if world:
            planner = world.get("planner", planner)
            margin = world.get("margin_px", margin)
            start = tuple(world.get("start", start))[:2]
        if planner != "paper":
            margin = None  # only the paper planner inflates in pixels
        return DroneInfo(d.info.drone_id, label, planner, margin, waypoints, start)  # type: ignore[arg-type]

    # -- what the view calls

    def infos(self) -> list[DroneInfo]:
        return [d.info for d in self.drones.values()]

    def _frame_at(
        self, d: _Drone, t: float
    ) -> tuple[tuple[SeenFrame, FrameRecord] | None, bytes | None]:
        """The frame to show at t: the latest recorded one (its image and all
        its boxes) unless a processed frame came RECORDED_STALE_S after it;
        else the latest processed frame's record alone (its sent box)."""
        i = bisect.bisect_right(d.times["processed"], t)
        if i == 0:
            return None, None
        record = d.processed[i - 1]
        j = bisect.bisect_right(d.times["images"], t)
        if j and (record.infer_done or 0.0) - d.images[j - 1]["infer_done"] <= RECORDED_STALE_S:
            line = d.images[j - 1]
            match = d.by_key.get((int(line["seq"]), round(float(line["arrival"]), 6)))
            if match is not None:
                path = self.folder / FRAMES_DIR / str(line["file"])
                jpeg = path.read_bytes() if path.is_file() else None
                boxes = tuple(
                    BoxDetection(b["class_id"], b["score"], b["xm"], b["ym"], b["xM"], b["yM"])
                    for b in line["boxes"]
                )
                seen = SeenFrame(line["infer_done"], int(line["width"]), int(line["height"]), boxes)
                return (seen, match), jpeg
        boxes = ()
        if record.detection is not None:
            det = record.detection
            boxes = (BoxDetection(det.class_id, det.score, det.xm, det.ym, det.xM, det.yM),)
        width, height = DEFAULT_SIZE
        return (SeenFrame(record.infer_done or 0.0, width, height, boxes), record), None

    def snapshot(self, drone_id: int, t: float) -> dict[str, Any]:
        """The drone's panel at run time t (monotonic s, clamped to the run)."""
        d = self.drones[drone_id]
        t = min(max(t, self.t_start), self.t_end)
        frame, jpeg = self._frame_at(d, t)
        records = DroneRecords(
            frames=_upto(d.frames, d.times["frames"], t),
            poses=_upto(d.poses, d.times["poses"], t),
            plans=_upto(d.plans, d.times["plans"], t),
            events=_upto(d.events, d.times["events"], t),
            truth=_upto(d.truth, d.times["truth"], t),
            obstacles=d.obstacles,
            frame=frame,
        )
        return drone_snapshot(d.info, records, t, threshold=self.threshold, jpeg=jpeg)
