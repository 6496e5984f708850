"""Run telemetry: one folder per run, JSON Lines records, a latency summary.

A run folder (for example ``runs/2026-12-13T20-15-00_corridor/``) holds

- ``frames.jsonl``: one ``FrameRecord`` per camera frame, with the OCU's
  timestamps along the pipeline (arrival, decode, inference, send), what was
  sent, and whether the frame was dropped as stale;
- ``pose.jsonl``: one ``PoseRecord`` per POSE message (100 Hz from the drone);
- ``plan.jsonl``: one ``PlanRecord`` per PLAN message (the planner's output,
  25 Hz while it drives);
- ``events.jsonl``: one ``EventRecord`` per state change, event, command or
  error, with wall-clock time;
- ``summary.json``: the ``RunSummary`` written when the log closes;
- ``clock.json``: the wall clock and the monotonic clock read together when
  the log opened, so events (wall clock) line up with the other records
  (monotonic) when a run is replayed (``nanonav view``).

Listeners (``add_listener``) see every record as it is written: the live view
(``ocu.view``) follows a flight through them. A listener must be quick (it runs
on the writer's thread, usually the event loop); its exceptions are logged and
never reach the writer.

Lines are buffered and flushed at least every ``flush_interval_s`` (0.5 s) by a
background thread, and at close; a ``with RunLog(...)`` block closes the log
even when its body raises, so no line written before is lost. Flushing hands
the lines to the operating system: they survive the process crashing, not the
laptop losing power (no fsync: at 100 Hz it would cost more than it saves).

The summary is computed by pure functions (``summarize_frames``,
``latency_stats``, ``percentile``) so it can be tested, and recomputed from a
folder's files, without a RunLog.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from types import TracebackType
from typing import IO, Any

log = logging.getLogger(__name__)

#: What a listener is called with: the file's name (FRAMES_FILE, POSE_FILE,
#: PLAN_FILE, EVENTS_FILE) and the record written to it.
Listener = Callable[[str, Any], None]

__all__ = [
    "FLUSH_INTERVAL_S",
    "EventKind",
    "EventRecord",
    "FrameRecord",
    "LatencyStats",
    "PlanRecord",
    "PoseRecord",
    "RunLog",
    "RunSummary",
    "SentDetection",
    "format_summary",
    "latency_stats",
    "load_jsonl",
    "percentile",
    "run_folder_name",
    "summarize_frames",
    "summarize_run",
]

#: Longest time a written line may sit in a buffer: short enough that a crash
#: loses under half a second of a run, long enough that 100 Hz poses do not
#: cost a system call each.
FLUSH_INTERVAL_S: float = 0.5

FRAMES_FILE = "frames.jsonl"
POSE_FILE = "pose.jsonl"
PLAN_FILE = "plan.jsonl"
CLOCK_FILE = "clock.json"
EVENTS_FILE = "events.jsonl"
SUMMARY_FILE = "summary.json"


# --- records ------------------------------------------------------------------------------


@dataclass(slots=True)
class SentDetection:
    """The obstacle sent to the drone for one frame."""

    class_id: int  # 0 cube, 1 short, 2 large, 3 column
    score: float
    xm: float  # box corners, px in the frame
    ym: float
    xM: float
    yM: float


@dataclass(slots=True)
class FrameRecord:
    """One camera frame's way through the OCU.

    Times are seconds on the OCU's monotonic clock (``time.monotonic()``, the
    clock ``ocu.cpx.Frame.arrival`` uses), None where a stage did not happen
    or is unknown.
    """

    drone_id: int
    seq: int  # the frame's sequence number in its stream
    arrival: float  # the frame's last byte arrived
    capture: float | None = None  # the camera captured it (None: unknown)
    # The parser released it: after arrival by the wait for the next packet,
    # which confirms the frame's end (see ocu.cpx.CPXParser's confirm_frames).
    delivered: float | None = None
    decoded: float | None = None  # image decoded (JPEG / Bayer) into greyscale
    infer_start: float | None = None
    infer_done: float | None = None
    sent: float | None = None  # DETECTION message handed to the radio (None: nothing sent)
    # The box sent; None with ``sent`` set means a "no obstacle" message.
    detection: SentDetection | None = None
    dropped: bool = False  # stale: a newer frame replaced it before inference

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> FrameRecord:
        """The record back from its ``asdict`` (a line of frames.jsonl)."""
        values = dict(d)
        det = values.get("detection")
        values["detection"] = SentDetection(**det) if det is not None else None
        return cls(**values)


@dataclass(slots=True)
class PoseRecord:
    """One POSE message from the drone (every 10 ms)."""

    drone_id: int
    time_ms: int  # drone clock
    x: float  # m
    y: float  # m
    z: float  # m
    yaw_deg: float  # deg, counter-clockwise positive
    arrival: float | None = None  # OCU monotonic clock, s


@dataclass(slots=True)
class PlanRecord:
    """One PLAN message from the drone: the planner's output on one tick."""

    drone_id: int
    time_ms: int  # drone clock
    frame_seq: int  # the last frame the planner observed
    v_forward: float  # m/s, commanded (v_d)
    yaw_rate: float  # deg/s, commanded, + = left
    safety: float  # filtered safety factor S, [0, 1]
    v_rep: float  # filtered repulsive velocity, + = turn left
    risk: float  # collision risk of the last observation, [0, 1]
    arrival: float | None = None  # OCU monotonic clock, s


