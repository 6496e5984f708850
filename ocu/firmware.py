"""The drone's C (planner and state machine) as Python objects.

`ocu._firmware` is the cffi build of `firmware_app/*.c`: the very code that
flies. This module only marshals values between dataclasses and the C structs;
all behaviour, defaults included, comes from the C.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from ocu._firmware import ffi, lib

T = TypeVar("T")


def _py(value: Any) -> Any:
    """A C field as a Python value: arrays become tuples."""
    if isinstance(value, ffi.CData) and ffi.typeof(value).kind == "array":
        return tuple(value)
    return value


def struct_to_dataclass(cls: type[T], cdata: Any) -> T:
    """Reads the fields of `cls` (named as in C) from a C struct."""
    return cls(**{f.name: _py(getattr(cdata, f.name)) for f in dataclasses.fields(cls)})


def dataclass_to_struct(ctype: str, obj: Any) -> Any:
    """A new C struct `ctype` filled from a dataclass with the C field names."""
    cdata = ffi.new(ctype + " *")
    for f in dataclasses.fields(obj):
        setattr(cdata, f.name, getattr(obj, f.name))
    return cdata


class State(enum.IntEnum):
    """The states the OCU and the drone share (the wire numbers)."""

    GROUND = lib.SM_STATE_GROUND
    HOVERING = lib.SM_STATE_HOVERING
    READY = lib.SM_STATE_READY
    STOPPING = lib.SM_STATE_STOPPING


class Setpoint(enum.IntEnum):
    """What the firmware commands on a tick."""

    NONE = lib.SM_SETPOINT_NONE
    CLIMB = lib.SM_SETPOINT_CLIMB
    HOLD = lib.SM_SETPOINT_HOLD
    VELOCITY = lib.SM_SETPOINT_VELOCITY
    LAND = lib.SM_SETPOINT_LAND
    MOTORS_OFF = lib.SM_SETPOINT_MOTORS_OFF


class Event(enum.IntEnum):
    """Events the drone reports in STATE."""

    NONE = lib.SM_EVENT_NONE
    COMMAND_ACCEPTED = lib.SM_EVENT_COMMAND_ACCEPTED
    COMMAND_REFUSED = lib.SM_EVENT_COMMAND_REFUSED
    HOVERING = lib.SM_EVENT_HOVERING
    WAYPOINT_REACHED = lib.SM_EVENT_WAYPOINT_REACHED
    FINAL_REACHED = lib.SM_EVENT_FINAL_REACHED
    LANDED = lib.SM_EVENT_LANDED
    PERCEPTION_LOST = lib.SM_EVENT_PERCEPTION_LOST
    PERCEPTION_RESUMED = lib.SM_EVENT_PERCEPTION_RESUMED
    LINK_LOST = lib.SM_EVENT_LINK_LOST
    EMERGENCY_STOP = lib.SM_EVENT_EMERGENCY_STOP
    PLAN_LOADED = lib.SM_EVENT_PLAN_LOADED
    PLAN_REFUSED = lib.SM_EVENT_PLAN_REFUSED
    PREFLIGHT_FAILED = lib.SM_EVENT_PREFLIGHT_FAILED
    CRASHED = lib.SM_EVENT_CRASHED
    PLAN_OUT_OF_AREA = lib.SM_EVENT_PLAN_OUT_OF_AREA


class CommandResult(enum.IntEnum):
    """How the drone answered the last command (STATE.last_cmd_result)."""

    NONE = lib.SM_RESULT_NONE
    ACCEPTED = lib.SM_RESULT_ACCEPTED
    REFUSED_STATE = lib.SM_RESULT_REFUSED_STATE
    REFUSED_NO_PLAN = lib.SM_RESULT_REFUSED_NO_PLAN
    REFUSED_ARG = lib.SM_RESULT_REFUSED_ARG
    REFUSED_PREFLIGHT = lib.SM_RESULT_REFUSED_PREFLIGHT


class StateFlag(enum.IntFlag):
    """STATE.flags bits."""

    AIRBORNE = lib.SM_FLAG_AIRBORNE
    PERCEPTION_HOLD = lib.SM_FLAG_PERCEPTION_HOLD
    PLAN_DONE = lib.SM_FLAG_PLAN_DONE
    EMERGENCY = lib.SM_FLAG_EMERGENCY
    PREFLIGHT = lib.SM_FLAG_PREFLIGHT
    CRASHED = lib.SM_FLAG_CRASHED
    CAN_TAKE_OFF = lib.SM_FLAG_CAN_TAKE_OFF


class Check(enum.IntFlag):
    """sm_set_checks bits: the firmware's pre-flight and in-flight checks."""

    POSITIONING = lib.SM_CHECK_POSITIONING
    ESTIMATOR = lib.SM_CHECK_ESTIMATOR
    SUPERVISOR = lib.SM_CHECK_SUPERVISOR
    ALL = lib.SM_CHECKS_ALL


