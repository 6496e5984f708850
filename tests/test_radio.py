"""The OCU radio: CRTP-over-UDP codec, in-memory links, and cflib's drivers."""

from __future__ import annotations

import asyncio
import queue
import socket
import threading
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest
from cflib.crtp.crtpstack import CRTPPacket
from hypothesis import given
from hypothesis import strategies as st

from ocu.crtp_udp import (
    APP_CHANNEL,
    APP_PORT,
    NULL_PACKET,
    CrtpDecodeError,
    CrtpPacket,
    CrtpUdpPeer,
    Impairment,
    decode_crtp,
    encode_crtp,
)
from ocu.radio import (
    APP_MTU,
    CflibLink,
    LinkClosed,
    LinkError,
    LinkState,
    MemoryLink,
    RadioLink,
)

# Generous bound for one packet to cross loopback and cflib's threads.
RX_TIMEOUT_S = 5.0


def app_datagram(payload: bytes) -> bytes:
    return encode_crtp(APP_PORT, APP_CHANNEL, payload)


# --- codec -------------------------------------------------------------------


@pytest.mark.unit
@pytest.mark.parametrize(
    ("port", "channel", "payload", "wire"),
    [
        # App channel: port 0xD in bits 7-4, bits 3-2 set as cflib sets them, channel 2.
        (0x0D, 2, b"hi", "de6869"),
        (0x0D, 2, b"", "de"),
        (0x00, 0, b"\x41", "0c41"),  # console
        (0x05, 1, b"\x01\x02", "5d0102"),  # logging, channel 1
        (0x0F, 3, b"", "ff"),  # the null packet cflib's UDP scan sends
    ],
)
def test_crtp_header_layout_round_trips(port: int, channel: int, payload: bytes, wire: str) -> None:
    assert encode_crtp(port, channel, payload) == bytes.fromhex(wire)
    assert decode_crtp(bytes.fromhex(wire)) == (port, channel, payload)
    assert CrtpPacket.parse(bytes.fromhex(wire)).serialize() == bytes.fromhex(wire)


@pytest.mark.unit
def test_app_channel_header_equals_cflibs() -> None:
    pk = CRTPPacket()
    pk.set_header(APP_PORT, APP_CHANNEL)
    assert bytes([pk.header]) == encode_crtp(APP_PORT, APP_CHANNEL, b"")


@pytest.mark.unit
def test_decode_ignores_the_legacy_header_bits() -> None:
    # The firmware may send headers without bits 3-2; port and channel still count.
    assert decode_crtp(b"\xd2\x07") == (0x0D, 2, b"\x07")


@pytest.mark.unit
def test_decode_rejects_empty_datagram() -> None:
    with pytest.raises(CrtpDecodeError, match="empty"):
        decode_crtp(b"")


@pytest.mark.unit
def test_decode_rejects_payload_over_30_bytes() -> None:
    assert decode_crtp(b"\xde" + bytes(30)).payload == bytes(30)
    with pytest.raises(CrtpDecodeError, match="31 bytes"):
        decode_crtp(b"\xde" + bytes(31))


@pytest.mark.unit
@pytest.mark.parametrize(
    ("port", "channel", "payload"),
    [(16, 0, b""), (-1, 0, b""), (0, 4, b""), (0x0D, 2, bytes(31))],
)
def test_encode_rejects_out_of_range(port: int, channel: int, payload: bytes) -> None:
    with pytest.raises(ValueError):
        encode_crtp(port, channel, payload)


@pytest.mark.unit
@given(
    port=st.integers(0, 15),
    channel=st.integers(0, 3),
    payload=st.binary(max_size=30),
)
def test_codec_round_trips_any_packet(port: int, channel: int, payload: bytes) -> None:
    assert decode_crtp(encode_crtp(port, channel, payload)) == (port, channel, payload)


# --- MemoryLink --------------------------------------------------------------


@pytest.fixture
async def mem_pair() -> AsyncIterator[tuple[MemoryLink, MemoryLink]]:
    ocu, drone = MemoryLink.pair()
    async with ocu, drone:
        yield ocu, drone


