"""The simulated Crazyflie: controller lags, bounds, tilt, drift, contacts."""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass

import pytest

from ocu.firmware import Event, PlannerOutput, Setpoint, SmOutput, State, StateMachine
from ocu.onboard import OnboardApp
from ocu.protocol import Command, CommandKind, Detection, waypoint_chunks
from ocu.sim.drone import DroneParams, SimDrone, signed_distance, wrap_deg

pytestmark = pytest.mark.unit

DT = 0.01
NO_PLAN = PlannerOutput(0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0)


def out(kind: Setpoint, *, x=0.0, y=0.0, z=0.3, yaw=0.0, vx=0.0, vy=0.0, yaw_rate=0.0):
    return SmOutput(kind, x, y, z, yaw, vx, vy, yaw_rate, NO_PLAN, False)


def airborne(params: DroneParams | None = None, seed: int = 0, **start) -> SimDrone:
    d = SimDrone(params or DroneParams(drift=False), seed=seed, **start)
    d.state.z = 0.3
    return d


def run(d: SimDrone, o: SmOutput, seconds: float) -> None:
    for _ in range(round(seconds / DT)):
        d.apply(o, DT)


@dataclass(frozen=True)
class Box:
    cx: float
    cy: float
    sx: float
    sy: float
    yaw_deg: float = 0.0


def test_forward_velocity_reaches_63_percent_of_a_step_after_tau():
    d = airborne()
    run(d, out(Setpoint.VELOCITY, vx=0.4), 0.25)  # a step small enough to stay under the bound
    fwd, left = d.body_velocity
    assert fwd == pytest.approx(0.632 * 0.4, abs=0.01)
    assert abs(left) < 1e-9
    run(d, out(Setpoint.VELOCITY, vx=0.4), 2.0)
    assert d.body_velocity[0] == pytest.approx(0.4, abs=1e-3)
    assert d.truth().x > 0.5 and abs(d.truth().y) < 1e-9


def test_acceleration_never_exceeds_the_bound():
    p = DroneParams(drift=False, max_accel=2.0)
    d = airborne(p)
    speeds = []
    for _ in range(100):
        d.apply(out(Setpoint.VELOCITY, vx=1.0, yaw_rate=40.0), DT)
        speeds.append((d.state.vx, d.state.vy))
    prev = (0.0, 0.0)
    for v in speeds:
        assert math.hypot(v[0] - prev[0], v[1] - prev[1]) / DT <= 2.0 + 1e-9
        prev = v
    # The bound, not the lag, limits the start of a 1 m/s step: 0.5 m/s after tau.
    d2 = airborne(p)
    run(d2, out(Setpoint.VELOCITY, vx=1.0), 0.25)
    assert d2.body_velocity[0] == pytest.approx(0.5, abs=0.02)


def test_yaw_rate_follows_its_lag_and_turns_left_when_positive():
    d = airborne()
    run(d, out(Setpoint.VELOCITY, yaw_rate=30.0), 0.1)
    assert d.yaw_rate == pytest.approx(0.632 * 30.0, abs=1.0)
    run(d, out(Setpoint.VELOCITY, yaw_rate=30.0), 1.0)
    assert d.yaw_rate == pytest.approx(30.0, abs=0.1)
    assert d.truth().yaw_deg > 25.0  # counter-clockwise


def test_yaw_acceleration_bound_limits_a_large_step():
    d = airborne(DroneParams(drift=False, max_yaw_accel_dps2=100.0))
    run(d, out(Setpoint.VELOCITY, yaw_rate=60.0), 0.1)
    assert d.yaw_rate == pytest.approx(10.0, abs=0.5)


def test_tilts_into_the_acceleration():
    d = airborne()
    d.apply(out(Setpoint.VELOCITY, vx=1.0), DT)
    assert d.truth().pitch_deg == pytest.approx(-math.degrees(math.atan(2.0 / 9.81)), abs=1e-6)
    assert d.truth().roll_deg == pytest.approx(0.0, abs=1e-9)
    left = airborne()
    left.apply(out(Setpoint.VELOCITY, vy=0.2), DT)  # 0.8 m/s^2 to the left
    assert left.truth().roll_deg == pytest.approx(-math.degrees(math.atan(0.8 / 9.81)), abs=1e-6)
    run(d, out(Setpoint.VELOCITY, vx=1.0), 3.0)
    assert abs(d.truth().pitch_deg) < 0.1  # steady speed: level again


