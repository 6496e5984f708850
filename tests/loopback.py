"""Shared fixtures of the loopback integration tests: the drone's C behind a
real CRTP-over-UDP peer (cflib's udp:// driver talks to it) and the frames a
deck streams."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator

import numpy as np

from ocu.cpx import FrameFormat, encode_frame
from ocu.crtp_udp import CrtpUdpPeer
from ocu.firmware import StateMachine
from ocu.onboard import LagAirframe, OnboardApp, serve_udp


def gray_frames(n: int = 4) -> list[bytes]:
    """n RAW 324x244 noise frames, CPX-encoded as the deck sends them."""
    rng = np.random.default_rng(1)
    return [
        encode_frame(rng.integers(0, 255, (244, 324), dtype=np.uint8), 324, 244, FrameFormat.RAW)
        for _ in range(n)
    ]


@contextlib.asynccontextmanager
async def simulated_drone() -> AsyncIterator[tuple[OnboardApp, CrtpUdpPeer]]:
    """The onboard app (state machine and planner, a lagging airframe) served
    on a loopback UDP port: yields (app, peer); peer.uri is the radio URI."""
    peer = CrtpUdpPeer()
    await peer.start("127.0.0.1", 0)
    app = OnboardApp(StateMachine(), LagAirframe())
    task = asyncio.get_running_loop().create_task(serve_udp(app, peer))
    try:
        yield app, peer
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        peer.close()
        await peer.wait_closed()