@pytest.mark.unit
async def test_memory_link_round_trip_keeps_bytes_and_order(
    mem_pair: tuple[MemoryLink, MemoryLink],
) -> None:
    ocu, drone = mem_pair
    assert isinstance(ocu, RadioLink)
    up = [bytes([i]) * (i % APP_MTU + 1) for i in range(20)]
    for p in up:
        await ocu.send(p)
    assert [await drone.recv(timeout=1) for _ in up] == up
    await drone.send(b"telemetry")
    assert await ocu.recv(timeout=1) == b"telemetry"
    assert (ocu.stats.sent, drone.stats.received) == (20, 20)
    assert (drone.stats.sent, ocu.stats.received) == (1, 1)


async def _delivered_with_loss(seed: int, n: int) -> list[bytes]:
    ocu, drone = MemoryLink.pair(uplink=Impairment(loss=0.3, seed=seed), queue_size=n)
    async with ocu, drone:
        for i in range(n):
            await ocu.send(i.to_bytes(2, "big"))
        got = []
        while True:
            try:
                got.append(await drone.recv(timeout=0.01))
            except asyncio.TimeoutError:
                break
        assert ocu.stats.lost + drone.stats.received == n
        return got


@pytest.mark.unit
async def test_memory_link_loss_is_deterministic_for_a_seed() -> None:
    first = await _delivered_with_loss(seed=7, n=200)
    again = await _delivered_with_loss(seed=7, n=200)
    other = await _delivered_with_loss(seed=8, n=200)
    assert first == again
    assert first != other
    assert 100 < len(first) < 180  # about 70 % of 200 get through
    assert first == sorted(first)  # loss never reorders


@pytest.mark.unit
async def test_memory_link_latency_delays_but_keeps_order() -> None:
    ocu, drone = MemoryLink.pair(uplink=Impairment(latency_s=0.05, jitter_s=0.03, seed=1))
    async with ocu, drone:
        loop = asyncio.get_running_loop()
        start = loop.time()
        for i in range(10):
            await ocu.send(bytes([i]))
        with pytest.raises(asyncio.TimeoutError):
            await drone.recv(timeout=0.03)
        got = [await drone.recv(timeout=1) for _ in range(10)]
        assert got == [bytes([i]) for i in range(10)]
        assert loop.time() - start >= 0.05


@pytest.mark.unit
async def test_send_refuses_packets_over_mtu_or_empty(
    mem_pair: tuple[MemoryLink, MemoryLink],
) -> None:
    ocu, _ = mem_pair
    await ocu.send(bytes(APP_MTU))
    with pytest.raises(ValueError, match="31 bytes"):
        await ocu.send(bytes(APP_MTU + 1))
    with pytest.raises(ValueError):
        await ocu.send(b"")
    with pytest.raises(TypeError):
        await ocu.send("text")  # type: ignore[arg-type]
    # Misuse is ours, not the link's: it stays usable and nothing is counted as an error.
    assert ocu.usable
    assert (ocu.stats.sent, ocu.stats.send_errors) == (1, 0)


@pytest.mark.unit
async def test_close_is_idempotent_and_recv_after_close_raises() -> None:
    ocu, drone = MemoryLink.pair()
    await ocu.open()
    await ocu.close()
    await ocu.close()
    assert ocu.state is LinkState.CLOSED
    with pytest.raises(LinkClosed):
        await ocu.recv(timeout=1)
    with pytest.raises(LinkClosed):
        await ocu.send(b"x")
    await drone.close()


@pytest.mark.unit
async def test_close_wakes_a_pending_recv_and_ends_iteration() -> None:
    ocu, drone = MemoryLink.pair()
    await ocu.open()
    await drone.open()

    async def collect() -> list[bytes]:
        return [p async for p in ocu]

    iterating = asyncio.ensure_future(collect())
    await drone.send(b"a")
    await drone.send(b"b")
    await asyncio.sleep(0.01)
    pending = asyncio.ensure_future(ocu.recv())  # joins the iterator in waiting
    await asyncio.sleep(0.01)
    await ocu.close()
    with pytest.raises(LinkClosed):
        await asyncio.wait_for(pending, 1)
    assert await asyncio.wait_for(iterating, 1) == [b"a", b"b"]
    await drone.close()


