"""CRTP over UDP: a sans-I/O codec and an asyncio peer that plays the drone.

Wire format, as cflib's ``udp://`` driver (cflib 0.1.34, ``crtp/udpdriver.py``)
frames it, checked against the driver on loopback:

- One UDP datagram carries exactly one CRTP packet: byte 0 is the CRTP header,
  bytes 1..30 the payload. No checksum, length or other framing.
- Header bits: port in bits 7-4, channel in bits 1-0. cflib's ``CRTPPacket``
  always sets bits 3-2 ("legacy support of the bootloader"), so the app channel
  (port 0x0D, channel 2) goes out as ``0xDE``. On reception cflib reads the port
  and channel only, so the value of bits 3-2 does not matter; we set them as
  cflib does so that our bytes equal cflib's.
- Connecting sends nothing: the driver only ``connect()``s its UDP socket. A
  peer therefore learns the client's address from the client's first datagram.
- The driver drops empty datagrams without telling anyone; any non-empty
  datagram becomes a packet, whatever its length.
- ``scan_interface`` probes with the single byte ``0xFF`` (the null packet,
  port 0x0F channel 3) and counts any reply as "a Crazyflie is there".

The codec at the top of this module does no I/O; ``CrtpUdpPeer`` below is the
thin asyncio shell around it.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple, cast

logger = logging.getLogger(__name__)

# The firmware's CRTP_MAX_DATA_SIZE, which is also APPCHANNEL_MTU: 32-byte
# nRF24 payloads minus the header byte and one byte the radio link keeps.
CRTP_MAX_PAYLOAD = 30

# Port and channel numbers are 4 and 2 bits wide in the header byte.
CRTP_MAX_PORT = 0x0F
CRTP_MAX_CHANNEL = 0x03

# The app channel of the firmware's platform service (app_channel.h).
APP_PORT = 0x0D
APP_CHANNEL = 2

# Bits 3-2 of the header, always set by cflib (see the module docstring).
_LEGACY_BITS = 0x0C

# The null packet: header only, port 0x0F channel 3. cflib's UDP scan sends it.
NULL_PACKET = b"\xff"


class CrtpDecodeError(ValueError):
    """A datagram that is not a CRTP packet (the peer's fault, not ours)."""


class CrtpPacket(NamedTuple):
    """One CRTP packet; unpacks as ``(port, channel, payload)``."""

    port: int  # 0..15
    channel: int  # 0..3
    payload: bytes  # 0..CRTP_MAX_PAYLOAD bytes

    def serialize(self) -> bytes:
        return encode_crtp(self.port, self.channel, self.payload)

    @classmethod
    def parse(cls, datagram: bytes) -> CrtpPacket:
        return decode_crtp(datagram)

    @property
    def is_app_channel(self) -> bool:
        return self.port == APP_PORT and self.channel == APP_CHANNEL


def encode_crtp(port: int, channel: int, payload: bytes) -> bytes:
    """Frame one CRTP packet as one datagram. Raises ValueError on misuse."""
    if not 0 <= port <= CRTP_MAX_PORT:
        raise ValueError(f"CRTP port must be 0..{CRTP_MAX_PORT}, got {port}")
    if not 0 <= channel <= CRTP_MAX_CHANNEL:
        raise ValueError(f"CRTP channel must be 0..{CRTP_MAX_CHANNEL}, got {channel}")
    if len(payload) > CRTP_MAX_PAYLOAD:
        raise ValueError(f"CRTP payload is {len(payload)} bytes, at most {CRTP_MAX_PAYLOAD}")
    return bytes((port << 4 | _LEGACY_BITS | channel,)) + bytes(payload)


def decode_crtp(datagram: bytes) -> CrtpPacket:
    """Split a datagram into port, channel and payload; CrtpDecodeError if invalid."""
    if not datagram:
        raise CrtpDecodeError("empty datagram: a CRTP packet has at least its header byte")
    if len(datagram) - 1 > CRTP_MAX_PAYLOAD:
        raise CrtpDecodeError(
            f"CRTP payload is {len(datagram) - 1} bytes, at most {CRTP_MAX_PAYLOAD}"
        )
    header = datagram[0]
    return CrtpPacket((header >> 4) & CRTP_MAX_PORT, header & CRTP_MAX_CHANNEL, bytes(datagram[1:]))


# --- impairments shared by the in-memory link and the UDP peer --------------


@dataclass(frozen=True)
class Impairment:
    """Loss and delay applied to each packet in one direction."""

    loss: float = 0.0  # probability in [0, 1) that a packet is dropped
    latency_s: float = 0.0  # fixed one-way delay, s
    jitter_s: float = 0.0  # extra delay drawn uniformly from [0, jitter_s], s
    seed: int | None = None  # seeds the loss and jitter draws; None: not reproducible

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {self.loss}")
        if self.latency_s < 0.0 or self.jitter_s < 0.0:
            raise ValueError("latency_s and jitter_s must be >= 0")

    @property
    def is_perfect(self) -> bool:
        return self.loss == 0.0 and self.latency_s == 0.0 and self.jitter_s == 0.0


class DelayLine:
    """Drops and delays items per an Impairment, keeping their order.

    Order is kept on purpose: both the Crazyradio link (safelink) and loopback
    UDP deliver in order, and a test that reorders by accident is a flaky
    test. Each item is due at max(now + delay, previous item's due time);
    one timer serves the head of a FIFO, so equal due times cannot be
    reordered by the event loop's timer heap.
    """

    def __init__(self, impairment: Impairment, deliver: Callable[[bytes], None]) -> None:
        self._imp = impairment
        self._deliver = deliver
        self._rng = random.Random(impairment.seed)
        self._pending: collections.deque[tuple[float, bytes]] = collections.deque()
        self._timer: asyncio.TimerHandle | None = None
        self._last_due = 0.0

    def push(self, item: bytes) -> bool:
        """Deliver item now or later; False when the loss draw dropped it."""
        # Draw for loss on every push, even with loss == 0, so that the jitter
        # sequence for a seed does not depend on the loss setting.
        lost = self._rng.random() < self._imp.loss
        if lost:
            return False
        if self._imp.latency_s == 0.0 and self._imp.jitter_s == 0.0:
            self._deliver(item)
            return True
        loop = asyncio.get_running_loop()
        delay = self._imp.latency_s + self._rng.uniform(0.0, self._imp.jitter_s)
        due = max(loop.time() + delay, self._last_due)
        self._last_due = due
        self._pending.append((due, item))
        if self._timer is None:
            self._timer = loop.call_at(due, self._fire)
        return True

    def _fire(self) -> None:
        self._timer = None
        loop = asyncio.get_running_loop()
        now = loop.time()
        while self._pending and self._pending[0][0] <= now:
            self._deliver(self._pending.popleft()[1])
        if self._pending:
            self._timer = loop.call_at(self._pending[0][0], self._fire)

    def cancel(self) -> None:
        """Forget everything still in flight."""
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self._pending.clear()


# --- the asyncio peer --------------------------------------------------------

# Received app-channel payloads waiting for recv(); beyond this the oldest go.
# The firmware's own app-channel queue holds 10; a simulator step may lag a
# little more than the drone's task, so allow a few radio periods' worth.
DEFAULT_PEER_QUEUE = 64
#: A new sender becomes the client after the client was silent this long, s
#: (the drone's link timeout: by then a drone whose OCU died is landing).
CLIENT_TAKEOVER_S = 3.0

# Datagrams kept in CrtpUdpPeer.datagrams_in for tests to inspect.
_DATAGRAM_HISTORY = 1024

# A datagram this long cannot be CRTP; cap reads there so garbage costs little.
_MAX_DATAGRAM = 2048


@dataclass
class PeerStats:
    received: int = 0  # valid CRTP datagrams from the client, any port
    app_received: int = 0  # of those, app-channel packets delivered
    sent: int = 0  # datagrams handed to the socket
    malformed: int = 0  # datagrams that failed decode_crtp
    lost_in: int = 0  # dropped by the uplink impairment
    lost_out: int = 0  # dropped by the downlink impairment
    dropped: int = 0  # app packets dropped because the receive queue was full
    no_client: int = 0  # sends attempted before any client had spoken
    foreign: int = 0  # datagrams from another sender than the client, dropped
    takeovers: int = 0  # a new client after the old one fell silent
    probes_answered: int = 0  # null packets answered (cflib's scan probe)


@dataclass
class _PeerConfig:
    uplink: Impairment = field(default_factory=Impairment)  # client -> peer
    downlink: Impairment = field(default_factory=Impairment)  # peer -> client


class CrtpUdpPeer(asyncio.DatagramProtocol):
    """The drone end of cflib's ``udp://`` link, for tests and the simulator.

    It listens on a UDP port and, like a Crazyradio link, talks to one client:
    the first sender of a valid datagram. Datagrams from anyone else are
    counted and dropped, and the downlink goes to the client alone, so a
    stray sender can neither starve the OCU of telemetry nor steer the drone.
    A new sender becomes the client only once the client has been silent for
    ``takeover_s`` (3 s, the drone's link timeout: a reconnecting OCU, with a
    new ephemeral port). App-channel payloads go to ``on_app_packet`` or,
    without a callback, to ``recv()``. Other CRTP ports are counted and ignored, except
    the null packet, which is answered with a null packet so that cflib's
    ``scan_interfaces()`` finds us. Garbage is counted, never raised.
    """

    def __init__(
        self,
        *,
        on_app_packet: Callable[[bytes], None] | None = None,
        uplink: Impairment | None = None,
        downlink: Impairment | None = None,
        queue_size: int = DEFAULT_PEER_QUEUE,
        answer_probes: bool = True,
        takeover_s: float = CLIENT_TAKEOVER_S,
    ) -> None:
        if queue_size < 1:
            raise ValueError("queue_size must be >= 1")
        if not takeover_s >= 0:
            raise ValueError("takeover_s must be >= 0")
        self._takeover_s = takeover_s
        self._client_seen = 0.0  # loop time of the client's last valid datagram
        self._cfg = _PeerConfig(uplink or Impairment(), downlink or Impairment())
        self._on_app_packet = on_app_packet
        self._answer_probes = answer_probes
        self._queue: collections.deque[bytes] = collections.deque(maxlen=queue_size)
        self._queue_size = queue_size
        self._waiters: list[asyncio.Future[None]] = []
        self._transport: asyncio.DatagramTransport | None = None
        self._closed = False
        self._lost = asyncio.Event()  # set once the socket is really closed
        self.client: tuple[str, int] | None = None
        self.stats = PeerStats()
        # Every datagram that arrived, raw, in order (bounded): lets tests
        # assert exactly what went over the wire.
        self.datagrams_in: collections.deque[bytes] = collections.deque(maxlen=_DATAGRAM_HISTORY)
        self._up: DelayLine | None = None
        self._down: DelayLine | None = None

    # -- lifecycle

    async def start(self, host: str = "127.0.0.1", port: int = 0) -> tuple[str, int]:
        """Bind and listen; port 0 picks a free one. Returns the bound address."""
        if self._transport is not None or self._closed:
            raise RuntimeError("CrtpUdpPeer.start() may be called once")
        loop = asyncio.get_running_loop()
        self._up = DelayLine(self._cfg.uplink, self._deliver_app)
        self._down = DelayLine(self._cfg.downlink, self._write)
        await loop.create_datagram_endpoint(lambda: self, local_addr=(host, port))
        return self.address

    @property
    def address(self) -> tuple[str, int]:
        if self._transport is None:
            raise RuntimeError("peer not started")
        host, port = self._transport.get_extra_info("sockname")[:2]
        return host, port

    @property
    def uri(self) -> str:
        """The cflib URI that reaches this peer."""
        host, port = self.address
        return f"udp://{host}:{port}"

    def close(self) -> None:
        """Stop listening; idempotent. A pending recv() raises ConnectionError."""
        if self._closed:
            return
        self._closed = True
        for line in (self._up, self._down):
            if line is not None:
                line.cancel()
        if self._transport is not None:
            self._transport.close()
        self._wake()

    async def wait_closed(self) -> None:
        """Wait until the socket is closed (close() only schedules that)."""
        if self._transport is not None:
            await self._lost.wait()

    async def __aenter__(self) -> CrtpUdpPeer:
        if self._transport is None:
            await self.start()
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        self.close()
        await self.wait_closed()

    # -- asyncio.DatagramProtocol

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        # The selector loop's datagram transport does not subclass
        # asyncio.DatagramTransport, though it has its methods.
        self._transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.datagrams_in.append(bytes(data[:_MAX_DATAGRAM]))
        try:
            packet = decode_crtp(data)
        except CrtpDecodeError as exc:
            self.stats.malformed += 1
            # Log the length, not the bytes: a flood of garbage must not
            # become a flood of hex in the log.
            logger.debug("ignoring %d-byte datagram from %s: %s", len(data), addr, exc)
            return
        now = asyncio.get_running_loop().time()
        if self.client is not None and addr != self.client:
            if now - self._client_seen < self._takeover_s:
                self.stats.foreign += 1
                return
            self.stats.takeovers += 1
            logger.info("new client %s after %.1f s of silence from %s", addr,
                        now - self._client_seen, self.client)  # fmt: skip
        self.stats.received += 1
        self.client = addr
        self._client_seen = now
        if packet.is_app_channel:
            assert self._up is not None
            if not self._up.push(packet.payload):
                self.stats.lost_in += 1
        elif data == NULL_PACKET and self._answer_probes:
            self.stats.probes_answered += 1
            self._write(NULL_PACKET)

    def connection_lost(self, exc: Exception | None) -> None:
        self._lost.set()

    def error_received(self, exc: Exception) -> None:
        # ICMP "port unreachable" after the client went away; the client may
        # come back, so this is not fatal for a simulator.
        logger.debug("UDP error from the client side: %s", exc)

    # -- receiving

    def _deliver_app(self, payload: bytes) -> None:
        if self._closed:
            return
        self.stats.app_received += 1
        if self._on_app_packet is not None:
            self._on_app_packet(payload)
            return
        if len(self._queue) == self._queue_size:
            self.stats.dropped += 1  # deque(maxlen) drops the oldest for us
        self._queue.append(payload)
        self._wake()

    def _wake(self) -> None:
        # Wake every waiter; each re-checks the queue, so none can be left
        # asleep behind another that took the packet.
        for waiter in self._waiters:
            if not waiter.done():
                waiter.set_result(None)

    async def recv(self) -> bytes:
        """Next app-channel payload from the client (only without a callback)."""
        if self._on_app_packet is not None:
            raise RuntimeError("this peer delivers to its on_app_packet callback")
        while not self._queue:
            if self._closed:
                raise ConnectionError("CrtpUdpPeer closed")
            waiter = asyncio.get_running_loop().create_future()
            self._waiters.append(waiter)
            try:
                await waiter
            finally:
                self._waiters.remove(waiter)
        return self._queue.popleft()

    # -- sending

    def send(self, payload: bytes) -> bool:
        """Send an app-channel packet to the client; False if not sent."""
        return self.send_crtp(APP_PORT, APP_CHANNEL, payload)

    def send_crtp(self, port: int, channel: int, payload: bytes) -> bool:
        """Send any CRTP packet to the client (ValueError on a bad packet)."""
        return self.send_raw(encode_crtp(port, channel, payload))

    def send_raw(self, datagram: bytes) -> bool:
        """Send bytes as they are, garbage included (for tests of the far end).

        False when closed, when no client has spoken yet (UDP has nowhere to
        send to), or when the downlink impairment dropped it.
        """
        if self._closed or self._transport is None:
            return False
        if self.client is None:
            self.stats.no_client += 1
            return False
        assert self._down is not None
        if not self._down.push(bytes(datagram)):
            self.stats.lost_out += 1
            return False
        return True

    def _write(self, datagram: bytes) -> None:
        if self._closed or self._transport is None or self.client is None:
            return
        self._transport.sendto(datagram, self.client)
        self.stats.sent += 1
