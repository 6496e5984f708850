"""What the live view shows of one drone, as plain JSON: one builder for the
live flight and for a replayed run folder.

No I/O and no asyncio here: records in (``ocu.telemetry``'s frame, pose, plan
and event records, and the frames the detector saw), one JSON-able dict out
(``drone_snapshot``). The message schema is in ``SCHEMA_VERSION``'s comment
and checked by tests/test_view.py.
"""

from __future__ import annotations

import base64
import ipaddress
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ocu.detector import BoxDetection
from ocu.protocol import ObstacleClass
from ocu.telemetry import EventRecord, FrameRecord, PlanRecord, PoseRecord, percentile

#: Version of the messages' schema. A "state" message is
#: {"type": "state", "mode": "live"|"replay", "t": s, "drones": [drone, ...]}
#: and each drone is drone_snapshot()'s dict: id, label, planner, state,
#: waypoint_index, events, series, top, link, frame (see drone_snapshot).
SCHEMA_VERSION = 1

#: Seconds of planner telemetry the strip charts show (the issue asks 10-20 s).
SERIES_WINDOW_S = 15.0
#: Seconds over which frame rates are counted: long enough to smooth a 8-30
#: frames/s stream, short enough that a stall shows within two seconds.
RATE_WINDOW_S = 2.0
#: Seconds of frames the latency percentiles are taken over.
LATENCY_WINDOW_S = 10.0
#: Seconds of POSE messages the downlink loss is estimated from: the share of
#: the POSEs the drone's clock says it sent (one per POSE_PERIOD_S) that did
#: not arrive. On a Crazyflie that is the radio's loss; a simulator whose
#: control loop runs late on a loaded machine also sends fewer.
LOSS_WINDOW_S = 5.0
#: At most this many points of a path go to the browser (a 2-minute flight has
#: 6000 POSEs); the path is thinned evenly, its last point always kept.
MAX_PATH_POINTS = 400
#: The latest events shown.
EVENTS_SHOWN = 12
#: The drone sends POSE every SM_POSE_PERIOD_MS (sm.h): the expected rate the
#: downlink's loss is measured against.
POSE_PERIOD_S = 0.020
#: The planner fields of a PLAN message, as the strip charts name them.
PLAN_SERIES = ("risk", "safety", "v_rep", "v_forward", "yaw_rate")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765


class ViewError(RuntimeError):
    """The view cannot start (a port in use, an address not on this machine)."""


def parse_address(text: str) -> tuple[str, int]:
    """'HOST:PORT', 'HOST' or ':PORT' -> (host, port), defaults 127.0.0.1:8765;
    port 0 takes any free port. ValueError says what is expected."""
    host, sep, port = text.strip().rpartition(":")
    if not sep:
        host, port = port, str(DEFAULT_PORT)
    host = host.strip("[]") or DEFAULT_HOST
    if not port.isdigit() or not 0 <= int(port) <= 65535 or any(c.isspace() for c in host):
        raise ValueError(f"--view {text!r} is not HOST:PORT (e.g. 127.0.0.1:8765)")
    return host, int(port)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


CLASS_NAMES = {c.value: c.name.lower() for c in ObstacleClass if c != ObstacleClass.NONE}


@dataclass(frozen=True)
class DroneInfo:
    """What the view knows of a drone before it flies."""

    drone_id: int
    label: str
    planner: str = "unknown"  # "guard", "paper" or "unknown" (a replay without it)
    # The paper planner's box inflation, px: the inflated box and the critical
    # window are drawn with it; None where the planner does not inflate in
    # pixels (the guard inflates in metres) or it is not known.
    margin_px: float | None = None
    waypoints: tuple[tuple[float, float], ...] = ()
    start: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class SeenFrame:
    """A frame the detector saw, and all its boxes (the DETECTION carries one)."""

    t: float  # OCU monotonic clock, s: inference done
    width: int
    height: int
    boxes: tuple[BoxDetection, ...]
    gray: np.ndarray | None = None  # (H, W) uint8, live only
    jpeg: bytes | None = None  # replay: the recorded file's bytes


