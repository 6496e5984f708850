"""The simulated Crazyflie 2.1: truth dynamics and a drifting onboard estimate.

`SimDrone` is an `ocu.onboard.Airframe`: the firmware's state machine sees only
`estimate()` (what the flow deck and the Kalman filter would report) and its
setpoints go to `apply()`, which plays the Crazyflie's cascaded controllers:

- VELOCITY: body-frame forward velocity and yaw rate, tracked with first-order
  lags and bounded acceleration (the PID's response, spec/sim.md), at the
  commanded height.
- HOLD / CLIMB / LAND: position setpoints **in the estimate's frame**. The real
  position controller closes its loop on the estimate, so when the estimate
  has drifted the true drone ends up offset by that drift; here a P position
  loop on the estimate feeds the same velocity lag, which gives exactly that.
- MOTORS_OFF / NONE: no thrust. On the ground nothing moves; in the air the
  drone falls to the floor.

Frames and signs (as the planner's, spec/planner.md): world x, y in metres, z up
from the floor; yaw in degrees, counter-clockwise positive; body x forward, body
y to the left. Tilt follows the aviation convention the camera uses: pitch > 0
is nose up, roll > 0 is the right side down. A quadrotor tilts into its
acceleration, so accelerating forward pitches the nose down
(pitch = -atan(a_forward / g)) and accelerating to the left lowers the left
side (roll = -atan(a_left / g)).

The estimate starts equal to the truth at the start pose (the Kalman filter is
initialised there, as `kalman.initialX/Y/Yaw` allow) and then drifts with the
distance flown (odometry scale and heading errors, a random walk) and with
time (a yaw-gyro bias), all seeded. Height comes from the ToF ranger, which does
not drift, so the estimate's z is the true z.

The step is a fixed pipeline of stages built once in `__init__` from the
parameters (crazyflow style): the drift switch picks the estimator stage there,
not at every tick.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol

from ocu.firmware import Pose, Setpoint, SmOutput

GRAVITY = 9.81  # m/s^2

# Below this height (m) the drone stands on the floor: no horizontal motion,
# and touching an obstacle there is not a crash.
GROUND_EPS = 0.01


class FootprintLike(Protocol):
    """An obstacle's oriented 2-D rectangle (ocu.sim.world.Footprint)."""

    cx: float  # m, centre, world
    cy: float
    sx: float  # m, full side length along the rectangle's own x axis
    sy: float  # m, full side length along its y axis
    yaw_deg: float  # deg, rotation of the rectangle's x axis from world x


@dataclass(frozen=True)
class DroneParams:
    """How the simulated Crazyflie flies and how its estimate drifts."""

    # -- the low-level controllers (spec/sim.md: lag 0.2-0.3 s, ~0.1 s for yaw)
    vel_tau_s: float = 0.25  # s, horizontal velocity lag
    yaw_tau_s: float = 0.1  # s, yaw-rate lag
    max_accel: float = 2.0  # m/s^2, bound on the horizontal acceleration (world vector)
    max_yaw_accel_dps2: float = 720.0  # deg/s^2, bound on the yaw acceleration
    # Position loop of HOLD/CLIMB/LAND (on the estimate). With the 0.25 s velocity
    # lag a gain of 2 /s gives damping ~0.7, like the stock position PID's Kp = 2.
    pos_gain: float = 2.0  # 1/s
    max_pos_speed: float = 1.0  # m/s, velocity cap of the position loop
    yaw_gain: float = 3.0  # 1/s, yaw-angle loop of the position setpoints
    max_hold_yaw_rate_dps: float = 90.0  # deg/s
    # -- vertical: a P loop on the height feeding a fast vertical-speed lag
    z_gain: float = 5.0  # 1/s
    max_vz: float = 1.0  # m/s
    vz_tau_s: float = 0.1  # s
    # -- geometry
    collision_radius: float = 0.065  # m, frame plus propellers (spec/sim.md)
    cut_motors_on_crash: bool = True  # a Crazyflie that hits a box tumbles down
    # -- estimate drift (drift=False: estimate == truth)
    drift: bool = True
    odometry_scale_sd: float = 0.02  # per-flight scale error of the flow odometry (fraction)
    heading_offset_sd_deg: float = 0.5  # per-flight rotation of the odometry, deg
    pos_walk: float = 0.03  # m/sqrt(m): random walk per axis, per sqrt of metres flown
    yaw_bias_dpm: tuple[float, float] = (0.5, 1.0)  # deg/min, magnitude range of the bias
    yaw_walk: float = 0.02  # deg/sqrt(s), yaw random walk on top of the bias
    # -- bookkeeping
    history_every: int = 10  # record one history sample every this many apply() calls

    def __post_init__(self) -> None:
        positive = (
            "vel_tau_s",
            "yaw_tau_s",
            "max_accel",
            "max_yaw_accel_dps2",
            "pos_gain",
            "max_pos_speed",
            "yaw_gain",
            "max_hold_yaw_rate_dps",
            "z_gain",
            "max_vz",
            "vz_tau_s",
            "collision_radius",
        )
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"DroneParams.{name} must be finite and > 0, got {value}")
        for name in ("odometry_scale_sd", "heading_offset_sd_deg", "pos_walk", "yaw_walk"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"DroneParams.{name} must be finite and >= 0, got {value}")
        lo, hi = self.yaw_bias_dpm
        if not 0.0 <= lo <= hi:
            raise ValueError(f"DroneParams.yaw_bias_dpm must be 0 <= lo <= hi, got {(lo, hi)}")
        if self.history_every < 1:
            raise ValueError(f"DroneParams.history_every must be >= 1, got {self.history_every}")

    def replace(self, **changes: Any) -> DroneParams:
        return replace(self, **changes)


