"""Mission control: the OCU's side of the shared state machine (paper Sec. III-A).

The OCU is the master: it uploads the plan, commands takeoff, waits for
hovering, commands start, follows the drone through ready, commands stop at
the final waypoint and waits for ground. Every command is resent every 100 ms
with the same sequence number until the drone's STATE confirms it (the drone
treats resends as one command). Any timeout, error or cancellation (Ctrl-C)
lands the drone: the OCU never leaves a drone flying without a plan.

`DroneLink` is the downlink half: it reads the radio, decodes STATE, POSE and
PLAN, counts malformed packets, and lets coroutines wait for a condition.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from ocu.aio import wait_for
from ocu.firmware import CommandResult, Event, State, StateFlag
from ocu.protocol import (
    Command,
    CommandKind,
    Plan,
    Pose,
    ProtocolError,
    parse_downlink,
    waypoint_chunks,
)
from ocu.protocol import State as StateMsg
from ocu.radio import LinkError, RadioLink
from ocu.telemetry import EventKind, PlanRecord, PoseRecord, RunLog

log = logging.getLogger(__name__)

#: Resend period of an unconfirmed command: the paper's OCU resends until the
#: drone answers; 100 ms is a few radio round trips and well inside the
#: drone's 3 s link timeout.
COMMAND_PERIOD_S = 0.1
#: While nothing is to be confirmed, the last command is resent this often so
#: that the drone's link watchdog sees the OCU alive even without a camera.
KEEPALIVE_PERIOD_S = 0.5
#: A flying drone whose estimate stays this close to the floor this long has
#: crashed, whatever its state machine says (the OCU's own crash check).
FLOOR_Z_M = 0.05
FLOOR_S = 1.0
#: With the live view's controls (``Mission(gated=True)``), how long the
#: mission waits for the operator's takeoff, and then start, before it gives up.
OPERATOR_WAIT_S = 600.0
#: The operator's commands (the live view's buttons): takeoff and start open
#: a gated mission's next phase; stop lands the drone and ends the mission
#: (the protocol's STOP: it has no hover-in-place command); emergency cuts
#: the motors at once, from any state.
OPERATOR_COMMANDS = ("takeoff", "start", "stop", "emergency")


def _takeoff_failed(s: StateMsg) -> bool:
    """The drone gave the takeoff up: its estimator never settled, or its
    supervisor stopped it (tumbled, locked) before it reached the height."""
    return s.event in (Event.PREFLIGHT_FAILED, Event.CRASHED) or bool(s.flags & StateFlag.CRASHED)


class MissionError(RuntimeError):
    """The mission cannot go on (a refusal, a timeout, a lost link)."""


#: Why the process is being stopped, as the CLI's signal handler noted it: a
#: cancellation can lose its message on the way (asyncio.wait_for in Python
#: 3.11 re-raises a CancelledError of its own), and the abort must still say
#: what stopped the mission.
_stop_reason: str | None = None


def note_operator_stop(reason: str) -> None:
    """Records the reason of the stop that is about to cancel the missions."""
    global _stop_reason
    _stop_reason = reason


@dataclass(frozen=True)
class MissionTimeouts:
    """Seconds each phase may take before the mission aborts and lands."""

    confirm: float = 2.0  # a command to be confirmed by STATE
    plan: float = 3.0  # the plan upload
    ready: float = 10.0  # the drone's pre-flight checks pass (CAN_TAKE_OFF)
    takeoff: float = 10.0  # takeoff to hovering
    flight: float = 120.0  # start to the final waypoint
    landing: float = 15.0  # stop to ground


@dataclass
class DroneStatus:
    """What the OCU knows of one drone, from its downlink."""

    state: StateMsg | None = None
    pose: Pose | None = None
    plan: Plan | None = None
    packets: int = 0
    malformed: int = 0
    events: list[tuple[float, Event, int]] = field(default_factory=list)


class DroneLink:
    """Reads one drone's downlink and tracks its status."""

    def __init__(self, link: RadioLink, drone_id: int = 0, runlog: RunLog | None = None) -> None:
        self.link = link
        self.drone_id = drone_id
        self.runlog = runlog
        self.status = DroneStatus()
        self._changed = asyncio.Condition()
        self._task: asyncio.Task[None] | None = None
        self._failure: BaseException | None = None
        self._floor_since: float | None = None  # monotonic, see on_floor_s
        self._abort: str | None = None  # the operator's stop, see abort()

    @property
    def failure(self) -> BaseException | None:
        """The radio fault that ended the downlink, if any."""
        return self._failure

    def abort(self, reason: str) -> None:
        """Ends the wait in progress (and every later one) with MissionError(reason):
        the operator's stop from the live view. The STATE heartbeat (every
        250 ms) wakes the wait."""
        self._abort = self._abort or reason

    @property
    def abort_reason(self) -> str | None:
        return self._abort

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._read())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None

    async def _read(self) -> None:
        try:
            async for packet in self.link:
                await self._handle(packet)
        except LinkError as exc:
            self._failure = exc
            log.error("drone %d: radio link failed: %s", self.drone_id, exc)
            if self.runlog:
                self.runlog.event(EventKind.ERROR, f"radio link failed: {exc}", self.drone_id)
        finally:
            async with self._changed:
                self._changed.notify_all()

    async def _handle(self, packet: bytes) -> None:
        try:
            msg = parse_downlink(packet)
        except ProtocolError as exc:
            self.status.malformed += 1
            if self.status.malformed <= 10 or self.status.malformed % 100 == 0:
                log.warning(
                    "drone %d: malformed downlink packet #%d (%s, %d bytes)",
                    self.drone_id,
                    self.status.malformed,
                    exc,
                    len(packet),
                )
            return
        self.status.packets += 1
        if isinstance(msg, Pose):
            self.status.pose = msg
            self._watch_floor(msg)
            if self.runlog:
                self.runlog.pose(
                    PoseRecord(
                        self.drone_id,
                        msg.time_ms,
                        msg.x,
                        msg.y,
                        msg.z,
                        msg.yaw_deg,
                        time.monotonic(),
                    )
                )
            return
        if isinstance(msg, Plan):
            self.status.plan = msg
            if self.runlog:
                self.runlog.plan(
                    PlanRecord(
                        self.drone_id,
                        msg.time_ms,
                        msg.frame_seq,
                        msg.v_forward,
                        msg.yaw_rate,
                        msg.safety,
                        msg.v_rep,
                        msg.risk,
                        time.monotonic(),
                    )
                )
            return
        self._on_state(msg)
        async with self._changed:
            self._changed.notify_all()

    def _watch_floor(self, pose: Pose) -> None:
        s = self.status.state
        flying = s is not None and s.state in (State.HOVERING, State.READY)
        if flying and pose.z < FLOOR_Z_M:
            if self._floor_since is None:
                self._floor_since = time.monotonic()
        else:
            self._floor_since = None

    def on_floor_s(self) -> float:
        """Seconds the POSE has been at floor level while STATE said flying."""
        return 0.0 if self._floor_since is None else time.monotonic() - self._floor_since

    def _on_state(self, msg: StateMsg) -> None:
        old = self.status.state
        self.status.state = msg
        if old is None or old.state != msg.state:
            name = State(msg.state).name.lower()
            log.info("drone %d: state %s", self.drone_id, name)
            if self.runlog:
                self.runlog.event(EventKind.STATE, name, self.drone_id, state=msg.state)
        if old is None or old.event_count != msg.event_count:
            try:
                event = Event(msg.event)
            except ValueError:
                event = Event.NONE
            self.status.events.append((time.monotonic(), event, msg.waypoint_index))
            if event in (Event.WAYPOINT_REACHED, Event.FINAL_REACHED) or (
                event not in (Event.COMMAND_ACCEPTED, Event.NONE)
            ):
                log.info(
                    "drone %d: %s (waypoint %d/%d)",
                    self.drone_id,
                    event.name.lower(),
                    msg.waypoint_index,
                    msg.waypoint_count,
                )
            if self.runlog:
                self.runlog.event(
                    EventKind.EVENT,
                    event.name.lower(),
                    self.drone_id,
                    waypoint_index=msg.waypoint_index,
                    event_count=msg.event_count,
                    flags=msg.flags,
                )

    async def wait_for(
        self,
        predicate: Callable[[StateMsg], bool],
        timeout: float,
        what: str,
        abortable: bool = True,
    ) -> StateMsg:
        """The first STATE that satisfies predicate; MissionError after timeout,
        or at once after abort() unless not ``abortable`` (the landing)."""

        def ready() -> bool:
            if self._failure is not None or (self._task is not None and self._task.done()):
                return True
            if abortable and self._abort is not None:
                return True
            s = self.status.state
            return s is not None and predicate(s)

        try:
            async with self._changed:
                await wait_for(self._changed.wait_for(ready), timeout)
        except TimeoutError:
            raise MissionError(f"timed out after {timeout:.1f} s waiting for {what}") from None
        if self._failure is not None:
            raise MissionError(f"radio link failed while waiting for {what}") from self._failure
        if self._task is not None and self._task.done():
            raise MissionError(f"radio link closed while waiting for {what}")
        if abortable and self._abort is not None:
            raise MissionError(self._abort)
        assert self.status.state is not None
        return self.status.state