class PlannerMode(enum.IntEnum):
    """planner_config_t.mode: the paper's Algorithm 2, or the guard (planner.h)."""

    PAPER = lib.PLANNER_MODE_PAPER
    GUARD = lib.PLANNER_MODE_GUARD


def planner_mode(name: str) -> PlannerMode:
    """'paper' or 'guard' (any case) as a PlannerMode; ValueError otherwise."""
    try:
        return PlannerMode[name.upper()]
    except KeyError:
        known = ", ".join(m.name.lower() for m in PlannerMode)
        raise ValueError(f"unknown planner {name!r} (known: {known})") from None


@dataclass(frozen=True)
class PlannerConfig:
    """The planner's parameters; `default()` reads the C defaults (the paper's
    mode; `default(PlannerMode.GUARD)` the guard's)."""

    k_vel: float
    alpha: float
    beta: float
    v_max: float  # m/s
    yaw_rate_max: float  # deg/s
    dt: float  # s
    margin_px: float
    risk_min: float
    risk_max: float
    target_radius: float  # m
    # Guard mode only.
    mode: int  # PlannerMode
    focal_px: float
    class_width: tuple[float, ...]  # m, per class (cube, short, large, column)
    class_depth: tuple[float, ...]  # m
    class_height: tuple[float, ...]  # m
    clearance_m: float
    gate_m: float
    k_stop: float  # 1/s
    memory_ms: int
    release_ms: int
    forget_frames: int
    new_score: float  # a box scoring less places no new obstacle (refines one only)
    # The flight area (m, world): x_min >= x_max means none.
    fence_x_min: float
    fence_x_max: float
    fence_y_min: float
    fence_y_max: float
    fence_m: float  # look-ahead: headings reaching the fence within it are blocked
    # Known keep-out boxes (m, world, axis-aligned): x_min, x_max, y_min, y_max
    # per box, PLANNER_KEEPOUTS of them; x_min >= x_max means unused.
    keepout: tuple[float, ...]

    @classmethod
    def default(cls, mode: PlannerMode = PlannerMode.PAPER) -> PlannerConfig:
        cfg = ffi.new("planner_config_t *")
        lib.planner_config_default(cfg)
        return dataclasses.replace(struct_to_dataclass(cls, cfg), mode=int(mode))

    def replace(self, **changes: Any) -> PlannerConfig:
        return dataclasses.replace(self, **changes)

    def to_c(self) -> Any:
        cfg = dataclass_to_struct("planner_config_t", self)
        if lib.planner_config_check(cfg) != lib.PLANNER_OK:
            raise ValueError(f"invalid planner configuration: {self}")
        return cfg


#: PlannerConfig fields a run sets by their own options, not by name: the
#: planner's choice sets the mode; k_vel and the paper's margin have theirs.
#: Arrays (the class sizes, the keep-outs the furniture sets) are not settable.
OWN_SETTINGS = ("mode", "k_vel", "margin_px")


