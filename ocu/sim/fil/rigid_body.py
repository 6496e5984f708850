"""A rigid-body Crazyflie 2.1 driven by motor PWM, and what its IMU measures.

The constants are CrazySim's (spec/fil.md, "The Crazyflie model"): the airframe
of ``model.sdf.jinja`` (mass, inertia, rotor positions and spin directions) and
the motor model of ``crazysim_plugin.cpp`` (rotor speed from PWM, thrust
kf * omega^2, drag torque km * thrust, first-order speed lag), so that the
stock firmware's PID gains, tuned in CrazySim, fly it.

Frames: world x, y horizontal, z up from the floor; body x forward, y left, z up.
The attitude is the body-to-world quaternion (w, x, y, z). Rotors, seen from
above: m1 front-right and m3 back-left spin counter-clockwise, m2 back-right and
m4 front-left clockwise. A rotor's drag torque on the body opposes its spin, so
speeding up the clockwise pair (m2, m4) yaws the drone left (counter-clockwise).

The truth pose uses the project's conventions (ocu.sim.drone): yaw
counter-clockwise positive, roll > 0 with the right side down (a rotation about
body x), pitch > 0 nose up, which is minus the rotation about body y (y points
left, so a positive rotation about it lowers the nose).

Integration: semi-implicit Euler at a fixed step (1 ms, the IMU's period), the
motor lag integrated exactly for a constant command over the step, the
quaternion renormalised every step.

Ground contact at z = 0 is a constraint, not a spring: while the thrust cannot
lift the drone off the floor, it rests level (yaw kept), without sliding or
spinning, and its accelerometer reads +1 g along body z; as soon as the thrust's
vertical part exceeds the weight it takes off. A landing flattens it at once
(the frame is 9 cm wide; its tipping over is not modelled).

``FlowDrift`` makes the external pose fed to the firmware drift like the flow
deck's estimate does in the kinematic simulator, with the same parameters and
the same model (ocu.sim.drone.SimDrone).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass, field

from ocu.firmware import Pose
from ocu.sim.drone import (
    GRAVITY,
    GROUND_EPS,
    DroneParams,
    TruthPose,
    draw_flight_errors,
    flow_odometry_step,
    wrap_deg,
)

# Rotor layout in the body frame: (x, y) in m and spin seen from above
# (+1 counter-clockwise, -1 clockwise), in motor order m1..m4.
ARM_XY = 0.031  # m, |x| = |y| of every rotor (model.sdf.jinja)
ROTORS: tuple[tuple[float, float, int], ...] = (
    (+ARM_XY, -ARM_XY, +1),  # m1 front-right, ccw
    (-ARM_XY, -ARM_XY, -1),  # m2 back-right, cw
    (-ARM_XY, +ARM_XY, +1),  # m3 back-left, ccw
    (+ARM_XY, +ARM_XY, -1),  # m4 front-left, cw
)

PWM_MAX = 65535
IMU_PERIOD_S = 0.001  # the firmware's stabilizer steps once per IMU packet, at 1 kHz


@dataclass(frozen=True)
class CrazyflieParams:
    """The airframe and motors (CrazySim's model.sdf.jinja and crazysim_plugin.cpp)."""

    body_mass: float = 0.025  # kg
    rotor_mass: float = 0.0008  # kg, each of four
    body_inertia: tuple[float, float, float] = (1.657e-5, 1.666e-5, 2.926e-5)  # kg m^2
    kf: float = 1.7965e-8  # N/(rad/s)^2, thrust per rotor = kf * omega^2
    km: float = 0.005964552  # m, drag torque = km * thrust
    tau_up_s: float = 0.0125  # s, rotor speed lag while speeding up
    tau_down_s: float = 0.025  # s, and while slowing down
    pwm_slope: float = 0.04076521  # rad/s per PWM count
    pwm_offset: float = 380.8359  # rad/s
    pwm_min: int = 1000  # below this PWM the rotor stands still
    linear_drag: float = 0.0  # N/(m/s), optional air drag on the translation
    gravity: float = GRAVITY  # m/s^2, the simulator's g (the firmware calibrates its scale)

    def __post_init__(self) -> None:
        for name in ("body_mass", "kf", "km", "tau_up_s", "tau_down_s", "gravity"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"CrazyflieParams.{name} must be finite and > 0, got {value}")
        if self.rotor_mass < 0 or self.linear_drag < 0 or min(self.body_inertia) <= 0:
            raise ValueError("rotor_mass and linear_drag must be >= 0, the inertia > 0")

    @property
    def mass(self) -> float:
        return self.body_mass + 4 * self.rotor_mass

    @property
    def inertia(self) -> tuple[float, float, float]:
        """Principal moments (kg m^2): the body's plus the rotors as point masses in
        the rotor plane (the model's symmetry makes the products of inertia zero)."""
        ixx, iyy, izz = self.body_inertia
        m = self.rotor_mass
        return (
            ixx + sum(m * y * y for _, y, _ in ROTORS),
            iyy + sum(m * x * x for x, _, _ in ROTORS),
            izz + sum(m * (x * x + y * y) for x, y, _ in ROTORS),
        )

    def rotor_speed(self, pwm: int) -> float:
        """Steady rotor speed (rad/s) for a PWM command."""
        return 0.0 if pwm < self.pwm_min else self.pwm_slope * pwm + self.pwm_offset

    def hover_pwm(self) -> float:
        """PWM at which four rotors carry the weight."""
        omega = math.sqrt(self.mass * self.gravity / (4 * self.kf))
        return (omega - self.pwm_offset) / self.pwm_slope


@dataclass
class RigidBodyState:
    """The truth state. Position and velocity in the world frame, angular rate in
    the body frame, attitude the body-to-world quaternion."""

    x: float = 0.0  # m
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0  # m/s
    vy: float = 0.0
    vz: float = 0.0
    qw: float = 1.0
    qx: float = 0.0
    qy: float = 0.0
    qz: float = 0.0
    p: float = 0.0  # rad/s about body x
    q: float = 0.0  # about body y
    r: float = 0.0  # about body z
    rotor_speed: list[float] = field(default_factory=lambda: [0.0] * 4)  # rad/s, m1..m4
    on_ground: bool = True
    # What the IMU measures at the end of the last step (body frame).
    specific_force: tuple[float, float, float] = (0.0, 0.0, GRAVITY)  # m/s^2
    t: float = 0.0  # s, simulated time


def quat_from_yaw(yaw_deg: float) -> tuple[float, float, float, float]:
    """(w, x, y, z) of a rotation about world z."""
    half = math.radians(yaw_deg) / 2
    return math.cos(half), 0.0, 0.0, math.sin(half)


def quat_multiply(
    a: tuple[float, float, float, float], b: tuple[float, float, float, float]
) -> tuple[float, float, float, float]:
    """Hamilton product a * b of (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def euler_zyx(qw: float, qx: float, qy: float, qz: float) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians of a body-to-world quaternion, intrinsic
    z-y-x (aerospace) order, rotations about body x, body y and world z."""
    roll = math.atan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy))
    sin_pitch = max(-1.0, min(1.0, 2 * (qw * qy - qz * qx)))
    pitch = math.asin(sin_pitch)
    yaw = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    return roll, pitch, yaw


