"""asyncio shells around :mod:`ocu.cpx`: read -> parser -> events, nothing more.

- :class:`DeckClient` dials the AI-deck (a TCP server on port 5000), detects a silent
  link, reconnects with exponential backoff and hands out frames.
- :class:`DeckListener` accepts streamers that dial in; one parser per connection.
- :class:`FrameStreamer` is a stand-in for the deck: a TCP server that serves one
  client at a time and streams frames exactly as Bitcraze's wifi-img-streamer does.

Protocol knowledge lives in the sans-I/O core; these classes only move bytes, time
out, count and log (never the peer's bytes).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import random
import time
from collections.abc import AsyncIterator, Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

from .aio import wait_for
from .cpx import (
    CPXParser,
    CPXStats,
    EndOfStream,
    Frame,
    FrameDropped,
    FrameReceived,
    PacketReceived,
)

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "BackoffPolicy",
    "DeckClient",
    "DeckListener",
    "DeckStats",
    "FrameStreamer",
    "PeerFrame",
    "StreamFault",
]

logger = logging.getLogger(__name__)

_S = TypeVar("_S", bound="SingleClientServer")

#: The deck's address in access-point mode and its CPX port (aideck-esp-firmware).
DEFAULT_HOST = "192.168.4.1"
DEFAULT_PORT = 5000
#: Bytes asked of one read: a few dozen TCP segments, about one RAW frame per 2 reads;
#: large enough that per-read overhead is negligible, small enough to keep latency low.
READ_SIZE = 64 * 1024
#: Frames held for a slow consumer before the oldest is discarded. Navigation wants the
#: newest image, not a growing backlog: at ~8 FPS, 4 frames are half a second.
DEFAULT_QUEUE_SIZE = 4
#: At most one "stream damaged" warning per this many seconds per connection, so a
#: noisy link cannot flood the log.
WARNING_INTERVAL_S = 5.0


@dataclass(frozen=True)
class BackoffPolicy:
    """Delay before reconnect attempt ``n`` (0-based): ``initial * factor**n`` capped at
    ``maximum``, spread by +-``jitter`` (a fraction) so many clients do not retry in step.
    """

    initial: float = 0.25  # s; the deck reboots in ~1 s, so the first retry is quick
    factor: float = 2.0
    maximum: float = 5.0  # s; a lost deck is noticed again within 5 s when it returns
    jitter: float = 0.1  # fraction of the delay; 0 makes delays deterministic

    def __post_init__(self) -> None:
        if self.initial < 0 or self.maximum < self.initial or self.factor < 1:
            raise ValueError(f"inconsistent backoff policy {self}")
        if not 0 <= self.jitter < 1:
            raise ValueError(f"jitter must be in [0, 1), got {self.jitter}")

    def delay(self, attempt: int, rng: random.Random | None = None) -> float:
        base = min(self.maximum, self.initial * self.factor ** min(attempt, 64))
        if self.jitter:
            base *= 1 + (rng or random).uniform(-self.jitter, self.jitter)
        return base


@dataclass
class DeckStats:
    """Counters of a :class:`DeckClient` or :class:`DeckListener` over its lifetime."""

    connects: int = 0
    connect_failures: int = 0
    disconnects: int = 0  #: connections that ended (peer closed, error, timeout)
    timeouts: int = 0  #: connections abandoned because the link went silent
    frames_delivered: int = 0
    frames_discarded_slow_consumer: int = 0
    cpx: CPXStats = field(default_factory=CPXStats)  #: summed over all connections


@dataclass
class _RateLimiter:
    interval: float
    last: float = float("-inf")

    def ready(self, now: float) -> bool:
        if now - self.last >= self.interval:
            self.last = now
            return True
        return False


class _FrameQueue:
    """Bounded queue that discards the oldest frame when full, plus an end marker."""

    _END = object()

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError("queue_size must be >= 1")
        self._q: asyncio.Queue[object] = asyncio.Queue(size)

    def put(self, item: object) -> bool:
        """Enqueue; False if an older item had to be discarded."""
        discarded = False
        if self._q.full():
            self._q.get_nowait()
            discarded = True
        self._q.put_nowait(item)
        return discarded

    def end(self) -> None:
        self.put(self._END)

    async def get(self) -> object | None:
        item = await self._q.get()
        if item is self._END:
            self._q.put_nowait(item)  # every later get() also ends
            return None
        return item

    async def items(self) -> AsyncIterator[Any]:
        """Everything put, in order, until end()."""
        while (item := await self.get()) is not None:
            yield item


class _Connection:
    """One TCP connection's read loop: bytes -> a fresh parser -> callbacks."""

    def __init__(
        self,
        reader: asyncio.StreamReader,
        label: str,
        parser: CPXParser,
        silence_timeout: float | None,
        on_frame: Callable[[Frame], None],
        stopping: Callable[[], bool],
    ) -> None:
        self.reader = reader
        self.stopping = stopping
        self.label = label
        self.parser = parser
        self.silence_timeout = silence_timeout
        self.on_frame = on_frame
        self.got_frame = False
        self.timed_out = False
        self.end_reason = "closed locally"
        self._warn = _RateLimiter(WARNING_INTERVAL_S)
        self._damage_seen = 0

    async def run(self) -> None:
        """Read until EOF, a silent link, an error or cancellation; always finishes the
        parser (a cut frame is dropped and counted)."""
        try:
            # Checked each turn as well: asyncio's wait_for before Python 3.12
            # swallowed a cancellation that raced with a completed read.
            while not self.stopping():
                try:
                    data = await wait_for(self.reader.read(READ_SIZE), self.silence_timeout)
                except asyncio.TimeoutError:
                    self.timed_out = True
                    self.end_reason = f"silent for {self.silence_timeout:.1f} s"
                    return
                except (ConnectionError, OSError) as exc:
                    self.end_reason = f"read failed ({type(exc).__name__})"
                    return
                if not data:
                    self.end_reason = "closed by peer"
                    return
                self.parser.receive_data(data)
                self._dispatch()
        finally:
            self.parser.receive_eof()
            self._dispatch()

    def log_end(self) -> None:
        """The one line per ended connection (a warning if the link went silent)."""
        logger.log(
            logging.WARNING if self.timed_out else logging.INFO,
            "%s: disconnected, %s, after %d frames",
            self.label,
            self.end_reason,
            self.parser.stats.frames,
        )

    def _dispatch(self) -> None:
        for event in self.parser.events():
            if isinstance(event, FrameReceived):
                self.got_frame = True
                self.on_frame(event.frame)
            elif isinstance(event, PacketReceived):
                logger.debug("%s: %s packet ignored", self.label, event.packet.function.name)
            elif isinstance(event, (FrameDropped, EndOfStream)):
                pass
        stats = self.parser.stats
        damage = stats.resyncs + stats.frames_dropped_corrupt + stats.invalid_image_headers
        if damage != self._damage_seen:
            self._damage_seen = damage
            if self._warn.ready(time.monotonic()):
                logger.warning(
                    "%s: damaged stream: %d resyncs, %d garbage bytes, %d corrupt frames "
                    "dropped, %d bad image headers on this connection",
                    self.label,
                    stats.resyncs,
                    stats.garbage_bytes,
                    stats.frames_dropped_corrupt,
                    stats.invalid_image_headers,
                )


