"""The rigid-body Crazyflie of the FIL bridge (constants from spec/fil.md)."""

from __future__ import annotations

import math

import pytest

from ocu.sim.drone import DroneParams, SimDrone
from ocu.sim.fil.rigid_body import (
    CrazyflieParams,
    FlowDrift,
    RigidBody,
    euler_zyx,
    quat_from_yaw,
)

pytestmark = pytest.mark.unit

HOVER_PWM = 38_800  # spec/fil.md: hover is about PWM 38,800 with these constants
G = 9.81


def flying(start: tuple[float, float, float] = (0.0, 0.0, 0.0), z: float = 1.0) -> RigidBody:
    """A body in the air with its rotors already at speed for `pwm`."""
    body = RigidBody(start=start)
    body.state.z = z
    body.state.on_ground = False
    return body


def spin_up(body: RigidBody, pwm: tuple[int, int, int, int]) -> None:
    body.set_pwm(pwm)
    body.state.rotor_speed = [body.params.rotor_speed(v) for v in pwm]


def run(body: RigidBody, seconds: float) -> None:
    for _ in range(round(seconds / body.dt)):
        body.step()


def test_mass_and_inertia() -> None:
    p = CrazyflieParams()
    assert p.mass == pytest.approx(0.0282)
    ixx, iyy, izz = p.inertia
    rotors = 4 * 0.0008 * 0.031**2
    assert ixx == pytest.approx(1.657e-5 + rotors)
    assert iyy == pytest.approx(1.666e-5 + rotors)
    assert izz == pytest.approx(2.926e-5 + 2 * rotors)


def test_rotor_speed_from_pwm() -> None:
    p = CrazyflieParams()
    assert p.rotor_speed(999) == 0.0
    assert p.rotor_speed(1000) == pytest.approx(0.04076521 * 1000 + 380.8359)
    assert p.rotor_speed(HOVER_PWM) == pytest.approx(1962.5, abs=0.1)


def test_hover_pwm_carries_the_weight() -> None:
    body = flying()
    spin_up(body, (HOVER_PWM,) * 4)
    assert body.thrust() == pytest.approx(body.params.mass * G, rel=2e-3)
    assert body.params.hover_pwm() == pytest.approx(38_790, abs=5)  # as measured in CrazySim
    run(body, 1.0)
    s = body.state
    assert abs(s.z - 1.0) < 0.01 and abs(s.vz) < 0.02
    assert body.truth().roll_deg == pytest.approx(0.0, abs=1e-9)
    assert body.imu()[0] == pytest.approx((0.0, 0.0, body.thrust() / body.params.mass / G))


def test_free_fall() -> None:
    body = flying(z=10.0)
    run(body, 1.0)
    assert body.state.vz == pytest.approx(-G, rel=1e-6)
    assert body.state.z == pytest.approx(10.0 - G / 2, abs=0.01)
    acc_g, gyro = body.imu()
    assert acc_g == pytest.approx((0.0, 0.0, 0.0))  # an accelerometer in free fall reads 0
    assert gyro == (0.0, 0.0, 0.0)


def test_yaw_left_speeds_up_the_clockwise_pair() -> None:
    # m2 (back-right) and m4 (front-left) spin clockwise; their drag torque on
    # the body is counter-clockwise: yaw left, positive.
    body = flying()
    spin_up(body, (HOVER_PWM - 1000, HOVER_PWM + 1000, HOVER_PWM - 1000, HOVER_PWM + 1000))
    run(body, 0.2)
    assert body.state.r > 0
    assert body.yaw_rate > 0
    assert body.truth().yaw_deg > 0
    assert body.imu()[1][2] > 0
    # Roll and pitch stay zero: the pairs are diagonal.
    assert abs(body.truth().roll_deg) < 1e-9 and abs(body.truth().pitch_deg) < 1e-9


def test_roll_right_side_down_from_the_left_motors() -> None:
    body = flying()
    spin_up(body, (HOVER_PWM - 500, HOVER_PWM - 500, HOVER_PWM + 500, HOVER_PWM + 500))
    run(body, 0.1)
    assert body.state.p > 0  # about body x (forward)
    assert body.truth().roll_deg > 0  # the project's roll: right side down
    assert body.state.vy < 0  # tilted to the right, it slides right (-y)


def test_pitch_nose_up_from_the_front_motors() -> None:
    body = flying()
    spin_up(body, (HOVER_PWM + 500, HOVER_PWM - 500, HOVER_PWM - 500, HOVER_PWM + 500))
    run(body, 0.1)
    assert body.state.q < 0  # a negative rotation about body y (left) raises the nose
    assert body.truth().pitch_deg > 0  # the project's pitch: nose up
    assert body.state.vx < 0  # nose up: it backs away