def planner_params(
    params: Sequence[tuple[str, float]],
    mode: PlannerMode = PlannerMode.PAPER,
    source: str = "params",
) -> dict[str, int | float]:
    """params (NAME, VALUE pairs) as PlannerConfig overrides, ints where the C
    has integers (the drone's PARAMs by their field names: clearance_m,
    new_score, memory_ms ...). ValueError names the first that has its own
    setting, is set twice, is unknown, is not of its field's kind, or is
    refused by planner_config_check on top of the mode's defaults; source
    names where they came from (the CLI's --param)."""
    names = [name for name, _ in params]
    own = [n for n in names if n in OWN_SETTINGS]
    if own:
        raise ValueError(
            f"planner parameter {own[0]} has its own setting: use its own option, not {source}"
        )
    twice = [n for n in dict.fromkeys(names) if names.count(n) > 1]
    if twice:
        raise ValueError(f"{source} sets a parameter twice ({twice[0]} set twice)")
    base = PlannerConfig.default(mode)
    fields = {
        f.name
        for f in dataclasses.fields(PlannerConfig)
        if f.name not in OWN_SETTINGS and not isinstance(getattr(base, f.name), tuple)
    }
    out: dict[str, int | float] = {}
    for name, value in params:
        if name not in fields:
            known = ", ".join(sorted(fields))
            raise ValueError(f"unknown planner parameter {name!r} (known: {known})")
        if not math.isfinite(value):
            raise ValueError(f"planner parameter {name} must be a finite number, not {value}")
        if isinstance(getattr(base, name), int):
            if float(value) != int(value) or not 0 <= value < 2**32:
                raise ValueError(
                    f"planner parameter {name} takes a whole number >= 0, not {value:g}"
                )
            out[name] = int(value)
        else:
            out[name] = float(value)
    try:
        base.replace(**out).to_c()
    except (ValueError, OverflowError):
        shown = ", ".join(f"{k}={v:g}" for k, v in out.items())
        raise ValueError(
            f"the planner refuses {shown} (planner_config_check: firmware_app/planner.c)"
        ) from None
    return out


@dataclass(frozen=True)
class PlannerOutput:
    """One control tick of the planner (units as in planner.h)."""

    v_forward: float
    yaw_rate: float
    safety: float
    v_rep: float
    risk: float
    psi_r: float
    psi_rep: float
    waypoint_index: int
    event: int
    done: int


