"""The OCU's radio: app-channel packets to and from the drone, as asyncio.

``RadioLink`` is the interface mission control uses; three things stand
behind it:

- ``CflibLink(uri)``: the real link through cflib's low-level CRTP drivers,
  ``radio://0/80/2M/E7E7E7E7E7`` (Crazyradio) or ``udp://127.0.0.1:19850``
  (a software-in-the-loop simulator, see ``ocu.crtp_udp``).
- ``MemoryLink.pair()``: two in-memory ends for unit tests, with seeded loss
  and latency.

Semantics shared by all of them:

- ``send`` takes one app-channel payload of 1..30 bytes. Anything else is our
  own misuse and raises ValueError, before the radio is touched. (Empty is
  refused too: the firmware's ``appchannelReceiveDataPacket`` returns 0 for
  "timeout", so an empty packet would read as no packet at all.)
- A link fault (dongle unplugged, socket error, driver error callback) is
  counted, logged once and raised as ``LinkError`` from ``send``/``recv``.
  Faults are final: cflib itself treats a link error as a disconnection, and
  mission control lands the drone rather than retrying. ``state`` and
  ``usable`` say where a link stands; a link is opened once, and reconnecting
  means a new link object.
- ``recv`` never waits forever on a dead link: a fault or ``close()`` wakes
  every waiting ``recv`` (``LinkError`` / ``LinkClosed``). Timeouts belong to
  the caller (``recv(timeout=...)`` or ``asyncio.wait_for``); a cancelled
  ``recv`` loses no packet.
- ``async for packet in link`` yields packets until the link is closed (then
  ends) or faults (then raises ``LinkError``).
- Received packets wait in a bounded queue; when the consumer falls behind
  the oldest is dropped (and counted): a stale packet is worth less than the
  next one.

Why not ``cflib.crazyflie.Crazyflie``: its ``open_link`` fetches platform info
and then downloads the log and param TOCs (hundreds of packets, seconds over
the radio, and a simulator would have to answer them). The app channel needs
none of it, so ``CflibLink`` uses ``cflib.crtp.get_link_driver`` directly and
filters port 0x0D channel 2 itself, as ``Appchannel`` does inside cflib.

What cflib's ``udp://`` driver (cflib 0.1.34) does on the wire, checked on
loopback: on connect it sends nothing (it only ``connect()``s a UDP socket);
each CRTP packet is one datagram, header byte then payload, no checksum; the
header has bits 3-2 set, so app-channel packets start with ``0xDE``; empty
datagrams are dropped silently and any other datagram, garbage included, is
handed up as a packet. Because nothing goes out on connect, a UDP simulator
cannot learn our address until we speak, so ``CflibLink`` sends one null
packet (``0xFF``, the byte cflib's own UDP scan probes with) right after
opening a ``udp://`` link. A stopped simulator shows up as ICMP "connection
refused", which cflib reports through the link error callback: a LinkError.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import enum
import logging
import threading
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any, Protocol, TypeVar, runtime_checkable

from ocu.aio import wait_for
from ocu.crtp_udp import APP_CHANNEL, APP_PORT, CRTP_MAX_PAYLOAD, DelayLine, Impairment

if TYPE_CHECKING:
    from cflib.crtp.crtpstack import CRTPPacket

__all__ = [
    "APP_MTU",
    "CflibLink",
    "CrtpDriver",
    "DriverFactory",
    "LinkClosed",
    "LinkError",
    "LinkState",
    "LinkStats",
    "MemoryLink",
    "RadioLink",
    "cflib_driver_factory",
]

logger = logging.getLogger(__name__)

# APPCHANNEL_MTU in the firmware's app_channel.h; the firmware crops longer
# packets, so we refuse them instead of letting bytes vanish.
APP_MTU = CRTP_MAX_PAYLOAD

# Received packets held for a slow consumer. The firmware's side holds 10;
# 64 covers about a second of telemetry at the rates we use (10-100 ms) while
# mission control is busy, without hiding a consumer that has stopped.
DEFAULT_QUEUE_SIZE = 64

# How long the reader thread blocks in the driver's receive_packet() before
# looking at its stop flag: bounds how long close() waits for it.
DEFAULT_POLL_INTERVAL_S = 0.05

# A reader thread that does not stop within this is abandoned (it is a daemon).
_READER_JOIN_TIMEOUT_S = 2.0

# cflib's error messages carry a whole traceback; keep log lines short.
_MAX_ERROR_TEXT = 200

_NULL_PORT = 0x0F
_NULL_CHANNEL = 0x03
_NULL_HEADER = 0xFF


class LinkError(Exception):
    """The radio link failed (a remote or hardware fault, not API misuse)."""


class LinkClosed(LinkError):
    """The link is not open: not yet opened, or closed by us."""


class LinkState(enum.Enum):
    NEW = "new"  # constructed, open() not called yet
    OPEN = "open"  # usable
    FAILED = "failed"  # a fault happened; see .error; only close() is left
    CLOSED = "closed"  # close() was called (or open() failed and cleaned up)


@dataclass
class LinkStats:
    """Counters of one link. Updated on the event loop unless noted."""

    sent: int = 0  # packets handed to the driver successfully
    received: int = 0  # app-channel packets that arrived (dropped ones included)
    send_errors: int = 0  # send() calls that failed with LinkError
    dropped: int = 0  # arrived packets discarded because the receive queue was full
    link_errors: int = 0  # faults reported by the driver outside send()
    ignored: int = 0  # packets on other CRTP ports/channels (null packets excluded)
    malformed: int = 0  # app-channel packets longer than APP_MTU
    lost: int = 0  # MemoryLink only: dropped by the injected impairment on send


@runtime_checkable
class RadioLink(Protocol):
    """What mission control needs from a radio link."""

    stats: LinkStats

    @property
    def state(self) -> LinkState: ...

    @property
    def usable(self) -> bool: ...

    @property
    def error(self) -> LinkError | None: ...

    async def open(self) -> None: ...

    async def close(self) -> None: ...

    async def send(self, packet: bytes) -> None: ...

    async def recv(self, timeout: float | None = None) -> bytes: ...

    def __aiter__(self) -> AsyncIterator[bytes]: ...

    async def __aenter__(self) -> RadioLink: ...

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


class _Inbox:
    """Bounded FIFO of received packets that wakes all waiters on a fault.

    asyncio.Queue cannot be told "fail every pending get", which is what a
    dead link needs; this is the small part of it we use, plus that.
    """

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError("queue_size must be >= 1")
        self._items: collections.deque[bytes] = collections.deque()
        self._maxsize = maxsize
        self._waiters: list[asyncio.Future[None]] = []
        self._exc: LinkError | None = None

    def put(self, item: bytes) -> bool:
        """Append; False when the oldest item had to go to make room."""
        evicted = len(self._items) >= self._maxsize
        if evicted:
            self._items.popleft()
        self._items.append(item)
        self._wake()
        return not evicted

    def fail(self, exc: LinkError) -> None:
        """From now on every get() raises exc; queued items are discarded."""
        self._exc = exc
        self._items.clear()
        self._wake()

    def _wake(self) -> None:
        for waiter in self._waiters:
            if not waiter.done():
                waiter.set_result(None)

    async def get(self) -> bytes:
        # The item stays in the deque until we take it, so a get() cancelled
        # while waiting (a timeout) loses nothing.
        while True:
            if self._exc is not None:
                raise self._exc
            if self._items:
                return self._items.popleft()
            waiter = asyncio.get_running_loop().create_future()
            self._waiters.append(waiter)
            try:
                await waiter
            finally:
                self._waiters.remove(waiter)


_L = TypeVar("_L", bound="_LinkBase")


class _LinkBase:
    """State, stats, receive queue and validation shared by the links."""

    def __init__(self, *, queue_size: int = DEFAULT_QUEUE_SIZE) -> None:
        self.stats = LinkStats()
        self._state = LinkState.NEW
        self._error: LinkError | None = None
        self._inbox = _Inbox(queue_size)
        self._close_task: asyncio.Future[None] | None = None

    # -- state

    @property
    def state(self) -> LinkState:
        return self._state

    @property
    def usable(self) -> bool:
        return self._state is LinkState.OPEN

    @property
    def error(self) -> LinkError | None:
        """The fault that failed the link, if any (kept after close)."""
        return self._error

    def _fail(self, exc: LinkError) -> None:
        """Record the first fault; later ones, or faults after close, are ignored."""
        if self._state not in (LinkState.NEW, LinkState.OPEN):
            return
        self._state = LinkState.FAILED
        self._error = exc
        logger.warning("radio link failed: %s", exc)
        self._inbox.fail(exc)

    def _check_usable(self) -> None:
        if self._state is LinkState.OPEN:
            return
        if self._state is LinkState.FAILED:
            assert self._error is not None
            raise self._error
        raise LinkClosed(f"link is {self._state.value}, not open")

    # -- lifecycle

    async def open(self) -> None:
        if self._state is not LinkState.NEW:
            raise RuntimeError(f"a link is opened once; this one is {self._state.value}")
        try:
            await self._open_impl()
        except BaseException as exc:
            # Whatever half-opened (threads, sockets) goes away; a cancelled
            # open cleans up too, shielded from a second cancellation.
            if isinstance(exc, LinkError):
                self._fail(exc)
            await self.close()
            raise
        if self._state is LinkState.NEW:
            self._state = LinkState.OPEN

    async def close(self) -> None:
        """Release the link; idempotent, and safe to cancel (cleanup goes on)."""
        if self._close_task is None:
            self._state = LinkState.CLOSED
            self._inbox.fail(LinkClosed("link closed"))
            self._close_task = asyncio.ensure_future(self._run_close())
        await asyncio.shield(self._close_task)

    async def _run_close(self) -> None:
        try:
            await self._close_impl()
        except Exception:
            # Closing must not raise into a landing sequence; the link is
            # already unusable, so there is nothing the caller could do.
            logger.exception("error while closing the radio link")

    async def __aenter__(self: _L) -> _L:
        await self.open()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    # -- data

    async def send(self, packet: bytes) -> None:
        """Send one app-channel packet (1..APP_MTU bytes)."""
        if not isinstance(packet, bytes | bytearray | memoryview):
            raise TypeError(f"packet must be bytes, not {type(packet).__name__}")
        data = bytes(packet)
        if not 1 <= len(data) <= APP_MTU:
            raise ValueError(f"app-channel packet is {len(data)} bytes, must be 1..{APP_MTU}")
        self._check_usable()
        try:
            await self._send_impl(data)
        except LinkError as exc:
            self.stats.send_errors += 1
            self._fail(exc)
            raise
        self.stats.sent += 1

    async def recv(self, timeout: float | None = None) -> bytes:
        """Next app-channel packet. asyncio.TimeoutError after timeout seconds."""
        if timeout is None:
            return await self._inbox.get()
        return await wait_for(self._inbox.get(), timeout)

    def __aiter__(self) -> AsyncIterator[bytes]:
        return self._iterate()

    async def _iterate(self) -> AsyncIterator[bytes]:
        while True:
            try:
                packet = await self._inbox.get()
            except LinkClosed:
                return
            yield packet

    def _deliver(self, payload: bytes) -> None:
        """An app-channel packet arrived (called on the event loop)."""
        if self._state not in (LinkState.NEW, LinkState.OPEN):
            return
        self.stats.received += 1
        if not self._inbox.put(payload):
            self.stats.dropped += 1

    # -- for subclasses

    async def _open_impl(self) -> None:
        raise NotImplementedError

    async def _send_impl(self, data: bytes) -> None:
        raise NotImplementedError

    async def _close_impl(self) -> None:
        raise NotImplementedError


# --- in memory ---------------------------------------------------------------


class MemoryLink(_LinkBase):
    """One end of an in-memory link; make them with ``MemoryLink.pair()``."""

    def __init__(
        self, *, impairment: Impairment | None = None, queue_size: int = DEFAULT_QUEUE_SIZE
    ) -> None:
        super().__init__(queue_size=queue_size)
        self._peer: MemoryLink | None = None
        self._impairment = impairment or Impairment()
        self._line: DelayLine | None = None

    @classmethod
    def pair(
        cls,
        *,
        uplink: Impairment | None = None,
        downlink: Impairment | None = None,
        queue_size: int = DEFAULT_QUEUE_SIZE,
    ) -> tuple[MemoryLink, MemoryLink]:
        """(ocu_side, drone_side). uplink impairs OCU -> drone, downlink the reverse.

        Packets sent before the far end is opened wait in its queue, as they
        would in a simulator that is still starting.
        """
        ocu = cls(impairment=uplink, queue_size=queue_size)
        drone = cls(impairment=downlink, queue_size=queue_size)
        ocu._connect(drone)
        drone._connect(ocu)
        return ocu, drone

    def _connect(self, peer: MemoryLink) -> None:
        self._peer = peer
        self._line = DelayLine(self._impairment, peer._deliver)

    def inject_fault(self, reason: str = "injected fault") -> None:
        """Act as if the driver reported a link error (for mission-control tests)."""
        if self.usable:
            self.stats.link_errors += 1
        self._fail(LinkError(reason))

    async def _open_impl(self) -> None:
        if self._line is None:
            raise RuntimeError("use MemoryLink.pair() to make connected links")

    async def _send_impl(self, data: bytes) -> None:
        assert self._line is not None
        if not self._line.push(data):
            self.stats.lost += 1

    async def _close_impl(self) -> None:
        # What is still in flight is lost, as on a radio that is switched off.
        if self._line is not None:
            self._line.cancel()


# --- cflib -------------------------------------------------------------------


class CrtpDriver(Protocol):
    """The part of cflib's ``CRTPDriver`` we use (a connected driver)."""

    def send_packet(self, pk: CRTPPacket) -> bool | None:
        """cflib's radio driver returns False when it could not queue the packet."""
        ...

    def receive_packet(self, wait: float = 0) -> CRTPPacket | None: ...

    def close(self) -> None: ...


