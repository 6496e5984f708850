"""The real-time bridge between one SITL firmware (``cf2``) and the simulator.

For drone N it binds two UDP sockets on loopback: the simulator's port
(19950 + N) that ``cf2`` talks to, and the radio port (19850 + N) that cflib's
``udp://`` driver talks to. After the 0xF3 handshake it streams the sensors to
the firmware (IMU at 1 kHz, baro at 50 Hz, the drifted external pose at 200 Hz,
spec/fil.md), applies the firmware's motor packets to the rigid body
(ocu.sim.fil.rigid_body), and relays every other CRTP packet both ways between
``cf2`` and cflib. cflib (0.1.x) sends no handshake; a client's address is learnt
from its first datagram. Up to MAX_CLIENTS clients are served at once (the OCU,
and a log or param client such as cfclient beside it; the oldest silent one
makes room for a reconnect): each gets every downlink packet.

Timing. ``cf2`` is not lockstepped: FreeRTOS ticks are wall clock, while the
stabilizer steps once per IMU packet and its controllers assume 1 ms per step.
So the bridge must produce 1000 IMU packets per wall-clock second, each with
the physics advanced by exactly 1 ms, whatever else the machine does. The 1 kHz
loop therefore runs in its own OS process (no GIL or event loop shared with the
OCU's detector and renderer) and schedules by absolute deadlines
(t0 + k ms, so errors never accumulate): it waits in ``select`` on both sockets
(relaying as packets come) until shortly before the deadline, then spins. After
a hiccup it catches up: the physics steps and their IMU packets are sent late,
spaced at least ``catch_up_spacing_s`` apart (the firmware's socket task queues
only 5 packets per tick, so a burst would be lost inside cf2), until simulated
time is back on the wall clock; past ``max_lag_s`` behind, steps are integrated
without a packet (counted as skipped) so simulated time never lags for long.
The process lowers its timer slack and asks for SCHED_FIFO where allowed
(LoopTiming.realtime; bench_fil.py shows why).

Lossless relay. cflib's UDP driver never resends (``needs_resending = False``):
one lost datagram stalls the link. On loopback UDP loses a datagram only when
the receiver's buffer is full, so: both of our sockets get 4 MiB buffers; the
loop drains both sockets completely at every wake-up (it wakes at least once a
millisecond, and at once when a datagram arrives), so cf2's and cflib's
sockets are read by their own threads and ours never fill; a send the kernel
refuses (EAGAIN) is queued in user space and retried in order, never dropped.
The stock cf2 itself still loses packets under load: its socket task hands
each datagram to a 5-slot FreeRTOS queue without waiting (``socketlink.c``),
and 1-8 % of cflib's requests were lost there on a loaded 2-core machine while
the relay had delivered all of them. cflib can resend what has an expected
answer: ``enable_cflib_udp_resend()`` makes its UDP links do so.
What cannot be delivered is counted: datagrams for cflib before cflib has
spoken (the real radio drops those too), for cf2 before its handshake, and
malformed ones. ``socket_drops()`` reads the kernel's own per-socket drop
counters (/proc/net/udp) for all four sockets of the link.

The parent side is asyncio: ``FilBridge`` starts the process, reads the truth
from shared memory (a seqlock over a small array of doubles, for the renderer
and the runtime at any rate), receives app-channel downlink packets and the
calibration notice through a queue, and sends fault settings through a pipe.
"""

from __future__ import annotations

import asyncio
import bisect
import contextlib
import ctypes
import gc
import logging
import math
import multiprocessing as mp
import multiprocessing.connection
import os
import queue
import select
import signal
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from multiprocessing.sharedctypes import RawArray
from typing import Any

from ocu.crtp_udp import APP_CHANNEL, APP_PORT
from ocu.firmware import Pose
from ocu.sim.drone import GROUND_EPS, DroneParams, TruthPose
from ocu.sim.fil import sitl
from ocu.sim.fil.rigid_body import (
    IMU_PERIOD_S,
    PWM_MAX,
    CrazyflieParams,
    FlowDrift,
    RigidBody,
)

logger = logging.getLogger(__name__)

SIM_BASE_PORT = 19950  # cf2 sends to 19950 + N (spec/fil.md)
RADIO_BASE_PORT = 19850  # cflib's udp://127.0.0.1:19850 + N

