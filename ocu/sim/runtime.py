"""The real-time simulator: one simulated Crazyflie with its AI-deck, on sockets.

What `nanonav sim` runs, and what the demo embeds beside the OCU in one event
loop. Unmodified OCU code reaches it exactly as it reaches the hardware:

- the radio: the drone's C (state machine and planner, `ocu.firmware`) in
  `ocu.onboard.OnboardApp`, served every 10 ms behind a `CrtpUdpPeer` on
  udp://127.0.0.1:19850 (cflib's udp:// driver), with the configured loss and
  latency;
- the camera: a `SimDeck` on 127.0.0.1:5000 (CPX over TCP, one client at a
  time), rendering with `ocu.sim.camera.Camera` from the drone's **true** pose
  (the camera at the drone's height, tilted with its roll and pitch, blurred
  with its yaw rate) at the link's capture times, delivered after the link's
  delay.

The drone side is a `DroneBackend`, one interface for the two depths of
simulation: `KinematicBackend` (the default) runs the drone's C through
`OnboardApp` on a `SimDrone`, in this event loop; `ocu.sim.fil.FilBackend`
runs the real Crazyflie firmware (`cf2`, the app linked in) on a rigid body.
The deck, the renderer, the checks and `outcome()` see only the interface:
the drone's truth (`drone`) and what its state machine reports (`onboard`).
The C sees the drifting estimate, collisions and outcomes use the truth.
Every control tick (the backend's ``on_tick``) runs a fixed list of checks
built at construction: the pose snapshot the camera renders from, contacts with
obstacles and the room, clearance, and the state machine's events. `outcome()` sums a run up.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np

from ocu.cpx import FrameFormat
from ocu.crtp_udp import CrtpUdpPeer, Impairment
from ocu.firmware import Event, PlannerConfig, SmConfig, State, StateMachine
from ocu.onboard import OnboardApp, serve_udp
from ocu.sim.drone import DroneParams, SimDrone, TruthPose
from ocu.sim.simdeck import DEFAULT_JPEG_QUALITY, SimDeck
from ocu.sim.timing import LinkTiming
from ocu.sim.world import with_known_map

log = logging.getLogger(__name__)

DEFAULT_DECK_HOST = "127.0.0.1"
DEFAULT_DECK_PORT = 5000  # the AI-deck's CPX port
DEFAULT_RADIO_HOST = "127.0.0.1"
DEFAULT_RADIO_PORT = 19850  # cflib's udp:// default for simulators
#: How often run() looks at its stop condition: a few control ticks, so a
#: stop on landing or a crash costs nothing and lands within 50 ms.
POLL_S = 0.05

# Seeds of the parts, derived from SimConfig.seed so that one number
# reproduces a run and the parts do not share a random stream.
_DRONE_SEED, _DECK_SEED, _CAMERA_SEED = 0, 1, 2


class ScenarioLike(Protocol):
    """What the runtime needs of `ocu.sim.world.Scenario`."""

    start: tuple[float, float, float]  # (x m, y m, yaw deg)
    waypoints: Sequence[tuple[float, float]]
    room: Any  # has contains(x, y)

    def footprints(self) -> list[Any]: ...


class CameraLike(Protocol):
    """What the runtime needs of `ocu.sim.camera.Camera`."""

    def render(self, pose: Any, yaw_rate_dps: float) -> Any:
        """An object with ``image`` ((H, W) uint8) and ``boxes``."""
        ...


@dataclass(frozen=True)
class SimConfig:
    """One simulated drone and its world."""

    scenario: ScenarioLike
    fmt: FrameFormat = FrameFormat.RAW  # what the deck streams
    timing: LinkTiming | None = None  # None: the paper's timing for fmt
    uplink: Impairment = field(default_factory=Impairment)  # radio, OCU -> drone
    downlink: Impairment = field(default_factory=Impairment)  # radio, drone -> OCU
    deck_host: str = DEFAULT_DECK_HOST
    deck_port: int = DEFAULT_DECK_PORT  # 0: any free port
    radio_host: str = DEFAULT_RADIO_HOST
    radio_port: int = DEFAULT_RADIO_PORT  # 0: any free port
    seed: int = 0
    # PlannerConfig overrides of planner_config_default, which is the paper mode;
    # the app flies the guard unless told otherwise, so the CLI and the demo
    # always set "mode" (--planner).
    planner: Mapping[str, float] = field(default_factory=dict)
    sm: Mapping[str, float] = field(default_factory=dict)  # SmConfig overrides
    drone: DroneParams = field(default_factory=DroneParams)
    camera: Any = None  # ocu.sim.camera.CameraConfig; None: its defaults
    jpeg_quality: int = DEFAULT_JPEG_QUALITY
    header_lead_s: float = 0.0  # see SimDeck: the image header ahead of the data

    def __post_init__(self) -> None:
        for name in ("deck_port", "radio_port"):
            port = getattr(self, name)
            if not 0 <= port <= 65535:
                raise ValueError(f"SimConfig.{name} must be 0..65535, got {port}")
        if not self.scenario.waypoints:
            raise ValueError("SimConfig.scenario has no waypoints")
        self.planner_config()  # unknown or out-of-range overrides fail here, not mid-run
        self.sm_config()

    def planner_overrides(self) -> dict[str, Any]:
        """``planner`` as the drone gets it: with the room's fence and its
        furniture's keep-outs for the guard (ocu.sim.world.with_known_map)
        unless ``planner`` sets its own."""
        return with_known_map(self.planner, self.scenario)

    def planner_config(self) -> PlannerConfig:
        try:
            cfg = PlannerConfig.default().replace(**self.planner_overrides())
        except TypeError as exc:
            raise ValueError(f"SimConfig.planner: {exc}") from None
        cfg.to_c()  # the C's own bounds check
        return cfg

    def sm_config(self) -> SmConfig:
        try:
            cfg = SmConfig.default().replace(**self.sm)
        except TypeError as exc:
            raise ValueError(f"SimConfig.sm: {exc}") from None
        cfg.to_c()
        return cfg

    def link_timing(self) -> LinkTiming:
        return self.timing if self.timing is not None else LinkTiming.for_format(self.fmt)


@dataclass(frozen=True)
class Collision:
    t_s: float  # s, runtime clock
    obstacle_id: int | None  # None: clutter (a distractor) or an unnamed footprint
    x: float  # m, true position of the drone then
    y: float

    @property
    def what(self) -> str:
        """What was hit, in words."""
        if self.obstacle_id is None:
            return "the room's furniture (not an obstacle)"
        return f"obstacle {self.obstacle_id}"


@dataclass(frozen=True)
class SimOutcome:
    """One run, from the truth (the estimate only where it says so)."""

    collided: bool  # touched an obstacle (in the air or not)
    collision: Collision | None
    crashed: bool  # collided in the air or left the room
    crash_reason: str | None
    reached_final: bool  # the drone's planner reported the final waypoint
    landed: bool  # back on the floor in GROUND after having flown
    final_distance_m: float  # true distance to the last waypoint, now
    path_length_m: float  # true horizontal path length
    completion_s: float | None  # START accepted (READY) to the final waypoint
    min_clearance_m: float  # smallest true gap to an obstacle while airborne
    estimate_error_m: float  # estimate minus truth, horizontal, now
    duration_s: float  # runtime clock now
    events: tuple[tuple[float, str], ...]  # (t s, state-machine event), in order


def default_camera(config: SimConfig) -> CameraLike:
    """`ocu.sim.camera.Camera` for the configured scenario."""
    from ocu.sim.camera import Camera, CameraConfig

    return Camera(
        config.camera if config.camera is not None else CameraConfig(),
        config.scenario,
        seed=config.seed * 3 + _CAMERA_SEED,
    )


class _FallbackCameraPose(NamedTuple):
    """`ocu.sim.camera.CameraPose`'s fields, for stand-in cameras where that
    module is not installed."""

    x: float
    y: float
    z: float
    yaw_deg: float
    pitch_deg: float
    roll_deg: float


def _camera_pose_type() -> Callable[..., Any]:
    try:
        from ocu.sim.camera import CameraPose
    except ModuleNotFoundError as exc:
        if exc.name != "ocu.sim.camera":
            raise
        return _FallbackCameraPose
    return CameraPose


TickCheck = Callable[[float], None]


class OnboardLike(Protocol):
    """The drone's state machine as the runtime follows it: `StateMachine`
    itself (kinematic), or its STATE packets (firmware in the loop)."""

    @property
    def state(self) -> State: ...

    @property
    def planner_done(self) -> bool: ...

    @property
    def event_count(self) -> int: ...

    @property
    def last_event(self) -> Event: ...


class DroneLike(Protocol):
    """The drone's truth and its contacts: `SimDrone`, or the FIL rigid body."""

    crashed: bool
    crash_reason: str | None
    distance_flown: float
    history: list[Any]  # HistorySample

    def truth(self) -> TruthPose: ...

    @property
    def yaw_rate(self) -> float: ...

    @property
    def airborne(self) -> bool: ...

    def estimate_error(self) -> float: ...

    def clearance(self, footprints: Any) -> float: ...

    def check(self, footprints: Sequence[Any], room: Any = None) -> Any: ...


