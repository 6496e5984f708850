"""Firmware in the loop: the app inside the real Crazyflie firmware (`cf2`,
the CrazySim fork's native build with the app linked in), on the rigid-body
bridge, flown by the OCU's own code over cflib's ``udp://``.

Each test boots its own cf2 (an emergency stop locks the supervisor until a
reboot, as on the drone). Real time: the firmware's FreeRTOS ticks are wall
clock. Skipped where the firmware snapshot or a compiler is missing, except
with CI=true (tests/fil_support.py).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import os
import signal
import sys
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import pytest
from cflib.crazyflie.commander import Commander
from cflib.crazyflie.high_level_commander import HighLevelCommander

from ocu.firmware import CommandResult, Event, State, StateFlag
from ocu.mission import DroneLink, MissionError
from ocu.protocol import Command, CommandKind, Detection, ObstacleClass, waypoint_chunks
from ocu.protocol import State as StateMsg
from ocu.radio import CflibLink, LinkError
from ocu.sim.demo import run_demo
from ocu.sim.fil import build
from ocu.sim.fil.runtime import FilBackend
from ocu.sim.runtime import SimConfig, SimRuntime
from ocu.sim.world import paper_scenario
from tests import fil_support

pytestmark = [
    pytest.mark.firmware,
    pytest.mark.integration,
    pytest.mark.timeout(240),
    fil_support.REALTIME_RERUN,
]

LARGE = paper_scenario(ObstacleClass.LARGE)
EMPTY = dataclasses.replace(LARGE, obstacles=())
HEIGHT = 0.5  # m, the commanded takeoff height
SAMPLE_S = 0.02


class Pilot:
    """The OCU's side of the app channel, reduced to what a test drives:
    commands resent until STATE confirms them, and detections at camera rate."""

    def __init__(self, link: CflibLink) -> None:
        self.link = link
        self.drone = DroneLink(link)
        self.seq = 0
        self._perception: asyncio.Task[None] | None = None

    def start(self) -> None:
        self.drone.start()

    async def stop(self) -> None:
        self.stop_perceiving()
        await self.drone.stop()

    @property
    def state(self) -> StateMsg | None:
        return self.drone.status.state

    async def wait(self, predicate: Callable[[StateMsg], bool], timeout: float) -> StateMsg:
        return await self.drone.wait_for(predicate, timeout, "the test's condition")

    async def command(self, kind: CommandKind, arg: float = 0.0) -> CommandResult:
        self.seq += 1
        packet = Command(seq=self.seq, command=kind, arg=arg).serialize()
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            await self.link.send(packet)
            s = self.state
            if s is not None and s.last_cmd_seq == self.seq and s.last_cmd_result:
                return CommandResult(s.last_cmd_result)
            await asyncio.sleep(0.05)
        raise AssertionError(f"{kind.name} was never confirmed")

    async def upload(self, points: list[tuple[float, float]]) -> None:
        for chunk in waypoint_chunks(1, points):
            await self.link.send(chunk.serialize())
        await self.wait(lambda s: s.waypoint_count == len(points), 3.0)

    def perceive(self, period_s: float = 0.1) -> None:
        """ "No obstacle" detections at camera rate, as the OCU's pipeline would send."""

        async def run() -> None:
            frame = 0
            while True:
                frame += 1
                await self.link.send(Detection.none(frame, 0, 324, 244).serialize())
                await asyncio.sleep(period_s)

        self._perception = asyncio.get_running_loop().create_task(run())

    def stop_perceiving(self) -> None:
        if self._perception is not None:
            self._perception.cancel()
            self._perception = None


