"""A scripted flight of the drone's C, with no sockets: the quick look.

The onboard state machine and planner (the C, through cffi) fly from A to B
around one box obstacle, fed over the real app-channel messages. The world is
deliberately simple: a pinhole camera that sees the obstacle's true box, a
first-order velocity lag and a fixed perception delay. The software-in-the-loop
simulator models all of this faithfully; this demo shows the onboard logic
working end to end in a second.
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from ocu.firmware import Event, PlannerConfig, Pose, Setpoint, SmOutput, State, StateMachine
from ocu.protocol import Command, CommandKind, Detection, ObstacleClass, waypoint_chunks

TICK_MS = 10  # the firmware's control period
FRAME_MS = 120  # ~8 frames/s, as the AI-deck streams
PERCEPTION_DELAY_MS = 330  # capture to detection on the drone, RAW (paper: 326 ms)
IMG_W, IMG_H = 324, 244
FOCAL_PX = 170.0  # HM01B0 with 87 degrees horizontal FOV
DRONE_RADIUS = 0.065  # m, with propellers
VEL_TAU_S = 0.25  # velocity lag of the onboard controller
YAW_TAU_S = 0.1


@dataclass(frozen=True)
class Obstacle:
    """An axis-aligned box on the floor: centre (m), size along x, y, z (m)."""

    cx: float
    cy: float
    sx: float
    sy: float
    sz: float
    obstacle_class: ObstacleClass

    def distance(self, x: float, y: float) -> float:
        dx = max(abs(x - self.cx) - self.sx / 2, 0.0)
        dy = max(abs(y - self.cy) - self.sy / 2, 0.0)
        return math.hypot(dx, dy)

    def corners(self) -> list[tuple[float, float, float]]:
        return [
            (self.cx + sx * self.sx / 2, self.cy + sy * self.sy / 2, z)
            for sx in (-1, 1)
            for sy in (-1, 1)
            for z in (0.0, self.sz)
        ]


# The paper's "large" obstacle: two 0.5 m boxes side by side, 2 m from A.
LARGE = Obstacle(2.0, 0.0, 0.5, 1.0, 0.5, ObstacleClass.LARGE)


def project_box(
    obstacle: Obstacle, x: float, y: float, z: float, yaw_deg: float
) -> tuple[float, float, float, float] | None:
    """The obstacle's box in the image of a forward camera at (x, y, z, yaw)."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    us, vs = [], []
    for px, py, pz in obstacle.corners():
        fwd = c * (px - x) + s * (py - y)
        left = -s * (px - x) + c * (py - y)
        if fwd < 0.05:
            continue  # behind the lens: a crude clip, enough for this demo
        us.append(IMG_W / 2 - FOCAL_PX * left / fwd)
        vs.append(IMG_H / 2 - FOCAL_PX * (pz - z) / fwd)
    if not us:
        return None
    xm, xM = max(min(us), 0.0), min(max(us), float(IMG_W))
    ym, yM = max(min(vs), 0.0), min(max(vs), float(IMG_H))
    if xM - xm < 2 or yM - ym < 2:
        return None
    return xm, ym, xM, yM


@dataclass
class DemoResult:
    reached: bool
    collided: bool
    landed: bool
    time_ms: int  # from start to final waypoint
    path_m: float
    min_clearance_m: float
    events: list[tuple[int, str]] = field(default_factory=list)
    path: list[tuple[float, float]] = field(default_factory=list)


def run(
    target: tuple[float, float] = (4.0, 0.0),
    obstacle: Obstacle = LARGE,
    planner: PlannerConfig | None = None,
    timeout_ms: int = 60_000,
) -> DemoResult:
    sm = StateMachine(planner=planner)
    now = 0
    x = y = z = yaw = 0.0
    vx = wz = 0.0
    seq = 0
    pending: deque[tuple[int, bytes]] = deque()  # detections in flight
    events: list[tuple[int, str]] = []
    path: list[tuple[float, float]] = [(0.0, 0.0)]
    last_event_count = sm.event_count
    start_ms = final_ms = None
    collided = False
    min_clear = math.inf
    frame = 0

    def command(kind: CommandKind) -> None:
        nonlocal seq
        seq += 1
        sm.handle_packet(now, Command(seq=seq, command=kind).serialize())

    for chunk in waypoint_chunks(1, [target]):
        sm.handle_packet(now, chunk.serialize())
    command(CommandKind.TAKEOFF)
    out: SmOutput
    while now < timeout_ms:
        now += TICK_MS
        while pending and pending[0][0] <= now:
            sm.handle_packet(now, pending.popleft()[1])
        if sm.state == State.READY and now % FRAME_MS == 0:
            box = project_box(obstacle, x, y, z, yaw)
            frame += 1
            if box is None:
                det = Detection.none(frame, now, IMG_W, IMG_H)
            else:
                det = Detection(frame, now, obstacle.obstacle_class, 0.9, *box, IMG_W, IMG_H)
            pending.append((now + PERCEPTION_DELAY_MS, det.serialize()))
        out = sm.step(now, Pose(x, y, z, yaw))
        if sm.event_count != last_event_count:
            last_event_count = sm.event_count
            events.append((now, sm.last_event.name))
            if sm.last_event == Event.HOVERING:
                command(CommandKind.START)
                start_ms = now
            elif sm.last_event == Event.FINAL_REACHED:
                final_ms = now
                command(CommandKind.STOP)
            elif sm.last_event == Event.LANDED:
                break
        dt = TICK_MS / 1000
        if out.setpoint == Setpoint.VELOCITY:
            vx += (out.vx - vx) * dt / VEL_TAU_S
            wz += (out.yaw_rate - wz) * dt / YAW_TAU_S
        elif out.setpoint in (Setpoint.HOLD, Setpoint.CLIMB, Setpoint.LAND):
            vx, wz = vx * (1 - dt / VEL_TAU_S), 0.0
            x += (out.x - x) * dt / VEL_TAU_S
            y += (out.y - y) * dt / VEL_TAU_S
            z = out.z
        yaw += wz * dt
        x += vx * math.cos(math.radians(yaw)) * dt
        y += vx * math.sin(math.radians(yaw)) * dt
        if math.dist(path[-1], (x, y)) > 0.01:
            path.append((x, y))
        clearance = obstacle.distance(x, y) - DRONE_RADIUS
        min_clear = min(min_clear, clearance)
        collided |= clearance <= 0
    length = sum(math.dist(a, b) for a, b in itertools.pairwise(path))
    return DemoResult(
        reached=final_ms is not None,
        collided=collided,
        landed=sm.state == State.GROUND and any(e == "LANDED" for _, e in events),
        time_ms=(final_ms - start_ms) if final_ms and start_ms else 0,
        path_m=length,
        min_clearance_m=min_clear,
        events=events,
        path=path,
    )


def plot(result: DemoResult, obstacle: Obstacle, target: tuple[float, float], out: Path) -> Path:
    """A top view of the path, like the paper's figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    fig, ax = plt.subplots(figsize=(7, 3.5))
    xs, ys = zip(*result.path, strict=True)
    ax.plot(xs, ys, label="path")
    ax.add_patch(
        Rectangle(
            (obstacle.cx - obstacle.sx / 2, obstacle.cy - obstacle.sy / 2),
            obstacle.sx,
            obstacle.sy,
            color="tab:brown",
            alpha=0.6,
            label=f"obstacle ({obstacle.obstacle_class.name.lower()})",
        )
    )
    ax.plot([0], [0], "ko")
    ax.plot([target[0]], [target[1]], "g*", markersize=12, label="B")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Scripted flight of the onboard C, top view")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