# Same signature as cflib.crtp.get_link_driver(uri, radio_link_statistics_callback,
# link_error_callback), but returns a connected driver or raises.
DriverFactory = Callable[[str, Callable[[Any], None] | None, Callable[[str], None]], CrtpDriver]

_cflib_init_lock = threading.Lock()


def cflib_driver_factory(
    uri: str,
    link_statistics_callback: Callable[[Any], None] | None,
    link_error_callback: Callable[[str], None],
) -> CrtpDriver:
    """Connect a cflib CRTP driver for uri (blocking: run it off the loop)."""
    import cflib.crtp  # imported here: it loads USB drivers, and tests of MemoryLink need none

    with _cflib_init_lock:
        # init_drivers() appends to a module-level list each time it runs,
        # so run it only if nobody in this process has (cfclient might have).
        if not cflib.crtp.CLASSES:
            cflib.crtp.init_drivers()
    try:
        driver = cflib.crtp.get_link_driver(uri, link_statistics_callback, link_error_callback)
    except Exception as exc:  # cflib raises bare Exception, e.g. no Crazyradio found
        raise LinkError(f"cannot open {uri}: {exc}") from exc
    if driver is None:
        raise LinkError(f"no cflib driver accepts {uri!r}")
    return driver


def _short(message: str) -> str:
    """cflib's error text without its traceback, on one line, bounded."""
    head = str(message).split("\n\n", 1)[0].replace("\n", " ").strip()
    return head[:_MAX_ERROR_TEXT]


