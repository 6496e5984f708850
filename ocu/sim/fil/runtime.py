"""Firmware in the loop as a `DroneBackend`: the real firmware behind the radio.

`FilBackend` runs the Crazyflie firmware natively (`cf2`, built by
`ocu.sim.fil.build` with the app linked in) on the rigid body of
`ocu.sim.fil.bridge.FilBridge`, so `SimRuntime` (the deck, the renderer, the
checks, `outcome()`) and the OCU fly it exactly as the kinematic drone: cflib's
``udp://`` reaches the firmware's own CRTP stack through the bridge's relay.

What the runtime cannot read from the C directly it reads as the OCU does:
the state machine from the STATE packets the app sends down (`ReportedState`),
observed in the relay. The truth, contacts and clearance come from the rigid
body (`FilDrone`); a collision in the air cuts its thrust, and the drone falls.
FreeRTOS runs on the wall clock, so this backend runs in real time only.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import math
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from ocu.aio import wait_for
from ocu.firmware import Event, Pose, State, StateFlag
from ocu.protocol import ProtocolError, parse_downlink
from ocu.protocol import State as StateMsg
from ocu.sim.drone import (
    DroneParams,
    FootprintLike,
    HistorySample,
    TruthPose,
    room_contains,
    signed_distance,
)
from ocu.sim.fil.bridge import Faults, FilBridge
from ocu.sim.fil.fwlog import FirmwareClient, app_params
from ocu.sim.fil.process import Cf2Process

log = logging.getLogger(__name__)

TICK_S = 0.01  # the runtime's checks run at the app's control rate
HISTORY_EVERY = 10  # ticks between two history samples (as SimDrone's default)
#: A cf2 boot (handshake, gyro calibration, stabilizer loop) normally takes
#: 1-2 s; past this it is restarted (the SITL boot hang, docs/firmware.md).
BOOT_TIMEOUT_S = 8.0
BOOT_ATTEMPTS = 3
#: cflib's connection (TOCs, then the app's params) normally takes 2-3 s.
CONNECT_TIMEOUT_S = 20.0
#: cf2's stabilizer sends the motors about 500 times a second, on the ground
#: too; this long without one, cf2 has hung (the flight cannot go on).
HUNG_S = 2.0


class ReportedState:
    """The onboard state machine as its STATE packets report it (`OnboardLike`)."""

    def __init__(self) -> None:
        self.msg: StateMsg | None = None
        self.state = State.GROUND
        self.last_event = Event.NONE
        self.event_count = 0
        self.flags = StateFlag(0)
        self.packets = 0
        self.malformed = 0

    @property
    def planner_done(self) -> bool:
        return StateFlag.PLAN_DONE in self.flags

    def feed(self, payload: bytes) -> None:
        """One app-channel packet the firmware sent down."""
        try:
            msg = parse_downlink(payload)
        except ProtocolError:
            self.malformed += 1
            return
        self.packets += 1
        if not isinstance(msg, StateMsg):
            return
        self.msg = msg
        self.state = State(msg.state)
        self.flags = StateFlag(msg.flags)
        if msg.event_count != self.event_count:
            self.event_count = msg.event_count
            try:
                self.last_event = Event(msg.event)
            except ValueError:
                self.last_event = Event.NONE


class FilDrone:
    """The rigid body's truth, contacts and history (`DroneLike`)."""

    def __init__(self, bridge: FilBridge, params: DroneParams | None = None) -> None:
        self.bridge = bridge
        self.params = params or DroneParams()
        self.crashed = False
        self.crash_reason: str | None = None
        self.collision: FootprintLike | None = None
        self.distance_flown = 0.0
        self.history: list[HistorySample] = []
        self._last_xy: tuple[float, float] | None = None
        self._ticks = 0
        self._t = 0.0

    def truth(self) -> TruthPose:
        return self.bridge.truth()

    @property
    def yaw_rate(self) -> float:
        return self.bridge.yaw_rate

    @property
    def airborne(self) -> bool:
        return self.bridge.airborne

    def estimate(self) -> Pose:
        return self.bridge.estimate()

    def estimate_error(self) -> float:
        t, e = self.truth(), self.estimate()
        return math.hypot(e.x - t.x, e.y - t.y)

    def sample(self, dt: float) -> None:
        """Per tick: path length and, every HISTORY_EVERY ticks, a history sample."""
        t = self.truth()
        if self._last_xy is not None:
            self.distance_flown += math.dist(self._last_xy, (t.x, t.y))
        self._last_xy = (t.x, t.y)
        self._t += dt
        if self._ticks % HISTORY_EVERY == 0:
            self.history.append(HistorySample(self._t, t, self.estimate()))
        self._ticks += 1

    def collided_with(self, footprints: Iterable[FootprintLike]) -> FootprintLike | None:
        t, r = self.truth(), self.params.collision_radius
        for fp in footprints:
            if signed_distance(t.x, t.y, fp) <= r:
                return fp
        return None

    def clearance(self, footprints: Iterable[FootprintLike]) -> float:
        t, r = self.truth(), self.params.collision_radius
        return min((signed_distance(t.x, t.y, fp) - r for fp in footprints), default=math.inf)

    def check(self, footprints: Sequence[FootprintLike], room: Any = None) -> FootprintLike | None:
        """As `SimDrone.check`; a crash also stops the rotors: the drone falls."""
        hit = self.collided_with(footprints)
        if hit is not None and self.collision is None:
            self.collision = hit
        if not self.crashed and self.airborne:
            t = self.truth()
            if hit is not None:
                self._crash("collision")
            elif not room_contains(room, t.x, t.y):
                self._crash("left the room")
        return hit

    def _crash(self, reason: str) -> None:
        self.crashed = True
        self.crash_reason = reason
        with contextlib.suppress(RuntimeError):
            self.bridge.inject(Faults(motor_gain=(0.0, 0.0, 0.0, 0.0)))