@pytest.mark.unit
async def test_recv_timeout_loses_no_packet(mem_pair: tuple[MemoryLink, MemoryLink]) -> None:
    ocu, drone = mem_pair
    with pytest.raises(asyncio.TimeoutError):
        await ocu.recv(timeout=0.01)
    with pytest.raises(asyncio.TimeoutError):
        await asyncio.wait_for(ocu.recv(), 0.01)
    await drone.send(b"late")
    assert await ocu.recv(timeout=1) == b"late"


@pytest.mark.unit
async def test_injected_fault_surfaces_as_link_error(
    mem_pair: tuple[MemoryLink, MemoryLink],
) -> None:
    ocu, _ = mem_pair
    pending = asyncio.ensure_future(ocu.recv())
    await asyncio.sleep(0)
    ocu.inject_fault("radio unplugged")
    with pytest.raises(LinkError, match="radio unplugged"):
        await asyncio.wait_for(pending, 1)
    assert (ocu.state, ocu.usable, ocu.stats.link_errors) == (LinkState.FAILED, False, 1)
    with pytest.raises(LinkError, match="radio unplugged"):
        await ocu.send(b"x")
    with pytest.raises(LinkError):
        async for _ in ocu:
            pass


@pytest.mark.unit
async def test_full_receive_queue_drops_oldest_and_counts() -> None:
    ocu, drone = MemoryLink.pair(queue_size=3)
    async with ocu, drone:
        for i in range(5):
            await drone.send(bytes([i]))
        assert [await ocu.recv(timeout=1) for _ in range(3)] == [b"\x02", b"\x03", b"\x04"]
        assert (ocu.stats.received, ocu.stats.dropped) == (5, 2)


@pytest.mark.unit
async def test_packets_sent_before_the_far_end_opens_wait_for_it() -> None:
    ocu, drone = MemoryLink.pair()
    async with ocu:
        await ocu.send(b"early")
        async with drone:
            assert await drone.recv(timeout=1) == b"early"


# --- CflibLink with a fake driver ---------------------------------------------


class FakeDriver:
    """Stands in for a connected cflib CRTPDriver (same three methods)."""

    def __init__(self) -> None:
        self.to_host: queue.Queue[CRTPPacket] = queue.Queue()
        self.sent: list[tuple[int, bytes]] = []
        self.send_exc: Exception | None = None
        self.send_result: bool | None = None
        self.recv_exc: Exception | None = None
        self.closed = threading.Event()

    def send_packet(self, pk: CRTPPacket) -> bool | None:
        if self.send_exc is not None:
            raise self.send_exc
        self.sent.append((pk.header, bytes(pk.data)))
        return self.send_result

    def receive_packet(self, wait: float = 0) -> CRTPPacket | None:
        if self.recv_exc is not None:
            raise self.recv_exc
        try:
            return self.to_host.get(timeout=wait)
        except queue.Empty:
            return None

    def close(self) -> None:
        self.closed.set()

    def inject(self, port: int, channel: int, payload: bytes) -> None:
        pk = CRTPPacket()
        pk.set_header(port, channel)
        pk.data = payload
        self.to_host.put(pk)


class FakeFactory:
    def __init__(self, driver: FakeDriver) -> None:
        self.driver = driver
        self.error_callback: Callable[[str], None] | None = None
        self.calls = 0

    def __call__(
        self, uri: str, stats_cb: Callable[[Any], None] | None, error_cb: Callable[[str], None]
    ) -> FakeDriver:
        self.calls += 1
        self.error_callback = error_cb
        return self.driver