class RigidBody:
    """The Crazyflie's 6-DoF dynamics; `step` advances one fixed step."""

    def __init__(
        self,
        params: CrazyflieParams | None = None,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        dt: float = IMU_PERIOD_S,
    ) -> None:
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be finite and > 0, got {dt}")
        self.params = p = params or CrazyflieParams()
        x0, y0, yaw0 = (float(v) for v in start)
        if not all(math.isfinite(v) for v in (x0, y0, yaw0)):
            raise ValueError(f"start must be finite (x, y, yaw_deg), got {start}")
        qw, qx, qy, qz = quat_from_yaw(yaw0)
        self.state = RigidBodyState(x=x0, y=y0, qw=qw, qx=qx, qy=qy, qz=qz)
        self.state.specific_force = (0.0, 0.0, p.gravity)
        self.dt = dt
        # Everything the step needs, precomputed: the step runs 1000 times a
        # second in pure Python.
        self._inv_mass = 1.0 / p.mass
        self._inertia = p.inertia
        self._alpha_up = 1.0 - math.exp(-dt / p.tau_up_s)
        self._alpha_down = 1.0 - math.exp(-dt / p.tau_down_s)
        self._pwm = (0, 0, 0, 0)
        self._omega_cmd = [0.0] * 4
        self.force_world = (0.0, 0.0, 0.0)  # N, an external push (fault injection)

    # -- inputs

    def set_pwm(self, pwm: tuple[int, int, int, int]) -> None:
        """The firmware's latest motor command, held until the next one."""
        if pwm == self._pwm:
            return
        self._pwm = pwm
        p = self.params
        self._omega_cmd = [p.rotor_speed(v) for v in pwm]

    @property
    def pwm(self) -> tuple[int, int, int, int]:
        return self._pwm

    # -- the step

    def step(self) -> None:
        """Advance one step of `dt` seconds."""
        s, p, dt = self.state, self.params, self.dt
        # Rotors: first-order lag, faster when speeding up than when slowing down.
        speeds = s.rotor_speed
        thrust = 0.0
        tau_x = tau_y = tau_z = 0.0
        kf, km = p.kf, p.km
        for i, (rx, ry, spin) in enumerate(ROTORS):
            w, cmd = speeds[i], self._omega_cmd[i]
            w += (cmd - w) * (self._alpha_up if cmd > w else self._alpha_down)
            speeds[i] = w
            f = kf * w * w
            thrust += f
            tau_x += ry * f  # r x (0, 0, f)
            tau_y -= rx * f
            tau_z -= spin * km * f  # drag torque opposes the spin
        qw, qx, qy, qz = s.qw, s.qx, s.qy, s.qz
        # Body z in the world: the thrust's direction (third column of R).
        zx = 2 * (qx * qz + qw * qy)
        zy = 2 * (qy * qz - qw * qx)
        zz = 1 - 2 * (qx * qx + qy * qy)
        im = self._inv_mass
        drag = p.linear_drag
        fx, fy, fz = self.force_world
        # Specific force (what an accelerometer measures), world frame.
        sfx = (thrust * zx - drag * s.vx + fx) * im
        sfy = (thrust * zy - drag * s.vy + fy) * im
        sfz = (thrust * zz - drag * s.vz + fz) * im
        g = p.gravity
        if s.on_ground and sfz <= g:
            self._rest()
            s.t += dt
            return
        s.on_ground = False
        s.vx += sfx * dt
        s.vy += sfy * dt
        s.vz += (sfz - g) * dt
        s.x += s.vx * dt
        s.y += s.vy * dt
        s.z += s.vz * dt
        # Euler's equations in the body frame: I w' = tau - w x (I w).
        ixx, iyy, izz = self._inertia
        wp, wq, wr = s.p, s.q, s.r
        s.p = wp + dt * (tau_x - (izz - iyy) * wq * wr) / ixx
        s.q = wq + dt * (tau_y - (ixx - izz) * wr * wp) / iyy
        s.r = wr + dt * (tau_z - (iyy - ixx) * wp * wq) / izz
        # q' = q * (0, w) / 2, with the new rate (semi-implicit), then renormalise.
        h = 0.5 * dt
        wp, wq, wr = s.p, s.q, s.r
        nw = qw + h * (-qx * wp - qy * wq - qz * wr)
        nx = qx + h * (qw * wp + qy * wr - qz * wq)
        ny = qy + h * (qw * wq - qx * wr + qz * wp)
        nz = qz + h * (qw * wr + qx * wq - qy * wp)
        norm = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        s.qw, s.qx, s.qy, s.qz = nw * norm, nx * norm, ny * norm, nz * norm
        if s.z <= 0.0:
            self._rest()
        else:
            s.specific_force = self._to_body(sfx, sfy, sfz)
        s.t += dt

    def _rest(self) -> None:
        """On the floor: level, still, the floor carrying what the rotors do not."""
        s = self.state
        s.on_ground = True
        s.z = 0.0
        s.vx = s.vy = s.vz = 0.0
        s.p = s.q = s.r = 0.0
        # Keep the heading, drop roll and pitch.
        yaw = math.atan2(2 * (s.qw * s.qz + s.qx * s.qy), 1 - 2 * (s.qy * s.qy + s.qz * s.qz))
        s.qw, s.qx, s.qy, s.qz = quat_from_yaw(math.degrees(yaw))
        s.specific_force = (0.0, 0.0, self.params.gravity)

    def _to_body(self, wx: float, wy: float, wz: float) -> tuple[float, float, float]:
        """A world vector in the body frame (R^T v)."""
        s = self.state
        qw, qx, qy, qz = s.qw, s.qx, s.qy, s.qz
        return (
            (1 - 2 * (qy * qy + qz * qz)) * wx
            + 2 * (qx * qy + qw * qz) * wy
            + 2 * (qx * qz - qw * qy) * wz,
            2 * (qx * qy - qw * qz) * wx
            + (1 - 2 * (qx * qx + qz * qz)) * wy
            + 2 * (qy * qz + qw * qx) * wz,
            2 * (qx * qz + qw * qy) * wx
            + 2 * (qy * qz - qw * qx) * wy
            + (1 - 2 * (qx * qx + qy * qy)) * wz,
        )

    # -- what sensors and the simulator read

    def imu(self) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        """(specific force in g, angular rate in deg/s), body frame: the IMU packet."""
        s = self.state
        g = self.params.gravity
        fx, fy, fz = s.specific_force
        d = 180.0 / math.pi
        return (fx / g, fy / g, fz / g), (s.p * d, s.q * d, s.r * d)

    def truth(self) -> TruthPose:
        s = self.state
        roll, pitch, yaw = euler_zyx(s.qw, s.qx, s.qy, s.qz)
        return TruthPose(
            s.x, s.y, s.z, wrap_deg(math.degrees(yaw)), math.degrees(roll), -math.degrees(pitch)
        )

    @property
    def yaw_rate(self) -> float:
        """Rate of the yaw angle, deg/s (z-y-x Euler rates from the body rates)."""
        s = self.state
        roll, pitch, _ = euler_zyx(s.qw, s.qx, s.qy, s.qz)
        cos_pitch = math.cos(pitch)
        if abs(cos_pitch) < 1e-6:
            return 0.0
        return math.degrees((s.q * math.sin(roll) + s.r * math.cos(roll)) / cos_pitch)

    @property
    def airborne(self) -> bool:
        return self.state.z > GROUND_EPS

    @property
    def quaternion_xyzw(self) -> tuple[float, float, float, float]:
        s = self.state
        return s.qx, s.qy, s.qz, s.qw

    def thrust(self) -> float:
        """Total rotor thrust now, N."""
        kf = self.params.kf
        return sum(kf * w * w for w in self.state.rotor_speed)