class FilBackend:
    """`cf2` on a `FilBridge`, behind the bridge's cflib port (`DroneBackend`)."""

    description = "the real firmware in the loop"

    def __init__(
        self,
        config: Any,  # ocu.sim.runtime.SimConfig
        cf2: Path,
        run_dir: Path,
        *,
        index: int = 0,
        boot_timeout_s: float = BOOT_TIMEOUT_S,
        boot_attempts: int = BOOT_ATTEMPTS,
        firmware_client: bool = True,
        connect_timeout_s: float = CONNECT_TIMEOUT_S,
    ) -> None:
        """``firmware_client``: connect a cflib client beside the OCU that sets
        the app's params from ``config.planner`` and logs the firmware's
        variables to ``firmware_log.csv`` (ocu.sim.fil.fwlog); it costs the TOC
        download, a second or two after the boot. Without it the app flies its
        default parameters. A cf2 that does not answer that client within
        ``connect_timeout_s`` is booted once more."""
        self.config = config
        self.cf2_path = Path(cf2)
        self.run_dir = Path(run_dir)
        self.boot_timeout_s = boot_timeout_s
        self.boot_attempts = boot_attempts
        self.connect_timeout_s = connect_timeout_s
        self.onboard = ReportedState()
        self.bridge = FilBridge(
            index,
            start=tuple(config.scenario.start),
            drift=config.drone,
            seed=config.seed * 3,
            sim_port=0,
            radio_port=config.radio_port,
            host=config.radio_host,
            on_app_packet=self.onboard.feed,
        )
        self.drone = FilDrone(self.bridge, config.drone)
        self.process: Cf2Process | None = None
        self.boot_starts = 0  # cf2 starts the boots took (1 = no restart)
        self.client: FirmwareClient | None = None
        if firmware_client:
            params = app_params(config.planner_overrides())
            self.client = FirmwareClient("", self.run_dir / "firmware_log.csv", params)
        elif config.planner:
            log.warning("FIL without a firmware client: %s not set on the app", config.planner)

    @property
    def radio_uri(self) -> str:
        return self.bridge.radio_uri

    async def start(self, on_tick: Callable[[], None]) -> asyncio.Task[None]:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        await self.bridge.start()
        self.process = Cf2Process(self.cf2_path, self.bridge.sim_port, self.run_dir)
        try:
            await self._boot()
            if self.client is not None:
                self.client.uri = self.radio_uri
                try:
                    await asyncio.to_thread(self.client.connect, self.connect_timeout_s)
                except ConnectionError as exc:
                    # A booted cf2 that never answers cflib (its socket task
                    # starved the param and log tasks before SITL patch 0004;
                    # docs/firmware.md): one more boot.
                    st = self.bridge.stats()
                    log.warning(
                        "%s (CRTP to cf2 %d, from cf2 %d, worst IMU gap %.3f s, %s); "
                        "restarting cf2",
                        exc,
                        st.to_firmware,
                        st.to_radio,
                        st.worst_gap_s,
                        "hung" if await self.stalled() else "still sending its motors",
                    )
                    await self.process.close()
                    await self._boot()
                    await asyncio.to_thread(self.client.connect, self.connect_timeout_s)
        except BaseException:
            await self.stop()
            raise
        log.info(
            "firmware in the loop: cf2 booted (%d start(s)), radio %s",
            self.boot_starts,
            self.radio_uri,
        )
        return asyncio.get_running_loop().create_task(self._tick(on_tick))

    async def stalled(self, window_s: float = 0.5) -> bool:
        """cf2 sent no motor packet for ``window_s``: its stabilizer, which
        sends them at about 500 Hz from the boot on, has stopped (a hung cf2)."""
        before = self.bridge.motors_received
        await asyncio.sleep(window_s)
        return self.bridge.motors_received == before

    async def _boot(self) -> None:
        assert self.process is not None
        self.bridge.calibrated.clear()
        self.boot_starts += await self.process.start_until_booted(
            timeout=self.boot_timeout_s, attempts=self.boot_attempts
        )
        # The estimator and the app need the sensor stream a moment more.
        await wait_for(self.bridge.calibrated.wait(), self.boot_timeout_s)

    async def _tick(self, on_tick: Callable[[], None]) -> None:
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        last_motors, motors_at = -1, next_t
        while True:
            next_t += TICK_S
            await asyncio.sleep(max(next_t - loop.time(), 0.0))
            if loop.time() - next_t > TICK_S:
                next_t = loop.time()  # fell a whole tick behind: no burst
            if self.process is not None and not self.process.running:
                raise RuntimeError(
                    f"cf2 exited ({self.process.returncode}); see {self.process.log_path}"
                )
            if not self.bridge.running:
                raise RuntimeError(f"the FIL bridge stopped: {self.bridge.error}")
            motors = self.bridge.motors_received
            if motors != last_motors:
                last_motors, motors_at = motors, loop.time()
            elif loop.time() - motors_at > HUNG_S:
                raise RuntimeError(
                    f"cf2 hung: no motor packet for {HUNG_S:.1f} s (its stabilizer "
                    f"stopped); see {self.process.log_path if self.process else 'cf2.log'}"
                )
            self.drone.sample(TICK_S)
            on_tick()

    async def stop(self) -> None:
        if self.client is not None:
            await asyncio.to_thread(self.client.close)
        if self.process is not None:
            await self.process.close()
        self._record_bridge()
        await self.bridge.close()

    def _record_bridge(self) -> None:
        """The bridge's counters in the run folder (bridge.json), and a warning
        where the bridge fell so far behind the wall clock that physics ran
        without the firmware: a flight that failed then failed in the
        simulation, not in the app."""
        if not self.bridge.running:
            return
        stats = self.bridge.stats()
        with contextlib.suppress(OSError):
            self.run_dir.mkdir(parents=True, exist_ok=True)
            (self.run_dir / "bridge.json").write_text(
                json.dumps(dataclasses.asdict(stats), indent=1) + "\n"
            )
        if stats.skipped_steps:
            log.warning(
                "the FIL bridge fell more than its max lag behind the wall clock: %d physics "
                "steps ran without an IMU packet to cf2 (longest gap between two %.3f s)",
                stats.skipped_steps,
                stats.worst_gap_s,
            )


__all__ = ["FilBackend", "FilDrone", "ReportedState"]
