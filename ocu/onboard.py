"""The drone's app loop around the same C, for the simulator and the tests.

`firmware_app/app_main.c` runs, every 10 ms: the packets that arrived, one
`sm_step` at the onboard estimate, the setpoint applied, and the tick's
downlink packets (`sm_downlink`: STATE, POSE, PLAN). `OnboardApp` does the
same with a Python airframe in place of the Crazyflie's controllers, and
`serve` runs it in real time behind a radio link's drone side or a
CRTP-over-UDP peer (what cflib's ``udp://`` driver talks to).
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Protocol

from ocu.crtp_udp import CrtpUdpPeer
from ocu.firmware import Check, Pose, Setpoint, SmOutput, StateMachine
from ocu.radio import LinkError, RadioLink

TICK_MS = 10  # app_main.c's control period


class Airframe(Protocol):
    """What the app needs of the drone under it."""

    def estimate(self) -> Pose:
        """The onboard state estimate (stateEstimate.x/y/z/yaw)."""
        ...

    def apply(self, out: SmOutput, dt: float) -> None:
        """Follows the tick's setpoint for dt seconds."""
        ...


@dataclass
class LagAirframe:
    """A Crazyflie reduced to first-order lags: the body velocity follows its
    setpoint with time constant vel_tau_s, the yaw rate with yaw_tau_s, and
    position setpoints are approached with pos_tau_s; no drift, no noise."""

    x: float = 0.0  # m, world
    y: float = 0.0
    z: float = 0.0
    yaw_deg: float = 0.0
    v_forward: float = 0.0  # m/s, body x
    yaw_rate: float = 0.0  # deg/s
    vel_tau_s: float = 0.25
    yaw_tau_s: float = 0.1
    pos_tau_s: float = 0.25

    def estimate(self) -> Pose:
        return Pose(self.x, self.y, self.z, self.yaw_deg)

    def apply(self, out: SmOutput, dt: float) -> None:
        if out.setpoint == Setpoint.VELOCITY:
            self.v_forward += (out.vx - self.v_forward) * min(dt / self.vel_tau_s, 1.0)
            self.yaw_rate += (out.yaw_rate - self.yaw_rate) * min(dt / self.yaw_tau_s, 1.0)
            self.z += (out.z - self.z) * min(dt / self.pos_tau_s, 1.0)
        elif out.setpoint in (Setpoint.CLIMB, Setpoint.HOLD, Setpoint.LAND):
            k = min(dt / self.pos_tau_s, 1.0)
            self.v_forward *= 1.0 - min(dt / self.vel_tau_s, 1.0)
            self.yaw_rate = 0.0
            self.x += (out.x - self.x) * k
            self.y += (out.y - self.y) * k
            self.z = out.z  # the height controller is fast next to the ramps
        else:  # NONE or MOTORS_OFF: on the ground
            self.v_forward = self.yaw_rate = 0.0
            self.z = max(self.z - 1.0 * dt, 0.0)
        self.yaw_deg += self.yaw_rate * dt
        rad = math.radians(self.yaw_deg)
        self.x += self.v_forward * math.cos(rad) * dt
        self.y += self.v_forward * math.sin(rad) * dt


class OnboardApp:
    """app_main.c's loop body: packets in, a tick, packets out."""

    def __init__(self, sm: StateMachine, airframe: Airframe) -> None:
        self.sm = sm
        self.airframe = airframe
        self.last: SmOutput | None = None

    def handle_packet(self, now_ms: int, data: bytes) -> int:
        return self.sm.handle_packet(now_ms, data)

    def tick(self, now_ms: int) -> list[bytes]:
        """One control tick; returns the downlink packets to send.

        An airframe that reports ``crashed`` (the simulator's drone after a
        collision in the air) stands for the firmware's supervisor detecting
        the tumble: the app's supervisor check fails, as on the drone."""
        if getattr(self.airframe, "crashed", False):
            self.sm.set_checks(Check.ALL & ~Check.SUPERVISOR)
        self.last = self.sm.step(now_ms, self.airframe.estimate())
        packets = self.sm.downlink(now_ms)
        self.airframe.apply(self.last, TICK_MS / 1000)
        return packets


async def serve(
    app: OnboardApp,
    packets: AsyncIterator[bytes],
    send: Callable[[bytes], Awaitable[None] | object],
    *,
    clock: Callable[[], float] = time.monotonic,
    on_tick: Callable[[int, OnboardApp], None] | None = None,
) -> None:
    """Runs the app in real time until cancelled: uplink packets are handled
    as they arrive, the tick runs every 10 ms and its packets go to send."""
    t0 = clock()

    def now_ms() -> int:
        return int((clock() - t0) * 1000)

    async def receive() -> None:
        async for packet in packets:
            app.handle_packet(now_ms(), packet)

    receiver = asyncio.get_running_loop().create_task(receive())
    try:
        next_tick = clock()
        while True:
            next_tick += TICK_MS / 1000
            await asyncio.sleep(max(next_tick - clock(), 0.0))
            if clock() - next_tick > TICK_MS / 1000:
                next_tick = clock()  # fell a whole tick behind: no burst
            now = now_ms()
            for packet in app.tick(now):
                with contextlib.suppress(LinkError):
                    sent = send(packet)
                    if inspect.isawaitable(sent):
                        await sent
            if on_tick is not None:
                on_tick(now, app)
    finally:
        receiver.cancel()
        with contextlib.suppress(asyncio.CancelledError, LinkError, ConnectionError):
            await receiver


async def serve_link(app: OnboardApp, link: RadioLink, **kwargs: Any) -> None:
    """`serve` on the drone side of a radio link (e.g. a MemoryLink pair)."""
    await serve(app, aiter(link), link.send, **kwargs)


async def serve_udp(app: OnboardApp, peer: CrtpUdpPeer, **kwargs: Any) -> None:
    """`serve` behind a CRTP-over-UDP peer: what cflib's udp:// driver reaches."""

    async def packets() -> AsyncIterator[bytes]:
        while True:
            try:
                yield await peer.recv()
            except ConnectionError:
                return

    await serve(app, packets(), peer.send, **kwargs)
