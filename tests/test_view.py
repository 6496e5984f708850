"""The live view: its state's schema, the hub's bounds, the aiohttp server's
endpoints, WebSocket, token and back-pressure on a real loopback socket, the
frame recorder, the replay of a run folder, and the operator's controls on a
flight over real sockets."""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from aiohttp import WSMsgType
from aiohttp.test_utils import TestClient, TestServer

from ocu.detector import BoxDetection, FakeDetector
from ocu.telemetry import (
    EventKind,
    FrameRecord,
    PlanRecord,
    PoseRecord,
    RunLog,
    SentDetection,
    load_jsonl,
)
from ocu.view.live import MAX_FRAMES, MAX_PLANS, LiveHub
from ocu.view.model import (
    PLAN_SERIES,
    DroneInfo,
    ViewError,
    is_loopback,
    parse_address,
)
from ocu.view.record import FrameRecorder
from ocu.view.replay import ReplayError, RunReplay
from ocu.view.server import TOKEN_COOKIE, ViewServer

pytestmark = [pytest.mark.timeout(60)]

BIG = BoxDetection(class_id=2, score=0.9, xm=40.0, ym=30.0, xM=200.0, yM=200.0)
FAINT = BoxDetection(class_id=0, score=0.7, xm=250.0, ym=100.0, xM=300.0, yM=140.0)
WEAK = BoxDetection(class_id=3, score=0.3, xm=0.0, ym=0.0, xM=10.0, yM=10.0)


def gray() -> np.ndarray:
    return np.tile(np.arange(324, dtype=np.uint8), (244, 1))


def feed(hub: LiveHub, runlog: RunLog, t0: float, n: int = 20, drone_id: int = 0) -> None:
    """n frames at 10 frames/s through the tapped detector and the run log,
    with poses (every 20 ms, every 5th lost), plans and a state event."""
    detector = hub.tap(drone_id, FakeDetector([WEAK, FAINT, BIG]))
    runlog.event(EventKind.STATE, "ready", drone_id, state=2)
    for i in range(n):
        t = t0 + i * 0.1
        hub.clock = lambda t=t: t + 0.005  # the detector's tap reads the hub's clock
        detector.detect(gray())
        runlog.frame(
            FrameRecord(
                drone_id,
                i,
                arrival=t,
                capture=t - 0.3,
                delivered=t,
                decoded=t,
                infer_start=t,
                infer_done=t + 0.01,
                sent=t + 0.012,
                detection=SentDetection(2, 0.9, 40.0, 30.0, 200.0, 200.0),
            )
        )
        runlog.plan(PlanRecord(drone_id, i * 100, i, 0.3, -5.0, 0.4, 0.2, 0.6, t))
        for k in range(5):
            if k != 4:  # one POSE in five lost
                runlog.pose(PoseRecord(drone_id, i * 100 + k * 20, 0.1 * i, 0.0, 0.3, 0.0, t))
    hub.clock = lambda: t0 + n * 0.1


def live_hub(tmp_path: Path, planner: str = "paper", margin: float | None = 20.0):
    runlog = RunLog(tmp_path / "run")
    hub = LiveHub()
    hub.add_drone(DroneInfo(0, "drone 0 (test)", planner, margin, ((4.0, 0.0),)))
    runlog.add_listener(hub.on_record)
    return hub, runlog


# -- the state ------------------------------------------------------------------------


def test_view_addresses_are_checked():
    assert parse_address("127.0.0.1:8765") == ("127.0.0.1", 8765)
    assert parse_address(":0") == ("127.0.0.1", 0)
    assert parse_address("0.0.0.0") == ("0.0.0.0", 8765)
    assert parse_address("[::1]:9000") == ("::1", 9000)
    for bad in ("host:99999", "host:x", "a b:80"):
        with pytest.raises(ValueError, match="HOST:PORT"):
            parse_address(bad)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.4.2")


