"""The whole OCU over real loopback sockets: a deck streaming CPX over TCP, the
drone's C behind cflib's udp:// driver, the pipeline and mission control."""

from __future__ import annotations

import asyncio

import pytest

from ocu.cpx import FrameFormat, encode_frame
from ocu.deck import FrameStreamer
from ocu.detector import BoxDetection, FakeDetector
from ocu.firmware import State
from ocu.mission import MissionTimeouts
from ocu.server import DroneSpec, fly, parse_host_port, parse_waypoints
from ocu.telemetry import RunLog, load_jsonl
from tests.loopback import gray_frames, simulated_drone

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

TIMEOUTS = MissionTimeouts(confirm=3.0, plan=3.0, takeoff=8.0, flight=20.0, landing=10.0)


async def test_flies_a_mission_over_real_sockets(tmp_path):
    async with simulated_drone() as (app, peer), FrameStreamer(gray_frames(), fps=8.0) as deck:
        host, port = deck.address
        with RunLog(tmp_path / "run") as runlog:
            report = await fly(
                [DroneSpec(host, port, peer.uri)],
                FakeDetector([]),
                [(0.5, 0.0)],
                runlog=runlog,
                timeouts=TIMEOUTS,
            )
    assert report.completed, report.drones[0].result
    assert app.sm.state == State.GROUND
    stats = report.drones[0].pipeline
    assert stats.processed > 5 and stats.sent == stats.processed
    frames = load_jsonl(tmp_path / "run" / "frames.jsonl")
    sent = [f for f in frames if f["sent"] is not None]
    assert len(sent) == stats.sent
    assert all(f["arrival"] <= f["infer_start"] <= f["infer_done"] <= f["sent"] for f in sent)
    assert load_jsonl(tmp_path / "run" / "pose.jsonl")  # the 100 Hz pose came back
    events = [e["message"] for e in load_jsonl(tmp_path / "run" / "events.jsonl")]
    assert "takeoff" in events and "final_reached" in events and "landed" in events


async def test_the_best_box_reaches_the_drones_planner():
    box = BoxDetection(class_id=2, score=0.9, xm=40.0, ym=30.0, xM=280.0, yM=200.0)
    weak = BoxDetection(class_id=0, score=0.4, xm=0.0, ym=0.0, xM=10.0, yM=10.0)
    risks: list[float] = []
    async with simulated_drone() as (app, peer), FrameStreamer(gray_frames(), fps=8.0) as deck:
        host, port = deck.address
        flight = asyncio.get_running_loop().create_task(
            fly(
                [DroneSpec(host, port, peer.uri)],
                FakeDetector([weak, box]),
                [(0.6, 0.0)],
                timeouts=TIMEOUTS,
            )
        )
        while not flight.done():
            await asyncio.sleep(0.05)
            if app.sm.state == State.READY:
                risks.append(app.last.plan.risk)
        report = flight.result()
    assert report.drones[0].pipeline.obstacles_sent > 0
    assert max(risks) > 0.5  # the wide box, not the weak one, was planned on


def test_parse_waypoints_and_addresses():
    assert parse_waypoints("4,0; 4, 2") == [(4.0, 0.0), (4.0, 2.0)]
    with pytest.raises(ValueError, match="x,y"):
        parse_waypoints("4;0")
    with pytest.raises(ValueError):
        parse_waypoints(" ")
    assert parse_host_port("192.168.4.1:5000") == ("192.168.4.1", 5000)
    assert parse_host_port("aideck-1234") == ("aideck-1234", 5000)
    with pytest.raises(ValueError):
        parse_host_port("host:99999")