class CrtpShim:
    """What cflib's Commander and HighLevelCommander need of a Crazyflie: a
    send_packet. The packets they build go out through the OCU's link."""

    def __init__(self, link: CflibLink) -> None:
        self.link = link
        self.sent: list[asyncio.Task[None]] = []

    def send_packet(self, pk: object) -> None:
        port, channel, data = pk.port, pk.channel, bytes(pk.data)  # type: ignore[attr-defined]
        self.sent.append(
            asyncio.get_running_loop().create_task(self.link.send_crtp(port, channel, data))
        )

    async def flush(self) -> None:
        await asyncio.gather(*self.sent)
        self.sent.clear()


@contextlib.asynccontextmanager
async def fil_drone(
    run_dir: Path, scenario=EMPTY, cf2: Path | None = None
) -> AsyncIterator[tuple[SimRuntime, FilBackend, Pilot]]:
    exe = cf2 or fil_support.cf2_build().exe
    for attempt in (1, 2):
        config = SimConfig(scenario=scenario, deck_port=0, radio_port=0)
        folder = run_dir if attempt == 1 else run_dir / "set-up-again"
        backend = FilBackend(config, exe, folder, firmware_client=False)
        runtime = SimRuntime(config, backend=backend)
        await runtime.start()
        link = CflibLink(runtime.radio_uri)
        pilot = Pilot(link)
        try:
            await link.open()
            pilot.start()
            # Set-up, not what a test measures: a loaded host boots cf2 and
            # settles its estimator slower (10 s was once too short in CI).
            await pilot.wait(lambda s: bool(s.flags & StateFlag.CAN_TAKE_OFF), 30.0)
        except (MissionError, LinkError, OSError) as exc:
            # One more set-up, on a fresh cf2, only for a cf2 whose app never
            # said a word after the boot (about once in 15-40 boots before SITL
            # patch 0004: the app's task starved, the stabilizer running on).
            silent = pilot.state is None
            await _tear_down(runtime, link, pilot)
            if attempt == 1 and silent:
                fil_log(f"set-up void, the app never answered after cf2's boot: {exc}")
                continue
            raise
        break
    try:
        yield runtime, backend, pilot
    finally:
        await _tear_down(runtime, link, pilot)


async def _tear_down(runtime: SimRuntime, link: CflibLink, pilot: Pilot) -> None:
    await pilot.stop()
    await link.close()
    await runtime.stop()


async def truth_until(
    backend: FilBackend, predicate: Callable[[object], bool], timeout: float
) -> float | None:
    """Seconds until predicate(snapshot) holds, or None after timeout."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if predicate(backend.bridge.snapshot()):
            return time.monotonic() - t0
        await asyncio.sleep(SAMPLE_S)
    return None


async def sample_truth(backend: FilBackend, seconds: float) -> list[object]:
    out = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        out.append(backend.bridge.snapshot())
        await asyncio.sleep(SAMPLE_S)
    return out


@dataclasses.dataclass(frozen=True)
class Takeoff:
    """How long a takeoff's two parts took, s (wall clock)."""

    preflight_s: float  # TAKEOFF sent to the climb's start: the estimator's reset and settling
    climb_s: float  # the climb's start to within 0.1 m of the height


async def hover(backend: FilBackend, pilot: Pilot) -> Takeoff:
    """Takes off to HEIGHT and waits for HOVERING."""
    pilot.perceive()  # keeps the link alive, as the OCU's detections do
    t0 = time.monotonic()
    assert await pilot.command(CommandKind.TAKEOFF, HEIGHT) == CommandResult.ACCEPTED
    # AIRBORNE: the pre-flight check passed and the climb began (sm.c's begin_climb).
    await pilot.wait(lambda s: bool(s.flags & StateFlag.AIRBORNE), 5.0)
    preflight = time.monotonic() - t0
    climb = await truth_until(backend, lambda s: abs(s.truth.z - HEIGHT) <= 0.1, 8.0)
    assert climb is not None, (
        f"never reached the takeoff height: z {backend.bridge.snapshot().truth.z:.3f} m, "
        f"state {pilot.state}, console tail {list(backend.process.lines)[-8:]}"
    )
    await pilot.wait(lambda s: s.state == State.HOVERING, 5.0)
    return Takeoff(preflight, climb)