class Planner:
    """The C reactive planner, one instance per drone."""

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self._p = ffi.new("planner_t *")
        lib.planner_init(self._p, (config or PlannerConfig.default()).to_c())

    @property
    def config(self) -> PlannerConfig:
        return struct_to_dataclass(PlannerConfig, self._p.cfg)

    def set_waypoints(self, points: list[tuple[float, float]]) -> None:
        flat = [float(c) for point in points for c in point]
        if lib.planner_set_waypoints(self._p, ffi.new("float[]", flat), len(points)) != 0:
            raise ValueError(
                f"invalid waypoints (1 to {lib.PLANNER_MAX_WAYPOINTS} finite points): {points}"
            )

    def observe_none(self) -> None:
        lib.planner_observe_none(self._p)

    def observe_box(self, xm: float, ym: float, xM: float, yM: float, img_width: float) -> None:
        if lib.planner_observe_box(self._p, xm, ym, xM, yM, img_width) != 0:
            raise ValueError(f"invalid box ({xm}, {ym}, {xM}, {yM}) in width {img_width}")

    def step(self, x: float, y: float, yaw_deg: float) -> PlannerOutput:
        out = ffi.new("planner_output_t *")
        if lib.planner_step(self._p, x, y, yaw_deg, out) != 0:
            raise ValueError(f"invalid pose ({x}, {y}, {yaw_deg})")
        return struct_to_dataclass(PlannerOutput, out)

    # The calls the state machine makes (either mode).

    def observe(
        self,
        cls: int,
        box: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0),
        img_w: float = 324.0,
        img_h: float = 244.0,
        capture_ms: int = 0,
        score: float = 1.0,
    ) -> None:
        """cls: a class number or lib.PLANNER_CLASS_NONE; score: the detector's, [0, 1]."""
        rc = lib.planner_observe(self._p, cls, *box, img_w, img_h, score, capture_ms & 0xFFFFFFFF)
        if rc != 0:
            raise ValueError(
                f"invalid observation: class {cls}, box {box} in {img_w}x{img_h}, score {score}"
            )

    def record_pose(self, now_ms: int, x: float, y: float, yaw_deg: float) -> None:
        lib.planner_record_pose(self._p, now_ms & 0xFFFFFFFF, x, y, yaw_deg)

    def tick(self, now_ms: int, x: float, y: float, yaw_deg: float) -> PlannerOutput:
        out = ffi.new("planner_output_t *")
        if lib.planner_tick(self._p, now_ms & 0xFFFFFFFF, x, y, yaw_deg, out) != 0:
            raise ValueError(f"invalid pose ({x}, {y}, {yaw_deg})")
        return struct_to_dataclass(PlannerOutput, out)

    def discs(self) -> list[tuple[float, float, float]]:
        """Guard mode: the remembered obstacles, (x, y, radius) m."""
        return [(d.x, d.y, d.radius) for d in self._p.guard.discs if d.active]

    @property
    def safety(self) -> float:
        return float(self._p.safety)

    @property
    def v_rep(self) -> float:
        return float(self._p.v_rep)

    @property
    def waypoint_index(self) -> int:
        return int(self._p.waypoint_index)

    @property
    def done(self) -> bool:
        return bool(self._p.done)


@dataclass(frozen=True)
class SmConfig:
    """The state machine's parameters; `default()` reads the C defaults."""

    takeoff_height: float  # m
    climb_rate: float  # m/s
    land_rate: float  # m/s
    height_tolerance: float  # m
    landed_height: float  # m
    perception_timeout_ms: int
    link_timeout_ms: int
    land_settle_ms: int
    state_period_ms: int
    preflight_timeout_ms: int
    release_ms: int
    flight_area_m: float  # m
    resume_frames: int

    @classmethod
    def default(cls) -> SmConfig:
        cfg = ffi.new("sm_config_t *")
        lib.sm_config_default(cfg)
        return struct_to_dataclass(cls, cfg)

    def replace(self, **changes: float) -> SmConfig:
        return dataclasses.replace(self, **changes)

    def to_c(self) -> Any:
        cfg = dataclass_to_struct("sm_config_t", self)
        if lib.sm_config_check(cfg) != lib.SM_OK:
            raise ValueError(f"invalid state-machine configuration: {self}")
        return cfg


@dataclass(frozen=True)
class Pose:
    """An onboard estimate: metres and degrees."""

    x: float
    y: float
    z: float
    yaw_deg: float


@dataclass(frozen=True)
class SmOutput:
    """What the firmware applies on one tick (see sm.h)."""

    setpoint: Setpoint
    x: float
    y: float
    z: float
    yaw_deg: float
    vx: float
    vy: float
    yaw_rate: float
    plan: PlannerOutput
    send_state: bool
    reset_estimator: bool = False
    emergency: bool = False