SOCKET_BUFFER_BYTES = 4 << 20
#: cflib clients served at once (the OCU, a logger or cfclient beside it).
MAX_CLIENTS = 4
_MAX_DATAGRAM = 2048


@dataclass(frozen=True)
class LoopTiming:
    """How the 1 kHz loop keeps its deadlines."""

    imu_period_s: float = IMU_PERIOD_S
    pose_every: int = 5  # IMU steps per external pose (200 Hz)
    baro_every: int = 20  # IMU steps per baro packet (50 Hz)
    spin_s: float = 0.0001  # wake this long before a deadline, then spin to it
    catch_up_spacing_s: float = 0.0004  # least gap between two late IMU packets
    max_lag_s: float = 0.05  # further behind than this, steps go without a packet
    publish_every: int = 4  # IMU steps per truth update in shared memory (250 Hz)
    # Ask for SCHED_FIFO (needs CAP_SYS_NICE; ignored where refused). The loop
    # sleeps most of each millisecond, so it takes little from the other
    # processes, and the kernel's RT throttling bounds it even if it did not.
    realtime: bool = True

    def __post_init__(self) -> None:
        if not self.imu_period_s > 0 or min(self.pose_every, self.baro_every) < 1:
            raise ValueError("imu_period_s must be > 0, pose_every and baro_every >= 1")
        if self.publish_every < 1:
            raise ValueError("publish_every must be >= 1")
        if self.spin_s < 0 or self.catch_up_spacing_s < 0 or self.max_lag_s <= 0:
            raise ValueError("spin_s and catch_up_spacing_s must be >= 0, max_lag_s > 0")


@dataclass(frozen=True)
class Faults:
    """Faults to inject; the default is none."""

    motor_gain: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)  # scales each PWM
    external_pose: bool = True  # False: the pose stream stops (a mocap dropout)
    force_world: tuple[float, float, float] = (0.0, 0.0, 0.0)  # N, a steady push


@dataclass(frozen=True)
class BridgeConfig:
    """Everything the loop process needs (picklable)."""

    host: str
    sim_port: int
    radio_port: int
    start: tuple[float, float, float]
    drift: DroneParams
    seed: int
    physics: CrazyflieParams
    timing: LoopTiming


# -- shared memory layout ------------------------------------------------------

# The truth array: a sequence number (odd while being written), then these.
_TRUTH_FIELDS = (
    "t",  # s, simulated time
    "x",
    "y",
    "z",
    "yaw_deg",
    "roll_deg",
    "pitch_deg",
    "vx",
    "vy",
    "vz",
    "yaw_rate_dps",
    "on_ground",
    "p_dps",
    "q_dps",
    "r_dps",
    "m1",
    "m2",
    "m3",
    "m4",
    "est_x",
    "est_y",
    "est_yaw_deg",
)
_TRUTH_LEN = 1 + len(_TRUTH_FIELDS)

# Late-packet histogram: upper bounds of the bins (s); the last bin is open.
LATE_BINS_S: tuple[float, ...] = (0.0001, 0.00025, 0.0005, 0.001, 0.002, 0.005, 0.01)


@dataclass
class BridgeStats:
    """Counters of the loop process (a snapshot)."""

    imu_sent: int = 0
    baro_sent: int = 0
    pose_sent: int = 0
    motors_received: int = 0
    handshakes: int = 0
    calibrated: int = 0  # calibration notices received
    to_radio: int = 0  # CRTP relayed cf2 -> cflib
    to_firmware: int = 0  # CRTP relayed cflib -> cf2
    app_observed: int = 0  # app-channel downlink packets passed to the observer
    malformed: int = 0  # datagrams from cf2 that break the protocol
    dropped_no_client: int = 0  # for cflib before cflib spoke
    dropped_no_firmware: int = 0  # for cf2 before its handshake
    deferred_sends: int = 0  # sends the kernel refused at first (retried, not lost)
    events_dropped: int = 0  # observer messages lost because the parent did not read
    skipped_steps: int = 0  # physics steps without an IMU packet (too far behind)
    worst_gap_s: float = 0.0  # longest wall time between two IMU packets
    worst_late_s: float = 0.0  # latest an IMU packet went out after its deadline
    loop_wall_s: float = 0.0  # wall time since the loop started
    streaming_wall_s: float = 0.0  # wall time since the handshake
    sim_lag_s: float = 0.0  # how far simulated time is behind the wall clock now
    cpu_s: float = 0.0  # CPU time of the loop process
    rcvbuf_bytes: int = 0  # what the kernel granted our sockets
    firmware_port: int = 0  # cf2's ephemeral port, 0 before the handshake
    client_port: int = 0  # cflib's, 0 before it spoke
    late_hist: list[int] = field(default_factory=lambda: [0] * (len(LATE_BINS_S) + 1))

    @property
    def imu_rate_hz(self) -> float:
        """IMU packets per wall second since the handshake."""
        return self.imu_sent / self.streaming_wall_s if self.streaming_wall_s > 0 else 0.0


