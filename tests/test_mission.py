"""Mission control against the drone's real C, in real time over a radio link
(in memory, lossy where said): the whole state-machine handshake."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses

import pytest

from ocu.crtp_udp import Impairment
from ocu.firmware import Check, State, StateMachine
from ocu.mission import DroneLink, Mission, MissionError, MissionTimeouts
from ocu.onboard import LagAirframe, OnboardApp, serve_link
from ocu.protocol import Detection
from ocu.radio import MemoryLink

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

FAST = MissionTimeouts(confirm=2.0, plan=2.0, takeoff=5.0, flight=15.0, landing=8.0)


@contextlib.asynccontextmanager
async def drone_and_ocu(uplink: Impairment | None = None, downlink: Impairment | None = None):
    ocu_link, drone_link = MemoryLink.pair(uplink=uplink, downlink=downlink)
    await ocu_link.open()
    await drone_link.open()
    app = OnboardApp(StateMachine(), LagAirframe())
    drone_task = asyncio.get_running_loop().create_task(serve_link(app, drone_link))
    try:
        yield app, ocu_link, drone_link
    finally:
        drone_task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await drone_task
        await ocu_link.close()
        await drone_link.close()


async def perceive_nothing(link: MemoryLink, period_s: float = 0.1) -> None:
    """Stands in for the perception pipeline: "no obstacle" at camera rate."""
    seq = 0
    while True:
        seq += 1
        with contextlib.suppress(Exception):
            await link.send(Detection.none(seq, 0, 324, 244).serialize())
        await asyncio.sleep(period_s)


async def test_mission_reaches_the_final_waypoint_and_lands():
    async with drone_and_ocu() as (app, link, _):
        perception = asyncio.get_running_loop().create_task(perceive_nothing(link))
        mission = Mission(link, [(0.4, 0.0), (0.8, 0.1)], timeouts=FAST)
        result = await mission.run()
        perception.cancel()
    assert result.completed, result.aborted
    assert [wp for _, wp in result.waypoint_events] == [1, 1]  # reached 0, then the final
    assert app.sm.state == State.GROUND
    assert mission.drone.status.pose is not None
    assert abs(app.airframe.x - 0.8) < 0.15


async def test_commands_get_through_a_lossy_link():
    lossy = Impairment(loss=0.4, latency_s=0.005, seed=3)
    async with drone_and_ocu(uplink=lossy, downlink=Impairment(loss=0.3, seed=4)) as (app, link, _):
        perception = asyncio.get_running_loop().create_task(perceive_nothing(link, 0.05))
        result = await Mission(link, [(0.3, 0.0)], timeouts=FAST).run()
        perception.cancel()
    assert result.completed, result.aborted
    assert app.sm.state == State.GROUND
    assert link.stats.lost > 0  # the loss really happened


async def test_cancelling_the_mission_lands_the_drone(caplog):
    async with drone_and_ocu() as (app, link, _):
        perception = asyncio.get_running_loop().create_task(perceive_nothing(link))
        mission = Mission(link, [(5.0, 0.0)], timeouts=FAST)
        task = asyncio.get_running_loop().create_task(mission.run())
        while app.sm.state != State.READY:
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.3)
        task.cancel("operator stop (Ctrl-C)")  # what Ctrl-C does to the main task
        with pytest.raises(asyncio.CancelledError):
            await task
        perception.cancel()
        assert app.sm.state == State.GROUND  # landed before the cancellation finished
        assert app.airframe.z < 0.06
    # The operator's stop is said as such, and is no error.
    aborted = [r for r in caplog.records if "mission aborted" in r.getMessage()]
    assert aborted and "operator stop (Ctrl-C)" in aborted[0].getMessage()
    assert aborted[0].levelname == "WARNING"


async def test_a_cancellation_that_lost_its_message_still_says_the_operator_stopped(
    caplog, monkeypatch
):
    import ocu.mission

    monkeypatch.setattr(ocu.mission, "_stop_reason", None)
    async with drone_and_ocu() as (app, link, _):
        perception = asyncio.get_running_loop().create_task(perceive_nothing(link))
        mission = Mission(link, [(5.0, 0.0)], timeouts=FAST)
        task = asyncio.get_running_loop().create_task(mission.run())
        while app.sm.state != State.READY:
            await asyncio.sleep(0.02)
        ocu.mission.note_operator_stop("operator stop (SIGTERM)")
        task.cancel()  # no message: as asyncio.wait_for can re-raise it
        with pytest.raises(asyncio.CancelledError):
            await task
        perception.cancel()
        assert app.sm.state == State.GROUND
    aborted = [r for r in caplog.records if "mission aborted" in r.getMessage()]
    assert aborted and "operator stop (SIGTERM)" in aborted[0].getMessage()


async def test_a_refused_plan_aborts_on_the_ground():
    async with drone_and_ocu() as (app, link, _):
        mission = Mission(link, [(float(i), 0.0) for i in range(20)], timeouts=FAST)
        result = await mission.run()
    assert not result.completed
    assert "refused the plan" in result.aborted
    assert app.sm.state == State.GROUND and not app.sm.climbing


async def test_a_timeout_lands_the_drone():
    # A flight timeout far too short for the distance: the OCU must land it.
    short = MissionTimeouts(confirm=2.0, plan=2.0, takeoff=5.0, flight=0.5, landing=8.0)
    async with drone_and_ocu() as (app, link, _):
        perception = asyncio.get_running_loop().create_task(perceive_nothing(link))
        result = await Mission(link, [(5.0, 0.0)], timeouts=short).run()
        perception.cancel()
    assert not result.completed
    assert "timed out" in result.aborted
    assert app.sm.state == State.GROUND


async def test_malformed_downlink_is_counted_and_survived():
    async with drone_and_ocu() as (_app, link, drone_side):
        drone = DroneLink(link)
        drone.start()
        for junk in (b"\x81", b"\x82\x01" + b"\xff" * 20, b"\x99garbage"):
            await drone_side.send(junk)
        await drone.wait_for(lambda s: True, 2.0, "a STATE")
        await asyncio.sleep(0.05)
        assert drone.status.malformed == 3
        assert drone.status.state.state == State.GROUND
        await drone.stop()


async def test_a_dead_link_is_a_mission_error():
    async with drone_and_ocu() as (_app, link, _):
        drone = DroneLink(link)
        drone.start()
        await drone.wait_for(lambda s: True, 2.0, "a STATE")
        link.inject_fault("radio unplugged")
        with pytest.raises(MissionError, match="link"):
            await drone.wait_for(lambda s: s.state == State.HOVERING, 2.0, "hovering")


async def test_a_takeoff_the_drone_gives_up_ends_the_mission_at_once():
    # The estimator never settles (pre-flight): the drone reports
    # PREFLIGHT_FAILED after its 3 s, and the OCU says so instead of waiting
    # for its own 5 s takeoff timeout.
    async with drone_and_ocu() as (app, link, _):
        app.sm.set_checks(Check.POSITIONING | Check.SUPERVISOR)
        t0 = asyncio.get_running_loop().time()
        result = await Mission(link, [(0.4, 0.0)], timeouts=FAST).run()
        waited = asyncio.get_running_loop().time() - t0
    assert not result.completed
    assert "takeoff failed: preflight_failed" in (result.aborted or "")
    assert waited < FAST.takeoff
    assert app.sm.state == State.GROUND and not app.sm.climbing


async def test_a_drone_that_cannot_take_off_is_reported_without_a_takeoff():
    # No position source: STATE never shows CAN_TAKE_OFF. The OCU waits its
    # `ready` time, sends no TAKEOFF and says why.
    async with drone_and_ocu() as (app, link, _):
        app.sm.set_checks(Check.ESTIMATOR | Check.SUPERVISOR)
        timeouts = dataclasses.replace(FAST, ready=0.5)
        result = await Mission(link, [(0.4, 0.0)], timeouts=timeouts).run()
        seq, _ = app.sm.last_command
    assert not result.completed
    assert "cannot take off" in (result.aborted or "")
    assert "position source" in (result.aborted or "")
    assert seq == 0  # no command was ever sent
    assert not app.sm.climbing and app.sm.state == State.GROUND


async def test_the_ocu_waits_for_a_drone_that_just_booted():
    # The firmware's supervisor is not ready for a second after boot: the
    # takeoff waits for CAN_TAKE_OFF instead of being refused.
    async with drone_and_ocu() as (app, link, _):
        app.sm.set_checks(Check.ESTIMATOR)
        asyncio.get_running_loop().call_later(0.5, app.sm.set_checks, Check.ALL)
        perception = asyncio.get_running_loop().create_task(perceive_nothing(link))
        result = await Mission(link, [(0.3, 0.0)], timeouts=FAST).run()
        perception.cancel()
    assert result.completed, result.aborted


async def test_a_drone_on_the_floor_while_ready_ends_the_mission_as_a_crash():
    # The drone's own checks missed it (a firmware without crash detection):
    # POSE at floor level for a second while STATE says ready is a crash.
    async with drone_and_ocu() as (app, link, _):
        perception = asyncio.get_running_loop().create_task(perceive_nothing(link))
        mission = Mission(link, [(5.0, 0.0)], timeouts=FAST)
        task = asyncio.get_running_loop().create_task(mission.run())
        while app.sm.state != State.READY:
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.3)
        app.airframe = FloorAirframe(app.airframe)  # it fell
        t0 = asyncio.get_running_loop().time()
        result = await asyncio.wait_for(task, 10.0)
        waited = asyncio.get_running_loop().time() - t0
        perception.cancel()
    assert not result.completed
    assert "crashed" in (result.aborted or "") and "on the floor" in (result.aborted or "")
    assert waited < 3.0


class FloorAirframe:
    """An airframe lying on the floor whatever it is told (a crashed drone
    whose state machine did not notice)."""

    def __init__(self, inner: LagAirframe) -> None:
        self.inner = inner

    def estimate(self):
        e = self.inner.estimate()
        return dataclasses.replace(e, z=0.0)

    def apply(self, out, dt: float) -> None:
        pass