class DroneBackend(Protocol):
    """One simulated drone behind its radio port (see the module docstring)."""

    drone: DroneLike
    onboard: OnboardLike
    description: str  # in words, for plots and summaries

    @property
    def radio_uri(self) -> str: ...

    async def start(self, on_tick: Callable[[], None]) -> asyncio.Task[None]:
        """Binds the radio and starts the drone; returns the task that runs it
        (its failure is the run's), which calls on_tick every control tick."""
        ...

    async def stop(self) -> None: ...


class KinematicBackend:
    """The drone's C (`StateMachine` in `OnboardApp`) on a `SimDrone`, served
    every 10 ms behind a `CrtpUdpPeer`."""

    description = "simulated flight, kinematic drone"

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        self.drone = SimDrone(
            config.drone, config.scenario.start, seed=config.seed * 3 + _DRONE_SEED
        )
        self.sm = StateMachine(config.sm_config(), config.planner_config())
        self.onboard = self.sm
        self.app = OnboardApp(self.sm, self.drone)
        self.peer = CrtpUdpPeer(uplink=config.uplink, downlink=config.downlink)

    @property
    def radio_uri(self) -> str:
        return self.peer.uri

    async def start(self, on_tick: Callable[[], None]) -> asyncio.Task[None]:
        await self.peer.start(self.config.radio_host, self.config.radio_port)
        return asyncio.get_running_loop().create_task(
            serve_udp(self.app, self.peer, on_tick=lambda now_ms, app: on_tick())
        )

    async def stop(self) -> None:
        self.peer.close()
        await self.peer.wait_closed()