@dataclass
class MissionResult:
    completed: bool  # the final waypoint was reached and the drone landed
    aborted: str | None  # why the mission landed early
    waypoint_events: list[tuple[float, int]] = field(default_factory=list)
    duration_s: float = 0.0  # start command to final waypoint


class Mission:
    """One drone's mission: plan, takeoff, start, follow, stop, ground."""

    def __init__(
        self,
        link: RadioLink,
        waypoints: Sequence[tuple[float, float]],
        *,
        drone: DroneLink | None = None,
        height: float = 0.0,
        timeouts: MissionTimeouts | None = None,
        plan_id: int = 1,
        runlog: RunLog | None = None,
        drone_id: int = 0,
        command_period_s: float = COMMAND_PERIOD_S,
        gated: bool = False,
    ) -> None:
        self.link = link
        self.drone = drone or DroneLink(link, drone_id, runlog)
        self.chunks = waypoint_chunks(plan_id, list(waypoints))  # validates the plan
        self.waypoints = list(waypoints)
        self.plan_id = plan_id
        self.height = height
        self.timeouts = timeouts or MissionTimeouts()
        self.runlog = runlog
        self.drone_id = drone_id
        self.command_period_s = command_period_s
        self._seq = 0
        self._last_command: bytes | None = None
        self._keepalive: asyncio.Task[None] | None = None
        # The operator's takeoff and start wait for their command (the live
        # view's --view-control); without, the mission flies by itself.
        self.gated = gated
        self._operator_go: set[str] = set()
        self._operator_tasks: set[asyncio.Task[None]] = set()

    # -- the operator (the live view's buttons)

    def operator(self, command: str) -> str:
        """Acts on the operator's command (OPERATOR_COMMANDS); returns what it
        did, in words. ValueError for another command. Call on the event loop."""
        if command not in OPERATOR_COMMANDS:
            raise ValueError(f"unknown operator command {command!r}")
        if self.runlog:
            self.runlog.event(EventKind.COMMAND, f"operator {command} (live view)", self.drone_id)
        log.warning("drone %d: operator %s (live view)", self.drone_id, command)
        if command == "emergency":
            task = asyncio.get_running_loop().create_task(self._emergency())
            self._operator_tasks.add(task)
            task.add_done_callback(self._operator_tasks.discard)
            self.drone.abort("operator emergency (live view)")
            return "emergency: motors off"
        if command == "stop":
            self.drone.abort("operator stop (live view)")
            return "stop: the drone lands"
        if not self.gated:
            return f"{command}: ignored, the mission flies by itself (no --view-control)"
        self._operator_go.add(command)
        return f"{command}: go"

    async def _emergency(self) -> None:
        with contextlib.suppress(MissionError):  # obeyed every time: resent until confirmed
            await self._command(CommandKind.EMERGENCY, abortable=False)

    async def _gate(self, command: str) -> None:
        if self.gated:
            await self.drone.wait_for(
                lambda s: command in self._operator_go,
                OPERATOR_WAIT_S,
                f"the operator's {command} (live view)",
            )

    # -- sending

    async def _send(self, packet: bytes) -> None:
        try:
            await self.link.send(packet)
        except LinkError as exc:
            raise MissionError(f"radio send failed: {exc}") from exc

    def _new_command(self, kind: CommandKind, arg: float = 0.0) -> Command:
        self._seq = (self._seq + 1) & 0xFFFF
        cmd = Command(seq=self._seq, command=kind, arg=arg)
        self._last_command = cmd.serialize()
        if self.runlog:
            self.runlog.event(
                EventKind.COMMAND, kind.name.lower(), self.drone_id, seq=self._seq, arg=arg
            )
        log.info("drone %d: command %s (seq %d)", self.drone_id, kind.name.lower(), self._seq)
        return cmd

    async def _command(self, kind: CommandKind, arg: float = 0.0, abortable: bool = True) -> None:
        """Sends a command until STATE confirms it; MissionError if refused."""
        cmd = self._new_command(kind, arg)
        packet = cmd.serialize()

        def answered(s: StateMsg) -> bool:
            return s.last_cmd_seq == cmd.seq and s.last_cmd_result != CommandResult.NONE

        deadline = time.monotonic() + self.timeouts.confirm
        while True:
            await self._send(packet)
            s = self.drone.status.state
            if s is not None and answered(s):
                break
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise MissionError(f"the drone did not confirm {kind.name.lower()}")
            with contextlib.suppress(MissionError):
                await self.drone.wait_for(
                    answered, min(self.command_period_s, remaining), "confirmation", abortable
                )
            if abortable and self.drone.abort_reason is not None:
                raise MissionError(self.drone.abort_reason)
            if self.drone.failure is not None:
                raise MissionError("radio link failed") from self.drone.failure
            s = self.drone.status.state
            if s is not None and answered(s):
                break
        result = CommandResult(s.last_cmd_result)
        if result != CommandResult.ACCEPTED:
            raise MissionError(
                f"the drone refused {kind.name.lower()}: {result.name.lower()} "
                f"(state {State(s.state).name.lower()})"
            )

    async def _wait_can_take_off(self) -> None:
        """A drone just booted (or without a position source, or with a locked
        supervisor) would refuse the takeoff: wait for it, then say why not."""
        try:
            await self.drone.wait_for(
                lambda s: bool(s.flags & StateFlag.CAN_TAKE_OFF),
                self.timeouts.ready,
                "the drone's pre-flight checks",
            )
        except MissionError as exc:
            if "timed out" not in str(exc):
                raise
            raise MissionError(
                f"the drone cannot take off after {self.timeouts.ready:.0f} s: no position "
                "source (Flow deck or external pose), or its supervisor is locked, tumbled "
                "or crashed (the drone's console says which)"
            ) from None

    async def _keep_alive(self) -> None:
        while True:
            await asyncio.sleep(KEEPALIVE_PERIOD_S)
            if self._last_command is not None:
                with contextlib.suppress(LinkError):
                    await self.link.send(self._last_command)

    async def _upload_plan(self) -> None:
        def loaded(s: StateMsg) -> bool:
            return s.plan_id == self.plan_id and s.waypoint_count == len(self.waypoints)

        deadline = time.monotonic() + self.timeouts.plan
        while True:
            for chunk in self.chunks:
                await self._send(chunk.serialize())
            with contextlib.suppress(MissionError):
                await self.drone.wait_for(loaded, self.command_period_s, "the plan")
            if self.drone.abort_reason is not None:
                raise MissionError(self.drone.abort_reason)
            s = self.drone.status.state
            if s is not None and loaded(s):
                break
            if s is not None and s.event == Event.PLAN_REFUSED:
                raise MissionError("the drone refused the plan")
            if s is not None and s.event == Event.PLAN_OUT_OF_AREA:
                raise MissionError(
                    "the drone refused the plan: a waypoint is beyond its flight area"
                )
            if time.monotonic() > deadline:
                raise MissionError("the drone did not confirm the plan")
        if self.runlog:
            self.runlog.event(
                EventKind.EVENT, "plan uploaded", self.drone_id, waypoints=self.waypoints
            )

    # -- the mission

    async def run(self) -> MissionResult:
        """Flies the mission; on any failure or cancellation the drone lands."""
        self.drone.start()
        self._keepalive = asyncio.get_running_loop().create_task(self._keep_alive())
        result = MissionResult(completed=False, aborted=None)
        try:
            await self.drone.wait_for(lambda s: True, self.timeouts.confirm, "the drone's STATE")
            s = self.drone.status.state
            assert s is not None
            if s.state != State.GROUND or StateFlag.AIRBORNE in StateFlag(s.flags):
                raise MissionError(
                    f"the drone is not on the ground (state {State(s.state).name.lower()})"
                )
            await self._upload_plan()
            await self._wait_can_take_off()
            await self._gate("takeoff")
            await self._command(CommandKind.TAKEOFF, self.height)
            s = await self.drone.wait_for(
                lambda s: s.state == State.HOVERING or _takeoff_failed(s),
                self.timeouts.takeoff,
                "hovering",
            )
            if s.state != State.HOVERING:
                raise MissionError(f"the takeoff failed: {Event(s.event).name.lower()}")
            await self._gate("start")
            await self._command(CommandKind.START)
            started = time.monotonic()
            await self.drone.wait_for(
                lambda s: s.state == State.READY, self.timeouts.confirm, "ready"
            )
            await self.drone.wait_for(
                lambda s: (
                    bool(s.flags & StateFlag.PLAN_DONE)
                    or s.state != State.READY
                    or self.drone.on_floor_s() >= FLOOR_S
                ),
                self.timeouts.flight,
                "the final waypoint",
            )
            s = self.drone.status.state
            if self.drone.on_floor_s() >= FLOOR_S:
                raise MissionError(
                    f"the drone crashed: on the floor (z < {FLOOR_Z_M} m) for "
                    f"{self.drone.on_floor_s():.1f} s while {State(s.state).name.lower()}"
                )
            if s.flags & StateFlag.CRASHED:
                raise MissionError("the drone crashed (its supervisor stopped the motors)")
            if not (s.flags & StateFlag.PLAN_DONE):
                raise MissionError(f"the drone left ready (state {State(s.state).name.lower()})")
            result.duration_s = time.monotonic() - started
            await self._command(CommandKind.STOP)
            await self.drone.wait_for(
                lambda s: s.state == State.GROUND, self.timeouts.landing, "ground"
            )
            result.completed = True
        except BaseException as exc:  # Ctrl-C (CancelledError) included: land first
            # A cancellation is the operator's stop (Ctrl-C, SIGTERM: its
            # message says which), not a fault of the drone or the OCU.
            stopped = isinstance(exc, asyncio.CancelledError)
            result.aborted = str(exc) or (stopped and _stop_reason) or type(exc).__name__
            log.log(
                logging.WARNING if stopped else logging.ERROR,
                "drone %d: mission aborted: %s; landing",
                self.drone_id,
                result.aborted,
            )
            if self.runlog:
                self.runlog.event(
                    EventKind.EVENT if stopped else EventKind.ERROR,
                    f"mission aborted: {result.aborted}",
                    self.drone_id,
                )
            await asyncio.shield(self.land())
            if not isinstance(exc, MissionError):
                raise
        finally:
            if self._keepalive is not None:
                self._keepalive.cancel()
        result.waypoint_events = [
            (t, wp)
            for t, e, wp in self.drone.status.events
            if e in (Event.WAYPOINT_REACHED, Event.FINAL_REACHED)
        ]
        return result

    async def land(self) -> bool:
        """Brings the drone down: stop until it lands; True once on the ground.

        Never raises: it is the last thing the OCU does for a drone. If the
        link is gone the drone's own watchdog lands it within 3 s.
        """
        try:
            s = self.drone.status.state
            if s is None or (s.state == State.GROUND and not s.flags & StateFlag.AIRBORNE):
                return True
            if s.state != State.STOPPING:
                with contextlib.suppress(MissionError):
                    await self._command(CommandKind.STOP, abortable=False)
            await self.drone.wait_for(
                lambda s: s.state == State.GROUND, self.timeouts.landing, "ground", False
            )
            return True
        except Exception as exc:
            log.error(
                "drone %d: could not confirm the landing (%s); its link watchdog lands it",
                self.drone_id,
                exc,
            )
            return False