@dataclass
class DroneRecords:
    """One drone's records up to the time shown, oldest first."""

    frames: Sequence[FrameRecord] = ()
    poses: Sequence[PoseRecord] = ()
    plans: Sequence[PlanRecord] = ()
    events: Sequence[tuple[float, EventRecord]] = ()  # (monotonic s, record)
    truth: Sequence[tuple[float, float, float]] = ()  # (monotonic s, x m, y m), sim only
    obstacles: Sequence[Sequence[tuple[float, float]]] | None = None  # corners, sim only
    # The latest processed frame and the record of its DETECTION.
    frame: tuple[SeenFrame, FrameRecord] | None = None
    live: dict[str, Any] = field(default_factory=dict)  # live-only counters


def _r(value: float | None, digits: int = 3) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return round(float(value), digits)


def thin(points: Sequence[Any], limit: int = MAX_PATH_POINTS) -> list[Any]:
    """At most ``limit`` points spread evenly over ``points``, the last kept."""
    n = len(points)
    if n <= limit:
        return list(points)
    step = n / (limit - 1)
    return [points[int(i * step)] for i in range(limit - 1)] + [points[-1]]


def box_dict(box: BoxDetection | Any) -> dict[str, Any]:
    return {
        "class_id": int(box.class_id),
        "class": CLASS_NAMES.get(int(box.class_id), str(box.class_id)),
        "score": _r(box.score),
        "xm": _r(box.xm, 1),
        "ym": _r(box.ym, 1),
        "xM": _r(box.xM, 1),
        "yM": _r(box.yM, 1),
    }


def frame_dict(
    seen: SeenFrame,
    record: FrameRecord,
    info: DroneInfo,
    threshold: float,
    jpeg: bytes | None,
) -> dict[str, Any]:
    """The frame panel: image, candidates above threshold, the chosen box and,
    for a planner that inflates in pixels, the inflated box and the critical
    window (the 2 x margin band about the image's centre)."""
    chosen = record.detection
    inflated = window = None
    if info.margin_px is not None:
        m = info.margin_px
        window = {"x0": _r(seen.width / 2 - m, 1), "x1": _r(seen.width / 2 + m, 1)}
        if chosen is not None:
            inflated = {
                "xm": _r(chosen.xm - m, 1),
                "ym": _r(chosen.ym, 1),
                "xM": _r(chosen.xM + m, 1),
                "yM": _r(chosen.yM, 1),
            }
    return {
        "seq": record.seq,
        "t": _r(record.arrival),
        "width": seen.width,
        "height": seen.height,
        "jpeg": base64.b64encode(jpeg).decode("ascii") if jpeg else None,
        "threshold": threshold,
        "candidates": [box_dict(b) for b in seen.boxes if b.score > threshold],
        "chosen": box_dict(chosen) if chosen is not None else None,
        "inflated": inflated,
        "window": window,
        "margin_px": info.margin_px,
    }


def _since(records: Sequence[Any], t0: float, key: str) -> list[Any]:
    """The records whose ``key`` time is >= t0 (records sorted by that time)."""
    out = []
    for r in reversed(records):
        v = getattr(r, key)
        if v is None:
            continue
        if v < t0:
            break
        out.append(r)
    out.reverse()
    return out