class CflibLink(_LinkBase):
    """App-channel link over a cflib CRTP driver, without TOC downloads.

    Threads: blocking driver calls (connect, send, close) run one at a time
    on a private single-thread executor, which also keeps sends in order; a
    reader thread polls ``receive_packet`` and passes app-channel payloads to
    the loop with ``call_soon_threadsafe``. Cancelling a ``send`` does not
    recall a packet the driver already has.
    """

    def __init__(
        self,
        uri: str,
        *,
        driver_factory: DriverFactory | None = None,
        queue_size: int = DEFAULT_QUEUE_SIZE,
        poll_interval_s: float = DEFAULT_POLL_INTERVAL_S,
        announce: bool | None = None,
    ) -> None:
        """announce: send a null packet after opening; None means "for udp:// only"."""
        super().__init__(queue_size=queue_size)
        if poll_interval_s <= 0:
            raise ValueError("poll_interval_s must be > 0")
        self.uri = uri
        self._factory = driver_factory or cflib_driver_factory
        self._poll_interval_s = poll_interval_s
        self._announce = uri.startswith("udp://") if announce is None else announce
        self._loop: asyncio.AbstractEventLoop | None = None
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._connect_future: asyncio.Future[CrtpDriver] | None = None
        self._driver: CrtpDriver | None = None
        self._reader: threading.Thread | None = None
        self._stop = threading.Event()
        # Guards _driver_error and _closing, touched by cflib's threads.
        self._lock = threading.Lock()
        self._driver_error: str | None = None
        self._closing = False

    # -- open

    async def _open_impl(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="cflib-link"
        )
        self._connect_future = self._loop.run_in_executor(self._executor, self._connect_blocking)
        # Shielded so that a cancelled open() still learns of the driver and
        # close() can shut it down, instead of leaking a connected driver.
        self._driver = await asyncio.shield(self._connect_future)
        self._check_driver_error()
        self._reader = threading.Thread(
            target=self._reader_main,
            args=(self._driver,),
            name=f"cflib-link-reader {self.uri}",
            daemon=True,  # never keep the process alive for a dead radio
        )
        self._reader.start()
        if self._announce:
            await self._send_impl(b"", header=_NULL_HEADER)

    def _connect_blocking(self) -> CrtpDriver:
        return self._factory(self.uri, None, self._on_driver_error)

    # -- cflib threads -> loop

    def _on_driver_error(self, message: str) -> None:
        """cflib's link_error_callback: any thread, even inside send_packet."""
        with self._lock:
            if self._closing or self._driver_error is not None:
                # Errors while we shut the driver down are expected, and after
                # the first fault the link is dead: cflib's UDP reader may keep
                # calling back; don't flood the loop.
                return
            self._driver_error = _short(message)
        self._call_soon(self._report_driver_error)

    def _report_driver_error(self) -> None:
        if self.usable or self._state is LinkState.NEW:
            self.stats.link_errors += 1
        assert self._driver_error is not None
        self._fail(LinkError(f"{self.uri}: {self._driver_error}"))

    def _check_driver_error(self) -> None:
        with self._lock:
            message = self._driver_error
        if message is not None:
            raise LinkError(f"{self.uri}: {message}")

    def _call_soon(self, callback: Callable[..., None], *args: object) -> None:
        assert self._loop is not None
        # RuntimeError: the loop is closed, and nobody is left to tell.
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(callback, *args)

    def _reader_main(self, driver: CrtpDriver) -> None:
        # The Crazyradio driver hands up the copter's (empty) null acks at USB
        # speed, so filtering happens here, off the loop. This thread is the
        # only writer of stats.ignored and stats.malformed.
        while not self._stop.is_set():
            try:
                pk = driver.receive_packet(self._poll_interval_s)
            except Exception as exc:
                self._on_driver_error(f"receive failed: {exc}")
                return
            if pk is None:
                continue
            port, channel, payload = pk.port, pk.channel, bytes(pk.data)
            if port == APP_PORT and channel == APP_CHANNEL:
                if len(payload) > APP_MTU:
                    self.stats.malformed += 1
                    continue
                self._call_soon(self._deliver, payload)
            elif not (port == _NULL_PORT and channel == _NULL_CHANNEL and not payload):
                self.stats.ignored += 1

    # -- send

    async def send_crtp(self, port: int, channel: int, payload: bytes) -> None:
        """Sends one CRTP packet on another port than the app channel, in order
        with the app-channel packets: a commander setpoint, a high-level
        commander command (what cfclient or cflib would send beside the OCU)."""
        if not (0 <= port <= 15 and 0 <= channel <= 3):
            raise ValueError(f"CRTP port 0..15 and channel 0..3, got {port}, {channel}")
        self._check_usable()
        await self._send_impl(payload, header=((port & 0x0F) << 4) | 0x0C | (channel & 0x03))

    async def _send_impl(self, data: bytes, header: int | None = None) -> None:
        assert self._loop is not None and self._executor is not None
        await self._loop.run_in_executor(self._executor, self._send_blocking, data, header)

    def _send_blocking(self, data: bytes, header: int | None) -> None:
        from cflib.crtp.crtpstack import CRTPPacket

        if header is None:
            pk = CRTPPacket()
            pk.set_header(APP_PORT, APP_CHANNEL)
            pk.data = data
        else:
            pk = CRTPPacket(header, data)
        assert self._driver is not None
        try:
            ok = self._driver.send_packet(pk)
        except Exception as exc:
            raise LinkError(f"{self.uri}: send failed: {_short(str(exc))}") from exc
        if ok is False:
            raise LinkError(f"{self.uri}: the driver could not queue the packet (link lost?)")
        # cflib's UDP driver reports a failed send through the error
        # callback, synchronously, instead of raising.
        self._check_driver_error()

    # -- close

    async def _close_impl(self) -> None:
        with self._lock:
            self._closing = True
        self._stop.set()
        if self._connect_future is None or self._executor is None:
            return  # never opened
        assert self._loop is not None
        try:
            driver: CrtpDriver | None = await self._connect_future
        except Exception:
            driver = None  # connecting failed: nothing to close
        # Queued behind any send still in the executor, so the driver is
        # never closed under a send.
        await self._loop.run_in_executor(self._executor, self._shutdown_blocking, driver)
        self._executor.shutdown(wait=False)

    def _shutdown_blocking(self, driver: CrtpDriver | None) -> None:
        if self._reader is not None:
            self._reader.join(_READER_JOIN_TIMEOUT_S)
            if self._reader.is_alive():
                logger.warning("radio reader thread did not stop; abandoning it")
        if driver is not None:
            # cflib's UDP driver joins its own reader here, which wakes once
            # a second: closing a udp:// link takes up to 1 s.
            try:
                driver.close()
            except Exception as exc:
                logger.warning("closing the cflib driver failed: %s", _short(str(exc)))