@dataclasses.dataclass
class StateTrace:
    """What the downlink brought while a test waited for a STATE."""

    seen: list[str]  # each (state, flags) change, with its time
    packets: int
    silence_s: float  # the longest time without any downlink packet

    def __str__(self) -> str:
        return (
            f"states seen {self.seen}, {self.packets} downlink packets, "
            f"longest downlink silence {self.silence_s:.2f} s"
        )


async def watch_states(
    pilot: Pilot, predicate: Callable[[StateMsg], bool], timeout: float
) -> tuple[StateMsg | None, StateTrace]:
    """The first STATE that satisfies predicate (None after timeout), and what
    the downlink brought meanwhile, for a failure message that says whether
    the drone or the link was late."""
    t0 = time.monotonic()
    packets0 = pilot.drone.status.packets
    last_packets, last_change = packets0, t0
    trace = StateTrace([], 0, 0.0)
    previous: tuple[int, int] | None = None
    while True:
        now = time.monotonic()
        status = pilot.drone.status
        if status.packets != last_packets:
            last_packets, last_change = status.packets, now
        trace.silence_s = max(trace.silence_s, now - last_change)
        trace.packets = last_packets - packets0
        s = status.state
        if s is not None and (s.state, s.flags) != previous:
            previous = (s.state, s.flags)
            trace.seen.append(f"{now - t0:.2f}s {State(s.state).name} flags {s.flags:#x}")
        if s is not None and predicate(s):
            return s, trace
        if now - t0 > timeout:
            return None, trace
        await asyncio.sleep(0.01)


def fil_log(message: str) -> None:
    """Measured figures, in the test log (`pytest -s`, and CI's output)."""
    print(f"[fil] {message}", file=sys.stderr)


async def test_takeoff_climbs_to_the_commanded_height_within_2_s_and_hovers(tmp_path):
    """TAKEOFF resets the estimator, then climbs at 0.4 m/s once it has settled
    (sm.c). The climb is the firmware's to keep. The settling also waits on
    the host (the whole takeoff once took 3.55 s on a loaded CI host, 1.7 s
    here) and is bounded by the pre-flight timeout, past which the app gives
    the takeoff up."""
    async with fil_drone(tmp_path) as (_runtime, backend, pilot):
        took = await hover(backend, pilot)
        zs = [s.truth.z for s in await sample_truth(backend, 2.0)]
        fil_log(
            f"takeoff to {HEIGHT} m: pre-flight (estimator reset and settling) "
            f"{took.preflight_s:.2f} s, climb {took.climb_s:.2f} s; "
            f"hover z {min(zs):.3f}..{max(zs):.3f} m; cf2 starts {backend.boot_starts}"
        )
        assert took.preflight_s < 3.0  # sm_config_default's preflight_timeout_ms
        assert took.climb_s <= 2.0
        assert max(abs(z - HEIGHT) for z in zs) <= 0.1
        assert pilot.state is not None and StateFlag.AIRBORNE in StateFlag(pilot.state.flags)


#: A downlink silent this long while STATE comes every 250 ms means the host
#: did not run the firmware or the bridge (CPU starvation), not a slow drone.
HOST_STALL_S = 1.0
#: What the firmware prints when its own loops fall behind the wall clock.
FIRMWARE_STALL_WARNINGS = ("loop rate is off", "prediction rate off")


def firmware_saw_a_stall(backend: FilBackend) -> bool:
    """The firmware's console says its stabilizer or estimator ran late: the
    host starved cf2 (the rates are wall clock in SITL)."""
    return any(w in line for line in backend.process.lines for w in FIRMWARE_STALL_WARNINGS)