def test_snapshot_shows_the_frame_boxes_telemetry_and_link(tmp_path):
    hub, runlog = live_hub(tmp_path)
    feed(hub, runlog, t0=100.0)
    snap = hub.snapshot(0, jpeg=b"\xff\xd8jpeg")
    runlog.close()
    assert snap["state"] == "ready" and snap["planner"] == "paper"
    f = snap["frame"]
    assert f["seq"] == 19 and (f["width"], f["height"]) == (324, 244)
    assert base64.b64decode(f["jpeg"]) == b"\xff\xd8jpeg"
    # The candidates above the 0.5 threshold, not the weak one; the sent box.
    assert sorted(c["class"] for c in f["candidates"]) == ["cube", "large"]
    assert f["chosen"]["class"] == "large" and f["chosen"]["score"] == 0.9
    # The paper planner's 20 px: the inflated box and the 2 x margin window.
    assert f["inflated"] == {"xm": 20.0, "ym": 30.0, "xM": 220.0, "yM": 200.0}
    assert f["window"] == {"x0": 142.0, "x1": 182.0}
    series = snap["series"]
    assert snap["plan_available"] and set(PLAN_SERIES) <= set(series)
    assert len(series["t"]) == 20 and series["risk"][-1] == 0.6 and series["yaw_rate"][0] == -5.0
    assert all(-15.0 <= t <= 0.0 for t in series["t"])
    link = snap["link"]
    assert link["fps_received"] == 10.0 and link["fps_processed"] == 10.0
    assert link["capture_to_send_p50_ms"] == pytest.approx(312.0, abs=0.1)
    assert link["arrival_to_send_p99_ms"] == pytest.approx(12.0, abs=0.1)
    assert link["downlink_loss"] == pytest.approx(0.2, abs=0.03)  # one POSE in five
    assert link["since_pose_s"] == pytest.approx(0.1, abs=1e-6)
    top = snap["top"]
    assert top["waypoints"] == [[4.0, 0.0]] and top["pose"]["x"] == pytest.approx(1.9)
    assert top["truth"] is None and top["obstacles"] is None  # not a simulation
    json.dumps(snap, allow_nan=False)  # plain JSON, no NaN


def test_the_guard_planner_has_no_pixel_window(tmp_path):
    hub, runlog = live_hub(tmp_path, planner="guard", margin=None)
    feed(hub, runlog, t0=5.0, n=3)
    snap = hub.snapshot(0)
    runlog.close()
    assert snap["frame"]["chosen"] is not None
    assert snap["frame"]["inflated"] is None and snap["frame"]["window"] is None
    assert snap["frame"]["jpeg"] is None


def test_without_plan_telemetry_the_page_is_told_so(tmp_path):
    hub, runlog = live_hub(tmp_path)
    runlog.pose(PoseRecord(0, 0, 0.0, 0.0, 0.0, 0.0, 1.0))
    snap = hub.snapshot(0, now=1.0)
    runlog.close()
    assert snap["plan_available"] is False and snap["series"]["risk"] == []
    assert snap["frame"] is None and snap["link"]["downlink_loss"] is None


def test_the_hub_keeps_bounded_buffers_however_long_the_flight(tmp_path):
    hub = LiveHub()
    hub.add_drone(DroneInfo(0, "d"))
    for i in range(MAX_FRAMES * 4):
        hub.on_record("frames.jsonl", FrameRecord(0, i, float(i)))
    for i in range(MAX_PLANS * 4):
        hub.on_record("plan.jsonl", PlanRecord(0, i, i, 0, 0, 1, 0, 0, float(i)))
    d = hub.drones[0]
    assert len(d.frames) == MAX_FRAMES and len(d.plans) == MAX_PLANS
    assert d.frames[-1].seq == MAX_FRAMES * 4 - 1  # the newest kept


