"""Lockstep simulation: the whole loop on a simulated clock, no sockets.

The same C (state machine and planner), the same simulated drone, camera,
link timing and detector as the real-time simulator, stepped on one thread:
every 10 ms a control tick; at each capture time a frame is rendered from the
true pose, it "arrives" at the OCU after the drawn capture-to-arrival delay,
is detected (latest frame wins, like the OCU's pipeline), and its DETECTION
reaches the drone after the inference time and the radio latency. The OCU's
side of the handshake (plan, takeoff, start, stop) is played as mission
control plays it. A run is deterministic for a given seed and much faster
than real time, which makes sweeps like the paper's experiment possible; the
real-time socket mode stays the integration truth (a test compares the two).
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace

from ocu.cpx import FrameFormat
from ocu.detector import Detector
from ocu.firmware import Event, PlannerConfig, PlannerMode, State, StateMachine
from ocu.onboard import TICK_MS, OnboardApp
from ocu.pipeline import SCORE_THRESHOLD, frame_age_ms, selection_for, to_message
from ocu.protocol import Command, CommandKind, waypoint_chunks
from ocu.sim.camera import Camera, CameraConfig, CameraPose, Render
from ocu.sim.drone import DroneParams, SimDrone
from ocu.sim.oracle import PERFECT, OracleDetector, OracleErrors
from ocu.sim.timing import FrameSchedule, LinkTiming
from ocu.sim.world import Scenario, with_known_map

#: Radio latency OCU -> drone (Crazyradio round trips are ~1-2 ms each way;
#: cflib queues add some): the default for lockstep runs.
UPLINK_LATENCY_S = 0.004
#: The OCU reacts to a STATE within a downlink and one command period.
OCU_REACTION_S = 0.05


@dataclass(frozen=True)
class RunConfig:
    """One simulated flight."""

    scenario: Scenario
    k_vel: float = 1.5
    planner: tuple[tuple[str, float], ...] = ()  # other PlannerConfig overrides
    fmt: FrameFormat = FrameFormat.RAW
    seed: int = 0
    timing: LinkTiming | None = None  # None: the paper's timing for fmt
    inference_s: float = 0.010  # detector time per frame on the OCU
    uplink_latency_s: float = UPLINK_LATENCY_S
    oracle: OracleErrors = PERFECT  # used when no detector is given
    drone: DroneParams = field(default_factory=DroneParams)
    camera: CameraConfig = field(default_factory=CameraConfig)
    max_time_s: float = 60.0
    # A deck outage of this long (s), from the first tick the planner finds an
    # obstacle critical (risk > 0): the worst moment to lose the camera.
    outage_s: float = 0.0
    # The guard keeps to the room and off its furniture (ocu.sim.world.
    # with_known_map) unless the planner overrides set their own, or these are
    # False: fence False flies with neither, keepouts False without the
    # furniture's keep-outs.
    fence: bool = True
    keepouts: bool = True

    def link_timing(self) -> LinkTiming:
        return self.timing or LinkTiming.for_format(self.fmt)


@dataclass
class Outcome:
    """What happened in one flight (truth, not the drone's estimate)."""

    reached: bool  # the drone's planner reported the final waypoint
    landed: bool
    collided: bool  # touched an obstacle or the room's furniture
    crashed: bool
    # The paper's criterion: the drone reached B (its planner's own test: the
    # onboard estimate within 0.10 m) and landed, without touching anything.
    # Its estimate drifts, so the true landing point can be further off
    # (final_error_m), as the paper's figures show.
    success: bool
    completion_ms: int  # start command to the final waypoint (0: not reached)
    path_m: float  # true horizontal path length, start to landing
    final_error_m: float  # true distance to the last waypoint at the end
    min_clearance_m: float
    frames: int = 0
    detections_sent: int = 0
    collision_with: int | None = None  # obstacle id (None: furniture, or no contact)
    truth_path: list[tuple[float, float]] = field(default_factory=list)
    estimate_path: list[tuple[float, float]] = field(default_factory=list)
    events: list[tuple[int, str]] = field(default_factory=list)
    sim_s: float = 0.0  # simulated time flown
    wall_s: float = 0.0


def run_lockstep(
    cfg: RunConfig,
    detector: Detector | None = None,
    progress: Callable[[float], None] | None = None,
    on_frame: Callable[[Render], None] | None = None,
) -> Outcome:
    """Flies cfg.scenario once on the simulated clock; on_frame sees every
    rendered frame (image and truth boxes), e.g. to record a flight data set."""
    import time

    wall0 = time.perf_counter()
    sc = cfg.scenario
    overrides = (
        with_known_map(cfg.planner, sc, keepouts=cfg.keepouts) if cfg.fence else dict(cfg.planner)
    )
    planner = PlannerConfig.default().replace(k_vel=cfg.k_vel, **overrides)
    sm = StateMachine(planner=planner)
    select = selection_for(PlannerMode(planner.mode))
    drone = SimDrone(cfg.drone, start=sc.start, seed=cfg.seed)
    app = OnboardApp(sm, drone)
    camera = Camera(cfg.camera, sc, seed=cfg.seed)
    oracle = OracleDetector(errors=cfg.oracle, seed=cfg.seed)
    footprints = sc.footprints()  # what clearance is measured to
    # The clutter by the walls is no obstacle of the experiment, but touching
    # it is a crash, as in the real-time simulator (ocu.sim.runtime).
    solids = footprints + sc.distractor_footprints()
    schedule = FrameSchedule(cfg.link_timing(), seed=cfg.seed)

    # Timed deliveries to the drone: (time_ms, order, packet).
    inbox: list[tuple[float, int, bytes]] = []
    order = 0

    def deliver(t_s: float, packet: bytes) -> None:
        nonlocal order
        order += 1
        heapq.heappush(inbox, (t_s * 1000.0, order, packet))

    seq = 0

    def command(t_s: float, kind: CommandKind) -> None:
        nonlocal seq
        seq += 1
        deliver(t_s + cfg.uplink_latency_s, Command(seq=seq, command=kind).serialize())

    for chunk in waypoint_chunks(1, sc.waypoints):
        deliver(cfg.uplink_latency_s, chunk.serialize())
    command(0.02, CommandKind.TAKEOFF)

    next_frame = next(schedule)
    outage: tuple[float, float] | None = None  # (start, end) s, once it happened
    dropped = 0
    detector_free_s = 0.0  # when the OCU's detector finishes its current frame
    frames = sent = 0
    events: list[tuple[int, str]] = []
    seen_events = sm.event_count
    start_ms = final_ms = None
    landed = False
    min_clear = math.inf
    now_ms = 0
    w, h = cfg.camera.width, cfg.camera.height

    while now_ms < cfg.max_time_s * 1000:
        now_ms += TICK_MS
        now_s = now_ms / 1000
        # Frames captured up to now, rendered from the truth at capture time.
        # Detection starts when the frame has arrived and the detector is free;
        # with inference far shorter than the frame interval no frame waits
        # for a busy detector, so latest-frame-wins never has to drop one.
        while next_frame.capture_s <= now_s:
            t = drone.truth()
            rendered = camera.render(
                CameraPose(t.x, t.y, t.z, t.yaw_deg, t.pitch_deg, t.roll_deg),
                yaw_rate_dps=drone.yaw_rate,
            )
            frames += 1
            if on_frame is not None:
                on_frame(rendered)
            if outage is not None and outage[0] <= next_frame.capture_s < outage[1]:
                dropped += 1  # the deck stalled: this frame never reaches the OCU
                next_frame = next(schedule)
                continue
            if detector is None:
                dets = oracle.from_truth(rendered.boxes, w, h)
            else:
                dets = detector.detect(rendered.image)
            detector_free_s = max(next_frame.arrival_s, detector_free_s) + cfg.inference_s
            # The OCU's estimate of the frame's age, as the pipeline makes it
            # (the nominal delay of this stream, not the one drawn).
            since = detector_free_s - next_frame.arrival_s
            age_ms = frame_age_ms(since, cfg.link_timing().delay_mean_s)
            msg = to_message(select(dets, SCORE_THRESHOLD), frames, 0, w, h, age_ms)
            deliver(detector_free_s + cfg.uplink_latency_s, msg.serialize())
            sent += 1
            next_frame = next(schedule)
        while inbox and inbox[0][0] <= now_ms:
            _, _, packet = heapq.heappop(inbox)
            app.handle_packet(now_ms, packet)
        app.tick(now_ms)
        if cfg.outage_s > 0 and outage is None and app.last is not None and app.last.plan.risk > 0:
            outage = (now_s, now_s + cfg.outage_s)
            events.append((now_ms, "DECK_OUTAGE"))
        drone.check(solids, sc.room)
        min_clear = min(min_clear, drone.clearance(footprints))
        if sm.event_count != seen_events:
            seen_events = sm.event_count
            event = sm.last_event
            events.append((now_ms, event.name))
            react = now_s + OCU_REACTION_S
            if event == Event.HOVERING and start_ms is None:
                command(react, CommandKind.START)
                start_ms = now_ms
            elif event == Event.FINAL_REACHED:
                final_ms = now_ms
                command(react, CommandKind.STOP)
            elif event == Event.LANDED:
                landed = True
                break
        if drone.crashed and not drone.airborne:
            break
        if progress is not None:
            progress(now_s)

    truth = drone.truth()
    bx, by = sc.waypoints[-1]
    final_error = math.hypot(truth.x - bx, truth.y - by)
    collided = drone.collision is not None
    truth_path = [(s.truth.x, s.truth.y) for s in drone.history]
    path = sum(math.dist(a, b) for a, b in itertools.pairwise(truth_path))
    return Outcome(
        reached=final_ms is not None,
        landed=landed and sm.state == State.GROUND,
        collided=collided,
        crashed=drone.crashed,
        success=final_ms is not None and landed and not collided,
        completion_ms=(final_ms - start_ms) if final_ms and start_ms else 0,
        path_m=path,
        final_error_m=final_error,
        min_clearance_m=min_clear,
        frames=frames,
        detections_sent=sent,
        collision_with=getattr(drone.collision, "obstacle_id", None),
        truth_path=truth_path,
        estimate_path=[(s.estimate.x, s.estimate.y) for s in drone.history],
        events=events,
        sim_s=now_ms / 1000,
        wall_s=time.perf_counter() - wall0,
    )


def with_seed(cfg: RunConfig, seed: int) -> RunConfig:
    return replace(cfg, seed=seed)