@pytest.fixture
async def fake_link() -> AsyncIterator[tuple[CflibLink, FakeDriver, FakeFactory]]:
    driver = FakeDriver()
    factory = FakeFactory(driver)
    link = CflibLink("radio://0/80/2M/E7E7E7E7E7", driver_factory=factory, poll_interval_s=0.01)
    async with link:
        yield link, driver, factory


@pytest.mark.unit
@pytest.mark.timeout(30)
async def test_cflib_link_sends_app_channel_packets_in_order(
    fake_link: tuple[CflibLink, FakeDriver, FakeFactory],
) -> None:
    link, driver, _ = fake_link
    for i in range(10):
        await link.send(bytes([i, i]))
    # Radio URIs get no announce packet: the Crazyradio driver polls by itself.
    assert driver.sent == [(0xDE, bytes([i, i])) for i in range(10)]
    assert link.stats.sent == 10


@pytest.mark.unit
@pytest.mark.timeout(30)
async def test_cflib_link_delivers_only_app_channel_packets(
    fake_link: tuple[CflibLink, FakeDriver, FakeFactory],
) -> None:
    link, driver, _ = fake_link
    driver.inject(0x00, 0, b"console text")
    driver.inject(APP_PORT, 1, b"platform, not app")
    driver.inject(0x0F, 3, b"")  # null ack: not even counted
    driver.inject(APP_PORT, APP_CHANNEL, bytes(31))  # over the MTU
    driver.inject(APP_PORT, APP_CHANNEL, b"ok")
    assert await link.recv(timeout=RX_TIMEOUT_S) == b"ok"
    assert (link.stats.received, link.stats.ignored, link.stats.malformed) == (1, 2, 1)


@pytest.mark.unit
@pytest.mark.timeout(30)
async def test_driver_raising_on_send_gives_link_error(
    fake_link: tuple[CflibLink, FakeDriver, FakeFactory],
) -> None:
    link, driver, _ = fake_link
    driver.send_exc = OSError("USB device unplugged")
    with pytest.raises(LinkError, match="USB device unplugged"):
        await link.send(b"cmd")
    assert (link.stats.send_errors, link.stats.sent) == (1, 0)
    assert (link.state, link.usable) == (LinkState.FAILED, False)
    assert isinstance(link.error, LinkError)
    # Later sends fail fast, without touching the dead driver again.
    driver.send_exc = None
    with pytest.raises(LinkError):
        await link.send(b"cmd")
    assert driver.sent == []
    with pytest.raises(LinkError):
        await link.recv(timeout=1)


@pytest.mark.unit
@pytest.mark.timeout(30)
async def test_driver_refusing_a_packet_gives_link_error(
    fake_link: tuple[CflibLink, FakeDriver, FakeFactory],
) -> None:
    link, driver, _ = fake_link
    driver.send_result = False  # what cflib's RadioDriver returns after 2 s of a full queue
    with pytest.raises(LinkError, match="could not queue"):
        await link.send(b"cmd")
    assert link.stats.send_errors == 1


@pytest.mark.unit
@pytest.mark.timeout(30)
async def test_error_callback_inside_send_gives_link_error() -> None:
    # cflib's UdpDriver does not raise on a failed send: it calls the link
    # error callback from inside send_packet.
    driver = FakeDriver()
    factory = FakeFactory(driver)

    def failing_send(pk: CRTPPacket) -> None:
        assert factory.error_callback is not None
        factory.error_callback("UdpDriver: Could not send packet to Crazyflie\nException: boom")

    driver.send_packet = failing_send  # type: ignore[method-assign]
    async with CflibLink("udp://fake:1", driver_factory=factory, announce=False) as link:
        with pytest.raises(LinkError, match="Could not send packet"):
            await link.send(b"x")
        await asyncio.sleep(0.01)
        assert (link.stats.send_errors, link.stats.link_errors) == (1, 1)
        assert not link.usable