class StateMachine:
    """The drone's onboard logic: state machine, planner and uplink decoding."""

    def __init__(
        self, config: SmConfig | None = None, planner: PlannerConfig | None = None
    ) -> None:
        self._sm = ffi.new("sm_t *")
        lib.sm_init(
            self._sm,
            (config or SmConfig.default()).to_c(),
            (planner or PlannerConfig.default()).to_c(),
        )
        self._out = ffi.new("sm_output_t *")
        self._pose = ffi.new("sm_pose_t *")
        self._downlink = ffi.new("sm_downlink_t *")

    def handle_packet(self, now_ms: int, data: bytes) -> int:
        """Feeds one uplink packet; returns 0 or the NAV_ERR_* code of a bad one.

        A bad packet is the peer's fault, not ours: it is counted (STATE's
        rx_errors) and changes nothing, so it is returned, not raised.
        """
        return int(lib.sm_handle_packet(self._sm, now_ms & 0xFFFFFFFF, data, len(data)))

    def set_checks(self, checks: Check | int) -> None:
        """The firmware's checks for the next step and TAKEOFF (Check bits)."""
        lib.sm_set_checks(self._sm, int(checks) & 0xFF)

    def step(self, now_ms: int, pose: Pose) -> SmOutput:
        p = self._pose
        p.x, p.y, p.z, p.yaw_deg = pose.x, pose.y, pose.z, pose.yaw_deg
        lib.sm_step(self._sm, now_ms & 0xFFFFFFFF, p, self._out)
        o = self._out
        return SmOutput(
            setpoint=Setpoint(o.setpoint),
            x=o.x,
            y=o.y,
            z=o.z,
            yaw_deg=o.yaw_deg,
            vx=o.vx,
            vy=o.vy,
            yaw_rate=o.yaw_rate,
            plan=struct_to_dataclass(PlannerOutput, o.plan),
            send_state=bool(o.send_state),
            reset_estimator=bool(o.reset_estimator),
            emergency=bool(o.emergency),
        )

    def downlink(self, now_ms: int) -> list[bytes]:
        """The downlink packets of the last step (STATE, POSE, PLAN), as the
        firmware sends them: sm_downlink decides which go out."""
        dl = self._downlink
        lib.sm_downlink(self._sm, now_ms & 0xFFFFFFFF, self._pose, self._out, dl)
        return [bytes(ffi.buffer(dl.data[i], dl.len[i])) for i in range(dl.count)]

    def state_packet(self, now_ms: int) -> bytes:
        """The encoded STATE message describing the machine now."""
        msg = ffi.new("nav_state_t *")
        lib.sm_state_message(self._sm, now_ms & 0xFFFFFFFF, msg)
        return _encode("state", msg, lib.NAV_LEN_STATE)

    def plan_packet(self, now_ms: int) -> bytes:
        """The encoded PLAN message for the last step's output."""
        msg = ffi.new("nav_plan_t *")
        lib.sm_plan_message(self._sm, now_ms & 0xFFFFFFFF, self._out, msg)
        return _encode("plan", msg, lib.NAV_LEN_PLAN)

    @property
    def state(self) -> State:
        return State(self._sm.state)

    @property
    def climbing(self) -> bool:
        return bool(self._sm.climbing)

    @property
    def rx_errors(self) -> int:
        return int(self._sm.rx_errors)

    @property
    def last_event(self) -> Event:
        return Event(self._sm.last_event)

    @property
    def event_count(self) -> int:
        return int(self._sm.event_count)

    @property
    def last_command(self) -> tuple[int, CommandResult]:
        return int(self._sm.last_cmd_seq), CommandResult(self._sm.last_cmd_result)

    @property
    def planner_done(self) -> bool:
        return bool(self._sm.planner.done)

    @property
    def waypoint_index(self) -> int:
        return int(self._sm.planner.waypoint_index)

    def snapshot(self) -> bytes:
        """The whole C state as bytes: equal snapshots mean nothing changed."""
        return bytes(ffi.buffer(self._sm))


def _encode(name: str, msg: Any, size: int) -> bytes:
    buf = ffi.new("uint8_t[]", lib.NAV_MTU)
    n = getattr(lib, f"nav_encode_{name}")(msg, buf, lib.NAV_MTU)
    if n != size:
        raise RuntimeError(f"nav_encode_{name} failed with {n}")
    return bytes(ffi.buffer(buf, n))
