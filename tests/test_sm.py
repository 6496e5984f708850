"""The drone's C state machine (through cffi): transitions, refusals,
idempotent commands, plan upload and failsafe timings."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ocu._firmware import ffi, lib
from ocu.firmware import (
    Check,
    CommandResult,
    Event,
    PlannerConfig,
    PlannerMode,
    Pose,
    Setpoint,
    SmConfig,
    SmOutput,
    State,
    StateFlag,
    StateMachine,
)
from ocu.protocol import (
    Command,
    CommandKind,
    Detection,
    ObstacleClass,
    Waypoints,
    waypoint_chunks,
)
from ocu.protocol import State as StateMsg

pytestmark = pytest.mark.unit

TICK_MS = 10


class Drone:
    """The state machine on an ideal airframe: the estimate follows position
    setpoints at once and integrates velocity setpoints (enough to test logic)."""

    def __init__(self, sm: StateMachine | None = None) -> None:
        self.sm = sm or StateMachine()
        self.now = 0
        self.pose = Pose(0.0, 0.0, 0.0, 0.0)
        self.seq = 0
        self.freeze_z = False
        self.last: SmOutput = self.sm.step(self.now, self.pose)

    def send(self, data: bytes) -> int:
        return self.sm.handle_packet(self.now, data)

    def command(self, kind: CommandKind, arg: float = 0.0, seq: int | None = None) -> int:
        if seq is None:
            self.seq += 1
            seq = self.seq
        return self.send(Command(seq=seq, command=kind, arg=arg).serialize())

    def detect_none(self, frame: int = 0) -> int:
        return self.send(Detection.none(frame, self.now, 324, 244).serialize())

    def upload(self, points: list[tuple[float, float]], plan_id: int = 1) -> None:
        for chunk in waypoint_chunks(plan_id, points):
            assert self.send(chunk.serialize()) == 0

    def tick(self, n: int = 1, perceive: bool = False) -> SmOutput:
        for _ in range(n):
            self.now += TICK_MS
            if perceive:
                self.detect_none(self.now)
            out = self.sm.step(self.now, self.pose)
            self._fly(out)
            self.last = out
        return self.last

    def _fly(self, out: SmOutput) -> None:
        dt = TICK_MS / 1000
        p = self.pose
        if out.setpoint in (Setpoint.CLIMB, Setpoint.HOLD, Setpoint.LAND):
            z = p.z if self.freeze_z else out.z
            self.pose = Pose(out.x, out.y, z, out.yaw_deg)
        elif out.setpoint == Setpoint.VELOCITY:
            yaw = p.yaw_deg + out.yaw_rate * dt
            rad = math.radians(p.yaw_deg)
            self.pose = Pose(
                p.x + out.vx * math.cos(rad) * dt,
                p.y + out.vx * math.sin(rad) * dt,
                out.z,
                yaw,
            )

    def until(self, predicate, limit_ms: int = 20_000, perceive: bool = False) -> SmOutput:
        start = self.now
        while not predicate(self):
            assert self.now - start < limit_ms, "condition never reached"
            self.tick(perceive=perceive)
        return self.last

    def state_msg(self) -> StateMsg:
        return StateMsg.parse(self.sm.state_packet(self.now))


def hovering_drone() -> Drone:
    d = Drone()
    assert d.command(CommandKind.TAKEOFF) == 0
    d.until(lambda d: d.sm.state == State.HOVERING)
    d.tick(5)  # settle at the height
    return d


def ready_drone(points=((4.0, 0.0),)) -> Drone:
    d = hovering_drone()
    d.upload(list(points))
    assert d.command(CommandKind.START) == 0
    d.tick()
    assert d.sm.state == State.READY
    return d


def test_boot_is_ground_and_leaves_the_commander_alone():
    d = Drone()
    assert d.sm.state == State.GROUND
    assert d.last.setpoint == Setpoint.NONE
    assert d.last.send_state  # the boot state is announced


def test_state_fits_the_targets_ram_budget():
    from tests.test_firmware_build import STATE_BUDGET

    assert ffi.sizeof("sm_t") <= STATE_BUDGET


def test_takeoff_climbs_then_hovers_at_the_nominal_height():
    d = Drone()
    assert d.command(CommandKind.TAKEOFF) == 0
    assert d.sm.last_command[1] == CommandResult.ACCEPTED
    out = d.tick()  # the pre-flight tick: the estimator is reset first
    assert out.reset_estimator and out.setpoint == Setpoint.NONE
    assert StateFlag.PREFLIGHT in StateFlag(d.state_msg().flags)
    assert not d.sm.climbing
    out = d.tick()
    assert d.sm.state == State.GROUND and d.sm.climbing
    assert not out.reset_estimator
    assert out.setpoint == Setpoint.CLIMB
    assert out.z == 0.0  # the ramp starts at the estimated height
    out = d.tick()
    assert 0.0 < out.z < 0.3  # a ramp, not a jump
    d.until(lambda d: d.sm.state == State.HOVERING)
    assert d.sm.last_event == Event.HOVERING
    out = d.tick()
    assert out.setpoint == Setpoint.HOLD
    assert out.z == pytest.approx(SmConfig.default().takeoff_height)
    assert StateFlag.AIRBORNE in StateFlag(d.state_msg().flags)


@pytest.mark.parametrize(
    "change",
    [
        {"takeoff_height": 0.05},
        {"takeoff_height": 3.0},
        {"land_rate": 0.0},
        {"landed_height": 0.2},  # above the lowest flight height
        {"climb_rate": math.nan},
        {"link_timeout_ms": 0},
        {"preflight_timeout_ms": 0},
    ],
)
def test_invalid_configuration_is_refused(change):
    with pytest.raises(ValueError):
        SmConfig.default().replace(**change).to_c()


def test_huge_estimate_while_landing_stays_defined():
    d = hovering_drone()
    d.command(CommandKind.STOP)
    d.pose = Pose(0.0, 0.0, 3e24, 0.0)
    d.freeze_z = True
    d.until(lambda d: d.sm.state == State.GROUND, limit_ms=10_000)
    assert d.tick().setpoint == Setpoint.MOTORS_OFF


def test_takeoff_height_argument_and_its_range():
    d = Drone()
    assert d.command(CommandKind.TAKEOFF, arg=0.5) == 0
    d.until(lambda d: d.sm.state == State.HOVERING)
    assert d.tick().z == pytest.approx(0.5)


# (state reached by, command) -> (result, state after)
def _make(state: str) -> Drone:
    if state == "ground":
        return Drone()
    if state == "climbing":
        d = Drone()
        d.command(CommandKind.TAKEOFF)
        d.freeze_z = True  # stays below the height
        d.tick(5)
        assert d.sm.climbing
        return d
    if state == "hovering":
        return hovering_drone()
    if state == "ready":
        return ready_drone()
    d = hovering_drone()
    d.command(CommandKind.STOP)
    d.freeze_z = True
    d.tick()
    assert d.sm.state == State.STOPPING
    return d


TABLE = [
    ("ground", CommandKind.TAKEOFF, CommandResult.ACCEPTED, State.GROUND),
    ("ground", CommandKind.START, CommandResult.REFUSED_STATE, State.GROUND),
    ("ground", CommandKind.STOP, CommandResult.REFUSED_STATE, State.GROUND),
    ("climbing", CommandKind.TAKEOFF, CommandResult.REFUSED_STATE, State.GROUND),
    ("climbing", CommandKind.START, CommandResult.REFUSED_STATE, State.GROUND),
    ("climbing", CommandKind.STOP, CommandResult.ACCEPTED, State.STOPPING),
    ("hovering", CommandKind.TAKEOFF, CommandResult.REFUSED_STATE, State.HOVERING),
    ("hovering", CommandKind.START, CommandResult.REFUSED_NO_PLAN, State.HOVERING),
    ("hovering", CommandKind.STOP, CommandResult.ACCEPTED, State.STOPPING),
    ("ready", CommandKind.TAKEOFF, CommandResult.REFUSED_STATE, State.READY),
    ("ready", CommandKind.START, CommandResult.REFUSED_STATE, State.READY),
    ("ready", CommandKind.STOP, CommandResult.ACCEPTED, State.STOPPING),
    ("stopping", CommandKind.TAKEOFF, CommandResult.REFUSED_STATE, State.STOPPING),
    ("stopping", CommandKind.START, CommandResult.REFUSED_STATE, State.STOPPING),
    ("stopping", CommandKind.STOP, CommandResult.REFUSED_STATE, State.STOPPING),
]


@pytest.mark.parametrize(("start", "kind", "result", "after"), TABLE)
def test_transition_table(start, kind, result, after):
    d = _make(start)
    before_out = d.tick()
    events = d.sm.event_count
    assert d.command(kind) == 0  # a refusal is reported, not a packet error
    assert d.sm.last_command == (d.seq, result)
    assert d.sm.state == after
    assert d.sm.event_count == events + 1
    expected_event = (
        Event.COMMAND_ACCEPTED if result == CommandResult.ACCEPTED else Event.COMMAND_REFUSED
    )
    assert d.sm.last_event == expected_event
    out = d.tick()
    assert out.send_state  # the answer goes out on the next tick
    msg = d.state_msg()
    assert (msg.last_cmd_seq, msg.last_cmd_result) == (d.seq, result)
    if result != CommandResult.ACCEPTED:
        assert out.setpoint == before_out.setpoint  # nothing changed


@pytest.mark.parametrize("start", ["ground", "climbing", "hovering", "ready", "stopping"])
def test_emergency_stops_the_motors_from_any_state(start):
    d = _make(start)
    assert d.command(CommandKind.EMERGENCY) == 0
    out = d.tick()
    assert d.sm.state == State.GROUND
    assert out.setpoint == Setpoint.MOTORS_OFF
    assert d.sm.last_event == Event.EMERGENCY_STOP
    assert StateFlag.EMERGENCY in StateFlag(d.state_msg().flags)


def test_a_resent_command_is_not_applied_twice():
    d = hovering_drone()
    d.upload([(4.0, 0.0)])
    assert d.command(CommandKind.START, seq=77) == 0
    events = d.sm.event_count
    d.tick()
    # The OCU resends until it sees the confirmation: same seq, no new effect.
    assert d.command(CommandKind.START, seq=77) == 0
    assert d.sm.event_count == events
    assert d.sm.last_command == (77, CommandResult.ACCEPTED)  # not "refused: ready"
    assert d.tick().send_state  # but it is answered again


def test_start_after_a_plan_then_the_planner_drives():
    d = ready_drone()
    out = d.tick(perceive=True)
    assert out.setpoint == Setpoint.VELOCITY
    assert out.vx > 0 and out.z == pytest.approx(0.3)
    assert out.plan.v_forward == out.vx


def test_start_forgets_what_was_seen_before_the_planner_took_over():
    d = hovering_drone()
    d.upload([(4.0, 0.0)])
    wide = Detection(1, 0, ObstacleClass.LARGE, 0.9, 10.0, 10.0, 314.0, 230.0, 324, 244)
    d.send(wide.serialize())  # seen while hovering
    assert d.sm._sm.planner.safety <= 0.5
    d.command(CommandKind.START)
    out = d.tick()
    assert out.plan.safety == 1.0 and out.plan.v_rep == 0.0


def test_waypoint_then_final_then_hold_on_the_target():
    d = ready_drone(points=((1.0, 0.0), (2.0, 0.0)))
    d.until(lambda d: d.sm.last_event == Event.WAYPOINT_REACHED, perceive=True)
    assert d.sm.waypoint_index == 1
    d.until(lambda d: d.sm.planner_done, perceive=True)
    assert d.sm.last_event == Event.FINAL_REACHED
    out = d.tick(perceive=True)
    assert d.sm.state == State.READY
    assert out.setpoint == Setpoint.HOLD
    assert (out.x, out.y) == (pytest.approx(2.0), pytest.approx(0.0))
    assert StateFlag.PLAN_DONE in StateFlag(d.state_msg().flags)
    assert d.command(CommandKind.STOP) == 0
    d.until(lambda d: d.sm.state == State.GROUND)
    assert d.sm.last_event == Event.LANDED
    assert d.tick().setpoint == Setpoint.MOTORS_OFF


def test_no_detection_for_half_a_second_holds_position():
    d = ready_drone()
    t0 = d.now - TICK_MS  # start (one tick ago) reset the perception clock
    d.until(lambda d: d.now - t0 >= 500)
    assert d.last.setpoint == Setpoint.VELOCITY  # 500 ms is still within the limit
    out = d.tick()
    assert out.setpoint == Setpoint.HOLD
    assert d.sm.last_event == Event.PERCEPTION_LOST
    held = (out.x, out.y)
    assert StateFlag.PERCEPTION_HOLD in StateFlag(d.state_msg().flags)
    out = d.tick(10)
    assert (out.x, out.y) == held
    # It resumes after resume_frames detections of new frames, not the first:
    # the first view after an outage is already old (the camera link's delay).
    for frame in range(1, SmConfig.default().resume_frames):
        d.detect_none(frame=frame)
        out = d.tick()
        assert out.setpoint == Setpoint.HOLD and (out.x, out.y) == held
    d.detect_none(frame=d.sm.rx_errors + 100)
    out = d.tick()
    assert out.setpoint == Setpoint.VELOCITY
    assert d.sm.last_event == Event.PERCEPTION_RESUMED


def test_commands_do_not_count_as_perception():
    d = ready_drone()
    t0 = d.now
    while d.now - t0 <= 500:
        d.command(CommandKind.START)  # refused, but a valid uplink packet
        d.tick()
    assert d.last.setpoint == Setpoint.HOLD


@pytest.mark.parametrize("start", ["climbing", "hovering", "ready"])
def test_link_silent_for_three_seconds_lands(start):
    d = _make(start)
    d.freeze_z = False
    t0 = d.sm._sm.last_uplink_ms  # the last valid uplink packet
    d.until(lambda d: d.now - t0 >= 3000)
    assert d.sm.state != State.STOPPING
    d.tick()
    assert d.sm.state == State.STOPPING
    assert d.sm.last_event == Event.LINK_LOST
    d.until(lambda d: d.sm.state == State.GROUND)
    assert d.sm.last_event == Event.LANDED
    assert d.tick().setpoint == Setpoint.MOTORS_OFF


def test_landing_descends_on_a_ramp():
    d = hovering_drone()
    d.command(CommandKind.STOP)
    zs = [d.tick().z for _ in range(30)]
    assert all(b < a for a, b in itertools.pairwise(zs) if a > 0)
    assert d.last.setpoint in (Setpoint.LAND, Setpoint.MOTORS_OFF)


def test_landing_ends_even_if_the_estimate_never_reaches_the_floor():
    d = hovering_drone()
    d.freeze_z = True  # e.g. landed on a table
    d.command(CommandKind.STOP)
    cfg = SmConfig.default()
    limit = 0.3 / cfg.land_rate * 1000 + cfg.land_settle_ms
    t0 = d.now
    d.until(lambda d: d.sm.state == State.GROUND, limit_ms=int(limit) + 100)
    assert d.now - t0 > limit - 20
    assert d.tick().setpoint == Setpoint.MOTORS_OFF


def test_plan_upload_in_chunks_any_order():
    d = Drone()
    points = [(float(i), float(-i)) for i in range(7)]
    chunks = waypoint_chunks(5, points)
    assert len(chunks) == 3
    for chunk in reversed(chunks):
        assert d.send(chunk.serialize()) == 0
    msg = d.state_msg()
    assert (msg.plan_id, msg.waypoint_count, msg.waypoint_index) == (5, 7, 0)
    assert d.sm.last_event == Event.PLAN_LOADED


def test_chunks_of_a_new_plan_restart_the_assembly():
    d = Drone()
    old = waypoint_chunks(1, [(1.0, 1.0)] * 5)
    new = waypoint_chunks(2, [(2.0, 2.0)] * 5)
    d.send(old[0].serialize())
    d.send(new[1].serialize())
    d.send(old[1].serialize())  # completes no plan: chunks of two plans never mix
    assert d.state_msg().waypoint_count == 0
    for chunk in new:  # the OCU resends until STATE confirms
        d.send(chunk.serialize())
    assert (d.state_msg().plan_id, d.state_msg().waypoint_count) == (2, 5)
    assert list(d.sm._sm.planner.waypoints)[:10] == [2.0] * 10


def test_too_long_a_plan_is_refused():
    d = Drone()
    for chunk in waypoint_chunks(3, [(0.0, 0.0)] * (lib.PLANNER_MAX_WAYPOINTS + 1)):
        d.send(chunk.serialize())
    assert d.sm.last_event == Event.PLAN_REFUSED
    assert d.state_msg().waypoint_count == 0


def test_no_new_plan_while_the_planner_flies():
    d = ready_drone()
    for chunk in waypoint_chunks(9, [(1.0, 1.0)]):
        d.send(chunk.serialize())
    assert d.sm.last_event == Event.PLAN_REFUSED
    assert d.state_msg().plan_id == 1


def test_state_heartbeat_repairs_lost_packets():
    d = Drone()
    d.tick()
    sends = [d.tick().send_state for _ in range(100)]  # one second
    period = SmConfig.default().state_period_ms // TICK_MS
    assert sum(sends) == 1000 // SmConfig.default().state_period_ms
    assert sends.index(True) == period - 2


def test_state_message_fields():
    d = ready_drone(points=((4.0, 0.0), (5.0, 0.0)))
    msg = d.state_msg()
    assert isinstance(msg, StateMsg)
    assert msg.state == State.READY
    assert (msg.waypoint_count, msg.waypoint_index, msg.plan_id) == (2, 0, 1)
    assert msg.time_ms == d.now


def test_non_finite_pose_holds_instead_of_flying_blind():
    d = ready_drone()
    d.tick(3, perceive=True)
    d.detect_none()
    last = Pose(0.5, 0.1, 0.3, 10.0)
    assert d.sm.step(d.now + 10, last).setpoint == Setpoint.VELOCITY
    out = d.sm.step(d.now + 20, Pose(math.nan, 0.0, 0.3, 0.0))
    assert out.setpoint == Setpoint.HOLD
    assert (out.x, out.y) == (pytest.approx(last.x), pytest.approx(last.y))


def test_detection_box_reaches_the_planner():
    d = ready_drone()
    box = Detection(
        frame_seq=42,
        capture_ms=0,
        obstacle_class=ObstacleClass.LARGE,
        score=0.9,
        xm=60.0,
        ym=40.0,
        xM=250.0,
        yM=200.0,
        img_w=324,
        img_h=244,
    )
    assert d.send(box.serialize()) == 0
    out = d.tick()
    assert out.plan.risk > 0 and out.plan.safety < 1
    assert out.plan.v_rep != 0


def _without_rx_errors(sm: StateMachine) -> bytes:
    raw = bytearray(sm.snapshot())
    offset = ffi.offsetof("sm_t", "rx_errors")
    raw[offset : offset + 2] = b"\0\0"
    return bytes(raw)


@pytest.mark.parametrize(
    "packet",
    [
        b"",
        b"\x01",
        bytes([lib.NAV_MSG_COMMAND, 9]) + bytes(7),  # other protocol version
        bytes([lib.NAV_MSG_COMMAND, 1, 0, 0, 99, 0, 0, 0, 0]),  # unknown command
        bytes([lib.NAV_MSG_STATE]) + bytes(18),  # a downlink type sent up
        bytes([200]) + bytes(10),
    ],
)
def test_malformed_packets_change_nothing_but_the_error_count(packet):
    d = ready_drone()
    before = _without_rx_errors(d.sm)
    errors = d.sm.rx_errors
    assert d.send(packet) < 0
    assert d.sm.rx_errors == errors + 1
    assert _without_rx_errors(d.sm) == before


@settings(max_examples=500, deadline=None)
@given(packet=st.binary(max_size=40))
def test_random_packets_never_corrupt_the_machine(packet):
    d = Drone()
    d.command(CommandKind.TAKEOFF)
    before = _without_rx_errors(d.sm)
    rc = d.send(packet)
    if rc < 0:
        assert _without_rx_errors(d.sm) == before
    out = d.tick()
    assert all(math.isfinite(v) for v in (out.x, out.y, out.z, out.vx, out.yaw_rate))


# -- the firmware around the app: checks, estimator reset, commander release


def test_a_packet_stamped_after_the_tick_is_no_link_loss():
    # The firmware stamps a packet when it arrives; a task that runs its tick a
    # little late then steps with a time before that stamp. Before the fix the
    # difference wrapped to ~49 days and the drone landed (LINK_LOST).
    d = hovering_drone()
    d.now += TICK_MS
    d.detect_none(d.now)  # received at t ...
    out = d.sm.step(d.now - 3, d.pose)  # ... the tick that reads it, 3 ms earlier
    assert d.sm.state == State.HOVERING and out.setpoint == Setpoint.HOLD
    assert d.sm.last_event != Event.LINK_LOST


def test_a_detection_stamped_after_the_tick_is_no_perception_loss():
    d = ready_drone()
    d.now += TICK_MS
    d.detect_none(d.now)
    d.sm.step(d.now - 5, d.pose)
    assert StateFlag.PERCEPTION_HOLD not in StateFlag(d.state_msg().flags)
    assert d.sm.last_event != Event.PERCEPTION_LOST


@pytest.mark.parametrize(
    "checks", [Check.ESTIMATOR | Check.SUPERVISOR, Check.POSITIONING | Check.ESTIMATOR]
)
def test_takeoff_is_refused_without_a_position_source_or_a_healthy_supervisor(checks):
    d = Drone()
    d.sm.set_checks(checks)
    before = d.sm.snapshot()
    assert d.command(CommandKind.TAKEOFF) == 0
    assert d.sm.last_command[1] == CommandResult.REFUSED_PREFLIGHT
    assert d.sm.last_event == Event.COMMAND_REFUSED
    out = d.tick()
    assert out.setpoint == Setpoint.NONE and not out.reset_estimator
    assert not d.sm.climbing and d.sm.state == State.GROUND
    assert len(before) == len(d.sm.snapshot())


def test_takeoff_resets_the_estimator_and_climbs_once_it_settles():
    d = Drone()
    d.sm.set_checks(Check.POSITIONING | Check.SUPERVISOR)  # not settled yet
    assert d.command(CommandKind.TAKEOFF) == 0
    assert d.sm.last_command[1] == CommandResult.ACCEPTED
    out = d.tick()
    assert out.reset_estimator and out.setpoint == Setpoint.NONE
    for _ in range(50):  # settling: no thrust, no second reset
        out = d.tick()
        assert out.setpoint == Setpoint.NONE and not out.reset_estimator
        assert StateFlag.PREFLIGHT in StateFlag(d.state_msg().flags)
        assert StateFlag.AIRBORNE not in StateFlag(d.state_msg().flags)
    d.sm.set_checks(Check.ALL)
    out = d.tick()
    assert out.setpoint == Setpoint.CLIMB and d.sm.climbing
    assert StateFlag.PREFLIGHT not in StateFlag(d.state_msg().flags)
    d.until(lambda d: d.sm.state == State.HOVERING)


def test_takeoff_gives_up_when_the_estimator_never_settles():
    d = Drone()
    d.sm.set_checks(Check.POSITIONING | Check.SUPERVISOR)
    d.command(CommandKind.TAKEOFF)
    limit = SmConfig.default().preflight_timeout_ms
    t0 = d.now
    d.until(lambda d: d.sm.last_event == Event.PREFLIGHT_FAILED, limit_ms=limit + 100)
    assert d.now - t0 > limit - TICK_MS
    assert d.tick().setpoint == Setpoint.NONE
    assert StateFlag.PREFLIGHT not in StateFlag(d.state_msg().flags)
    d.sm.set_checks(Check.ALL)  # a new takeoff may follow
    assert d.command(CommandKind.TAKEOFF) == 0
    assert d.sm.last_command[1] == CommandResult.ACCEPTED


def test_stop_during_the_preflight_cancels_the_takeoff():
    d = Drone()
    d.sm.set_checks(Check.POSITIONING | Check.SUPERVISOR)
    d.command(CommandKind.TAKEOFF)
    d.tick(3)
    assert d.command(CommandKind.STOP) == 0
    assert d.sm.last_command[1] == CommandResult.ACCEPTED
    d.sm.set_checks(Check.ALL)
    assert d.tick(5).setpoint == Setpoint.NONE
    assert not d.sm.climbing and d.sm.state == State.GROUND


@pytest.mark.parametrize("start", ["climbing", "hovering", "ready", "stopping"])
def test_a_supervisor_fault_in_flight_cuts_the_motors(start):
    d = _make(start)
    d.sm.set_checks(Check.POSITIONING | Check.ESTIMATOR)  # tumbled, crashed or locked
    out = d.tick()
    assert d.sm.state == State.GROUND and out.setpoint == Setpoint.MOTORS_OFF
    assert d.sm.last_event == Event.CRASHED
    flags = StateFlag(d.state_msg().flags)
    assert StateFlag.CRASHED in flags and StateFlag.AIRBORNE not in flags


@pytest.mark.parametrize("end", ["landed", "emergency", "crash"])
def test_the_commander_is_given_back_after_every_flight(end):
    # MOTORS_OFF for release_ms, then NONE: app_main.c relaxes the commander's
    # priority, so a high-level-commander or cfclient flight works afterwards.
    d = hovering_drone()
    if end == "landed":
        d.command(CommandKind.STOP)
        d.until(lambda d: d.sm.state == State.GROUND)
    elif end == "emergency":
        d.command(CommandKind.EMERGENCY)
        assert d.tick().emergency
    else:
        d.sm.set_checks(Check.POSITIONING)
        d.tick()
    t0 = d.now
    release = SmConfig.default().release_ms
    kinds = []
    while d.now - t0 < release + 100:
        kinds.append((d.now - t0, d.tick().setpoint))
    off = [t for t, k in kinds if k == Setpoint.MOTORS_OFF]
    assert off and max(off) <= release
    assert all(k == Setpoint.NONE for t, k in kinds if t > release)


def test_emergency_asks_the_firmware_to_lock_the_motors_until_takeoff():
    d = hovering_drone()
    assert not d.last.emergency
    d.command(CommandKind.EMERGENCY)
    assert all(d.tick().emergency for _ in range(100))  # latched
    assert d.command(CommandKind.TAKEOFF) == 0
    assert not d.tick().emergency


def test_downlink_stays_within_what_the_ocu_needs():
    # ~80 packets/s while the planner drives (it was ~200: POSE and PLAN on
    # every 10 ms tick), so cfclient's log and param traffic still fit.
    d = ready_drone()
    kinds: list[int] = []
    for _ in range(100):  # 1 s
        d.tick(perceive=True)
        kinds += [p[0] for p in d.sm.downlink(d.now)]
    poses = kinds.count(lib.NAV_MSG_POSE)
    plans = kinds.count(lib.NAV_MSG_PLAN)
    assert 1000 // lib.SM_POSE_PERIOD_MS - 2 <= poses <= 1000 // lib.SM_POSE_PERIOD_MS + 1
    assert 1000 // lib.SM_PLAN_PERIOD_MS - 2 <= plans <= 1000 // lib.SM_PLAN_PERIOD_MS + 1
    assert len(kinds) <= 90


def test_state_says_whether_a_takeoff_would_pass_the_checks():
    d = Drone()
    d.sm.set_checks(Check.ESTIMATOR | Check.SUPERVISOR)
    out = d.tick()
    assert out.send_state  # the change goes out at once, not at the heartbeat
    assert StateFlag.CAN_TAKE_OFF not in StateFlag(d.state_msg().flags)
    d.sm.set_checks(Check.POSITIONING | Check.SUPERVISOR)  # settling comes later
    assert d.tick().send_state
    assert StateFlag.CAN_TAKE_OFF in StateFlag(d.state_msg().flags)


# -- what counts as link (issue: a stray sender kept a drone with a dead OCU aloft)


def _silence_from_the_master(d: Drone, stray: Callable[[Drone], object], seconds: float) -> None:
    """The OCU died: for `seconds` only `stray` speaks, once a second."""
    t_end = d.now + int(seconds * 1000)
    next_stray = d.now
    while d.now < t_end and d.sm.state != State.STOPPING:
        if d.now >= next_stray:
            stray(d)
            next_stray += 1000
        d.tick()


@pytest.mark.parametrize(
    "stray",
    [
        pytest.param(lambda d: d.command(CommandKind.TAKEOFF), id="refused-takeoff"),
        pytest.param(lambda d: d.command(CommandKind.START, seq=d.seq), id="refused-resend"),
        pytest.param(
            lambda d: d.send(
                Waypoints(plan_id=9, total=1, first=0, points=((1e30, 0.0),)).serialize()
            ),
            id="absurd-plan",
        ),
        pytest.param(lambda d: d.send(b"\x01\x02garbage"), id="malformed"),
        pytest.param(lambda d: d.detect_none(frame=1), id="stale-detection"),
    ],
)
def test_packets_that_are_not_the_masters_mission_do_not_keep_the_link(stray):
    d = hovering_drone()
    d.detect_none(frame=5)  # the OCU's last detection before it died
    assert d.command(CommandKind.START) == 0  # refused: no plan (the resend stray)
    _silence_from_the_master(d, stray, 3.5)
    assert d.sm.state == State.STOPPING
    assert d.sm.last_event == Event.LINK_LOST


def test_the_masters_keepalive_and_new_frames_keep_the_link():
    d = hovering_drone()
    seq = d.seq  # the accepted TAKEOFF, resent as the OCU's keep-alive does
    frame = 0

    def master(d: Drone) -> None:
        nonlocal frame
        frame += 1
        d.command(CommandKind.TAKEOFF, seq=seq)
        d.detect_none(frame=frame)

    _silence_from_the_master(d, master, 6.0)
    assert d.sm.state == State.HOVERING


def test_a_plan_beyond_the_flight_area_is_refused_with_its_own_event():
    d = Drone()
    area = SmConfig.default().flight_area_m
    for x in (area + 1.0, 1e30, 3.4e38, -area - 0.5):
        before = d.sm.snapshot()
        d.send(Waypoints(plan_id=2, total=1, first=0, points=((x, 0.0),)).serialize())
        assert d.sm.last_event == Event.PLAN_OUT_OF_AREA
        assert d.state_msg().waypoint_count == 0
        assert len(d.sm.snapshot()) == len(before)
    d.upload([(area, -area)])  # the edge is inside
    assert d.sm.last_event == Event.PLAN_LOADED


def _discs(d: Drone) -> int:
    return sum(disc.active for disc in d.sm._sm.planner.guard.discs)


def test_frames_of_the_climb_reach_the_guard_only_with_the_box_in_full_view():
    """Seen from below the flight height, a box cut at its top would be ranged
    from its width and placed short (planner.h): in guard mode such a frame
    captured before the climb ended is perception (it keeps the drone from
    holding) but not the planner's, and neither is an empty one. A box in
    full view is ranged by its height, which the camera's height does not
    change: the guard gets it, and knows what stands in front before it
    flies. The paper mode gets every frame."""
    guard = Drone(StateMachine(planner=PlannerConfig.default(PlannerMode.GUARD)))
    paper = Drone()
    cut = Detection(1, 0, ObstacleClass.LARGE, 0.9, 10.0, 0.0, 314.0, 230.0, 324, 244)
    for d in (guard, paper):
        assert d.command(CommandKind.TAKEOFF) == 0
        d.until(lambda d: d.sm.climbing)
        assert d.send(cut.serialize()) == 0  # accepted
    assert _discs(guard) == 0  # ...but not placed
    assert paper.sm._sm.planner.safety <= 0.5  # ...observed as ever
    d = guard
    whole = dataclasses.replace(cut, frame_seq=2, ym=4.5, obstacle_class=ObstacleClass.CUBE)
    assert d.send(whole.serialize()) == 0
    assert _discs(d) == 1  # in full view: placed during the climb
    empty = Detection(3, 0, ObstacleClass.NONE, 0.0, 0.0, 0.0, 0.0, 0.0, 324, 244)
    before = bytes(ffi.buffer(ffi.addressof(d.sm._sm.planner.guard)))
    for seq in range(3, 3 + d.sm._sm.planner.cfg.forget_frames + 1):
        assert d.send(dataclasses.replace(empty, frame_seq=seq).serialize()) == 0
    assert bytes(ffi.buffer(ffi.addressof(d.sm._sm.planner.guard))) == before  # nothing forgotten
    d.until(lambda d: d.sm.state == State.HOVERING)
    d.tick(5)
    climb_ms = d.now - d.sm._sm.level_since_ms + 100  # captured 0.1 s before the height
    late = dataclasses.replace(cut, frame_seq=20, age_ms=climb_ms, xm=180.0, xM=300.0)
    assert d.send(late.serialize()) == 0
    assert _discs(d) == 1
    level = dataclasses.replace(late, frame_seq=21, age_ms=0)
    assert d.send(level.serialize()) == 0
    assert _discs(d) == 2


def test_the_detections_score_reaches_the_guard():
    """A box scoring under the guard's new_score places no obstacle (the
    detector's false alarms score low); one above it does, and a weak box
    of the same obstacle then keeps that one. The state machine hands the
    DETECTION's score to the planner."""
    d = Drone(StateMachine(planner=PlannerConfig.default(PlannerMode.GUARD)))
    gate = d.sm._sm.planner.cfg.new_score
    assert d.command(CommandKind.TAKEOFF) == 0
    d.until(lambda d: d.sm.state == State.HOVERING)
    d.tick(5)
    box = (140.0, 100.0, 184.0, 144.0)  # a cube about 2 m ahead
    weak = Detection(1, 0, ObstacleClass.CUBE, gate - 0.1, *box, 324, 244, age_ms=0)
    assert d.send(weak.serialize()) == 0
    assert _discs(d) == 0
    strong = dataclasses.replace(weak, frame_seq=2, score=gate + 0.1)
    assert d.send(strong.serialize()) == 0
    assert _discs(d) == 1
    seen = d.sm._sm.planner.guard.discs[0].seen_ms
    d.tick(10)
    again = dataclasses.replace(weak, frame_seq=3)
    assert d.send(again.serialize()) == 0
    assert _discs(d) == 1
    assert d.sm._sm.planner.guard.discs[0].seen_ms > seen  # kept alive by the weak box