async def test_the_drone_holds_within_half_a_second_of_losing_the_deck_stream(tmp_path):
    # One retry, on a fresh cf2, only for an attempt during which the host
    # demonstrably stalled (the downlink went silent, or the firmware said its
    # loops ran late); its figures are printed.
    for attempt in range(2):
        async with fil_drone(tmp_path / f"attempt{attempt}") as (_runtime, backend, pilot):
            try:
                await hover(backend, pilot)
            except (AssertionError, MissionError) as exc:
                if attempt == 0 and firmware_saw_a_stall(backend):
                    fil_log(f"attempt {attempt} void, the firmware ran late: {exc}")
                    continue
                raise
            await pilot.upload([(4.0, 0.0)])
            assert await pilot.command(CommandKind.START) == CommandResult.ACCEPTED
            await asyncio.sleep(1.5)  # flying towards B
            speed = math.hypot(*backend.bridge.snapshot().velocity[:2])
            assert speed > 0.2, "the planner was not flying"
            pilot.stop_perceiving()  # the deck stream is gone: no more detections
            lost = time.monotonic()
            s, trace = await watch_states(
                pilot, lambda s: bool(s.flags & StateFlag.PERCEPTION_HOLD), 2.5
            )
            held_after = time.monotonic() - lost
            stalled = trace.silence_s > HOST_STALL_S or (
                s is None and firmware_saw_a_stall(backend)
            )
            report = (
                f"{trace}; bridge {backend.bridge.stats()}; "
                f"console tail {list(backend.process.lines)[-8:]}"
            )
            if stalled and attempt == 0:
                fil_log(f"attempt {attempt} void, the host stalled: {report}")
                continue
            assert s is not None, f"no PERCEPTION_HOLD within 2.5 s of the last detection; {report}"
            before = backend.bridge.snapshot().truth
            held = await sample_truth(backend, 2.0)
            drift = max(math.dist((before.x, before.y), (h.truth.x, h.truth.y)) for h in held)
            fil_log(
                f"deck lost at {speed:.2f} m/s: hold after {held_after:.2f} s, then at most "
                f"{drift:.2f} m from there in 2 s (attempt {attempt})"
            )
            assert s.state == State.READY
            assert held_after <= 0.5 + 0.15, report  # the 0.5 s timeout, a tick and the radio
            assert drift < 0.5  # braking from ~1 m/s, then holding
            return


async def test_emergency_stops_the_motors_while_a_crtp_setpoint_stream_runs(tmp_path):
    async with fil_drone(tmp_path) as (_runtime, backend, pilot):
        await hover(backend, pilot)
        shim = CrtpShim(pilot.link)
        commander = Commander(shim)  # type: ignore[arg-type]

        async def stream() -> None:  # a gamepad in cfclient: thrust well above hover
            while True:
                commander.send_setpoint(0.0, 0.0, 0.0, 45000)
                await shim.flush()
                await asyncio.sleep(0.01)

        streamer = asyncio.get_running_loop().create_task(stream())
        try:
            await asyncio.sleep(0.5)
            assert await pilot.command(CommandKind.EMERGENCY) == CommandResult.ACCEPTED
            stopped = await truth_until(backend, lambda s: max(s.pwm) == 0, 1.0)
            after = await sample_truth(backend, 2.0)
        finally:
            streamer.cancel()
        fil_log(f"emergency: motors 0 after {stopped} s with a CRTP stream at thrust 45000")
        assert stopped is not None and stopped <= 0.2
        assert all(max(s.pwm) == 0 for s in after)  # the stream never restarts them
        assert after[-1].truth.z < 0.05
        s = await pilot.wait(lambda s: s.state == State.GROUND, 1.0)
        assert StateFlag.EMERGENCY in StateFlag(s.flags)
        # The supervisor is locked until a reboot: no takeoff, and the OCU is told.
        await pilot.wait(lambda s: not s.flags & StateFlag.CAN_TAKE_OFF, 2.0)
        assert await pilot.command(CommandKind.TAKEOFF, HEIGHT) == (CommandResult.REFUSED_PREFLIGHT)


