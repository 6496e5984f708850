"""Support of the firmware-build tests: the cf2 built once per session, the skip-or-fail rule,
and a minimal simulator that boots cf2 (handshake, then IMU at rest at 1 kHz).

The tests that need the snapshots, cmake or a compiler are skipped where they are missing,
except with CI=true, where they fail.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from ocu.sim.fil import build

HANDSHAKE = b"\xf3"
# IMU at rest: type 0, acc (0, 0, +1 g) in g x 65536/32, gyro 0.
IMU_AT_REST = bytes([0x90, 0]) + struct.pack("<6h", 0, 0, 65536 // 32, 0, 0, 0)


#: Up to two reruns, 10 s apart and each on a fresh cf2, of a flight through
#: cf2 that failed. In real time the SITL can fall out of step with the wall
#: clock for a minute at a time (its loops run late or fast: docs/firmware.md,
#: "The FIL tier"). A failure that repeats three times is reported as one.
REALTIME_RERUN = pytest.mark.flaky(reruns=2, reruns_delay=10)


def require(condition: bool, message: str) -> None:
    """Skips the test unless ``condition``; fails instead with CI=true."""
    if condition:
        return
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI=true: {message}")
    pytest.skip(message)


def require_snapshot(tarball: str) -> Path:
    folder = build.find_snapshot()
    require(
        folder is not None and (folder / tarball).is_file(),
        f"needs the firmware snapshot {tarball} (NANONAV_THIRDPARTY or ../shared/thirdparty)",
    )
    assert folder is not None
    return folder


def require_tools(*tools: str) -> None:
    missing = [t for t in tools if shutil.which(t) is None]
    require(not missing, f"needs {', '.join(missing)} (Debian: {' '.join(missing)})")


@dataclass
class Cf2Build:
    exe: Path
    build_dir: Path
    tree: Path
    seconds: float


_session_build: Cf2Build | None = None


def cf2_build() -> Cf2Build:
    """cf2 with the app (the default priority), built once per session into build/fil."""
    global _session_build
    if _session_build is None:
        require_snapshot(build.SITL.tarball)
        require_tools("cmake", "make", "cc", "patch")
        start = time.monotonic()
        exe = build.build_cf2(log=lambda _m: None)
        seconds = time.monotonic() - start
        build_dir = exe.parents[1]
        info = (build_dir / "build.json").read_text()
        tree = Path(__import__("json").loads(info)["tree"])
        _session_build = Cf2Build(exe, build_dir, tree, seconds)
    return _session_build


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class MiniSim(asyncio.DatagramProtocol):
    """The least of a simulator: answers cf2's handshake, streams IMU at rest at 1 kHz, and
    records what cf2 sends on port 9 (the gyro-bias packet, the motor packets)."""

    answer_handshake: bool = True
    rate_hz: float = 1000.0
    on_calibrated: list = field(default_factory=list)  # callables run on the bias packet
    peer: tuple[str, int] | None = None
    handshakes: int = 0
    imu_sent: int = 0
    calibrated_at: float | None = None
    motor_packets: int = 0
    last_motors: tuple[int, ...] = ()
    transport: asyncio.DatagramTransport | None = None
    _streamer: asyncio.Task[None] | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if data == HANDSHAKE:
            if not self.answer_handshake:
                return
            self.handshakes += 1
            if addr != self.peer:  # a (re)started cf2: a new ephemeral port
                self.peer = addr
                self.calibrated_at = None
            assert self.transport is not None
            self.transport.sendto(HANDSHAKE, addr)
            if self._streamer is None:
                self._streamer = asyncio.get_running_loop().create_task(self._stream())
        elif data[:1] == b"\x90" and len(data) == 2 and data[1] == 1:
            if self.calibrated_at is None:
                self.calibrated_at = time.monotonic()
                for callback in self.on_calibrated:
                    callback()
        elif data[:1] == b"\x90" and len(data) == 9:
            self.motor_packets += 1
            self.last_motors = struct.unpack("<4H", data[1:])

    async def _stream(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while True:
            now = time.monotonic()
            if now >= next_t:
                if self.peer is not None and self.transport is not None:
                    self.transport.sendto(IMU_AT_REST, self.peer)
                    self.imu_sent += 1
                next_t = max(next_t + period, now - 0.02)  # no long bursts after a stall
            await asyncio.sleep(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        if self._streamer is not None:
            self._streamer.cancel()
            self._streamer = None
        if self.transport is not None:
            self.transport.close()


async def start_mini_sim(port: int, **kwargs: object) -> MiniSim:
    loop = asyncio.get_running_loop()
    _, sim = await loop.create_datagram_endpoint(
        lambda: MiniSim(**kwargs),  # type: ignore[arg-type]
        local_addr=("127.0.0.1", port),
    )
    return sim