@pytest.mark.unit
@pytest.mark.timeout(30)
async def test_error_callback_from_cflib_thread_fails_next_recv(
    fake_link: tuple[CflibLink, FakeDriver, FakeFactory],
) -> None:
    link, _, factory = fake_link
    pending = asyncio.ensure_future(link.recv())
    await asyncio.sleep(0.01)
    assert factory.error_callback is not None
    # cflib calls back from its own driver thread, with a traceback attached.
    t = threading.Thread(
        target=factory.error_callback,
        args=("Too many packets lost\n\nTraceback (most recent call last): ...",),
    )
    t.start()
    t.join()
    with pytest.raises(LinkError, match="Too many packets lost") as info:
        await asyncio.wait_for(pending, RX_TIMEOUT_S)
    assert "Traceback" not in str(info.value)
    assert (link.stats.link_errors, link.state) == (1, LinkState.FAILED)
    # Repeated callbacks (cflib's UDP reader keeps calling) change nothing.
    factory.error_callback("again")
    await asyncio.sleep(0.01)
    assert link.stats.link_errors == 1
    with pytest.raises(LinkError, match="Too many packets lost"):
        await link.recv(timeout=1)


@pytest.mark.unit
@pytest.mark.timeout(30)
async def test_driver_raising_on_receive_fails_the_link(
    fake_link: tuple[CflibLink, FakeDriver, FakeFactory],
) -> None:
    link, driver, _ = fake_link
    driver.recv_exc = OSError("pipe error")
    with pytest.raises(LinkError, match="pipe error"):
        await link.recv(timeout=RX_TIMEOUT_S)


@pytest.mark.unit
@pytest.mark.timeout(30)
async def test_close_stops_reader_and_closes_driver() -> None:
    driver = FakeDriver()
    link = CflibLink("radio://0", driver_factory=FakeFactory(driver), poll_interval_s=0.01)
    await link.open()
    reader = link._reader
    assert reader is not None and reader.is_alive()
    await link.close()
    await link.close()
    assert driver.closed.is_set()
    assert not reader.is_alive()
    with pytest.raises(LinkClosed):
        await link.send(b"x")


@pytest.mark.unit
@pytest.mark.timeout(30)
async def test_failed_connect_raises_link_error_and_cleans_up() -> None:
    def factory(uri: str, stats_cb: object, error_cb: object) -> FakeDriver:
        raise LinkError("Cannot find a Crazyradio Dongle")

    link = CflibLink("radio://0/80/2M", driver_factory=factory)
    with pytest.raises(LinkError, match="Crazyradio"):
        await link.open()
    assert link.state is LinkState.CLOSED
    assert isinstance(link.error, LinkError)
    with pytest.raises(RuntimeError):
        await link.open()  # links are single-use


@pytest.mark.unit
@pytest.mark.timeout(30)
async def test_cancelled_open_still_closes_the_driver() -> None:
    driver = FakeDriver()
    release = threading.Event()

    def slow_factory(uri: str, stats_cb: object, error_cb: object) -> FakeDriver:
        release.wait(5)  # a Crazyradio connect that takes its time
        return driver

    link = CflibLink("radio://0", driver_factory=slow_factory)
    opening = asyncio.ensure_future(link.open())
    await asyncio.sleep(0.05)
    opening.cancel()
    release.set()
    with pytest.raises(asyncio.CancelledError):
        await opening
    await link.close()
    assert driver.closed.is_set()
    assert link.state is LinkState.CLOSED


@pytest.mark.unit
@pytest.mark.timeout(30)
async def test_unknown_uri_gives_link_error_from_cflib() -> None:
    with pytest.raises(LinkError, match="no cflib driver"):
        await CflibLink("bogus://nowhere").open()


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_radio_uri_without_dongle_gives_link_error() -> None:
    import cflib.drivers.crazyradio as crazyradio

    try:
        dongles = crazyradio.get_serials()
    except Exception:  # no USB backend at all: still "no dongle"
        dongles = ()
    if dongles:
        pytest.skip("a Crazyradio is plugged in; this test wants none")
    with pytest.raises(LinkError, match="cannot open radio://"):
        await CflibLink("radio://0/80/2M/E7E7E7E7E7").open()


# --- CrtpUdpPeer ---------------------------------------------------------------