async def test_one_process_flies_two_drones_at_once(tmp_path):
    async with (
        simulated_drone() as (app_a, peer_a),
        simulated_drone() as (app_b, peer_b),
        FrameStreamer(gray_frames(), fps=8.0) as deck_a,
        FrameStreamer(gray_frames(), fps=8.0) as deck_b,
    ):
        with RunLog(tmp_path / "two") as runlog:
            report = await fly(
                [
                    DroneSpec(*deck_a.address, peer_a.uri),
                    DroneSpec(*deck_b.address, peer_b.uri),
                ],
                FakeDetector([]),
                [(0.4, 0.0)],
                runlog=runlog,
                timeouts=TIMEOUTS,
            )
    assert report.completed
    assert app_a.sm.state == State.GROUND and app_b.sm.state == State.GROUND
    assert all(d.pipeline.processed > 3 for d in report.drones)
    frames = load_jsonl(tmp_path / "two" / "frames.jsonl")
    assert {f["drone_id"] for f in frames} == {0, 1}


def test_waypoints_must_be_finite_and_inside_the_flight_area():
    from ocu.server import DEFAULT_FLIGHT_AREA_M

    for text in ("nan,0", "0,inf", "4,0; -inf,1"):
        with pytest.raises(ValueError, match="not finite"):
            parse_waypoints(text)
    edge = DEFAULT_FLIGHT_AREA_M
    assert parse_waypoints(f"{edge},-{edge}") == [(edge, -edge)]
    with pytest.raises(ValueError, match=r"'4,0\.5'.*outside the flight area"):
        parse_waypoints("1,0; 4,0.5", area_m=3.0)
    assert parse_waypoints("60,0", area_m=100.0) == [(60.0, 0.0)]


def test_radio_uris_are_checked_before_anything_opens():
    from ocu.server import check_radio_uri

    for good in ("radio://0/80/2M/E7E7E7E7E7", "udp://127.0.0.1:19850", "usb://0"):
        assert check_radio_uri(good) == good
    for bad in ("foo", "http://x", "radio://", "udp://127.0.0.1", "udp://h:0", "udp://h:99999"):
        with pytest.raises(ValueError, match="radio"):
            check_radio_uri(bad)


async def test_no_takeoff_without_a_deck_stream(tmp_path):
    """A live radio and a deck where nothing listens: the flight is given up
    within the deck timeout and no command ever reaches the drone."""
    import socket

    from ocu.server import FlightError

    with socket.socket() as s:  # a port where nothing listens
        s.bind(("127.0.0.1", 0))
        dead_port = s.getsockname()[1]
    async with simulated_drone() as (app, peer):
        start = asyncio.get_running_loop().time()
        with RunLog(tmp_path / "blind") as runlog, pytest.raises(FlightError) as exc:
            await fly(
                [DroneSpec("127.0.0.1", dead_port, peer.uri)],
                FakeDetector([]),
                [(0.5, 0.0)],
                runlog=runlog,
                timeouts=TIMEOUTS,
                deck_timeout=1.0,
            )
        elapsed = asyncio.get_running_loop().time() - start
        await asyncio.sleep(0.5)  # anything sent late would show now
        assert app.sm.state == State.GROUND
    assert elapsed < 4.0
    assert "no frame from the deck" in str(exc.value) and str(dead_port) in str(exc.value)
    events = load_jsonl(tmp_path / "blind" / "events.jsonl")
    assert not [e for e in events if e["kind"] == "command"]  # no TAKEOFF, nothing


async def test_no_takeoff_while_no_detection_goes_out(tmp_path):
    """Frames arrive but none decodes (so no DETECTION is sent): no takeoff."""
    from ocu.server import FlightError

    garbage = encode_frame(b"\xff\xd8 garbage " * 40, 324, 244, FrameFormat.JPEG)
    async with simulated_drone() as (app, peer), FrameStreamer([garbage], fps=20) as deck:
        with pytest.raises(FlightError, match="no DETECTION sent"):
            await fly(
                [DroneSpec(*deck.address, peer.uri)],
                FakeDetector([]),
                [(0.5, 0.0)],
                timeouts=TIMEOUTS,
                deck_timeout=1.0,
            )
        assert app.sm.state == State.GROUND