def test_rest_on_the_ground_reads_plus_one_g() -> None:
    body = RigidBody(start=(1.0, 2.0, 90.0))
    spin_up(body, (20_000,) * 4)  # spinning, not enough to lift
    run(body, 0.5)
    s = body.state
    assert (s.x, s.y, s.z) == (1.0, 2.0, 0.0)
    assert s.on_ground and not body.airborne
    acc_g, gyro = body.imu()
    assert acc_g == pytest.approx((0.0, 0.0, 1.0))
    assert gyro == (0.0, 0.0, 0.0)
    assert body.truth().yaw_deg == pytest.approx(90.0)


def test_ground_holds_against_a_yaw_torque_and_lets_it_take_off() -> None:
    body = RigidBody()
    spin_up(body, (10_000, 30_000, 10_000, 30_000))  # a yaw torque, too little thrust
    run(body, 0.5)
    assert body.state.r == 0.0 and body.truth().yaw_deg == 0.0  # friction: no spinning
    body.set_pwm((45_000,) * 4)
    run(body, 0.5)
    assert body.state.z > 0.05 and body.airborne and not body.state.on_ground


def test_landing_stops_without_penetrating_or_sliding() -> None:
    body = flying(z=0.2)
    body.state.vx = 0.5
    run(body, 1.0)  # motors off: falls, lands
    s = body.state
    assert s.z == 0.0 and s.on_ground
    assert s.vx == s.vy == s.vz == 0.0
    x = s.x
    run(body, 0.5)
    assert s.x == x
    assert body.imu()[0] == pytest.approx((0.0, 0.0, 1.0))


def test_motor_lag_time_constants() -> None:
    body = RigidBody()
    target = body.params.rotor_speed(40_000)
    body.set_pwm((40_000,) * 4)
    run(body, 0.025)  # two rising time constants (12.5 ms): 86 %
    assert body.state.rotor_speed[0] == pytest.approx(target * (1 - math.exp(-2)), rel=1e-6)
    run(body, 0.5)
    body.set_pwm((0,) * 4)
    run(body, 0.025)  # one falling time constant: 37 % left
    assert body.state.rotor_speed[0] == pytest.approx(target * math.exp(-1), rel=1e-3)


def test_linear_drag_slows_the_drone() -> None:
    body = RigidBody(CrazyflieParams(linear_drag=0.01))
    body.state.z, body.state.on_ground, body.state.vx = 10.0, False, 1.0
    spin_up(body, (HOVER_PWM,) * 4)
    run(body, 0.5)
    assert 0.0 < body.state.vx < 1.0
    assert body.imu()[0][0] < 0  # the drag decelerates: specific force backwards


def test_quaternion_stays_normalised() -> None:
    body = flying(z=100.0)
    spin_up(body, (HOVER_PWM + 3000, HOVER_PWM, HOVER_PWM - 2000, HOVER_PWM + 500))
    run(body, 2.0)
    s = body.state
    assert math.sqrt(s.qw**2 + s.qx**2 + s.qy**2 + s.qz**2) == pytest.approx(1.0, abs=1e-12)


def test_euler_of_a_yaw_quaternion() -> None:
    roll, pitch, yaw = euler_zyx(*quat_from_yaw(135.0))
    assert (roll, pitch) == pytest.approx((0.0, 0.0))
    assert math.degrees(yaw) == pytest.approx(135.0)


def test_flow_drift_matches_the_kinematic_simulator_s() -> None:
    params = DroneParams()
    drift = FlowDrift(params, start=(0.0, 0.0, 0.0), seed=7)
    kinematic = SimDrone(params, seed=7)
    # Same seed, same per-flight errors as SimDrone.
    assert drift.est == kinematic.est
    for i in range(1, 201):  # 2 m along x in 1 cm steps
        drift.update(0.01 * i, 0.0, 0.005)
    ex, ey = drift.estimate_xy(2.0, 0.0)
    assert (ex, ey) != (2.0, 0.0)
    assert math.hypot(ex - 2.0, ey) < 0.3
    assert drift.yaw_error_deg != 0.0


def test_flow_drift_off_feeds_the_truth() -> None:
    drift = FlowDrift(DroneParams(drift=False), start=(1.0, 1.0, 30.0))
    body = RigidBody(start=(1.0, 1.0, 30.0))
    body.state.x = 3.0
    drift.update(3.0, 1.0, 0.005)
    position, quat = drift.external_pose(body)
    assert position == (3.0, 1.0, 0.0)
    assert quat == pytest.approx(body.quaternion_xyzw)


def test_external_pose_turns_the_attitude_by_the_yaw_error() -> None:
    drift = FlowDrift(DroneParams(yaw_bias_dpm=(60.0, 60.0), yaw_walk=0.0), seed=1)
    body = RigidBody(start=(0.0, 0.0, 10.0))
    drift.update(0.0, 0.0, 60.0)  # a minute of gyro bias: 60 deg of yaw error
    _, (qx, qy, qz, qw) = drift.external_pose(body)
    yaw = math.degrees(euler_zyx(qw, qx, qy, qz)[2])
    assert abs(yaw - 10.0) == pytest.approx(60.0, abs=1e-6)
    assert drift.estimate(body).yaw_deg == pytest.approx(yaw)