def _udp_client(addr: tuple[str, int]) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(RX_TIMEOUT_S)
    s.connect(addr)
    return s


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_peer_answers_null_probe_like_cflib_scan_expects() -> None:
    async with CrtpUdpPeer() as peer:
        s = _udp_client(peer.address)
        try:
            s.send(NULL_PACKET)
            reply = await asyncio.get_running_loop().run_in_executor(None, s.recv, 64)
        finally:
            s.close()
        assert reply == NULL_PACKET
        assert peer.stats.probes_answered == 1


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_peer_counts_garbage_and_keeps_going() -> None:
    async with CrtpUdpPeer() as peer:
        s = _udp_client(peer.address)
        try:
            s.send(b"")
            s.send(b"\xde" + bytes(40))
            s.send(app_datagram(b"after garbage"))
            assert await asyncio.wait_for(peer.recv(), RX_TIMEOUT_S) == b"after garbage"
            # Only the valid datagram counts as the client speaking.
            assert peer.client == s.getsockname()
        finally:
            s.close()
        assert (peer.stats.malformed, peer.stats.app_received) == (2, 1)
        assert list(peer.datagrams_in) == [b"", b"\xde" + bytes(40), app_datagram(b"after garbage")]


async def _drain(s: socket.socket) -> list[bytes]:
    """Every datagram waiting on a client socket."""
    await asyncio.sleep(0.1)
    s.setblocking(False)
    got = []
    try:
        while True:
            got.append(s.recv(64))
    except BlockingIOError:
        return got
    finally:
        s.settimeout(RX_TIMEOUT_S)


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_peer_talks_to_its_client_only_while_another_sender_floods() -> None:
    # Like a Crazyradio link, one-to-one: a second sender on the UDP port
    # neither steers the drone nor takes the OCU's telemetry away.
    async with CrtpUdpPeer() as peer:
        ocu, stray = _udp_client(peer.address), _udp_client(peer.address)
        ocu_address = ocu.getsockname()
        try:
            ocu.send(app_datagram(b"master"))
            assert await asyncio.wait_for(peer.recv(), RX_TIMEOUT_S) == b"master"
            for i in range(200):
                stray.send(app_datagram(b"stray %d" % i))
            for i in range(20):
                assert peer.send(b"pose %d" % i)
            to_ocu, to_stray = await _drain(ocu), await _drain(stray)
        finally:
            ocu.close()
            stray.close()
        assert to_ocu == [app_datagram(b"pose %d" % i) for i in range(20)]
        assert to_stray == []
        assert peer.stats.foreign == 200 and peer.stats.app_received == 1
        assert peer.client == ocu_address


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_a_new_client_takes_over_once_the_old_one_fell_silent() -> None:
    async with CrtpUdpPeer(takeover_s=0.3) as peer:
        old, new = _udp_client(peer.address), _udp_client(peer.address)
        try:
            old.send(app_datagram(b"old"))
            await asyncio.wait_for(peer.recv(), RX_TIMEOUT_S)
            new.send(app_datagram(b"too early"))
            await asyncio.sleep(0.4)
            new.send(app_datagram(b"new"))
            assert await asyncio.wait_for(peer.recv(), RX_TIMEOUT_S) == b"new"
            assert peer.send(b"to the new one")
            assert await _drain(new) == [app_datagram(b"to the new one")]
        finally:
            old.close()
            new.close()
        assert peer.stats.takeovers == 1 and peer.stats.foreign == 1


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_peer_cannot_send_before_a_client_speaks() -> None:
    async with CrtpUdpPeer() as peer:
        assert peer.send(b"hello?") is False
        assert peer.stats.no_client == 1


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_peer_downlink_loss_is_seeded() -> None:
    async def survivors(seed: int) -> list[bool]:
        async with CrtpUdpPeer(downlink=Impairment(loss=0.5, seed=seed)) as peer:
            s = _udp_client(peer.address)
            s.send(NULL_PACKET)
            await asyncio.get_running_loop().run_in_executor(None, s.recv, 64)
            s.close()
            return [peer.send(bytes([i])) for i in range(50)]

    assert await survivors(3) == await survivors(3)
    assert 10 < sum(await survivors(3)) < 40