class DeckClient:
    """Receives frames from an AI-deck, reconnecting for as long as it is open.

    Use ``async for frame in client.frames()`` and/or pass ``on_frame``; ``close()``
    (or leaving ``async with``) stops everything. Each connection gets a fresh
    :class:`~ocu.cpx.CPXParser`, so nothing from a dead link leaks into the next.
    """

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        connect_timeout: float = 5.0,
        silence_timeout: float = 2.0,
        backoff: BackoffPolicy | None = None,
        bayer: bool = False,
        confirm_frames: bool = True,
        on_frame: Callable[[Frame], None] | None = None,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if connect_timeout <= 0 or silence_timeout <= 0:
            raise ValueError("timeouts must be positive")
        self.host = host
        self.port = port
        self.connect_timeout = connect_timeout
        self.silence_timeout = silence_timeout
        self.backoff = backoff if backoff is not None else BackoffPolicy()
        self.bayer = bayer
        self.confirm_frames = confirm_frames
        self.on_frame = on_frame
        self._queue_size = queue_size
        self._clock = clock
        self._stats = DeckStats()
        self._parser: CPXParser | None = None
        self._queue: _FrameQueue | None = None
        self._task: asyncio.Task[None] | None = None
        self._closing = False
        self._closed_event: asyncio.Event | None = None
        self._rng = random.Random()

    # ------------------------------------------------------------ public API

    @property
    def label(self) -> str:
        return f"deck {self.host}:{self.port}"

    @property
    def connected(self) -> bool:
        return self._parser is not None

    @property
    def stats(self) -> DeckStats:
        """A snapshot; ``cpx`` includes the live connection's counters."""
        cpx = self._stats.cpx.copy()
        if self._parser is not None:
            cpx += self._parser.stats
        return DeckStats(
            connects=self._stats.connects,
            connect_failures=self._stats.connect_failures,
            disconnects=self._stats.disconnects,
            timeouts=self._stats.timeouts,
            frames_delivered=self._stats.frames_delivered,
            frames_discarded_slow_consumer=self._stats.frames_discarded_slow_consumer,
            cpx=cpx,
        )

    def start(self) -> None:
        """Start the connection loop in the background (idempotent)."""
        if self._task is not None:
            return
        if self._closing:
            raise RuntimeError("DeckClient was closed before it started")
        self._queue = _FrameQueue(self._queue_size)
        self._closed_event = asyncio.Event()
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def frames(self) -> AsyncIterator[Frame]:
        """Frames as they arrive (oldest discarded if the consumer lags); ends on close."""
        self.start()
        assert self._queue is not None
        async for item in self._queue.items():
            yield item

    async def close(self) -> None:
        """Stop reconnecting, drop the link, end ``frames()``. Safe to call twice."""
        self._closing = True
        if self._closed_event is not None:
            self._closed_event.set()
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self._queue is not None:
            self._queue.end()

    async def __aenter__(self) -> DeckClient:
        self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------ internals

    def _deliver(self, frame: Frame) -> None:
        self._stats.frames_delivered += 1
        assert self._queue is not None
        if self._queue.put(frame):
            self._stats.frames_discarded_slow_consumer += 1
        if self.on_frame is not None:
            try:
                self.on_frame(frame)
            except Exception:
                logger.exception("%s: on_frame callback failed", self.label)

    async def _pause(self, attempt: int) -> None:
        delay = self.backoff.delay(attempt, self._rng)
        assert self._closed_event is not None
        with contextlib.suppress(asyncio.TimeoutError):
            await wait_for(self._closed_event.wait(), delay)

    async def _run(self) -> None:
        attempt = 0
        while not self._closing:
            try:
                reader, writer = await wait_for(
                    asyncio.open_connection(self.host, self.port), self.connect_timeout
                )
            except (OSError, asyncio.TimeoutError) as exc:
                self._stats.connect_failures += 1
                logger.info(
                    "%s: connect failed (%s), retry %d", self.label, type(exc).__name__, attempt
                )
                await self._pause(attempt)
                attempt += 1
                continue
            self._stats.connects += 1
            logger.info("%s: connected", self.label)
            parser = CPXParser(
                bayer=self.bayer, confirm_frames=self.confirm_frames, clock=self._clock
            )
            self._parser = parser
            conn = _Connection(
                reader,
                self.label,
                parser,
                self.silence_timeout,
                self._deliver,
                lambda: self._closing,
            )
            try:
                await conn.run()
            finally:
                self._parser = None
                self._stats.cpx += parser.stats
                self._stats.disconnects += 1
                if conn.timed_out:
                    self._stats.timeouts += 1
                writer.close()
                with contextlib.suppress(Exception):
                    await writer.wait_closed()
                conn.log_end()
            if self._closing:
                break
            # A link that delivered frames was healthy: start the backoff afresh.
            if conn.got_frame:
                attempt = 0
            await self._pause(attempt)
            attempt += 1