_SCALAR_STATS = tuple(f.name for f in fields(BridgeStats) if f.name != "late_hist")
_STATS_INDEX = {name: i for i, name in enumerate(_SCALAR_STATS)}
_STATS_LEN = len(_SCALAR_STATS) + len(LATE_BINS_S) + 1


def _read_stats(arr: Any) -> BridgeStats:
    values = list(arr)
    stats = BridgeStats()
    for name, i in _STATS_INDEX.items():
        current = getattr(stats, name)
        setattr(stats, name, type(current)(values[i]))
    stats.late_hist = [int(v) for v in values[len(_SCALAR_STATS) :]]
    return stats


@dataclass(frozen=True)
class TruthSnapshot:
    """One consistent read of the loop's truth state."""

    t: float
    truth: TruthPose
    velocity: tuple[float, float, float]  # m/s, world
    yaw_rate_dps: float
    body_rates_dps: tuple[float, float, float]
    on_ground: bool
    pwm: tuple[int, int, int, int]
    estimate: Pose  # the drifted pose the firmware is given


def _read_truth(arr: Any) -> TruthSnapshot:
    for _ in range(1000):
        before = arr[0]
        values = arr[1:_TRUTH_LEN]
        if before == arr[0] and int(before) % 2 == 0:
            break
    else:  # the writer died mid-write; its last values are still the best there is
        values = arr[1:_TRUTH_LEN]
    v = dict(zip(_TRUTH_FIELDS, values, strict=True))
    return TruthSnapshot(
        t=v["t"],
        truth=TruthPose(v["x"], v["y"], v["z"], v["yaw_deg"], v["roll_deg"], v["pitch_deg"]),
        velocity=(v["vx"], v["vy"], v["vz"]),
        yaw_rate_dps=v["yaw_rate_dps"],
        body_rates_dps=(v["p_dps"], v["q_dps"], v["r_dps"]),
        on_ground=bool(v["on_ground"]),
        pwm=(int(v["m1"]), int(v["m2"]), int(v["m3"]), int(v["m4"])),
        estimate=Pose(v["est_x"], v["est_y"], v["z"], v["est_yaw_deg"]),
    )


# -- the loop process ------------------------------------------------------------