@dataclass(frozen=True)
class TruthPose:
    """Where the drone really is (world frame)."""

    x: float  # m
    y: float  # m
    z: float  # m, above the floor
    yaw_deg: float  # deg, in (-180, 180]
    roll_deg: float  # deg, > 0: right side down
    pitch_deg: float  # deg, > 0: nose up


@dataclass(frozen=True)
class HistorySample:
    t: float  # s, simulated time since the drone was made
    truth: TruthPose
    estimate: Pose


@dataclass
class DroneState:
    """The truth state; world frame unless said otherwise."""

    x: float = 0.0  # m
    y: float = 0.0  # m
    z: float = 0.0  # m
    yaw: float = 0.0  # deg, unwrapped (continuous)
    vx: float = 0.0  # m/s, world
    vy: float = 0.0  # m/s, world
    vz: float = 0.0  # m/s
    yaw_rate: float = 0.0  # deg/s
    ax: float = 0.0  # m/s^2, world, horizontal acceleration of the last step
    ay: float = 0.0
    roll: float = 0.0  # deg, > 0: right side down
    pitch: float = 0.0  # deg, > 0: nose up
    thrust: bool = False  # motors producing lift this step


@dataclass
class EstimateState:
    """The onboard estimate and the drift that separates it from the truth."""

    x: float = 0.0  # m, estimate frame
    y: float = 0.0
    yaw_err: float = 0.0  # deg, estimate yaw minus true yaw
    scale: float = 1.0  # odometry scale (per flight)
    heading_offset: float = 0.0  # deg, odometry rotation (per flight)
    yaw_bias_dps: float = 0.0  # deg/s, gyro bias (per flight)


@dataclass
class Command:
    """What the controllers were asked for this step (output of the first stage)."""

    vx: float = 0.0  # m/s, desired world velocity
    vy: float = 0.0
    yaw_rate: float = 0.0  # deg/s, desired
    z: float = 0.0  # m, desired height
    thrust: bool = False


def wrap_deg(angle: float) -> float:
    """An angle in degrees brought into (-180, 180]."""
    a = math.fmod(angle, 360.0)
    if a > 180.0:
        a -= 360.0
    elif a <= -180.0:
        a += 360.0
    return a


def signed_distance(x: float, y: float, fp: FootprintLike) -> float:
    """Distance (m) from the point to the oriented rectangle; negative inside
    (minus the depth to the nearest edge), 0 on its boundary."""
    c, s = math.cos(math.radians(fp.yaw_deg)), math.sin(math.radians(fp.yaw_deg))
    dx, dy = x - fp.cx, y - fp.cy
    qx = abs(c * dx + s * dy) - fp.sx / 2
    qy = abs(-s * dx + c * dy) - fp.sy / 2
    outside = math.hypot(max(qx, 0.0), max(qy, 0.0))
    inside = min(max(qx, qy), 0.0)
    return outside + inside