class EventKind:
    """The values of ``EventRecord.kind``."""

    STATE = "state"  # the drone's state machine changed state
    EVENT = "event"  # something happened (connected, plan uploaded, failsafe, ...)
    COMMAND = "command"  # the OCU sent a command
    ERROR = "error"  # something failed on either side


@dataclass(slots=True)
class EventRecord:
    """A state change, event, command or error."""

    wall: float  # Unix time, s: when it happened, for matching with video or notes
    kind: str  # an EventKind value
    message: str
    drone_id: int | None = None
    data: dict[str, Any] = field(default_factory=dict)  # JSON-serialisable details


# --- summary -------------------------------------------------------------------------------


@dataclass(slots=True)
class LatencyStats:
    """Distribution of one latency over a run, in ms (None without samples)."""

    count: int
    p50_ms: float | None
    p90_ms: float | None
    p99_ms: float | None
    max_ms: float | None
    mean_ms: float | None


@dataclass(slots=True)
class RunSummary:
    """What a run's frames add up to."""

    frames_received: int
    frames_processed: int  # inference done
    frames_dropped: int  # stale, never inferred
    drop_rate: float  # dropped / received (0 without frames)
    messages_sent: int  # DETECTION messages, with or without an obstacle
    detections_sent: int  # those with an obstacle
    duration_s: float  # first to last frame arrival
    fps_received: float
    fps_processed: float
    arrival_to_send: LatencyStats  # server overhead + inference
    inference: LatencyStats
    decode: LatencyStats  # delivered (else arrival) -> decoded
    confirm_wait: LatencyStats  # arrival -> delivered: the frame's end confirmed
    capture_to_send: LatencyStats  # only frames whose capture time is known

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> RunSummary:
        """The summary back from summary.json."""
        values = dict(d)
        for key in ("arrival_to_send", "inference", "decode", "confirm_wait", "capture_to_send"):
            values[key] = LatencyStats(**values[key])
        return cls(**values)


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100) by linear interpolation between the closest
    ranks (numpy's default method), so p50 of [1, 2, 3, 4] is 2.5."""
    if not values:
        raise ValueError("percentile of no values")
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"q must be in [0, 100], got {q}")
    ordered = sorted(values)
    pos = (len(ordered) - 1) * q / 100.0
    lo = math.floor(pos)
    hi = min(lo + 1, len(ordered) - 1)
    return ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo)


def latency_stats(durations_s: Iterable[float]) -> LatencyStats:
    """Percentiles, max and mean of durations given in seconds, in ms."""
    ms = [d * 1000.0 for d in durations_s]
    if not ms:
        return LatencyStats(0, None, None, None, None, None)
    return LatencyStats(
        count=len(ms),
        p50_ms=percentile(ms, 50),
        p90_ms=percentile(ms, 90),
        p99_ms=percentile(ms, 99),
        max_ms=max(ms),
        mean_ms=sum(ms) / len(ms),
    )


def _spans(
    frames: Sequence[FrameRecord],
    start: Callable[[FrameRecord], float | None],
    end: Callable[[FrameRecord], float | None],
) -> list[float]:
    out = []
    for f in frames:
        a, b = start(f), end(f)
        if a is not None and b is not None:
            out.append(b - a)
    return out