def test_a_failing_listener_never_stops_the_run_log(tmp_path):
    def broken(file: str, record: Any) -> None:
        raise RuntimeError("viewer bug")

    with RunLog(tmp_path / "run") as runlog:
        runlog.add_listener(broken)
        runlog.pose(PoseRecord(0, 0, 1.0, 2.0, 0.3, 0.0, 1.0))
        runlog.event(EventKind.EVENT, "still logging")
    assert len(load_jsonl(tmp_path / "run" / "pose.jsonl")) == 1
    assert load_jsonl(tmp_path / "run" / "events.jsonl")[0]["message"] == "still logging"


# -- the server ----------------------------------------------------------------------


@dataclass
class FakeMission:
    gated: bool = True
    commands: list[str] = field(default_factory=list)

    def operator(self, command: str) -> str:
        self.commands.append(command)
        return f"{command}: go"


@contextlib.asynccontextmanager
async def served(server: ViewServer):
    client = TestClient(TestServer(server.make_app(), host="127.0.0.1"))
    await client.start_server()
    try:
        yield client
    finally:
        await client.close()


async def test_the_page_and_its_static_files_are_served(tmp_path):
    hub, runlog = live_hub(tmp_path)
    async with served(ViewServer(hub)) as client:
        page = await client.get("/")
        assert page.status == 200 and "<canvas" in await page.text()
        script = await client.get("/static/view.js")
        assert script.status == 200 and "new WebSocket" in await script.text()
        assert (await client.get("/static/missing.js")).status == 404
        # Nothing from elsewhere: no http(s) URL in the page or its script.
        assert "http" not in (await page.text()) + (await script.text()).replace(
            'location.protocol === "https:"', ""
        )
    runlog.close()


async def test_websocket_sends_hello_then_states_of_the_schema(tmp_path):
    hub, runlog = live_hub(tmp_path)
    feed(hub, runlog, t0=time.monotonic() - 2.0)
    hub.clock = time.monotonic
    server = ViewServer(hub, rate_hz=20.0)
    async with served(server) as client:
        ws = await client.ws_connect("/ws")
        hello = json.loads((await ws.receive(timeout=5)).data)
        assert hello["type"] == "hello" and hello["mode"] == "live" and hello["schema"] == 1
        assert hello["control"] is False and hello["drones"][0]["planner"] == "paper"
        state = json.loads((await ws.receive(timeout=5)).data)
        assert state["type"] == "state" and state["mode"] == "live"
        (drone,) = state["drones"]
        keys = {"id", "label", "planner", "state", "waypoint_index", "events", "series"}
        assert keys | {"top", "link", "frame", "plan_available"} <= set(drone)
        assert drone["frame"]["chosen"]["class"] == "large"
        assert base64.b64decode(drone["frame"]["jpeg"])[:2] == b"\xff\xd8"  # a JPEG
        # Read-only: a command is refused, and nothing reaches a mission.
        await ws.send_str(json.dumps({"type": "command", "drone": 0, "command": "emergency"}))
        while (msg := json.loads((await ws.receive(timeout=5)).data))["type"] != "command_result":
            pass
        assert msg["ok"] is False and "read-only" in msg["message"]
        await ws.close()
        rest = await client.get("/api/state")
        assert rest.status == 200 and (await rest.json())["drones"][0]["id"] == 0
    runlog.close()