def link_health(records: DroneRecords, now: float) -> dict[str, Any]:
    """Frame rates, latencies, radio loss and the age of the last POSE."""
    window = _since(records.frames, now - max(RATE_WINDOW_S, LATENCY_WINDOW_S), "arrival")
    recent = [f for f in window if f.arrival >= now - RATE_WINDOW_S]
    c2s = [f.sent - f.capture for f in window if f.sent is not None and f.capture is not None]
    a2s = [f.sent - f.arrival for f in window if f.sent is not None]

    def pct(values: list[float], q: float) -> float | None:
        return _r(percentile(values, q) * 1000.0, 2) if values else None

    poses = _since(records.poses, now - LOSS_WINDOW_S, "arrival")
    loss = None
    if len(poses) >= 10:
        span_s = (poses[-1].time_ms - poses[0].time_ms) / 1000.0
        expected = span_s / POSE_PERIOD_S + 1
        if expected > 0:
            loss = _r(max(0.0, 1.0 - len(poses) / expected), 3)
    last_pose = records.poses[-1].arrival if records.poses else None
    out: dict[str, Any] = {
        "fps_received": _r(len(recent) / RATE_WINDOW_S, 1),
        "fps_processed": _r(sum(f.infer_done is not None for f in recent) / RATE_WINDOW_S, 1),
        "fps_dropped": _r(sum(f.dropped for f in recent) / RATE_WINDOW_S, 1),
        "capture_to_send_p50_ms": pct(c2s, 50),
        "capture_to_send_p99_ms": pct(c2s, 99),
        "arrival_to_send_p50_ms": pct(a2s, 50),
        "arrival_to_send_p99_ms": pct(a2s, 99),
        "downlink_loss": loss,
        "since_pose_s": _r(now - last_pose, 2) if last_pose is not None else None,
        # Only known live (the deck client's and radio's counters): None in a replay.
        "deck_reconnects": None,
        "uplink_rejected": None,
        "radio_send_errors": None,
    }
    out.update(records.live)
    return out


def _state(events: Sequence[tuple[float, EventRecord]]) -> tuple[str | None, int | None]:
    state = waypoint = None
    for _, e in reversed(events):
        if state is None and e.kind == "state":
            state = e.message
        if waypoint is None and "waypoint_index" in e.data:
            waypoint = int(e.data["waypoint_index"])
        if state is not None and waypoint is not None:
            break
    return state, waypoint


def drone_snapshot(
    info: DroneInfo,
    records: DroneRecords,
    now: float,
    *,
    threshold: float,
    jpeg: bytes | None = None,
) -> dict[str, Any]:
    """One drone's panel at time ``now`` (OCU monotonic s), from its records
    up to then. ``jpeg``: the encoded image of ``records.frame``, if any."""
    state, waypoint = _state(records.events)
    plans = _since(records.plans, now - SERIES_WINDOW_S, "arrival")
    series: dict[str, Any] = {"t": [_r(p.arrival - now, 3) for p in plans]}
    for name in PLAN_SERIES:
        series[name] = [_r(getattr(p, name), 4) for p in plans]
    pose = records.poses[-1] if records.poses else None
    top = {
        "waypoints": [list(w) for w in info.waypoints],
        "start": list(info.start),
        "path": [[_r(p.x), _r(p.y)] for p in thin(records.poses)],
        "pose": (
            {"x": _r(pose.x), "y": _r(pose.y), "z": _r(pose.z), "yaw_deg": _r(pose.yaw_deg, 1)}
            if pose
            else None
        ),
        "truth": [[_r(x), _r(y)] for _, x, y in thin(records.truth)] if records.truth else None,
        "obstacles": (
            [[[_r(x), _r(y)] for x, y in corners] for corners in records.obstacles]
            if records.obstacles is not None
            else None
        ),
    }
    events = [
        {"t": _r(t - now, 2), "kind": e.kind, "message": e.message}
        for t, e in list(records.events)[-EVENTS_SHOWN:]
    ]
    frame = None
    if records.frame is not None:
        seen, record = records.frame
        frame = frame_dict(seen, record, info, threshold, jpeg)
    return {
        "id": info.drone_id,
        "label": info.label,
        "planner": info.planner,
        "state": state,
        "waypoint_index": waypoint,
        "events": events,
        "series": series,
        # Where no PLAN came (a drone whose firmware does not send it), the
        # page says so instead of drawing empty charts.
        "plan_available": bool(records.plans),
        "top": top,
        "link": link_health(records, now),
        "frame": frame,
    }


def encode_jpeg(gray: np.ndarray, quality: int = 80) -> bytes:
    """A greyscale frame as JPEG bytes (for the browser and for recording)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", gray, [int(cv2.IMWRITE_JPEG_QUALITY), quality])
    if not ok:
        raise ValueError("the frame does not encode as JPEG")
    return buf.tobytes()
