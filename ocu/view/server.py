"""The live view's web server: aiohttp (HTTP and WebSocket) on the OCU's own
event loop.

- ``GET /``: the page (static/index.html, plain JS and canvas, nothing fetched
  from elsewhere); ``/static/*``: its script and style.
- ``GET /ws``: the WebSocket. The server sends ``hello`` once, then ``state``
  messages (ocu.view.model's schema); a live view pushes the latest state at
  ``rate_hz``, a replay answers the page's ``seek`` with the state at that
  time. With controls, the page sends ``command`` and gets ``command_result``.
- ``GET /api/state``: one ``state`` message, for scripts (and tests).
- ``POST /api/command``: ``{"drone": id | null, "command": ...}``, with controls.

Each browser gets the latest state only: a message waiting for a browser is
replaced by the next (and counted as dropped), never queued behind it, and a
browser that has not taken a message for ``send_timeout_s`` is disconnected.
The state is built once per tick for every browser, in a worker thread, and
only while one is connected; a live tick goes just after a DETECTION has been
sent (or half a period late without frames), so that the browsers render
between frames (docs/performance.md, Live view). Exceptions in the view are logged and end at
most one browser's connection, never the OCU.

The token: with controls, or bound to an address other than loopback, every
request needs the random token printed in the URL (as Jupyter does): in the
query (``?token=``, which also sets a cookie), the cookie, or an
``Authorization: token ...`` header; otherwise 403.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import hmac
import json
import logging
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from ocu.aio import wait_for
from ocu.mission import OPERATOR_COMMANDS
from ocu.view.model import (
    DEFAULT_HOST,
    DEFAULT_PORT,
    SCHEMA_VERSION,
    DroneInfo,
    ViewError,
    encode_jpeg,
    is_loopback,
)

log = logging.getLogger(__name__)

STATIC = Path(__file__).resolve().parent / "static"
#: Live states per second pushed to each browser: smooth enough to watch a
#: 8-30 frames/s camera, and a small, fixed cost to the OCU's process.
DEFAULT_RATE_HZ = 10.0
#: A browser that has not taken a message for this long is dropped (a closed
#: laptop lid, a dead tab): its socket's buffers are all it ever held.
SEND_TIMEOUT_S = 3.0
#: Messages a browser may send us, bytes: a command or a seek is under 100.
MAX_INCOMING_BYTES = 4096
#: How long, as a fraction of the period, a live tick waits for the next
#: DETECTION to go out before it pushes the state (ViewServer._after_next_frame).
FRAME_SYNC_WAIT = 0.5
#: Browsers at once; more are refused (503) rather than slowing the others.
MAX_CLIENTS = 8
TOKEN_COOKIE = "nanonav_view_token"


class Source(Protocol):
    """A LiveHub (ocu.view.live) or a RunReplay (ocu.view.replay)."""

    mode: str
    threshold: float

    def infos(self) -> list[DroneInfo]: ...


@dataclass
class ClientStats:
    sent: int = 0
    dropped: int = 0  # replaced by a newer state before it went out
    max_buffered: int = 0  # the most bytes its transport held after a send


@dataclass(eq=False)  # one per connection, hashed by identity
class _Client:
    ws: web.WebSocketResponse
    request: web.Request
    pending: str | None = None
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    stats: ClientStats = field(default_factory=ClientStats)

    def offer(self, message: str) -> None:
        if self.pending is not None:
            self.stats.dropped += 1
        self.pending = message
        self.wake.set()


@dataclass
class ServerStats:
    clients_total: int = 0
    clients_dropped: int = 0  # too slow (SEND_TIMEOUT_S) or failed
    refused: int = 0  # wrong token, bad origin, too many clients
    ticks: int = 0  # live states built
    errors: int = 0  # exceptions caught in the view's own tasks
    build_ms_max: float = 0.0  # the longest state build


class ViewServer:
    """Serves a Source on host:port (see the module docstring)."""

    def __init__(
        self,
        source: Any,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        control: bool = False,
        token: str | None = None,
        rate_hz: float = DEFAULT_RATE_HZ,
        send_timeout_s: float = SEND_TIMEOUT_S,
        frame_sync: bool = True,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError("rate_hz must be > 0")
        if control and source.mode != "live":
            raise ValueError("controls are for a live flight, not a replay")
        self.source = source
        self.host = host
        self.port = port
        self.control = control
        self.needs_token = control or not is_loopback(host)
        self.token = token or secrets.token_urlsafe(24)
        self.period_s = 1.0 / rate_hz
        self.send_timeout_s = send_timeout_s
        # Live ticks wait for the next DETECTION sent (_after_next_frame);
        # off only to measure what that is worth (benchmarks/bench_view.py).
        self.frame_sync = frame_sync
        self.stats = ServerStats()
        self.clients: set[_Client] = set()
        self._runner: web.AppRunner | None = None
        self._ticker: asyncio.Task[None] | None = None
        # One thread builds the states: JSON and JPEG never run on the loop.
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="view")
        self._jpeg_cache: dict[int, tuple[int, bytes]] = {}
        self._frame_sent: asyncio.Event | None = None  # set after each DETECTION sent
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread: int | None = None

    # -- lifecycle

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        base = f"http://{host}:{self.port}/"
        return f"{base}?token={self.token}" if self.needs_token else base

    def make_app(self) -> web.Application:
        """The aiohttp application (start() serves it; tests may serve it with
        aiohttp's TestServer)."""
        app = web.Application(client_max_size=MAX_INCOMING_BYTES)
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_get("/api/state", self._api_state)
        app.router.add_post("/api/command", self._api_command)
        app.router.add_static("/static/", STATIC, show_index=False)
        app.on_startup.append(self._on_startup)
        app.on_shutdown.append(self._on_shutdown)
        app.on_cleanup.append(self._on_cleanup)
        return app

    async def _on_startup(self, app: web.Application) -> None:
        if self.source.mode == "live":
            loop = asyncio.get_running_loop()
            self._loop, self._loop_thread = loop, threading.get_ident()
            self._frame_sent = asyncio.Event()
            if hasattr(self.source, "add_frame_listener"):
                self.source.add_frame_listener(self._on_frame_sent)
            self._ticker = loop.create_task(self._tick_loop())

    def _on_frame_sent(self) -> None:
        """A DETECTION has gone out (LiveHub's frame listener)."""
        event, loop = self._frame_sent, self._loop
        if event is None or loop is None or loop.is_closed():
            return
        if threading.get_ident() == self._loop_thread:
            event.set()
        else:
            loop.call_soon_threadsafe(event.set)

    async def _on_shutdown(self, app: web.Application) -> None:
        if hasattr(self.source, "remove_frame_listener"):
            self.source.remove_frame_listener(self._on_frame_sent)
        if self._ticker is not None:
            self._ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._ticker
            self._ticker = None
        for client in list(self.clients):
            with contextlib.suppress(Exception):
                await client.ws.close()

    async def _on_cleanup(self, app: web.Application) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)

    async def start(self) -> str:
        """Binds and serves; returns the URL to open. ViewError if it cannot bind."""
        self._runner = web.AppRunner(self.make_app(), access_log=None, handle_signals=False)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        try:
            await site.start()
        except OSError as exc:
            await self._runner.cleanup()
            self._runner = None
            raise ViewError(
                f"cannot serve the view on {self.host}:{self.port}: "
                f"{exc.strerror or exc} (is another view running? choose another port)"
            ) from None
        if self.port == 0:  # the port the system chose
            server = site._server
            sockets = getattr(server, "sockets", None) or []
            if sockets:
                self.port = sockets[0].getsockname()[1]
        return self.url

    async def stop(self) -> None:
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None

    async def __aenter__(self) -> ViewServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # -- the token

    def _authorised(self, request: web.Request) -> bool:
        if not self.needs_token:
            return True
        offered = (
            request.query.get("token")
            or request.cookies.get(TOKEN_COOKIE)
            or request.headers.get("Authorization", "").removeprefix("token ").strip()
        )
        return bool(offered) and hmac.compare_digest(offered, self.token)

    def _same_origin(self, request: web.Request) -> bool:
        """A page from another site may not drive this one (a WebSocket or a
        POST carries no same-origin check of its own)."""
        origin = request.headers.get("Origin")
        if origin is None or (origin == "null" and not self.control):
            return True
        return urlsplit(origin).netloc == request.host

    def _refuse(self, request: web.Request) -> web.Response | None:
        if not self._authorised(request):
            self.stats.refused += 1
            return web.Response(
                status=403,
                text="403: this view needs its token: open the URL printed in the OCU's "
                "terminal (...?token=...)\n",
            )
        if not self._same_origin(request):
            self.stats.refused += 1
            return web.Response(status=403, text="403: cross-origin request refused\n")
        return None

    # -- HTTP

    async def _index(self, request: web.Request) -> web.StreamResponse:
        refused = self._refuse(request)
        if refused is not None:
            return refused
        response = web.FileResponse(STATIC / "index.html")
        response.headers["Cache-Control"] = "no-store"
        if self.needs_token and request.query.get("token"):
            response.set_cookie(TOKEN_COOKIE, self.token, httponly=True, samesite="Strict")
        return response

    def hello(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "type": "hello",
            "schema": SCHEMA_VERSION,
            "mode": self.source.mode,
            "control": self.control,
            "commands": list(OPERATOR_COMMANDS) if self.control else [],
            "rate_hz": 1.0 / self.period_s,
            "drones": [
                {"id": i.drone_id, "label": i.label, "planner": i.planner}
                for i in self.source.infos()
            ],
        }
        if self.source.mode == "replay":
            out.update(
                t_start=self.source.t_start,
                t_end=self.source.t_end,
                has_images=self.source.has_images,
                folder=self.source.folder.name,
            )
        return out

    async def _api_state(self, request: web.Request) -> web.Response:
        refused = self._refuse(request)
        if refused is not None:
            return refused
        t = request.query.get("t")
        try:
            at = float(t) if t is not None else None
        except ValueError:
            return web.json_response({"error": f"t={t!r} is not a number"}, status=400)
        loop = asyncio.get_running_loop()
        message = await loop.run_in_executor(self._executor, self.build_state, at)
        return web.Response(text=message, content_type="application/json")

    async def _api_command(self, request: web.Request) -> web.Response:
        refused = self._refuse(request)
        if refused is not None:
            return refused
        try:
            body = await request.json()
        except ValueError:
            return web.json_response({"ok": False, "message": "the body is not JSON"}, status=400)
        result = self._command(body)
        return web.json_response(result, status=200 if result["ok"] else 400)

    def _command(self, body: Any) -> dict[str, Any]:
        if not self.control:
            return {"ok": False, "message": "read-only view (nanonav ... --view-control)"}
        if not isinstance(body, dict) or body.get("command") not in OPERATOR_COMMANDS:
            return {"ok": False, "message": f"the command is one of {list(OPERATOR_COMMANDS)}"}
        drone = body.get("drone")
        if drone is not None and not isinstance(drone, int):
            return {"ok": False, "message": "drone is a drone's id or null (every drone)"}
        try:
            done = self.source.command(drone, body["command"])
        except ValueError as exc:
            return {"ok": False, "message": str(exc)}
        except Exception as exc:  # contained: the OCU flies on
            self.stats.errors += 1
            log.exception("live view: command failed")
            return {"ok": False, "message": f"failed: {exc}"}
        return {"ok": True, "message": "; ".join(done)}

    # -- the state

    def _jpeg(self, drone_id: int) -> bytes | None:
        """The latest frame of a drone as JPEG, encoded once per new frame."""
        d = self.source.drones[drone_id]
        if d.latest is None or d.latest[0].gray is None:
            return None
        cached = self._jpeg_cache.get(drone_id)
        if cached is not None and cached[0] == d.version:
            return cached[1]
        data = encode_jpeg(d.latest[0].gray)
        self._jpeg_cache[drone_id] = (d.version, data)
        return data

    def build_state(self, t: float | None = None) -> str:
        """A ``state`` message as JSON text (in the worker thread)."""
        t0 = time.perf_counter()
        if self.source.mode == "live":
            now = self.source.clock()
            drones = [
                self.source.snapshot(i.drone_id, self._jpeg(i.drone_id), now)
                for i in self.source.infos()
            ]
        else:
            now = self.source.t_start if t is None else t
            drones = [self.source.snapshot(i.drone_id, now) for i in self.source.infos()]
            now = min(max(now, self.source.t_start), self.source.t_end)
        message = json.dumps(
            {"type": "state", "mode": self.source.mode, "t": now, "drones": drones},
            separators=(",", ":"),
        )
        self.stats.build_ms_max = max(self.stats.build_ms_max, (time.perf_counter() - t0) * 1e3)
        return message

    async def _tick_loop(self) -> None:
        loop = asyncio.get_running_loop()
        due = loop.time()
        while True:
            due = max(due + self.period_s, loop.time())  # no burst after a stall
            await asyncio.sleep(due - loop.time())
            if not self.clients:
                continue
            if self.frame_sync:
                await self._after_next_frame(FRAME_SYNC_WAIT * self.period_s)
            try:
                message = await loop.run_in_executor(self._executor, self.build_state, None)
            except Exception:
                self.stats.errors += 1
                if self.stats.errors <= 3 or self.stats.errors % 100 == 0:
                    log.exception("live view: building the state failed")
                continue
            self.stats.ticks += 1
            for client in list(self.clients):
                client.offer(message)

    async def _after_next_frame(self, max_wait_s: float) -> None:
        """Returns just after the next DETECTION goes out, or after
        ``max_wait_s`` (telemetry still moves without frames). A state pushed
        then reaches the browsers, which render it, in the gap before the
        next frame rather than while the OCU handles it: on a laptop whose
        cores the browser shares, its rendering is what delays a frame."""
        assert self._frame_sent is not None
        self._frame_sent.clear()
        with contextlib.suppress(asyncio.TimeoutError):  # not TimeoutError on 3.10
            await wait_for(self._frame_sent.wait(), max_wait_s)

    # -- WebSocket

    async def _websocket(self, request: web.Request) -> web.StreamResponse:
        refused = self._refuse(request)
        if refused is not None:
            return refused
        if len(self.clients) >= MAX_CLIENTS:
            self.stats.refused += 1
            return web.Response(status=503, text=f"503: {MAX_CLIENTS} browsers already watch\n")
        # No permessage-deflate: a state is mostly a JPEG in base64, which does
        # not shrink, and deflating 30 KB ten times a second per browser is CPU
        # the control path shares (aiohttp also runs it in a task of its own,
        # whose failure on a closing socket nobody would see).
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=MAX_INCOMING_BYTES, compress=False)
        await ws.prepare(request)
        client = _Client(ws, request)
        self.clients.add(client)
        self.stats.clients_total += 1
        writer = asyncio.get_running_loop().create_task(self._write(client))
        try:
            await ws.send_str(json.dumps(self.hello()))
            if self.source.mode == "replay":
                client.offer(await self._replay_state(None))
            async for msg in ws:
                if msg.type != WSMsgType.TEXT:
                    continue
                await self._on_message(client, msg.data)
        except Exception:  # one browser's trouble ends its connection only
            self.stats.errors += 1
            log.exception("live view: a browser's connection failed")
        finally:
            self.clients.discard(client)
            writer.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await writer
        return ws

    async def _replay_state(self, t: float | None) -> str:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self._executor, self.build_state, t)

    async def _on_message(self, client: _Client, data: str) -> None:
        try:
            msg = json.loads(data)
        except ValueError:
            return
        if not isinstance(msg, dict):
            return
        if msg.get("type") == "seek" and self.source.mode == "replay":
            t = msg.get("t")
            if isinstance(t, (int, float)):
                client.offer(await self._replay_state(float(t)))
        elif msg.get("type") == "command":
            result = self._command(msg)
            await client.ws.send_str(json.dumps({"type": "command_result", **result}))

    async def _write(self, client: _Client) -> None:
        """Sends the client's latest message; drops a client that stops reading."""
        transport = client.request.transport
        try:
            while not client.ws.closed:
                await client.wake.wait()
                client.wake.clear()
                message, client.pending = client.pending, None
                if message is None:
                    continue
                await wait_for(client.ws.send_str(message), self.send_timeout_s)
                client.stats.sent += 1
                if transport is not None:
                    buffered = transport.get_write_buffer_size()
                    client.stats.max_buffered = max(client.stats.max_buffered, buffered)
                    if buffered > 0:  # not read yet: wait until it is, or drop it
                        await wait_for(self._drained(client), self.send_timeout_s)
        except (TimeoutError, asyncio.TimeoutError):
            self.stats.clients_dropped += 1
            log.warning(
                "live view: a browser stopped reading for %.0f s: dropped", self.send_timeout_s
            )
            self.clients.discard(client)
            if transport is not None:
                transport.abort()
        except (ConnectionError, RuntimeError):
            self.stats.clients_dropped += 1
            self.clients.discard(client)

    @staticmethod
    async def _drained(client: _Client) -> None:
        transport = client.request.transport
        while transport is not None and transport.get_write_buffer_size() > 0:
            await asyncio.sleep(0.02)