class FlowDrift:
    """The flow deck's drift, applied to the pose the firmware is given.

    The model and its parameters are the kinematic simulator's (DroneParams's
    drift fields; `draw_flight_errors` and `flow_odometry_step` of
    ocu.sim.drone), fed with the rigid body's true displacement, and the random
    stream is seeded as SimDrone's: one seed gives the same per-flight errors
    in both simulators.
    """

    def __init__(
        self,
        params: DroneParams | None = None,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        seed: int = 0,
    ) -> None:
        self.params = params or DroneParams()
        self._rng = random.Random(seed)
        self.est = draw_flight_errors(self.params, self._rng, float(start[0]), float(start[1]))
        self._last_xy = (float(start[0]), float(start[1]))

    def update(self, x: float, y: float, dt: float) -> None:
        """Advance the estimate by the true move since the last call (dt seconds)."""
        lx, ly = self._last_xy
        self._last_xy = (x, y)
        if not self.params.drift:
            return
        flow_odometry_step(self.est, self.params, self._rng, x - lx, y - ly, dt)

    @property
    def yaw_error_deg(self) -> float:
        return self.est.yaw_err if self.params.drift else 0.0

    def estimate_xy(self, x: float, y: float) -> tuple[float, float]:
        """The drifted horizontal position (the truth when drift is off)."""
        if not self.params.drift:
            return x, y
        return self.est.x, self.est.y

    def external_pose(
        self, body: RigidBody
    ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """(position, quaternion x y z w) of the drifted pose: the estimate's x, y,
        the true height (the ToF ranger does not drift), the attitude turned by
        the yaw error about world z."""
        s = body.state
        ex, ey = self.estimate_xy(s.x, s.y)
        qw, qx, qy, qz = quat_multiply(quat_from_yaw(self.yaw_error_deg), (s.qw, s.qx, s.qy, s.qz))
        return (ex, ey, s.z), (qx, qy, qz, qw)

    def estimate(self, body: RigidBody) -> Pose:
        s = body.state
        ex, ey = self.estimate_xy(s.x, s.y)
        yaw = body.truth().yaw_deg
        return Pose(ex, ey, s.z, wrap_deg(yaw + self.yaw_error_deg))


__all__ = [
    "IMU_PERIOD_S",
    "PWM_MAX",
    "ROTORS",
    "CrazyflieParams",
    "FlowDrift",
    "RigidBody",
    "RigidBodyState",
    "euler_zyx",
    "quat_from_yaw",
    "quat_multiply",
]