async def test_controls_need_the_token_and_reach_the_mission(tmp_path):
    hub, runlog = live_hub(tmp_path)
    mission = FakeMission()
    hub.attach(0, mission=mission)
    server = ViewServer(hub, control=True, token="s3cret-token")
    assert server.needs_token and server.url.endswith("?token=s3cret-token")
    async with served(server) as client:
        assert (await client.get("/")).status == 403
        assert (await client.get("/?token=wrong")).status == 403
        assert (await client.get("/api/state")).status == 403
        assert (await client.post("/api/command", json={"command": "stop"})).status == 403
        with pytest.raises(Exception, match="403"):
            await client.ws_connect("/ws")
        assert mission.commands == []
        page = await client.get("/?token=s3cret-token")
        assert page.status == 200 and TOKEN_COOKIE in page.cookies
        # The cookie now carries the token (as a browser's would).
        ok = await client.post("/api/command", json={"drone": 0, "command": "takeoff"})
        assert ok.status == 200 and (await ok.json())["ok"] is True
        bad = await client.post("/api/command", json={"drone": 0, "command": "self-destruct"})
        assert bad.status == 400
        ws = await client.ws_connect("/ws")
        hello = json.loads((await ws.receive(timeout=5)).data)
        assert hello["control"] is True and "emergency" in hello["commands"]
        await ws.send_str(json.dumps({"type": "command", "drone": None, "command": "emergency"}))
        while (msg := json.loads((await ws.receive(timeout=5)).data))["type"] != "command_result":
            pass
        assert msg["ok"] is True
        await ws.close()
        # A page from another site may not drive it, token or not.
        other = await client.post(
            "/api/command",
            json={"command": "stop"},
            headers={"Origin": "http://evil.example", "Authorization": "token s3cret-token"},
        )
        assert other.status == 403
    assert mission.commands == ["takeoff", "emergency"]
    runlog.close()


async def test_an_address_other_than_loopback_needs_the_token(tmp_path):
    hub, runlog = live_hub(tmp_path)
    server = ViewServer(hub, host="0.0.0.0")
    assert server.needs_token and not server.control
    async with served(server) as client:
        assert (await client.get("/")).status == 403
        header = {"Authorization": f"token {server.token}"}
        assert (await client.get("/api/state", headers=header)).status == 200
    runlog.close()


async def test_a_port_in_use_is_a_clear_error(tmp_path):
    hub, runlog = live_hub(tmp_path)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(ViewError, match=f"127.0.0.1:{port}"):
            await ViewServer(hub, "127.0.0.1", port).start()
    server = ViewServer(hub, "127.0.0.1", 0)
    url = await server.start()
    assert server.port != 0 and url == f"http://127.0.0.1:{server.port}/"
    await server.stop()
    runlog.close()