def summarize_frames(frames: Iterable[FrameRecord]) -> RunSummary:
    """Counts, rates and latency distributions of a run's frames."""
    frames = list(frames)
    received = len(frames)
    processed = sum(1 for f in frames if f.infer_done is not None)
    dropped = sum(1 for f in frames if f.dropped)
    sent = [f for f in frames if f.sent is not None]
    if received >= 2:
        arrivals = [f.arrival for f in frames]
        duration = max(arrivals) - min(arrivals)
    else:
        duration = 0.0
    # n frames span n - 1 intervals; a rate needs at least two frames.
    fps = (received - 1) / duration if duration > 0 else 0.0
    fps_processed = fps * processed / received if received else 0.0
    return RunSummary(
        frames_received=received,
        frames_processed=processed,
        frames_dropped=dropped,
        drop_rate=dropped / received if received else 0.0,
        messages_sent=len(sent),
        detections_sent=sum(1 for f in sent if f.detection is not None),
        duration_s=duration,
        fps_received=fps,
        fps_processed=fps_processed,
        arrival_to_send=latency_stats(_spans(frames, lambda f: f.arrival, lambda f: f.sent)),
        inference=latency_stats(_spans(frames, lambda f: f.infer_start, lambda f: f.infer_done)),
        decode=latency_stats(
            _spans(
                frames,
                lambda f: f.delivered if f.delivered is not None else f.arrival,
                lambda f: f.decoded,
            )
        ),
        confirm_wait=latency_stats(_spans(frames, lambda f: f.arrival, lambda f: f.delivered)),
        capture_to_send=latency_stats(_spans(frames, lambda f: f.capture, lambda f: f.sent)),
    )


def _ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def format_summary(summary: RunSummary) -> str:
    """A short table for the end of a run."""
    s = summary
    lines = [
        f"frames: {s.frames_received} received, {s.frames_processed} processed, "
        f"{s.frames_dropped} dropped ({100 * s.drop_rate:.1f} %)",
        f"sent: {s.messages_sent} messages, {s.detections_sent} with an obstacle",
        f"rate: {s.fps_received:.1f} frames/s received, {s.fps_processed:.1f} processed, "
        f"over {s.duration_s:.1f} s",
        f"{'latency (ms)':<16}{'n':>7}{'p50':>8}{'p90':>8}{'p99':>8}{'max':>8}",
    ]
    rows = [
        ("arrival->send", s.arrival_to_send),
        ("inference", s.inference),
        ("decode", s.decode),
        ("end confirmed", s.confirm_wait),
        ("capture->send", s.capture_to_send),
    ]
    for label, st in rows:
        lines.append(
            f"{label:<16}{st.count:>7}{_ms(st.p50_ms):>8}{_ms(st.p90_ms):>8}"
            f"{_ms(st.p99_ms):>8}{_ms(st.max_ms):>8}"
        )
    return "\n".join(lines)


# --- files ---------------------------------------------------------------------------------