def test_without_drift_the_estimate_is_the_truth():
    d = airborne(start=(1.0, -2.0, 30.0))
    run(d, out(Setpoint.VELOCITY, vx=0.8, yaw_rate=20.0), 3.0)
    run(d, out(Setpoint.HOLD, x=1.5, y=-1.0, yaw=90.0), 6.0)
    e, t = d.estimate(), d.truth()
    assert (e.x, e.y, e.z, e.yaw_deg) == (t.x, t.y, t.z, t.yaw_deg)
    assert (t.x, t.y) == pytest.approx((1.5, -1.0), abs=0.01)
    assert t.yaw_deg == pytest.approx(90.0, abs=0.5)


def straight_error(seed: int, metres: float) -> float:
    d = airborne(DroneParams(), seed=seed)
    run(d, out(Setpoint.VELOCITY, vx=1.0), metres + 0.25)
    return d.estimate_error()


def test_drift_grows_with_the_distance_flown():
    short = [straight_error(seed, 1.0) for seed in range(40)]
    long = [straight_error(seed, 4.0) for seed in range(40)]
    assert statistics.mean(long) > 1.5 * statistics.mean(short)
    # "a few cm per metre": on the order of centimetres, not millimetres or metres.
    assert 0.01 < statistics.mean(short) < 0.08
    assert 0.04 < statistics.mean(long) < 0.25


def test_drift_is_deterministic_per_seed():
    assert straight_error(7, 2.0) == straight_error(7, 2.0)
    assert straight_error(7, 2.0) != straight_error(8, 2.0)


def test_yaw_drifts_slowly_even_in_a_hover():
    d = airborne(DroneParams(yaw_walk=0.0), seed=3)
    run(d, out(Setpoint.HOLD, z=0.3), 60.0)
    err = wrap_deg(d.estimate().yaw_deg - d.truth().yaw_deg)
    assert 0.4 <= abs(err) <= 1.1  # the 0.5-1 deg/min bias
    assert abs(d.estimate().yaw_deg) < 0.05  # the loop holds the *estimate* on its setpoint


def test_position_setpoints_are_tracked_in_the_estimate_frame():
    # A known, noise-free odometry error: the estimate sees every displacement
    # 5 % longer and turned by 3 degrees, so estimate = R(3 deg) * 1.05 * truth.
    p = DroneParams(pos_walk=0.0, yaw_walk=0.0, yaw_bias_dpm=(0.0, 0.0))
    d = airborne(p, seed=11)
    d.est.scale, d.est.heading_offset = 1.05, 3.0
    run(d, out(Setpoint.VELOCITY, vx=1.0), 3.0)
    assert d.estimate_error() > 0.1
    run(d, out(Setpoint.HOLD, x=3.0, y=0.5), 6.0)
    e, t = d.estimate(), d.truth()
    assert (e.x, e.y) == pytest.approx((3.0, 0.5), abs=1e-3)
    c, s = math.cos(math.radians(-3.0)), math.sin(math.radians(-3.0))
    expected = ((c * 3.0 - s * 0.5) / 1.05, (s * 3.0 + c * 0.5) / 1.05)
    assert (t.x, t.y) == pytest.approx(expected, abs=1e-3)  # off the setpoint by the drift


def test_hold_settles_with_a_random_walk_too():
    d = airborne(DroneParams(pos_walk=0.05), seed=11)
    run(d, out(Setpoint.VELOCITY, vx=1.0), 3.5)
    run(d, out(Setpoint.HOLD, x=3.0, y=0.5), 6.0)
    e, t = d.estimate(), d.truth()
    assert (e.x, e.y) == pytest.approx((3.0, 0.5), abs=0.01)
    assert math.hypot(t.x - 3.0, t.y - 0.5) > 0.02