async def test_the_commander_is_given_back_after_landing(tmp_path):
    # After the app's flight, a high-level-commander takeoff sent with cflib's
    # own HighLevelCommander flies: the app no longer holds the commander.
    async with fil_drone(tmp_path) as (_runtime, backend, pilot):
        await hover(backend, pilot)
        assert await pilot.command(CommandKind.STOP) == CommandResult.ACCEPTED
        await pilot.wait(lambda s: s.state == State.GROUND, 8.0)
        landed = await truth_until(backend, lambda s: s.truth.z < 0.03, 3.0)
        assert landed is not None
        await asyncio.sleep(1.0)  # the app's release_ms, and a margin
        shim = CrtpShim(pilot.link)
        hlc = HighLevelCommander(shim)  # type: ignore[arg-type]
        hlc.takeoff(0.4, 2.0)
        await shim.flush()
        climbed = await truth_until(backend, lambda s: s.truth.z > 0.3, 4.0)
        fil_log(f"high-level-commander takeoff after the app's landing: 0.3 m after {climbed} s")
        assert climbed is not None
        hlc.land(0.0, 2.0)
        await shim.flush()


async def test_a_killed_ocu_lands_the_drone(tmp_path):
    # `nanonav fly` is killed (SIGKILL: no landing command of its own) while
    # the planner flies; the app's link watchdog lands the drone.
    async with fil_drone(tmp_path) as (runtime, backend, pilot):
        await pilot.stop()  # this test's own link stays silent from here on
        await pilot.link.close()
        host, port = runtime.deck_address
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        ocu = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "ocu.cli",
            "fly",
            "--deck",
            f"{host}:{port}",
            "--radio",
            runtime.radio_uri,
            "--waypoints",
            "4,0",
            "--height",
            str(HEIGHT),
            "--runs",
            str(tmp_path / "runs"),
            stdout=asyncio.subprocess.DEVNULL,
            stderr=asyncio.subprocess.DEVNULL,
            env=env,
        )
        try:
            deadline = time.monotonic() + 40.0
            while runtime.sm.state != State.READY and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            assert runtime.sm.state == State.READY, "the OCU never started the mission"
            await asyncio.sleep(1.0)
        finally:
            with contextlib.suppress(ProcessLookupError):
                ocu.send_signal(signal.SIGKILL)
            await ocu.wait()
        killed = time.monotonic()
        while runtime.sm.state != State.STOPPING and time.monotonic() - killed < 6.0:
            await asyncio.sleep(0.02)
        landing = time.monotonic() - killed
        on_floor = await truth_until(backend, lambda s: s.truth.z < 0.05, 6.0)
        fil_log(f"OCU killed: landing began after {landing:.2f} s, on the floor {on_floor} s later")
        assert runtime.sm.last_event in (Event.LINK_LOST, Event.LANDED)
        assert landing <= 3.0 + 0.3  # the app's 3 s link timeout
        assert on_floor is not None and on_floor <= 3.0


