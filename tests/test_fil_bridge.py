"""The FIL bridge with a real SITL firmware: stock cf2, flown through cflib.

Flies the cf2 named by NANONAV_CF2 (e.g. a stock SITL build, spec/fil.md), or
else the project's own build (tests/fil_support.py: skipped where the snapshot
or a compiler is missing, a failure under CI=true). Ports are ephemeral, so
the tests run beside others.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import subprocess
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest

from ocu.sim.drone import DroneParams
from ocu.sim.fil.bridge import FilBridge, enable_cflib_udp_resend
from tests import fil_support

pytestmark = [pytest.mark.firmware, pytest.mark.timeout(120)]

# The FreeRTOS POSIX port hangs at boot in some runs on a loaded machine
# (spec/fil.md, "What was seen"): a firmware that does not calibrate is retried.
BOOT_ATTEMPTS = 3
CALIBRATION_TIMEOUT_S = 10.0

HOVER_Z = 0.5  # m
CLIMB_S = 3.0  # s, to reach the hover height
HOLD_S = 3.0  # s, then held
Z_TOLERANCE = 0.1  # m
SETPOINT_PERIOD_S = 0.01


def cf2_binary() -> Path:
    name = os.environ.get("NANONAV_CF2")
    path = Path(name) if name else None
    if path is not None and path.is_file() and os.access(path, os.X_OK):
        return path
    if name:
        pytest.fail(f"NANONAV_CF2={name} is not an executable")
    # The project's own build (the app linked in: it leaves the commander
    # alone until the OCU's takeoff, so cflib flies it as a stock firmware).
    return fil_support.cf2_build().exe


@contextlib.contextmanager
def run_cf2(binary: Path, port: int, log: Path) -> Iterator[subprocess.Popen[bytes]]:
    with log.open("wb") as out:
        proc = subprocess.Popen([str(binary), str(port), "127.0.0.1"], stdout=out, stderr=out)
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@contextlib.asynccontextmanager
async def booted_firmware(tmp_path: Path) -> AsyncIterator[FilBridge]:
    """A bridge with a calibrated stock cf2 behind it (the true pose, no drift)."""
    binary = cf2_binary()
    for attempt in range(BOOT_ATTEMPTS):
        bridge = FilBridge(0, sim_port=0, radio_port=0, drift=DroneParams(drift=False))
        await bridge.start()
        try:
            with run_cf2(binary, bridge.sim_port, tmp_path / f"cf2-{attempt}.log"):
                try:
                    await asyncio.wait_for(bridge.calibrated.wait(), CALIBRATION_TIMEOUT_S)
                except asyncio.TimeoutError:
                    continue
                yield bridge
                return
        finally:
            await bridge.close()
    pytest.fail(f"cf2 did not calibrate in {BOOT_ATTEMPTS} boots (logs in {tmp_path})")


def fly_hover(bridge: FilBridge, cache: Path) -> dict[str, list[tuple[float, float]]]:
    """Take off to HOVER_Z through cflib, hold, land; the true heights seen."""
    import cflib.crtp
    from cflib.crazyflie import Crazyflie
    from cflib.crazyflie.syncCrazyflie import SyncCrazyflie

    cflib.crtp.init_drivers()
    # The stock cf2 drops packets inside itself under load (bridge docstring).
    enable_cflib_udp_resend()
    heights: dict[str, list[tuple[float, float]]] = {"climb": [], "hold": [], "land": []}
    with SyncCrazyflie(bridge.radio_uri, cf=Crazyflie(rw_cache=str(cache))) as scf:
        cf = scf.cf
        cf.param.set_value("kalman.resetEstimation", "1")
        time.sleep(0.1)
        cf.param.set_value("kalman.resetEstimation", "0")
        time.sleep(1.0)  # the Kalman filter settles on the external pose
        start = bridge.truth()

        def hold(phase: str, z: float, duration: float) -> None:
            t0 = time.monotonic()
            while (t := time.monotonic() - t0) < duration:
                cf.commander.send_position_setpoint(start.x, start.y, z, 0.0)
                heights[phase].append((t, bridge.truth().z))
                time.sleep(SETPOINT_PERIOD_S)

        hold("climb", HOVER_Z, CLIMB_S)
        hold("hold", HOVER_Z, HOLD_S)
        for z in (0.3, 0.15, 0.05):
            hold("land", z, 0.7)
        cf.commander.send_stop_setpoint()
        time.sleep(0.5)
        heights["land"].append((0.0, bridge.truth().z))
    return heights


async def test_stock_firmware_calibrates_at_1khz(tmp_path: Path) -> None:
    async with booted_firmware(tmp_path) as bridge:
        await asyncio.sleep(1.0)
        stats = bridge.stats()
        assert stats.handshakes == 1
        assert 950 <= stats.imu_rate_hz <= 1050, stats
        assert stats.motors_received > 0
        assert stats.malformed == 0
        assert not bridge.airborne


@fil_support.REALTIME_RERUN
async def test_stock_firmware_hovers_through_the_relay(tmp_path: Path) -> None:
    async with booted_firmware(tmp_path) as bridge:
        heights = await asyncio.to_thread(fly_hover, bridge, tmp_path / "cache")
        stats = bridge.stats()
        drops = bridge.socket_drops()
    reached = heights["climb"][-1][1]
    held = [z for _, z in heights["hold"]]
    assert abs(reached - HOVER_Z) <= Z_TOLERANCE, f"at {reached:.3f} m after {CLIMB_S} s"
    assert max(abs(z - HOVER_Z) for z in held) <= Z_TOLERANCE, (min(held), max(held))
    assert heights["land"][-1][1] < 0.05, heights["land"][-1]
    assert stats.to_radio > 0 and stats.to_firmware > 0
    assert stats.malformed == 0
    assert all(v == 0 for v in drops.values()), drops