class SimRuntime:
    """The simulated drone and deck, in real time (see the module docstring)."""

    def __init__(
        self,
        config: SimConfig,
        camera_factory: Callable[[SimConfig], CameraLike] | None = None,
        backend: DroneBackend | None = None,
    ) -> None:
        self.config = config
        scenario = config.scenario
        self.backend: DroneBackend = backend or KinematicBackend(config)
        self.drone = self.backend.drone
        self.sm = self.backend.onboard
        self.camera = (camera_factory or default_camera)(config)
        self._camera_pose = _camera_pose_type()
        self.obstacles = list(scenario.footprints())  # what clearance is measured to
        distractors = getattr(scenario, "distractor_footprints", None)
        # Clutter by the walls is no obstacle of the experiment, but touching it
        # is still a crash.
        self.solids = self.obstacles + (list(distractors()) if distractors else [])
        self.room = scenario.room
        self.goal = tuple(scenario.waypoints[-1])
        self.deck = SimDeck(
            self._render,
            config.link_timing(),
            config.fmt,
            config.deck_host,
            config.deck_port,
            jpeg_quality=config.jpeg_quality,
            seed=config.seed * 3 + _DECK_SEED,
            clock=self.now,
            header_lead_s=config.header_lead_s,
        )
        self.events: list[tuple[float, Event]] = []
        self.collision: Collision | None = None
        self.min_clearance = math.inf
        self.ticks = 0
        self.ready_at: float | None = None  # s, first tick in READY (START accepted)
        self.final_at: float | None = None  # s, first tick with the plan done
        self.has_flown = False
        self._event_count = self.sm.event_count
        self._latest: tuple[TruthPose, float] = (self.drone.truth(), 0.0)
        self._t0: float | None = None
        self._task: asyncio.Task[None] | None = None
        # The per-tick checks, fixed at construction (crazyflow style).
        self._checks: tuple[TickCheck, ...] = (
            self._snapshot,
            self._contacts,
            self._clearance,
            self._events,
            self._milestones,
        )

    # -- clock and addresses

    def now(self) -> float:
        """Runtime clock, s since start() (0 before)."""
        return 0.0 if self._t0 is None else time.monotonic() - self._t0

    @property
    def t0(self) -> float | None:
        """time.monotonic() at start(): converts the deck's capture times."""
        return self._t0

    @property
    def radio_uri(self) -> str:
        """cflib's URI of the drone (after start())."""
        return self.backend.radio_uri

    @property
    def deck_address(self) -> tuple[str, int]:
        return self.deck.address

    @property
    def running(self) -> bool:
        return self._task is not None and not self._task.done()

    # -- lifecycle

    async def start(self) -> None:
        """Bind the radio and deck ports and start the 10 ms control loop."""
        if self._t0 is not None:
            raise RuntimeError("SimRuntime.start() may be called once")
        self._t0 = time.monotonic()
        self._task = await self.backend.start(self._on_tick)
        try:
            await self.deck.start()
        except BaseException:
            await self.stop()
            raise
        log.info("simulated drone at %s, deck at %s:%d", self.radio_uri, *self.deck_address)

    async def stop(self) -> None:
        """Stop the loop and close both ports; idempotent."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        await self.backend.stop()
        await self.deck.close()

    async def run(self, until: Callable[[SimRuntime], bool] | None = None) -> SimOutcome:
        """Runs until cancelled or until ``until(self)`` holds; then stops.

        Starts first if needed. A failure of the control loop is raised here.
        """
        if self._t0 is None:
            await self.start()
        try:
            while True:
                assert self._task is not None
                if self._task.done():
                    self._task.result()  # raises what killed the loop
                    break
                if until is not None and until(self):
                    break
                await asyncio.sleep(POLL_S)
        finally:
            await self.stop()
        return self.outcome()

    async def __aenter__(self) -> SimRuntime:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # -- stop conditions

    @property
    def finished(self) -> bool:
        """Back on the ground after a flight (landed or fallen)."""
        return self.has_flown and self.sm.state == State.GROUND and not self.drone.airborne

    # -- the camera (runs in the deck's worker thread)

    def _render(self, t: float) -> tuple[np.ndarray, list[Any], TruthPose]:
        truth, yaw_rate = self._latest  # one reference, replaced whole every tick
        pose = self._camera_pose(
            truth.x, truth.y, truth.z, truth.yaw_deg, truth.pitch_deg, truth.roll_deg
        )
        rendered = self.camera.render(pose, yaw_rate)
        return rendered.image, list(rendered.boxes), truth

    # -- per-tick checks

    def _on_tick(self) -> None:
        t = self.now()
        self.ticks += 1
        for check in self._checks:
            check(t)

    def _snapshot(self, t: float) -> None:
        self._latest = (self.drone.truth(), self.drone.yaw_rate)

    def _contacts(self, t: float) -> None:
        hit = self.drone.check(self.solids, self.room)
        if hit is not None and self.collision is None:
            s = self.drone.truth()
            self.collision = Collision(t, getattr(hit, "obstacle_id", None), s.x, s.y)
            log.warning("collision at %.2f s with %s", t, self.collision.what)

    def _clearance(self, t: float) -> None:
        if self.drone.airborne:
            self.has_flown = True
            self.min_clearance = min(self.min_clearance, self.drone.clearance(self.obstacles))

    def _events(self, t: float) -> None:
        # STATE carries the last event only; between two ticks a command's
        # acceptance and a tick's event may both happen, so the count can
        # jump by 2: the milestones below do not rely on seeing every event.
        count = self.sm.event_count
        if count != self._event_count:
            self._event_count = count
            self.events.append((t, self.sm.last_event))

    def _milestones(self, t: float) -> None:
        if self.ready_at is None and self.sm.state == State.READY:
            self.ready_at = t
        if self.final_at is None and self.sm.planner_done:
            self.final_at = t

    # -- results

    def outcome(self) -> SimOutcome:
        d = self.drone
        truth = d.truth()
        completion = (
            self.final_at - self.ready_at
            if self.final_at is not None and self.ready_at is not None
            else None
        )
        return SimOutcome(
            collided=self.collision is not None,
            collision=self.collision,
            crashed=d.crashed,
            crash_reason=d.crash_reason,
            reached_final=self.sm.planner_done,
            landed=self.finished and not d.crashed,
            final_distance_m=math.dist((truth.x, truth.y), self.goal),
            path_length_m=d.distance_flown,
            completion_s=completion,
            min_clearance_m=self.min_clearance,
            estimate_error_m=d.estimate_error(),
            duration_s=self.now(),
            events=tuple((t, e.name.lower()) for t, e in self.events),
        )


__all__ = [
    "DEFAULT_DECK_PORT",
    "DEFAULT_RADIO_PORT",
    "CameraLike",
    "Collision",
    "DroneBackend",
    "DroneLike",
    "KinematicBackend",
    "OnboardLike",
    "ScenarioLike",
    "SimConfig",
    "SimOutcome",
    "SimRuntime",
    "default_camera",
]