def test_climb_and_land_follow_the_height_setpoint():
    d = SimDrone(DroneParams(drift=False))
    assert not d.airborne
    run(d, out(Setpoint.CLIMB, z=0.3), 2.0)
    assert d.truth().z == pytest.approx(0.3, abs=0.005)
    run(d, out(Setpoint.LAND, z=0.0), 1.5)
    assert d.truth().z == 0.0 and not d.airborne


def test_on_the_ground_without_thrust_nothing_moves():
    d = SimDrone(DroneParams(drift=False), start=(0.5, 0.5, 10.0))
    for kind in (Setpoint.NONE, Setpoint.MOTORS_OFF):
        run(d, out(kind, vx=1.0, yaw_rate=50.0), 1.0)
    t = d.truth()
    assert (t.x, t.y, t.z, t.yaw_deg) == (0.5, 0.5, 0.0, 10.0)


def test_falls_to_the_floor_when_the_motors_are_cut_in_the_air():
    d = airborne()
    run(d, out(Setpoint.VELOCITY, vx=0.5), 2.0)
    x_cut = d.truth().x
    run(d, out(Setpoint.MOTORS_OFF), 0.2)
    assert 0.0 < d.truth().z < 0.15  # free fall: 0.3 - g t^2 / 2
    run(d, out(Setpoint.MOTORS_OFF), 0.2)
    assert d.truth().z == 0.0
    x_floor = d.truth().x
    assert 0.1 < x_floor - x_cut < 0.2  # coasted at 0.5 m/s for ~0.25 s
    run(d, out(Setpoint.MOTORS_OFF), 1.0)
    assert d.truth().x == x_floor


def test_signed_distance_to_rectangles():
    box = Box(2.0, 0.0, 1.0, 0.5)
    assert signed_distance(2.0, 0.0, box) == pytest.approx(-0.25)
    assert signed_distance(1.0, 0.0, box) == pytest.approx(0.5)
    assert signed_distance(2.5 + 0.3, 0.25 + 0.4, box) == pytest.approx(0.5)  # off a corner
    turned = Box(0.0, 0.0, 1.0, 1.0, 45.0)
    assert signed_distance(math.sqrt(0.5) + 0.1, 0.0, turned) == pytest.approx(0.1)


def test_collision_inside_touching_and_clear():
    box = Box(1.0, 0.0, 0.5, 0.5)
    r = DroneParams().collision_radius
    inside = airborne(start=(1.1, 0.1, 0.0))
    assert inside.collided_with([box]) is box
    touching = airborne(start=(0.75 - r, 0.0, 0.0))
    assert touching.collided_with([box]) is box
    clear = airborne(start=(0.75 - r - 1e-3, 0.0, 0.0))
    assert clear.collided_with([box]) is None
    assert clear.clearance([box]) == pytest.approx(1e-3)


def test_collision_with_a_rotated_rectangle():
    diamond = Box(0.0, 0.0, 1.0, 1.0, 45.0)  # corners on the axes at sqrt(0.5)
    r = DroneParams().collision_radius
    corner = math.sqrt(0.5)
    assert airborne(start=(corner + r - 1e-3, 0.0, 0.0)).collided_with([diamond]) is diamond
    assert airborne(start=(corner + r + 1e-3, 0.0, 0.0)).collided_with([diamond]) is None
    # Axis-aligned it would reach x = 0.5 only; at (0.6, 0.6) it is the diamond's edge.
    assert airborne(start=(0.4, 0.4, 0.0)).collided_with([diamond]) is None


def test_a_collision_in_the_air_is_a_crash_and_the_drone_falls():
    box = Box(1.0, 0.0, 0.5, 0.5)
    d = airborne()
    for _ in range(300):
        d.apply(out(Setpoint.VELOCITY, vx=1.0), DT)
        d.check([box])
        if d.crashed:
            break
    assert d.crashed and d.crash_reason == "collision" and d.collision is box
    run(d, out(Setpoint.VELOCITY, vx=1.0), 0.5)
    assert d.truth().z == 0.0