async def test_a_browser_that_never_reads_is_dropped_and_holds_little(tmp_path):
    hub, runlog = live_hub(tmp_path)
    feed(hub, runlog, t0=time.monotonic() - 2.0)
    hub.clock = time.monotonic
    # A large state (a 300 KB frame) at 50 Hz: 15 MB/s for a client that reads nothing.
    noise = np.random.default_rng(0).integers(0, 255, (480, 640), dtype=np.uint8)
    hub.drones[0].latest = (
        hub.drones[0].latest[0].__class__(0.0, 640, 480, (BIG,), noise),
        hub.drones[0].latest[1],
    )
    server = ViewServer(hub, "127.0.0.1", 0, rate_hz=50.0, send_timeout_s=1.0)
    await server.start()
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        sock = writer.get_extra_info("socket")
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        key = base64.b64encode(b"0123456789abcdef").decode()
        writer.write(
            (
                "GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                "Sec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        await writer.drain()
        assert b"101" in await reader.readline()
        # ...and never another read.
        deadline = time.monotonic() + 10.0
        while server.stats.clients_dropped == 0 and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
            for c in server.clients:
                assert c.pending is None or isinstance(c.pending, str)  # one message at most
        assert server.stats.clients_dropped == 1 and not server.clients
        assert server.stats.ticks > 10  # the states kept coming meanwhile
        writer.close()
    finally:
        await server.stop()
        runlog.close()


async def test_a_browser_that_reads_gets_the_states_at_the_rate_and_stays(tmp_path):
    hub, runlog = live_hub(tmp_path)
    feed(hub, runlog, t0=time.monotonic() - 2.0)
    hub.clock = time.monotonic
    server = ViewServer(hub, "127.0.0.1", 0, rate_hz=40.0, send_timeout_s=1.0)
    await server.start()
    try:
        from aiohttp import ClientSession

        async with ClientSession() as session, session.ws_connect(server.url + "ws") as ws:
            await ws.receive(timeout=5)  # hello
            states = 0
            t_end = time.monotonic() + 1.5
            while time.monotonic() < t_end:
                msg = await ws.receive(timeout=5)
                assert msg.type == WSMsgType.TEXT
                states += 1
            # 40 states/s for 1.5 s, give or take the build time on a loaded machine.
            assert 15 <= states <= 62
            (client,) = server.clients
            assert client.stats.max_buffered < 1_000_000
        assert server.stats.clients_dropped == 0
    finally:
        await server.stop()
        runlog.close()


async def test_a_live_tick_waits_for_the_next_detection_sent(tmp_path):
    """The state goes out just after a DETECTION (so the browsers render in the
    gap between frames): a frame sent wakes the tick, a frame dropped does not,
    and without frames the tick goes at its deadline."""
    hub, runlog = live_hub(tmp_path)
    server = ViewServer(hub, "127.0.0.1", 0, rate_hz=10.0)
    await server.start()
    try:
        loop = asyncio.get_running_loop()

        def frame(seq: int, sent: bool) -> None:
            t = time.monotonic()
            runlog.frame(
                FrameRecord(0, seq, arrival=t, delivered=t, infer_done=t, sent=t if sent else None)
            )

        t0 = time.monotonic()
        await server._after_next_frame(0.2)  # no frame: the deadline
        assert time.monotonic() - t0 >= 0.19

        loop.call_later(0.1, frame, 1, False)  # dropped, never sent
        loop.call_later(0.3, frame, 2, True)
        t0 = time.monotonic()
        await server._after_next_frame(30.0)
        waited = time.monotonic() - t0
        assert 0.29 <= waited < 20.0
    finally:
        await server.stop()
        runlog.close()
    assert hub._frame_listeners == []  # the server let go of the hub


# -- recording and replay ------------------------------------------------------------


def record_frames(folder: Path, n: int, fps_in: float, **bounds: Any):
    now = [0.0]
    rec = FrameRecorder(folder, clock=lambda: now[0], **bounds)
    hub = LiveHub(frame_sink=rec.offer)
    hub.add_drone(DroneInfo(0, "d"))
    det = hub.tap(0, FakeDetector([BIG]))
    for i in range(n):
        now[0] = i / fps_in
        hub.clock = lambda: now[0]
        det.detect(gray())
        hub.on_record("frames.jsonl", FrameRecord(0, i, now[0], infer_done=now[0] + 0.001))
    return rec.close()


def test_the_recorder_keeps_at_most_its_rate(tmp_path):
    # 4 s of a 40 frames/s stream at 10 frames/s: a second's burst, then 10 a second.
    stats = record_frames(tmp_path, 160, 40.0, fps=10.0, queue_size=200)
    files = sorted((tmp_path / "frames").glob("*.jpg"))
    index = load_jsonl(tmp_path / "frames" / "index.jsonl")
    assert stats.recorded == len(files) == len(index)
    assert 40 <= stats.recorded <= 51 and stats.skipped_rate == 160 - stats.recorded
    assert files[0].read_bytes()[:2] == b"\xff\xd8"
    assert index[0]["boxes"][0]["class"] == "large" and index[0]["width"] == 324


def test_the_recorder_stops_at_its_bound(tmp_path):
    stats = record_frames(tmp_path, 40, 5.0, max_frames=5)
    assert stats.recorded == 5 and stats.skipped_bound == 35
    assert len(list((tmp_path / "frames").glob("*.jpg"))) == 5


def write_run(folder: Path) -> None:
    """A run folder as nanonav fly writes it, with recorded frames."""
    hub = LiveHub()
    hub.add_drone(DroneInfo(0, "d", "paper", 20.0))
    rec = FrameRecorder(folder, fps=100.0)
    hub.frame_sink = rec.offer
    # The events' wall clock runs with the records' simulated monotonic time.
    wall = [1000.0]
    t0 = time.monotonic()
    with RunLog(folder, wall_clock=lambda: wall[0]) as runlog:
        runlog.add_listener(hub.on_record)
        runlog.event(EventKind.EVENT, "radio udp://x:1 open", 0, planner="paper", margin_px=20.0)
        runlog.event(EventKind.EVENT, "plan uploaded", 0, waypoints=[(4.0, 0.0)])
        feed(hub, runlog, t0=t0, n=10)
        wall[0] = 1000.0 + 0.85  # at t0 + 0.85 s
        runlog.event(EventKind.STATE, "stopping", 0, state=3)
    rec.close()


def test_replay_shows_the_run_at_any_time(tmp_path):
    write_run(tmp_path / "run")
    replay = RunReplay(tmp_path / "run")
    assert replay.has_images and replay.t_end - replay.t_start == pytest.approx(0.912, abs=0.001)
    (info,) = replay.infos()
    assert info.planner == "paper" and info.margin_px == 20.0 and info.waypoints == ((4.0, 0.0),)
    early = replay.snapshot(0, replay.t_start + 0.25)
    late = replay.snapshot(0, replay.t_end)
    assert early["frame"]["seq"] == 2 and late["frame"]["seq"] == 9
    assert base64.b64decode(late["frame"]["jpeg"])[:2] == b"\xff\xd8"
    assert len(late["frame"]["candidates"]) == 2 and late["frame"]["window"] is not None
    assert len(early["series"]["t"]) == 3 and len(late["series"]["t"]) == 10
    assert late["top"]["pose"]["x"] > early["top"]["pose"]["x"]
    # The state of the time shown: "stopping" came 0.85 s in.
    assert early["state"] == "ready" and late["state"] == "stopping"
    assert replay.snapshot(0, replay.t_end + 100)["frame"]["seq"] == 9  # clamped


async def test_replay_serves_states_on_seek(tmp_path):
    write_run(tmp_path / "run")
    replay = RunReplay(tmp_path / "run")
    server = ViewServer(replay)
    async with served(server) as client:
        ws = await client.ws_connect("/ws")
        hello = json.loads((await ws.receive(timeout=5)).data)
        assert hello["mode"] == "replay" and hello["has_images"] is True
        assert hello["t_end"] > hello["t_start"]
        first = json.loads((await ws.receive(timeout=5)).data)
        assert first["t"] == pytest.approx(hello["t_start"])
        await ws.send_str(json.dumps({"type": "seek", "t": hello["t_start"] + 0.55}))
        state = json.loads((await ws.receive(timeout=5)).data)
        assert state["drones"][0]["frame"]["seq"] == 5
        await ws.close()
    with pytest.raises(ValueError, match="replay"):
        ViewServer(replay, control=True)


def test_replay_refuses_what_is_not_a_run_folder(tmp_path):
    with pytest.raises(ReplayError, match="no such folder"):
        RunReplay(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ReplayError, match="not a run folder"):
        RunReplay(tmp_path / "empty")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "frames.jsonl").write_text('{"nope": 1}\n')
    with pytest.raises(ReplayError, match="does not read"):
        RunReplay(tmp_path / "bad")


def test_cli_view_errors_are_one_line(tmp_path, capsys):
    from ocu.cli import main

    assert main(["view", str(tmp_path / "missing")]) == 2
    assert "no such folder" in capsys.readouterr().out
    with socket.socket() as taken:  # before anything flies
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        args = ["demo", "--detector", "oracle", "--runs", str(tmp_path), "--view", f":{port}"]
        assert main(args) == 2
        out = capsys.readouterr().out
        assert f"cannot serve the view on 127.0.0.1:{port}" in out and "mission" not in out
        write_run(tmp_path / "run")
        assert main(["view", str(tmp_path / "run"), "--bind", f"127.0.0.1:{port}"]) == 2
        assert f"cannot serve the view on 127.0.0.1:{port}" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["demo", "--view", "host:port"])
    assert "is not HOST:PORT" in capsys.readouterr().err
