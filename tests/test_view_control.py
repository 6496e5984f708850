"""The live view's controls on a flight over real sockets: a gated mission
waits for the operator's takeoff and start, and stop and emergency end it."""

from __future__ import annotations

import asyncio
import contextlib
import time

import pytest

from ocu.deck import FrameStreamer
from ocu.detector import FakeDetector
from ocu.firmware import State
from ocu.mission import MissionTimeouts
from ocu.server import DroneSpec, fly
from ocu.telemetry import RunLog, load_jsonl
from ocu.view.live import LiveHub
from tests.loopback import gray_frames, simulated_drone

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

TIMEOUTS = MissionTimeouts(confirm=3.0, plan=3.0, takeoff=8.0, flight=20.0, landing=10.0)


@contextlib.asynccontextmanager
async def drone_and_deck():
    async with simulated_drone() as (app, peer), FrameStreamer(gray_frames(), fps=8.0) as deck:
        yield app, peer, deck


def start_flight(hub: LiveHub, peer, deck, runlog: RunLog, goal: float, **options):
    """`fly` to (goal, 0) watched by hub, as a task."""
    return asyncio.get_running_loop().create_task(
        fly(
            [DroneSpec(*deck.address, peer.uri)],
            FakeDetector([]),
            [(goal, 0.0)],
            runlog=runlog,
            timeouts=TIMEOUTS,
            view=hub,
            **options,
        )
    )


async def until(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


async def test_a_gated_mission_waits_for_takeoff_and_start_then_obeys_emergency(tmp_path):
    hub = LiveHub()
    async with drone_and_deck() as (app, peer, deck):
        with RunLog(tmp_path / "run") as runlog:
            flight = start_flight(hub, peer, deck, runlog, 2.0, operator_gates=True)

            def plan_loaded() -> bool:
                link = hub.drones[0].link if 0 in hub.drones else None
                state = link.status.state if link is not None else None
                return state is not None and state.waypoint_count == 1

            await until(plan_loaded, 10, "the plan")
            await asyncio.sleep(1.0)
            assert app.sm.state == State.GROUND  # no takeoff without the operator
            assert hub.snapshot(0)["gated"] is True
            assert hub.command(0, "takeoff") == ["drone 0: takeoff: go"]
            await until(lambda: app.sm.state == State.HOVERING, 10, "hovering")
            await asyncio.sleep(0.8)
            assert app.sm.state == State.HOVERING  # no start without the operator
            hub.command(0, "start")
            await until(lambda: app.sm.state == State.READY, 5, "ready")
            t = time.monotonic()
            hub.command(None, "emergency")
            await until(lambda: app.sm.state == State.GROUND, 2, "the motors off")
            assert time.monotonic() - t < 1.0
            report = await asyncio.wait_for(flight, 15)
        result = report.drones[0].result
        assert result is not None and not result.completed
        assert result.aborted == "operator emergency (live view)"
        messages = [e["message"] for e in load_jsonl(tmp_path / "run" / "events.jsonl")]
        assert "operator emergency (live view)" in messages and "emergency" in messages
        with pytest.raises(ValueError, match="unknown operator command"):
            hub.command(0, "barrel roll")


async def test_the_operator_stop_lands_an_ungated_mission(tmp_path):
    hub = LiveHub()
    async with drone_and_deck() as (app, peer, deck):
        with RunLog(tmp_path / "run") as runlog:
            flight = start_flight(hub, peer, deck, runlog, 3.0)
            await until(lambda: app.sm.state == State.READY, 15, "ready")
            # Takeoff and start are the mission's own without gates.
            assert "ignored" in hub.command(0, "takeoff")[0]
            hub.command(0, "stop")
            report = await asyncio.wait_for(flight, 20)
    result = report.drones[0].result
    assert result is not None and result.aborted == "operator stop (live view)"
    assert app.sm.state == State.GROUND