@dataclass(frozen=True)
class PeerFrame:
    """A frame from a streamer that dialled in, tagged with its address."""

    peer: tuple[str, int]
    frame: Frame


class DeckListener:
    """Listen mode: accept streamers that dial in (each connection has its own parser)."""

    def __init__(
        self,
        host: str = "0.0.0.0",
        port: int = DEFAULT_PORT,
        *,
        silence_timeout: float | None = None,
        bayer: bool = False,
        confirm_frames: bool = True,
        on_frame: Callable[[PeerFrame], None] | None = None,
        queue_size: int = 4 * DEFAULT_QUEUE_SIZE,
    ) -> None:
        self.host = host
        self.port = port
        self.silence_timeout = silence_timeout
        self.bayer = bayer
        self.confirm_frames = confirm_frames
        self.on_frame = on_frame
        self._queue_size = queue_size
        self._queue: _FrameQueue | None = None
        self._server: asyncio.Server | None = None
        self._stats = DeckStats()
        self._parsers: set[CPXParser] = set()
        self._tasks: set[asyncio.Task[None]] = set()
        self._closing = False

    @property
    def address(self) -> tuple[str, int]:
        """The bound address (useful with ``port=0``)."""
        if self._server is None:
            raise RuntimeError("listener not started")
        host, port = self._server.sockets[0].getsockname()[:2]
        return host, port

    @property
    def stats(self) -> DeckStats:
        cpx = self._stats.cpx.copy()
        for p in self._parsers:
            cpx += p.stats
        s = self._stats
        return DeckStats(
            s.connects,
            s.connect_failures,
            s.disconnects,
            s.timeouts,
            s.frames_delivered,
            s.frames_discarded_slow_consumer,
            cpx,
        )

    async def start(self) -> None:
        if self._server is None:
            self._queue = _FrameQueue(self._queue_size)
            self._server = await asyncio.start_server(self._handle, self.host, self.port)
            logger.info("listening for streamers on %s:%d", *self.address)

    async def frames(self) -> AsyncIterator[PeerFrame]:
        await self.start()
        assert self._queue is not None
        async for item in self._queue.items():
            yield item

    async def close(self) -> None:
        self._closing = True
        if self._server is not None:
            self._server.close()
            for task in list(self._tasks):
                task.cancel()
            for task in list(self._tasks):
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            await self._server.wait_closed()
        if self._queue is not None:
            self._queue.end()

    async def __aenter__(self) -> DeckListener:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        peername = writer.get_extra_info("peername")
        peer = (str(peername[0]), int(peername[1])) if peername else ("?", 0)
        label = f"streamer {peer[0]}:{peer[1]}"
        self._stats.connects += 1
        logger.info("%s: connected", label)
        parser = CPXParser(bayer=self.bayer, confirm_frames=self.confirm_frames)
        self._parsers.add(parser)

        def deliver(frame: Frame) -> None:
            item = PeerFrame(peer, frame)
            self._stats.frames_delivered += 1
            assert self._queue is not None
            if self._queue.put(item):
                self._stats.frames_discarded_slow_consumer += 1
            if self.on_frame is not None:
                try:
                    self.on_frame(item)
                except Exception:
                    logger.exception("%s: on_frame callback failed", label)

        conn = _Connection(
            reader, label, parser, self.silence_timeout, deliver, lambda: self._closing
        )
        try:
            await conn.run()
        except asyncio.CancelledError:
            # close() cancels connection tasks; ending quietly here keeps asyncio's
            # stream-server callback (Python < 3.12) from logging the cancellation.
            pass
        finally:
            self._parsers.discard(parser)
            self._stats.cpx += parser.stats
            self._stats.disconnects += 1
            if conn.timed_out:
                self._stats.timeouts += 1
            writer.close()
            self._tasks.discard(task)
            conn.log_end()