# --- CflibLink through cflib's real udp:// driver --------------------------------


@pytest.fixture
async def udp_pair() -> AsyncIterator[tuple[CflibLink, CrtpUdpPeer]]:
    async with CrtpUdpPeer() as peer:
        link = CflibLink(peer.uri)
        async with link:
            # The announce packet teaches the peer where we are.
            await _until(lambda: peer.client is not None)
            yield link, peer


async def _until(cond: Callable[[], bool], timeout: float = RX_TIMEOUT_S) -> None:
    async def poll() -> None:
        while not cond():
            await asyncio.sleep(0.005)

    await asyncio.wait_for(poll(), timeout)


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_cflib_udp_link_exchanges_app_packets_both_ways_without_toc_traffic(
    udp_pair: tuple[CflibLink, CrtpUdpPeer],
) -> None:
    link, peer = udp_pair
    up = [b"\x01", b"cmd:forward", bytes(range(30)), b"\x00\xff" * 15, b"last"]
    down = [b"\x10", b"state:hover", bytes(range(30, 0, -1)), b"\xde\xad\xbe\xef"]

    for p in up:
        await link.send(p)
    got_up = [await asyncio.wait_for(peer.recv(), RX_TIMEOUT_S) for _ in up]
    for p in down:
        assert peer.send(p)
    got_down = [await link.recv(timeout=RX_TIMEOUT_S) for _ in down]

    assert got_up == up
    assert got_down == down
    assert (link.stats.sent, link.stats.received) == (len(up), len(down))
    assert (link.stats.ignored, link.stats.malformed, link.stats.dropped) == (0, 0, 0)
    # Everything that reached the simulated drone, byte for byte: our one null
    # announce packet (cflib's udp driver itself sends nothing on connect), then
    # the app-channel packets. No platform-info or log/param TOC requests.
    assert list(peer.datagrams_in) == [NULL_PACKET] + [app_datagram(p) for p in up]
    assert peer.stats.probes_answered == 1  # the peer's null reply, which the link ignores


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_cflib_udp_link_ignores_other_ports_and_survives_garbage(
    udp_pair: tuple[CflibLink, CrtpUdpPeer],
) -> None:
    link, peer = udp_pair
    assert peer.send_crtp(0x00, 0, b"console: hello")  # console
    assert peer.send_crtp(0x05, 1, b"\x01\x02\x03")  # a log block
    assert peer.send_crtp(APP_PORT, 0, b"platform cmd")  # same port, other channel
    assert peer.send_raw(b"")  # cflib's driver drops this one without a trace
    assert peer.send_raw(b"\xde" + bytes(range(40)))  # app channel but over the MTU
    assert peer.send_raw(b"\x2a\x00garbage\xff")  # port 2 (param): ignored
    assert peer.send(b"still here")

    assert await link.recv(timeout=RX_TIMEOUT_S) == b"still here"
    assert link.usable
    assert (link.stats.ignored, link.stats.malformed, link.stats.received) == (4, 1, 1)

    await link.send(b"and back")
    assert await asyncio.wait_for(peer.recv(), RX_TIMEOUT_S) == b"and back"


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_cflib_udp_link_fails_when_the_simulator_goes_away() -> None:
    peer = CrtpUdpPeer()
    await peer.start()
    async with CflibLink(peer.uri) as link:
        await _until(lambda: peer.client is not None)
        peer.close()
        await peer.wait_closed()  # else our packet may still reach the open socket
        # UDP send itself succeeds; the kernel's ICMP "port unreachable"
        # reaches cflib's reader thread, which reports it as a link error.
        # The error may even arrive while send() is still checking for one,
        # so either call may be the one to raise.
        with pytest.raises(LinkError, match="refused"):
            await link.send(b"anyone?")
            await link.recv(timeout=RX_TIMEOUT_S)
        assert not link.usable
        assert link.stats.link_errors == 1