def room_contains(room: Any, x: float, y: float) -> bool:
    """Whether (x, y) lies in the room: None (no walls), an object with
    `contains(x, y)`, one with xmin/ymin/xmax/ymax, or a tuple of those four."""
    if room is None:
        return True
    if hasattr(room, "contains"):
        return bool(room.contains(x, y))
    if hasattr(room, "xmin"):
        return room.xmin <= x <= room.xmax and room.ymin <= y <= room.ymax
    xmin, ymin, xmax, ymax = room
    return xmin <= x <= xmax and ymin <= y <= ymax


def draw_flight_errors(
    params: DroneParams, rng: random.Random, x: float, y: float
) -> EstimateState:
    """The estimate at the start pose, with this flight's odometry scale,
    misalignment and yaw-gyro bias drawn from rng (none without drift)."""
    est = EstimateState(x=x, y=y)
    if params.drift:
        lo, hi = params.yaw_bias_dpm
        sign = 1.0 if rng.random() < 0.5 else -1.0
        est.scale = 1.0 + rng.gauss(0.0, params.odometry_scale_sd)
        est.heading_offset = rng.gauss(0.0, params.heading_offset_sd_deg)
        est.yaw_bias_dps = sign * rng.uniform(lo, hi) / 60.0
    return est


def flow_odometry_step(
    est: EstimateState, params: DroneParams, rng: random.Random, dx: float, dy: float, dt: float
) -> None:
    """Flow odometry: the true displacement (dx, dy), seen in the body frame,
    is put back into the estimate's frame with the estimated yaw (plus a fixed
    misalignment) and the per-flight scale, plus a random walk whose variance
    grows with the distance; the yaw integrates a biased gyro."""
    est.yaw_err += est.yaw_bias_dps * dt + params.yaw_walk * math.sqrt(dt) * rng.gauss(0.0, 1.0)
    ds = math.hypot(dx, dy)
    if ds == 0.0:
        return
    rot = math.radians(est.yaw_err + est.heading_offset)
    c, sn = math.cos(rot), math.sin(rot)
    walk = params.pos_walk * math.sqrt(ds)
    est.x += est.scale * (c * dx - sn * dy) + walk * rng.gauss(0.0, 1.0)
    est.y += est.scale * (sn * dx + c * dy) + walk * rng.gauss(0.0, 1.0)


Stage = Callable[[float], None]