# --------------------------------------------------------------------------- streamer


@dataclass(frozen=True)
class StreamFault:
    """A fault injected into one connection of a :class:`FrameStreamer`."""

    after_bytes: int  #: stream this many bytes first (may end mid-packet)
    action: Literal["cut", "stall"]  #: close the connection / go silent but stay open


class SingleClientServer:
    """A TCP server that serves one client at a time, as the AI-deck's ESP32 does:
    a second connection is accepted by the kernel but gets no data until the
    first client disconnects. Subclasses implement ``_serve``."""

    def __init__(self, host: str, port: int) -> None:
        self.host = host
        self.port = port
        self.waiting = 0  #: connections accepted but not yet served
        self.clients_served = 0  #: connections that got (or get) the stream
        self.client_connected = False  #: a client is being served now
        self.error: Exception | None = None  #: the last failure of _serve (ours, not the peer's)
        self._lock = asyncio.Lock()
        self._server: asyncio.Server | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._closing = False

    @property
    def address(self) -> tuple[str, int]:
        if self._server is None:
            raise RuntimeError(f"{type(self).__name__} not started")
        host, port = self._server.sockets[0].getsockname()[:2]
        return host, port

    async def start(self) -> tuple[str, int]:
        """Listen (port 0 picks a free one); returns the bound address."""
        if self._server is None:
            self._server = await asyncio.start_server(self._handle, self.host, self.port)
        return self.address

    async def close(self) -> None:
        self._closing = True
        if self._server is not None:
            self._server.close()
            for task in list(self._tasks):
                task.cancel()
            for task in list(self._tasks):
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            await self._server.wait_closed()

    async def __aenter__(self: _S) -> _S:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._tasks.add(task)
        self.waiting += 1
        index = -1
        try:
            async with self._lock:
                self.waiting -= 1
                index = self.clients_served
                self.clients_served += 1
                self.client_connected = True
                try:
                    await self._serve(reader, writer, index)
                finally:
                    self.client_connected = False
        except (ConnectionError, OSError):
            pass  # the client went away; the deck just waits for the next one
        except asyncio.CancelledError:
            pass  # close(); see DeckListener._handle
        except Exception as exc:  # our own failure (e.g. a renderer): say so once
            self.error = exc
            logger.exception("%s: serving client %d failed", type(self).__name__, index)
        finally:
            writer.close()
            # A second cancel (close() while the socket drains) ends the handler
            # here too: asyncio would log a cancelled connection callback.
            with contextlib.suppress(Exception, asyncio.CancelledError):
                await writer.wait_closed()
            self._tasks.discard(task)

    async def _serve(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, index: int
    ) -> None:
        raise NotImplementedError