def _lower_timer_slack() -> None:
    """Ask for 1 us timer slack (default 50 us) so select() wakes when told."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_timerslack = 29
        libc.prctl(pr_set_timerslack, 1, 0, 0, 0)


def _ask_realtime() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except (OSError, AttributeError):
        return False
    return True


def _open_socket(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for opt, force in ((socket.SO_RCVBUF, 33), (socket.SO_SNDBUF, 32)):
        # SO_RCVBUFFORCE / SO_SNDBUFFORCE pass rmem_max where allowed.
        try:
            sock.setsockopt(socket.SOL_SOCKET, force, SOCKET_BUFFER_BYTES)
        except OSError:
            sock.setsockopt(socket.SOL_SOCKET, opt, SOCKET_BUFFER_BYTES)
    sock.bind((host, port))
    sock.setblocking(False)
    return sock


class _Outbox:
    """Datagrams for one destination, in order; what the kernel refuses waits."""

    def __init__(self, sock: socket.socket, stats: Any) -> None:
        self.sock = sock
        self.pending: deque[tuple[bytes, tuple[str, int]]] = deque()
        self._stats = stats

    def send(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.pending:
            self.pending.append((data, addr))
            self.flush()
            return
        try:
            self.sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            self.pending.append((data, addr))
            self._stats[_STATS_INDEX["deferred_sends"]] += 1

    def flush(self) -> None:
        while self.pending:
            data, addr = self.pending[0]
            try:
                self.sock.sendto(data, addr)
            except (BlockingIOError, InterruptedError):
                return
            self.pending.popleft()


class _Loop:
    """The 1 kHz loop (runs in the child process)."""

    def __init__(
        self,
        cfg: BridgeConfig,
        truth_arr: Any,
        stats_arr: Any,
        events: Any,
        commands: multiprocessing.connection.Connection,
    ) -> None:
        self.cfg = cfg
        self.timing = cfg.timing
        self.truth_arr = truth_arr
        self.stats = stats_arr
        self.events = events
        self.commands = commands
        self.body = RigidBody(cfg.physics, start=cfg.start, dt=cfg.timing.imu_period_s)
        self.drift = FlowDrift(cfg.drift, start=cfg.start, seed=cfg.seed)
        self.sim = _open_socket(cfg.host, cfg.sim_port)
        self.radio = _open_socket(cfg.host, cfg.radio_port)
        self.to_cf2 = _Outbox(self.sim, stats_arr)
        self.to_client = _Outbox(self.radio, stats_arr)
        self.cf2: tuple[str, int] | None = None
        # cflib clients, most recent last: the OCU, and a log or param client
        # beside it (cfclient next to the OCU). Every downlink packet goes to
        # each; each one's uplink goes to cf2.
        self.clients: list[tuple[str, int]] = []
        self.faults = Faults()
        self.firmware_pwm = (0, 0, 0, 0)
        self.running = True
        self.steps = 0
        self.seq = 0
        self.stream_t0 = 0.0

    # -- relay

    def _drain_firmware(self) -> None:
        stats, idx = self.stats, _STATS_INDEX
        while True:
            try:
                data, addr = self.sim.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                continue  # an ICMP error from a cf2 that went away
            try:
                msg = sitl.classify(data)
            except sitl.SitlDecodeError:
                stats[idx["malformed"]] += 1
                continue
            if isinstance(msg, sitl.MotorPwm):
                stats[idx["motors_received"]] += 1
                self.firmware_pwm = msg.as_tuple()
                self._apply_pwm()
            elif isinstance(msg, sitl.Relay):
                if not self.clients:
                    stats[idx["dropped_no_client"]] += 1
                for client in self.clients:
                    self.to_client.send(msg.datagram, client)
                    stats[idx["to_radio"]] += 1
                if msg.port == APP_PORT and msg.channel == APP_CHANNEL:
                    stats[idx["app_observed"]] += 1
                    self._event(("app", msg.datagram[1:]))
            elif isinstance(msg, sitl.Handshake):
                # A new address is a restarted cf2: follow it.
                self.to_cf2.send(sitl.HANDSHAKE, addr)
                if self.cf2 != addr:
                    self.cf2 = addr
                    stats[idx["handshakes"]] += 1
                    stats[idx["firmware_port"]] = addr[1]
                    self._start_streaming()
            elif isinstance(msg, sitl.CalibrationDone):
                stats[idx["calibrated"]] += 1
                self._event(("calibrated",))

    def _drain_client(self) -> None:
        stats, idx = self.stats, _STATS_INDEX
        while True:
            try:
                data, addr = self.radio.recvfrom(_MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                continue
            if not data:
                continue  # cflib drops empty datagrams too; nothing to relay
            if not self.clients or addr != self.clients[-1]:
                if addr in self.clients:
                    self.clients.remove(addr)
                elif len(self.clients) >= MAX_CLIENTS:
                    self.clients.pop(0)  # the longest silent: a client that went away
                self.clients.append(addr)
                stats[idx["client_port"]] = addr[1]
            if self.cf2 is None:
                stats[idx["dropped_no_firmware"]] += 1
            else:
                self.to_cf2.send(data, self.cf2)
                stats[idx["to_firmware"]] += 1

    def _event(self, item: tuple[Any, ...]) -> None:
        try:
            self.events.put_nowait(item)
        except queue.Full:
            self.stats[_STATS_INDEX["events_dropped"]] += 1

    # -- commands from the parent

    def _poll_commands(self) -> None:
        try:
            while self.commands.poll():
                kind, value = self.commands.recv()
                if kind == "stop":
                    self.running = False
                elif kind == "faults":
                    self.faults = value
                    self.body.force_world = value.force_world
                    self._apply_pwm()
        except (EOFError, OSError):
            self.running = False  # the parent is gone

    def _apply_pwm(self) -> None:
        gains = self.faults.motor_gain
        pwm = self.firmware_pwm
        if gains != (1.0, 1.0, 1.0, 1.0):
            pwm = tuple(  # type: ignore[assignment]
                max(0, min(PWM_MAX, int(v * g))) for v, g in zip(pwm, gains, strict=True)
            )
        self.body.set_pwm(pwm)

    # -- sensors

    def _start_streaming(self) -> None:
        self.stream_t0 = time.perf_counter()
        self.stats[_STATS_INDEX["imu_sent"]] = 0

    def _publish(self) -> None:
        body, s = self.body, self.body.state
        truth = body.truth()
        est = self.drift.estimate(body)
        d = 180.0 / math.pi
        values = (
            s.t,
            truth.x,
            truth.y,
            truth.z,
            truth.yaw_deg,
            truth.roll_deg,
            truth.pitch_deg,
            s.vx,
            s.vy,
            s.vz,
            body.yaw_rate,
            1.0 if s.on_ground else 0.0,
            s.p * d,
            s.q * d,
            s.r * d,
            *body.pwm,
            est.x,
            est.y,
            est.yaw_deg,
        )
        arr = self.truth_arr
        self.seq += 1
        arr[0] = self.seq  # odd: a write is under way
        arr[1:_TRUTH_LEN] = values
        self.seq += 1
        arr[0] = self.seq

    def _step(self, send: bool) -> None:
        """One physics step and, when streaming, its sensor packets."""
        body, t = self.body, self.timing
        body.step()
        self.steps += 1
        k = self.steps
        if k % t.pose_every == 0:
            s = body.state
            self.drift.update(s.x, s.y, t.imu_period_s * t.pose_every)
        if self.cf2 is None or not send:
            return
        stats, idx, cf2 = self.stats, _STATS_INDEX, self.cf2
        acc, gyro = body.imu()
        self.to_cf2.send(sitl.encode_imu(acc, gyro), cf2)
        stats[idx["imu_sent"]] += 1
        if k % t.pose_every == 0 and self.faults.external_pose:
            position, quat = self.drift.external_pose(body)
            self.to_cf2.send(sitl.encode_ext_pose(position, quat), cf2)
            stats[idx["pose_sent"]] += 1
        if k % t.baro_every == 0:
            self.to_cf2.send(sitl.encode_baro_at_height(body.state.z), cf2)
            stats[idx["baro_sent"]] += 1

    # -- the loop

    def run(self) -> None:
        t = self.timing
        clock = time.perf_counter
        stats, idx = self.stats, _STATS_INDEX
        period = t.imu_period_s
        max_lag_steps = max(1, int(t.max_lag_s / period))
        publish_every = t.publish_every
        late_bins = LATE_BINS_S
        hist0 = len(_SCALAR_STATS)
        fds = [self.sim, self.radio]
        cpu0 = time.process_time()
        t0 = clock()
        last_sent = 0.0
        worst_gap = worst_late = 0.0
        self._publish()
        while self.running:
            due = t0 + (self.steps + 1) * period
            now = clock()
            if now < due:
                wait = due - now - t.spin_s
                if wait > 0:
                    readable, _, _ = select.select(fds, [], [], wait)
                    if readable:
                        self._drain_firmware()
                        self._drain_client()
                    continue
                while clock() < due:
                    pass
                now = clock()
            elif last_sent and now - last_sent < t.catch_up_spacing_s:
                # Behind: send the owed packets, but spaced (see the docstring).
                wait = last_sent + t.catch_up_spacing_s - now
                readable, _, _ = select.select(fds, [], [], wait)
                if readable:
                    self._drain_firmware()
                    self._drain_client()
                continue
            owed = int((now - t0) / period) - self.steps
            if owed > max_lag_steps:
                for _ in range(owed - max_lag_steps):
                    self._step(send=False)
                stats[idx["skipped_steps"]] += owed - max_lag_steps
            self._step(send=True)
            if self.cf2 is not None:
                late = now - due
                if late > worst_late:
                    worst_late = late
                    stats[idx["worst_late_s"]] = late
                if last_sent:
                    gap = now - last_sent
                    if gap > worst_gap:
                        worst_gap = gap
                        stats[idx["worst_gap_s"]] = gap
                last_sent = now
                stats[hist0 + bisect.bisect_right(late_bins, late)] += 1
            # One zero-timeout select instead of a failing recv on each socket.
            readable, _, _ = select.select(fds, [], [], 0)
            if readable:
                self._drain_firmware()
                self._drain_client()
            if self.to_cf2.pending or self.to_client.pending:
                self.to_cf2.flush()
                self.to_client.flush()
            if self.steps % publish_every == 0:
                self._publish()
            if self.steps % 10 == 0:
                self._poll_commands()
                wall = clock()
                stats[idx["loop_wall_s"]] = wall - t0
                stats[idx["sim_lag_s"]] = max(0.0, wall - t0 - self.steps * period)
                if self.stream_t0:
                    stats[idx["streaming_wall_s"]] = wall - self.stream_t0
                if self.steps % 1000 == 0:
                    stats[idx["cpu_s"]] = time.process_time() - cpu0

    def close(self) -> None:
        self.sim.close()
        self.radio.close()


def _child_main(
    cfg: BridgeConfig,
    truth_arr: Any,
    stats_arr: Any,
    events: Any,
    commands: multiprocessing.connection.Connection,
) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when we stop
    try:
        loop = _Loop(cfg, truth_arr, stats_arr, events, commands)
    except OSError as exc:
        events.put(("error", f"cannot bind the bridge's sockets: {exc}"))
        return
    _lower_timer_slack()
    realtime = cfg.timing.realtime and _ask_realtime()
    stats_arr[_STATS_INDEX["rcvbuf_bytes"]] = loop.sim.getsockopt(
        socket.SOL_SOCKET, socket.SO_RCVBUF
    )
    events.put(("ready", loop.sim.getsockname()[1], loop.radio.getsockname()[1], realtime))
    # The loop allocates only short-lived objects without cycles: reference
    # counting frees them, and a collector pause of several ms would be a gap.
    gc.disable()
    try:
        loop.run()
    except Exception as exc:  # report, do not vanish silently
        events.put(("error", f"bridge loop failed: {exc!r}"))
        raise
    finally:
        loop.close()
        events.put(("closed",))


# -- the parent side -------------------------------------------------------------


def socket_drops(ports: list[int]) -> dict[int, int]:
    """The kernel's receive-drop counter of each local UDP port on this host
    (/proc/net/udp's last column; a drop there is a datagram lost on loopback)."""
    wanted = set(ports)
    drops: dict[int, int] = {}
    try:
        with open("/proc/net/udp") as f:
            next(f)
            for line in f:
                cols = line.split()
                port = int(cols[1].rsplit(":", 1)[1], 16)
                if port in wanted:
                    drops[port] = drops.get(port, 0) + int(cols[-1])
    except (OSError, ValueError, IndexError, StopIteration):
        pass
    return drops


def enable_cflib_udp_resend() -> None:
    """Make cflib resend udp:// requests that got no answer in 0.2 s.

    cflib's UDP driver says ``needs_resending = False`` (loopback loses nothing),
    but a SITL cf2 drops packets inside itself (see the module docstring). This
    puts a subclass that says True in place of the UdpDriver in cflib's driver
    list; call it after ``cflib.crtp.init_drivers()``. Idempotent.
    """
    import cflib.crtp
    from cflib.crtp.udpdriver import UdpDriver

    class ResendingUdpDriver(UdpDriver):  # type: ignore[misc]
        def __init__(self) -> None:
            super().__init__()
            self.needs_resending = True

    classes = cflib.crtp.CLASSES
    for i, cls in enumerate(classes):
        if cls is UdpDriver:
            classes[i] = ResendingUdpDriver


class FilBridge:
    """The bridge for drone `index` (see the module docstring); asyncio side.

    Ports: None means the default (19950 + index for cf2, 19850 + index for
    cflib), 0 an ephemeral port, reported by `sim_port` / `radio_port` after
    `start()`. `drift` takes the kinematic simulator's DroneParams (its drift
    fields; `drift=False` there feeds the true pose). App-channel packets the
    firmware sends down go to `on_app_packet` (called in the event loop) and to
    the `downlink` queue.

    The loop process is started with multiprocessing's "spawn" (a fork would
    copy the OCU's threads and locks), so a script that makes a FilBridge needs
    the usual ``if __name__ == "__main__":`` guard.
    """

    def __init__(
        self,
        index: int = 0,
        *,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        drift: DroneParams | None = None,
        seed: int = 0,
        physics: CrazyflieParams | None = None,
        timing: LoopTiming | None = None,
        host: str = "127.0.0.1",
        sim_port: int | None = None,
        radio_port: int | None = None,
        on_app_packet: Callable[[bytes], None] | None = None,
        downlink_queue: int = 256,
    ) -> None:
        if index < 0:
            raise ValueError(f"index must be >= 0, got {index}")
        self.index = index
        self._cfg = BridgeConfig(
            host=host,
            sim_port=SIM_BASE_PORT + index if sim_port is None else sim_port,
            radio_port=RADIO_BASE_PORT + index if radio_port is None else radio_port,
            start=tuple(float(v) for v in start),  # type: ignore[arg-type]
            drift=drift or DroneParams(),
            seed=seed,
            physics=physics or CrazyflieParams(),
            timing=timing or LoopTiming(),
        )
        self._on_app_packet = on_app_packet
        self.downlink: asyncio.Queue[bytes] = asyncio.Queue(maxsize=downlink_queue)
        self.downlink_dropped = 0
        self.calibrated = asyncio.Event()
        self.realtime = False
        self.error: str | None = None
        self._truth = RawArray(ctypes.c_double, _TRUTH_LEN)
        self._stats = RawArray(ctypes.c_double, _STATS_LEN)
        self._ctx = mp.get_context("spawn")
        self._events: Any = None
        self._commands: multiprocessing.connection.Connection | None = None
        self._process: Any = None
        self._reader: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ready: asyncio.Future[tuple[int, int]] | None = None
        self._sim_port = 0
        self._radio_port = 0
        self._closed = False

    # -- lifecycle

    async def start(self, timeout_s: float = 20.0) -> None:
        """Start the loop process and wait until its sockets are bound."""
        if self._process is not None:
            raise RuntimeError("FilBridge.start() may be called once")
        self._loop = asyncio.get_running_loop()
        self._ready = self._loop.create_future()
        self._events = self._ctx.Queue(maxsize=4096)
        parent_end, child_end = self._ctx.Pipe()
        self._commands = parent_end
        self._process = self._ctx.Process(
            target=_child_main,
            args=(self._cfg, self._truth, self._stats, self._events, child_end),
            name=f"fil-bridge-{self.index}",
            daemon=True,
        )
        self._process.start()
        child_end.close()
        self._reader = threading.Thread(
            target=self._read_events, name=f"fil-bridge-{self.index}-events", daemon=True
        )
        self._reader.start()
        try:
            deadline = self._loop.time() + timeout_s
            while not self._ready.done():
                if not self._process.is_alive():
                    raise RuntimeError(
                        f"the FIL bridge process exited ({self._process.exitcode}) before it "
                        "was ready; a script that starts it needs the usual "
                        "`if __name__ == '__main__':` guard (multiprocessing's spawn)"
                    )
                if self._loop.time() > deadline:
                    raise TimeoutError(f"the FIL bridge process was not ready in {timeout_s} s")
                await asyncio.wait([self._ready], timeout=0.05)
            self._sim_port, self._radio_port = self._ready.result()
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Stop the loop process; idempotent."""
        if self._closed:
            return
        self._closed = True
        if self._commands is not None:
            with contextlib.suppress(OSError, BrokenPipeError):
                self._commands.send(("stop", None))
        if self._process is not None:
            await asyncio.to_thread(self._process.join, 3.0)
            if self._process.is_alive():
                self._process.terminate()
                await asyncio.to_thread(self._process.join, 2.0)
            # Wake the reader thread in case the child died without saying so.
            with contextlib.suppress(Exception):
                self._events.put(("closed",))
        if self._reader is not None:
            await asyncio.to_thread(self._reader.join, 2.0)
        if self._commands is not None:
            self._commands.close()

    async def __aenter__(self) -> FilBridge:
        await self.start()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        await self.close()

    def _read_events(self) -> None:
        loop = self._loop
        assert loop is not None
        while True:
            try:
                item = self._events.get()
            except (EOFError, OSError):
                return
            kind = item[0]
            if kind == "closed":
                return
            with contextlib.suppress(RuntimeError):  # the event loop is closed
                loop.call_soon_threadsafe(self._on_event, item)

    def _on_event(self, item: tuple[Any, ...]) -> None:
        kind = item[0]
        if kind == "app":
            payload = item[1]
            if self._on_app_packet is not None:
                self._on_app_packet(payload)
            if self.downlink.full():
                self.downlink.get_nowait()
                self.downlink_dropped += 1
            self.downlink.put_nowait(payload)
        elif kind == "calibrated":
            self.calibrated.set()
        elif kind == "ready":
            _, sim_port, radio_port, realtime = item
            self.realtime = realtime
            if self._ready is not None and not self._ready.done():
                self._ready.set_result((sim_port, radio_port))
        elif kind == "error":
            self.error = item[1]
            logger.error("FIL bridge %d: %s", self.index, item[1])
            if self._ready is not None and not self._ready.done():
                self._ready.set_exception(OSError(item[1]))

    # -- what the runtime reads

    @property
    def sim_port(self) -> int:
        """The UDP port cf2 must send to (`cf2 <sim_port> 127.0.0.1`)."""
        self._require_started()
        return self._sim_port

    @property
    def radio_port(self) -> int:
        self._require_started()
        return self._radio_port

    @property
    def radio_uri(self) -> str:
        """cflib's URI for this drone."""
        return f"udp://{self._cfg.host}:{self.radio_port}"

    @property
    def running(self) -> bool:
        return self._process is not None and self._process.is_alive() and not self._closed

    def snapshot(self) -> TruthSnapshot:
        return _read_truth(self._truth)

    def truth(self) -> TruthPose:
        return _read_truth(self._truth).truth

    def estimate(self) -> Pose:
        """The drifted pose being fed to the firmware as its external pose."""
        return _read_truth(self._truth).estimate

    @property
    def yaw_rate(self) -> float:
        """True yaw rate, deg/s (the camera's motion blur)."""
        return _read_truth(self._truth).yaw_rate_dps

    @property
    def airborne(self) -> bool:
        return _read_truth(self._truth).truth.z > GROUND_EPS

    def stats(self) -> BridgeStats:
        return _read_stats(self._stats)

    @property
    def motors_received(self) -> int:
        """Motor packets from cf2 so far: one read, for a check at every tick."""
        return int(self._stats[_STATS_INDEX["motors_received"]])

    def socket_drops(self) -> dict[str, int]:
        """Kernel receive drops on the link's four sockets (0 is what we want)."""
        s = self.stats()
        named = {
            "bridge_sim": self._sim_port,
            "bridge_radio": self._radio_port,
            "cf2": s.firmware_port,
            "cflib": s.client_port,
        }
        drops = socket_drops([p for p in named.values() if p])
        return {name: drops.get(port, 0) for name, port in named.items() if port}

    # -- faults

    def inject(self, faults: Faults) -> None:
        """Replace the active faults (Faults() clears them)."""
        if self._commands is None or self._closed:
            raise RuntimeError("bridge not running")
        self._commands.send(("faults", faults))

    def _require_started(self) -> None:
        if not self._sim_port:
            raise RuntimeError("bridge not started")


__all__ = [
    "LATE_BINS_S",
    "RADIO_BASE_PORT",
    "SIM_BASE_PORT",
    "BridgeConfig",
    "BridgeStats",
    "Faults",
    "FilBridge",
    "LoopTiming",
    "TruthSnapshot",
    "enable_cflib_udp_resend",
    "socket_drops",
]