def load_jsonl(path: str | Path) -> list[dict[str, Any]]:
    """The records of a JSON Lines file.

    A last line without its newline is the one being written when the process
    died: it is skipped, not an error. Any other line that is not JSON raises
    ValueError with its line number.
    """
    text = Path(path).read_text(encoding="utf-8")
    lines = text.split("\n")
    complete, tail = lines[:-1], lines[-1]
    out: list[dict[str, Any]] = []
    for number, line in enumerate(complete, start=1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: line {number} is not JSON: {exc}") from exc
    if tail.strip():
        with contextlib.suppress(json.JSONDecodeError):  # cut off mid-write
            out.append(json.loads(tail))
    return out


def summarize_run(folder: str | Path) -> RunSummary:
    """The summary of a run folder, recomputed from its frames.jsonl."""
    return summarize_frames(
        FrameRecord.from_dict(d) for d in load_jsonl(Path(folder) / FRAMES_FILE)
    )


def run_folder_name(name: str, when: datetime | None = None) -> str:
    """``2026-12-13T20-15-00_<name>``: sortable by time, no colons (Windows
    refuses them), and the name reduced to letters, digits, '-', '_' and '.'."""
    when = datetime.now() if when is None else when
    safe = re.sub(r"[^A-Za-z0-9._-]+", "-", name).strip("-.") or "run"
    return f"{when.strftime('%Y-%m-%dT%H-%M-%S')}_{safe}"


def _dumps(record: Any) -> str:
    # Python's json writes NaN/inf as bare tokens, which it also reads back; a
    # non-finite value in a log is worth keeping rather than crashing over.
    return json.dumps(asdict(record), separators=(",", ":"))


class RunLog:
    """The writer of one run folder; thread-safe (the event loop and the
    inference executor both write)."""

    def __init__(
        self,
        folder: str | Path,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        if flush_interval_s <= 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self.flush_interval_s = flush_interval_s
        self._wall_clock = wall_clock
        self._lock = threading.Lock()
        # Append, never truncate: reopening a folder must not erase a run.
        self._files: dict[str, IO[str]] = {
            name: open(self.folder / name, "a", encoding="utf-8")  # noqa: SIM115 (closed in close())
            for name in (FRAMES_FILE, POSE_FILE, PLAN_FILE, EVENTS_FILE)
        }
        if not (self.folder / CLOCK_FILE).exists():  # a reopened folder keeps its first
            (self.folder / CLOCK_FILE).write_text(
                json.dumps({"wall": self._wall_clock(), "monotonic": time.monotonic()}) + "\n",
                encoding="utf-8",
            )
        self._listeners: list[Listener] = []
        self._listener_errors = 0
        self._dirty = False
        self._last_flush = time.monotonic()
        # Frames only (a few hundred bytes each, ~30 per second): the summary
        # needs them; poses and events are not kept.
        self._frames: list[FrameRecord] = []
        self._closed = False
        self._summary: RunSummary | None = None
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, name="runlog-flush", daemon=True)
        self._flusher.start()

    @classmethod
    def create(cls, root: str | Path, name: str, **kwargs: Any) -> RunLog:
        """A RunLog in a new time-stamped folder under ``root``."""
        return cls(Path(root) / run_folder_name(name), **kwargs)

    # -- writing --

    def _write(self, file: str, record: Any) -> None:
        line = _dumps(record) + "\n"
        with self._lock:
            if self._closed:
                raise ValueError(f"RunLog {self.folder} is closed")
            self._files[file].write(line)
            if file == FRAMES_FILE:
                self._frames.append(record)
            self._dirty = True
            if time.monotonic() - self._last_flush >= self.flush_interval_s:
                self._flush_locked()
        for listener in tuple(self._listeners):
            try:
                listener(file, record)
            except Exception:  # a viewer's fault must never stop the flight's log
                self._listener_errors += 1
                if self._listener_errors <= 3 or self._listener_errors % 1000 == 0:
                    log.exception("run log listener failed (%d so far)", self._listener_errors)

    def add_listener(self, listener: Listener) -> None:
        """Calls ``listener(file, record)`` after each record is written."""
        self._listeners.append(listener)

    def remove_listener(self, listener: Listener) -> None:
        with contextlib.suppress(ValueError):
            self._listeners.remove(listener)

    def frame(self, record: FrameRecord) -> None:
        self._write(FRAMES_FILE, record)

    def pose(self, record: PoseRecord) -> None:
        self._write(POSE_FILE, record)

    def plan(self, record: PlanRecord) -> None:
        self._write(PLAN_FILE, record)

    def log_event(self, record: EventRecord) -> None:
        self._write(EVENTS_FILE, record)

    def event(
        self, kind: str, message: str, drone_id: int | None = None, **data: Any
    ) -> EventRecord:
        """Records an event stamped with the wall clock now; returns it."""
        record = EventRecord(self._wall_clock(), kind, message, drone_id, dict(data))
        self.log_event(record)
        return record

    # -- flushing --

    def _flush_locked(self) -> None:
        for f in self._files.values():
            f.flush()
        self._dirty = False
        self._last_flush = time.monotonic()

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_loop(self) -> None:
        # Lines written just before a quiet spell would otherwise wait in the
        # buffer until the next write.
        while not self._stop.wait(self.flush_interval_s):
            with self._lock:
                if self._closed:
                    return
                if self._dirty:
                    self._flush_locked()

    # -- summary and closing --

    def summary(self) -> RunSummary:
        """The summary of the frames recorded so far."""
        with self._lock:
            frames = list(self._frames)
        return summarize_frames(frames)

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> RunSummary:
        """Flushes and closes the files and writes summary.json; returns the
        summary. Closing twice returns the same summary."""
        with self._lock:
            if self._closed:
                assert self._summary is not None
                return self._summary
            self._closed = True
            self._stop.set()
            for f in self._files.values():
                f.flush()
                f.close()
            frames = list(self._frames)
        summary = summarize_frames(frames)
        (self.folder / SUMMARY_FILE).write_text(
            json.dumps(asdict(summary), indent=2) + "\n", encoding="utf-8"
        )
        self._summary = summary
        self._flusher.join(timeout=2 * self.flush_interval_s)
        return summary

    def __enter__(self) -> RunLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is not None and not self._closed:
            # The run ended on an exception: say so in the log itself.
            self.event(EventKind.ERROR, f"run ended by {type(exc).__name__}: {exc}"[:500])
        self.close()