async def test_the_old_priority_would_cut_the_motors(tmp_path):
    # Regression: at COMMANDER_PRIORITY_HIGHLEVEL (1) the idle high-level
    # commander's null setpoint overwrites the app's on every step: the
    # takeoff is accepted, the motors never start.
    fil_support.require_snapshot(build.SITL.tarball)
    cf2 = build.build_cf2(priority=1, log=lambda _m: None)
    async with fil_drone(tmp_path, cf2=cf2) as (_runtime, backend, pilot):
        pilot.perceive()
        assert await pilot.command(CommandKind.TAKEOFF, HEIGHT) == CommandResult.ACCEPTED
        samples = await sample_truth(backend, 4.0)
        fil_log(f"priority 1: highest z {max(s.truth.z for s in samples):.3f} m in 4 s")
        assert max(s.truth.z for s in samples) < 0.02
        assert all(max(s.pwm) == 0 for s in samples[len(samples) // 2 :])
        assert pilot.state is not None and pilot.state.state != State.HOVERING


async def test_the_paper_scenario_is_flown_to_b_through_the_real_firmware(tmp_path):
    result = await run_demo(
        LARGE,
        None,  # the oracle: this test is about the firmware, not the detector
        runs_root=tmp_path,
        name="fil",
        firmware=fil_support.cf2_build().exe,
    )
    o = result.outcome
    fil_log(
        f"paper large through cf2: completed {result.report.completed}, collision "
        f"{o.collision}, path {o.path_length_m:.2f} m, completion {o.completion_s} s"
    )
    assert result.ok, (o, result.report.drones[0].result if result.report.drones else None)
    assert (result.folder / "cf2.log").is_file() and (result.folder / "topview.png").is_file()
    bridge = json.loads((result.folder / "bridge.json").read_text())
    assert bridge["imu_sent"] > 1000 and bridge["handshakes"] == 1


async def test_a_cf2_that_hangs_after_its_boot_is_booted_again(tmp_path):
    """cf2 frozen (SIGSTOP) between its boot and cflib's connection: the
    backend's cflib client times out, cf2 is killed and booted again, and the
    client connects to the new one."""
    config = SimConfig(scenario=EMPTY, deck_port=0, radio_port=0)
    backend = FilBackend(config, fil_support.cf2_build().exe, tmp_path, connect_timeout_s=4.0)
    boot = backend._boot

    async def boot_then_hang() -> None:
        await boot()
        if backend.boot_starts == 1:
            os.kill(backend.process.pids[-1], signal.SIGSTOP)

    backend._boot = boot_then_hang  # type: ignore[method-assign]
    runtime = SimRuntime(config, backend=backend)
    await runtime.start()
    try:
        assert backend.boot_starts == 2
        assert len(set(backend.process.pids)) == 2
        t0 = time.monotonic()
        while backend.client.rows == 0:  # the firmware's log reaches the new client
            assert time.monotonic() - t0 < 5.0, "no firmware log rows after the reboot"
            await asyncio.sleep(0.05)
    finally:
        await runtime.stop()
    log = (tmp_path / "cf2.log").read_text()
    assert "--- start 2" in log


async def _fly_through_cf2(scenario, tmp_path, what: str):
    """The scenario flown by run_demo through cf2 with the oracle; asserts it succeeded."""
    result = await run_demo(
        scenario, None, runs_root=tmp_path, name="fil", firmware=fil_support.cf2_build().exe
    )
    o = result.outcome
    fil_log(f"{what} through cf2: completed {result.report.completed}, crash {o.crashed}")
    assert result.ok, (o, result.report.drones[0].result if result.report.drones else None)
    return result


async def test_a_flight_heading_beyond_90_degrees_holds(tmp_path):
    """Straight ahead at yaw -140 degrees (as after the guard has turned the
    drone round): the SITL's Kalman filter took the external pose's attitude
    residual in the wrong frame past 90 degrees and diverged
    (firmware_app/sitl/patches/0003-mm-pose-residual-order.patch)."""
    yaw = -140.0
    a = math.radians(yaw)
    start = (1.5, 0.5)
    goal = (start[0] + 2.0 * math.cos(a), start[1] + 2.0 * math.sin(a))
    scenario = dataclasses.replace(
        EMPTY, name="heading-140", start=(*start, yaw), waypoints=(goal,)
    ).validate()
    result = await _fly_through_cf2(scenario, tmp_path, "heading -140")
    resets = (result.folder / "cf2.log").read_text().count("State out of bounds")
    assert resets <= 1, f"the Kalman filter reset {resets} times (once is the boot's)"


async def test_the_guard_told_of_the_furniture_flies_round_a_desk_through_the_real_firmware(
    tmp_path,
):
    """The keep-out boxes reach the app as PARAMs (nanonav.ko<k>_*) and the
    firmware's guard flies round a desk across the line, which the oracle does
    not report: flown into, the desk would end the flight as a crash."""
    from ocu.sim.world import Box

    desk = Box(center=(2.0, 0.1, 0.37), size=(0.8, 1.2, 0.74), material="wood", shade=0.5)
    scenario = dataclasses.replace(
        EMPTY, name="desk", distractors=(*EMPTY.distractors, desk)
    ).validate()
    result = await _fly_through_cf2(scenario, tmp_path, "desk")
    assert not result.outcome.crashed


async def test_cf2_dies_with_a_killed_parent(tmp_path):
    # SIGKILL of the simulator (no close(), no atexit): cf2 must not be left
    # spinning at a third of a core.
    exe = fil_support.cf2_build().exe
    script = (
        "import asyncio, sys\n"
        "from pathlib import Path\n"
        "from ocu.sim.fil.process import Cf2Process\n"
        "async def main():\n"
        f"    p = Cf2Process(Path({str(exe)!r}), {fil_support.free_udp_port()}, "
        f"Path({str(tmp_path)!r}))\n"
        "    await p.start()\n"
        "    print(p.pid, flush=True)\n"
        "    await asyncio.sleep(60)\n"
        "asyncio.run(main())\n"
    )
    parent = await asyncio.create_subprocess_exec(
        sys.executable, "-c", script, stdout=asyncio.subprocess.PIPE
    )
    assert parent.stdout is not None
    pid = int(await asyncio.wait_for(parent.stdout.readline(), 20.0))
    os.kill(pid, 0)  # cf2 runs
    parent.kill()
    await parent.wait()
    for _ in range(100):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        await asyncio.sleep(0.02)
    else:
        os.kill(pid, signal.SIGKILL)
        pytest.fail(f"cf2 (pid {pid}) outlived its killed parent")


@pytest.mark.parametrize(
    ("name", "default", "bad"),
    [("k_vel", 1.5, 100.0), ("new_score", 0.6, 2.0)],  # the guard's score gate is in [0, 1]
)
async def test_a_rejected_param_is_reverted_and_cfclient_is_told(tmp_path, name, default, bad):
    # cfclient (here cflib's own param API, beside the OCU) sets a nanonav
    # param out of range: the app keeps its value and puts it back through the
    # param module, so the client sees the value that is really in force.
    from cflib.crazyflie import Crazyflie

    from ocu.sim.fil.bridge import enable_cflib_udp_resend
    from ocu.sim.fil.fwlog import CACHE_DIR

    def set_and_watch(uri: str) -> list[float]:
        import threading

        import cflib.crtp

        cflib.crtp.init_drivers()
        enable_cflib_udp_resend()
        cf = Crazyflie(rw_cache=str(CACHE_DIR))
        connected = threading.Event()
        cf.fully_connected.add_callback(lambda _uri: connected.set())
        cf.open_link(uri)
        try:
            assert connected.wait(20.0), "cflib did not connect"
            seen: list[float] = []
            reverted = threading.Event()

            def updated(_name: str, value: str) -> None:
                seen.append(float(value))
                if abs(float(value) - default) < 1e-6 and any(abs(v - bad) < 1e-6 for v in seen):
                    reverted.set()

            cf.param.add_update_callback(group="nanonav", name=name, cb=updated)
            cf.param.set_value(f"nanonav.{name}", str(bad))
            reverted.wait(10.0)  # returns as soon as the revert is seen
            return seen
        finally:
            cf.close_link()

    async with fil_drone(tmp_path) as (runtime, _backend, _pilot):
        seen = await asyncio.to_thread(set_and_watch, runtime.radio_uri)
    fil_log(f"nanonav.{name} set to {bad}: the client saw {seen}")
    assert seen and seen[-1] == pytest.approx(default)
    assert any(v == pytest.approx(bad) for v in seen)  # the write happened, then the revert