class SimDrone:
    """A simulated Crazyflie with a flow-deck estimate (see the module docstring)."""

    def __init__(
        self,
        params: DroneParams | None = None,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        seed: int = 0,
    ) -> None:
        self.params = p = params or DroneParams()
        x0, y0, yaw0 = (float(v) for v in start)
        if not all(math.isfinite(v) for v in (x0, y0, yaw0)):
            raise ValueError(f"start must be finite (x, y, yaw_deg), got {start}")
        self.state = DroneState(x=x0, y=y0, yaw=yaw0)
        self._rng = random.Random(seed)
        self.est = draw_flight_errors(p, self._rng, x0, y0)
        self.t = 0.0  # s, simulated time (sum of apply()'s dt)
        self.distance_flown = 0.0  # m, true horizontal path length
        self.crashed = False
        self.crash_reason: str | None = None
        self.collision: FootprintLike | None = None  # the first obstacle touched
        self.history: list[HistorySample] = []
        self._steps = 0
        self._cmd = Command()
        self._step_dx = self._step_dy = 0.0  # m, true displacement of the last step
        self._last_out: SmOutput | None = None
        # The fixed step pipeline (crazyflow: construct the step at initialisation).
        self._stages: tuple[Stage, ...] = (
            self._control,
            self._horizontal,
            self._yaw,
            self._vertical,
            self._tilt,
            self._estimate_with_drift if p.drift else self._estimate_exact,
            self._record,
        )
        self._record_sample()

    # -- the Airframe protocol

    def estimate(self) -> Pose:
        s, e = self.state, self.est
        return Pose(e.x, e.y, s.z, wrap_deg(s.yaw + e.yaw_err))

    def apply(self, out: SmOutput, dt: float) -> None:
        if not dt > 0:
            raise ValueError(f"dt must be > 0, got {dt}")
        self._last_out = out
        for stage in self._stages:
            stage(dt)

    # -- what the simulator reads

    def truth(self) -> TruthPose:
        s = self.state
        return TruthPose(s.x, s.y, s.z, wrap_deg(s.yaw), s.roll, s.pitch)

    @property
    def airborne(self) -> bool:
        return self.state.z > GROUND_EPS

    @property
    def yaw_rate(self) -> float:
        """True yaw rate, deg/s (the camera's motion blur)."""
        return self.state.yaw_rate

    @property
    def body_velocity(self) -> tuple[float, float]:
        """True (forward, left) velocity, m/s."""
        s = self.state
        c, sn = math.cos(math.radians(s.yaw)), math.sin(math.radians(s.yaw))
        return c * s.vx + sn * s.vy, -sn * s.vx + c * s.vy

    def estimate_error(self) -> float:
        """Horizontal distance (m) between the estimate and the truth."""
        return math.hypot(self.est.x - self.state.x, self.est.y - self.state.y)

    def collided_with(self, footprints: Iterable[FootprintLike]) -> FootprintLike | None:
        """The first footprint within the collision radius of the true position."""
        s, r = self.state, self.params.collision_radius
        for fp in footprints:
            if signed_distance(s.x, s.y, fp) <= r:
                return fp
        return None

    def clearance(self, footprints: Iterable[FootprintLike]) -> float:
        """Smallest gap (m) between the drone's disc and any footprint (inf if none);
        negative once they overlap."""
        s, r = self.state, self.params.collision_radius
        return min((signed_distance(s.x, s.y, fp) - r for fp in footprints), default=math.inf)

    def check(self, footprints: Sequence[FootprintLike], room: Any = None) -> FootprintLike | None:
        """Per-tick contact check: records the first collision and sets `crashed`
        when the drone touches an obstacle in the air or leaves the room."""
        hit = self.collided_with(footprints)
        if hit is not None and self.collision is None:
            self.collision = hit
        if not self.crashed and self.airborne:
            if hit is not None:
                self._crash("collision")
            elif not room_contains(room, self.state.x, self.state.y):
                self._crash("left the room")
        return hit

    def _crash(self, reason: str) -> None:
        self.crashed = True
        self.crash_reason = reason

    # -- the stages

    def _control(self, dt: float) -> None:
        """The setpoint, turned into desired world velocity, yaw rate and height.

        Position setpoints are in the estimate's frame, and so are the errors
        the loop closes on; the desired velocity is then turned from the
        estimate's frame into the body frame (the controller's own frame) and
        from the body into the world with the true yaw.
        """
        out, s, e, p, cmd = self._last_out, self.state, self.est, self.params, self._cmd
        assert out is not None
        kind = out.setpoint
        cut = self.crashed and p.cut_motors_on_crash
        cmd.thrust = not cut and kind not in (Setpoint.NONE, Setpoint.MOTORS_OFF)
        cmd.z = out.z
        if not cmd.thrust:
            cmd.vx = cmd.vy = cmd.yaw_rate = 0.0
            return
        yaw = math.radians(s.yaw)
        if kind == Setpoint.VELOCITY:
            fwd, left = out.vx, out.vy
            cmd.yaw_rate = out.yaw_rate
        else:  # CLIMB, HOLD, LAND: position in the estimate's frame
            ex, ey = out.x - e.x, out.y - e.y
            vx_e, vy_e = p.pos_gain * ex, p.pos_gain * ey
            speed = math.hypot(vx_e, vy_e)
            if speed > p.max_pos_speed:
                vx_e, vy_e = vx_e * p.max_pos_speed / speed, vy_e * p.max_pos_speed / speed
            yaw_e = math.radians(s.yaw + e.yaw_err)
            c, sn = math.cos(yaw_e), math.sin(yaw_e)
            fwd, left = c * vx_e + sn * vy_e, -sn * vx_e + c * vy_e
            rate = p.yaw_gain * wrap_deg(out.yaw_deg - (s.yaw + e.yaw_err))
            cmd.yaw_rate = max(-p.max_hold_yaw_rate_dps, min(p.max_hold_yaw_rate_dps, rate))
        c, sn = math.cos(yaw), math.sin(yaw)
        cmd.vx, cmd.vy = c * fwd - sn * left, sn * fwd + c * left

    def _horizontal(self, dt: float) -> None:
        """Velocity lag with a bounded acceleration; no thrust: coasting (in the
        air) or standing (on the floor)."""
        s, p, cmd = self.state, self.params, self._cmd
        self._step_dx = self._step_dy = 0.0
        if not self.airborne and s.vz <= 0.0:
            s.vx = s.vy = s.ax = s.ay = 0.0  # standing on the floor
            return
        if not cmd.thrust:
            s.ax = s.ay = 0.0  # falling: nothing pushes sideways (drag ignored)
        else:
            k = 1.0 / p.vel_tau_s
            ax, ay = (cmd.vx - s.vx) * k, (cmd.vy - s.vy) * k
            a = math.hypot(ax, ay)
            if a > p.max_accel:
                ax, ay = ax * p.max_accel / a, ay * p.max_accel / a
            # Do not overshoot the setpoint within one step (dt may exceed tau).
            if a * dt > math.hypot(cmd.vx - s.vx, cmd.vy - s.vy) > 0:
                ax, ay = (cmd.vx - s.vx) / dt, (cmd.vy - s.vy) / dt
            s.ax, s.ay = ax, ay
        s.vx += s.ax * dt
        s.vy += s.ay * dt
        dx, dy = s.vx * dt, s.vy * dt
        s.x += dx
        s.y += dy
        self.distance_flown += math.hypot(dx, dy)
        self._step_dx, self._step_dy = dx, dy

    def _yaw(self, dt: float) -> None:
        s, p, cmd = self.state, self.params, self._cmd
        if not cmd.thrust or (not self.airborne and s.vz <= 0.0):
            s.yaw_rate = 0.0
            return
        acc = (cmd.yaw_rate - s.yaw_rate) / p.yaw_tau_s
        acc = max(-p.max_yaw_accel_dps2, min(p.max_yaw_accel_dps2, acc))
        step = acc * dt
        gap = cmd.yaw_rate - s.yaw_rate
        s.yaw_rate = cmd.yaw_rate if abs(step) >= abs(gap) else s.yaw_rate + step
        s.yaw += s.yaw_rate * dt

    def _vertical(self, dt: float) -> None:
        s, p, cmd = self.state, self.params, self._cmd
        if cmd.thrust:
            vz_cmd = max(-p.max_vz, min(p.max_vz, p.z_gain * (cmd.z - s.z)))
            s.vz += (vz_cmd - s.vz) * min(dt / p.vz_tau_s, 1.0)
        else:
            s.vz -= GRAVITY * dt
        s.z += s.vz * dt
        if s.z <= 0.0:
            s.z = 0.0
            s.vz = max(s.vz, 0.0)
            if not cmd.thrust:  # on the floor without thrust: everything stops
                s.vx = s.vy = s.yaw_rate = 0.0
        s.thrust = cmd.thrust

    def _tilt(self, dt: float) -> None:
        """Roll and pitch that produce this step's acceleration (see the module
        docstring for the signs); level on the floor or when falling."""
        s = self.state
        if not s.thrust or not self.airborne:
            s.roll = s.pitch = 0.0
            return
        c, sn = math.cos(math.radians(s.yaw)), math.sin(math.radians(s.yaw))
        a_fwd = c * s.ax + sn * s.ay
        a_left = -sn * s.ax + c * s.ay
        s.pitch = -math.degrees(math.atan2(a_fwd, GRAVITY))
        s.roll = -math.degrees(math.atan2(a_left, GRAVITY))

    def _estimate_exact(self, dt: float) -> None:
        self.est.x, self.est.y = self.state.x, self.state.y

    def _estimate_with_drift(self, dt: float) -> None:
        flow_odometry_step(self.est, self.params, self._rng, self._step_dx, self._step_dy, dt)

    def _record(self, dt: float) -> None:
        self.t += dt
        self._steps += 1
        if self._steps % self.params.history_every == 0:
            self._record_sample()

    def _record_sample(self) -> None:
        self.history.append(HistorySample(self.t, self.truth(), self.estimate()))


__all__ = [
    "GRAVITY",
    "Command",
    "DroneParams",
    "DroneState",
    "EstimateState",
    "FootprintLike",
    "HistorySample",
    "SimDrone",
    "TruthPose",
    "draw_flight_errors",
    "flow_odometry_step",
    "room_contains",
    "signed_distance",
    "wrap_deg",
]