class FrameStreamer(SingleClientServer):
    """A fake AI-deck: TCP server streaming pre-encoded frames (``encode_frame`` output).

    Like the deck's ESP32 it serves one client at a time: a second connection is
    accepted by the kernel but gets no data until the first client disconnects. Frames
    cycle through ``frames`` continuously across connections, as a camera keeps
    capturing; ``faults[i]`` (if given) applies to the i-th connection served.
    """

    def __init__(
        self,
        frames: Sequence[bytes],
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        fps: float | None = 8.0,
        faults: Sequence[StreamFault | None] = (),
    ) -> None:
        if not frames:
            raise ValueError("FrameStreamer needs at least one frame")
        if fps is not None and fps <= 0:
            raise ValueError("fps must be positive (or None for as fast as possible)")
        super().__init__(host, port)
        self.frames = [bytes(f) for f in frames]
        self.fps = fps
        self.faults = list(faults)
        self.frames_sent = 0
        self._next_frame = 0

    @property
    def connections_served(self) -> int:
        return self.clients_served

    async def _serve(
        self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, index: int
    ) -> None:
        fault = self.faults[index] if index < len(self.faults) else None
        # The deck notices a client leaving; so does this stand-in, via EOF on its input.
        gone = asyncio.ensure_future(self._drain_input(reader))
        try:
            period = 1.0 / self.fps if self.fps else 0.0
            loop = asyncio.get_running_loop()
            deadline = loop.time()
            budget = fault.after_bytes if fault is not None else None
            while not gone.done() and not self._closing:
                wire = self.frames[self._next_frame % len(self.frames)]
                if budget is not None and budget < len(wire):
                    writer.write(wire[:budget])
                    await writer.drain()
                    if fault is not None and fault.action == "stall":
                        await asyncio.shield(gone)  # silent but open until the client leaves
                    return
                self._next_frame += 1
                writer.write(wire)
                await writer.drain()
                self.frames_sent += 1
                if budget is not None:
                    budget -= len(wire)
                deadline += period
                delay = deadline - loop.time()
                if delay < -period:
                    deadline = loop.time()  # fell behind (slow client): do not burst
                with contextlib.suppress(asyncio.TimeoutError):
                    await wait_for(asyncio.shield(gone), max(0.0, delay))
        finally:
            gone.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionError, OSError):
                await gone

    @staticmethod
    async def _drain_input(reader: asyncio.StreamReader) -> None:
        # Input from the client (e.g. CRTP) is read and discarded.
        while await reader.read(4096):
            pass