def test_leaving_the_room_is_a_crash():
    d = airborne()
    run(d, out(Setpoint.VELOCITY, vx=1.0), 1.5)
    d.check([], room=(-1.0, -1.0, 1.0, 1.0))
    assert d.crashed and d.crash_reason == "left the room"
    assert d.collision is None


def test_history_is_decimated():
    d = airborne(DroneParams(drift=False, history_every=5))
    run(d, out(Setpoint.VELOCITY, vx=0.3), 1.0)
    assert len(d.history) == 1 + 100 // 5
    assert d.history[-1].t == pytest.approx(1.0)
    assert d.history[-1].truth.x == d.truth().x


def test_bad_parameters_fail_at_construction():
    with pytest.raises(ValueError, match="vel_tau_s"):
        DroneParams(vel_tau_s=0.0)
    with pytest.raises(ValueError, match="yaw_bias_dpm"):
        DroneParams(yaw_bias_dpm=(1.0, 0.5))
    with pytest.raises(ValueError, match="start"):
        SimDrone(start=(math.nan, 0.0, 0.0))


def test_the_firmware_flies_the_sim_drone_to_a_waypoint_and_lands():
    """Lockstep: the C state machine and planner on the simulated airframe."""
    sm = StateMachine()
    drone = SimDrone(DroneParams(), seed=1)
    app = OnboardApp(sm, drone)
    events: list[Event] = []
    seq, now, count = 0, 0, sm.event_count

    def command(kind: CommandKind) -> None:
        nonlocal seq
        seq += 1
        assert sm.handle_packet(now, Command(seq=seq, command=kind).serialize()) == 0

    for chunk in waypoint_chunks(1, [(1.0, 0.0)]):
        sm.handle_packet(now, chunk.serialize())
    command(CommandKind.TAKEOFF)
    while now < 30_000 and Event.LANDED not in events:
        now += 10
        if now % 100 == 0:  # the OCU's "no obstacle" messages keep perception alive
            sm.handle_packet(now, Detection.none(now // 100, now, 324, 244).serialize())
        app.tick(now)
        if sm.event_count != count:
            count = sm.event_count
            events.append(sm.last_event)
            if sm.last_event == Event.HOVERING:
                command(CommandKind.START)
            elif sm.last_event == Event.FINAL_REACHED:
                command(CommandKind.STOP)
    for _ in range(50):  # landed at the firmware's 5 cm: the motors stop, it drops
        now += 10
        app.tick(now)
    flight = [e for e in events if e != Event.COMMAND_ACCEPTED]
    assert flight == [Event.HOVERING, Event.FINAL_REACHED, Event.LANDED]
    assert sm.state == State.GROUND and drone.truth().z == 0.0
    e = drone.estimate()
    assert math.hypot(e.x - 1.0, e.y) < 0.1  # the planner's radius, on the estimate
    assert math.hypot(drone.truth().x - 1.0, drone.truth().y) < 0.25  # plus the drift


def test_contacts_agree_with_the_worlds_footprints_and_room():
    from ocu.sim.world import Footprint, Room, paper_scenario

    fp = Footprint(2.0, 0.5, 0.5, 1.0, 30.0, obstacle_id=3)
    for x, y in [(2.0, 0.5), (2.3, 0.9), (1.0, 0.0), (2.6, 1.4), (2.2, -0.2)]:
        assert signed_distance(x, y, fp) == pytest.approx(fp.signed_distance(x, y), abs=1e-9)
    scenario = paper_scenario()
    d = airborne(start=scenario.start)
    assert d.collided_with(scenario.footprints()) is None
    d.state.x = 2.0 - 0.25 - 0.05  # 5 cm from the obstacle's face: inside the radius
    assert d.collided_with(scenario.footprints()).obstacle_id == 0
    d.check(scenario.footprints(), scenario.room)
    assert d.crashed and d.crash_reason == "collision"
    out_of_room = airborne(start=(0.0, 0.0, 0.0))
    out_of_room.state.x = 10.0
    out_of_room.check([], Room(-1.0, 1.0, -1.0, 1.0))
    assert out_of_room.crash_reason == "left the room"
