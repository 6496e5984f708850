"""Unit tests of the sans-I/O CPX codec (ocu.cpx)."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ocu.cpx import (
    MAX_DATA_SIZE,
    MAX_DIMENSION,
    CPXFormatError,
    CPXFunction,
    CPXLocalError,
    CPXPacket,
    CPXParser,
    CPXTarget,
    EndOfStream,
    Frame,
    FrameDecodeError,
    FrameDropped,
    FrameFormat,
    FrameReceived,
    ImageHeader,
    PacketReceived,
    encode_frame,
    encode_image_header,
    encode_packet,
    max_jpeg_size,
)
from ocu.cpx import DropReason as Drop

pytestmark = pytest.mark.unit

STOCK_HEADER_HEX = "0D 00 63 05 BC 44 01 F4 00 01 00 D0 34 01 00"


def pixels(width: int, height: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width), dtype=np.uint8)


def feed(parser: CPXParser, data: bytes, step: int | None = None, eof: bool = True) -> list:
    if step is None:
        parser.receive_data(data)
    else:
        for i in range(0, len(data), step):
            parser.receive_data(data[i : i + step])
    if eof:
        parser.receive_eof()
    return list(parser.events())


def frames_of(events: list) -> list[Frame]:
    return [e.frame for e in events if isinstance(e, FrameReceived)]


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        self.t += 1.0
        return self.t


# --------------------------------------------------------------------------- packets


def test_stock_image_header_packet_bytes() -> None:
    wire = encode_image_header(324, 244, FrameFormat.RAW, 79056)
    assert wire == bytes.fromhex(STOCK_HEADER_HEX)
    header = ImageHeader.parse(wire[4:])
    assert header == ImageHeader(324, 244, 1, FrameFormat.RAW, 79056)


@pytest.mark.parametrize(
    ("hexstr", "packet"),
    [
        (
            STOCK_HEADER_HEX,
            CPXPacket(
                CPXTarget.WIFI_HOST,
                CPXTarget.GAP8,
                CPXFunction.APP,
                bytes.fromhex("BC 44 01 F4 00 01 00 D0 34 01 00"),
            ),
        ),
        # Zero-data packet: length counts only the routing header.
        ("02 00 63 05", CPXPacket(CPXTarget.WIFI_HOST, CPXTarget.GAP8, CPXFunction.APP)),
        # STM32 -> host CRTP, lastPacket clear: dest 3 | src 1 << 3 = 0x0B.
        (
            "05 00 0B 03 AA BB CC",
            CPXPacket(
                CPXTarget.WIFI_HOST,
                CPXTarget.STM32,
                CPXFunction.CRTP,
                b"\xaa\xbb\xcc",
                last_packet=False,
            ),
        ),
        # Host -> ESP32 WIFI_CTRL with lastPacket: 0x40 | 3 << 3 | 2 = 0x5A.
        (
            "03 00 5A 04 01",
            CPXPacket(CPXTarget.ESP32, CPXTarget.WIFI_HOST, CPXFunction.WIFI_CTRL, b"\x01"),
        ),
    ],
)
def test_packet_round_trips_hex(hexstr: str, packet: CPXPacket) -> None:
    wire = bytes.fromhex(hexstr)
    assert packet.serialize() == wire
    assert CPXPacket.parse(wire) == packet


def test_full_chunk_starts_fe_03_63_05() -> None:
    wire = encode_packet(CPXTarget.WIFI_HOST, CPXTarget.GAP8, CPXFunction.APP, bytes(1020))
    assert wire[:4] == bytes.fromhex("FE 03 63 05")
    assert len(wire) == 1024


@pytest.mark.parametrize(
    "hexstr",
    [
        "",  # nothing
        "01 00 63",  # length 1 < routing header
        "FF 03 63 05",  # length 1023 > MTU
        "04 00 63 05 00",  # length says 4, 3 bytes follow
        "02 00 E3 05",  # reserved bit set
        "02 00 60 05",  # destination 0
        "02 00 63 06",  # function 6 unknown
        "02 00 63 45",  # version 1
    ],
)
def test_packet_parse_rejects_bad_wire(hexstr: str) -> None:
    with pytest.raises(CPXFormatError):
        CPXPacket.parse(bytes.fromhex(hexstr))


def test_encoding_more_than_mtu_is_a_local_error() -> None:
    with pytest.raises(CPXLocalError):
        encode_packet(CPXTarget.WIFI_HOST, CPXTarget.GAP8, CPXFunction.APP, bytes(1021))
    with pytest.raises(CPXLocalError):
        encode_frame(bytes(10), 3, 3)  # RAW size must be exactly w*h*depth


# --------------------------------------------------------------------------- frames


def test_stock_raw_frame_is_header_77_full_chunks_and_516() -> None:
    px = pixels(324, 244, 1)
    wire = encode_frame(px, 324, 244, FrameFormat.RAW)
    assert wire[:15] == bytes.fromhex(STOCK_HEADER_HEX)
    offsets, pos = [], 15
    while pos < len(wire):
        length = struct.unpack_from("<H", wire, pos)[0]
        assert wire[pos + 2 : pos + 4] == b"\x63\x05"
        offsets.append(length - 2)
        pos += 2 + length
    assert pos == len(wire)
    assert offsets == [1020] * 77 + [516]

    frames = frames_of(feed(CPXParser(), wire))
    assert len(frames) == 1
    f = frames[0]
    assert (f.width, f.height, f.depth, f.fmt, f.seq) == (324, 244, 1, FrameFormat.RAW, 0)
    assert f.data == px.tobytes()
    assert np.array_equal(f.to_gray(), px)


def test_stock_raw_frame_refed_one_byte_at_a_time() -> None:
    px = pixels(324, 244, 2)
    wire = encode_frame(px, 324, 244) + encode_frame(px[::-1].copy(), 324, 244)
    whole = frames_of(feed(CPXParser(), wire))
    bytewise_parser = CPXParser()
    bytewise = frames_of(feed(bytewise_parser, wire, step=1))
    assert [f.data for f in bytewise] == [f.data for f in whole]
    assert len(bytewise) == 2
    assert bytewise_parser.stats.garbage_bytes == 0
    assert bytewise_parser.stats.resyncs == 0


def test_frame_held_until_next_packet_confirms_it() -> None:
    px = pixels(40, 30, 3)
    wire = encode_frame(px, 40, 30)
    parser = CPXParser()
    parser.receive_data(wire)
    assert frames_of(list(parser.events())) == []
    parser.receive_data(wire[:4])  # the next header's length and routing
    assert len(frames_of(list(parser.events()))) == 1


def test_unconfirmed_mode_releases_at_once() -> None:
    wire = encode_frame(pixels(40, 30, 4), 40, 30)
    parser = CPXParser(confirm_frames=False)
    parser.receive_data(wire)
    assert len(frames_of(list(parser.events()))) == 1


def test_width_and_height_come_from_the_header() -> None:
    px = pixels(160, 120, 5)
    (f,) = frames_of(feed(CPXParser(), encode_frame(px, 160, 120)))
    assert (f.width, f.height) == (160, 120)
    assert f.to_gray().shape == (120, 160)
    assert np.array_equal(f.to_gray(), px)


def test_arrival_and_first_byte_time_use_injected_clock() -> None:
    clock = FakeClock()
    parser = CPXParser(clock=clock, confirm_frames=False)
    wire = encode_frame(pixels(40, 30, 6), 40, 30)
    parser.receive_data(wire[:10])  # t=101: header starts
    parser.receive_data(wire[10:])  # t=102: last byte
    (f,) = frames_of(list(parser.events()))
    assert f.first_byte_time == 101.0
    assert f.arrival == 102.0


def test_seq_counts_headers_so_drops_leave_gaps() -> None:
    a, b, c = (encode_frame(pixels(40, 30, s), 40, 30) for s in (7, 8, 9))
    # Cut b short: its header arrives, a chunk goes missing, then c's header.
    b_cut = b[: 15 + 1024]
    events = feed(CPXParser(), a + b_cut + c)
    frames = frames_of(events)
    assert [f.seq for f in frames] == [0, 2]
    assert FrameDropped(1, Drop.CORRUPT) in events


def test_jpeg_frame_decodes_and_segments_are_separate_packets() -> None:
    img = cv2.GaussianBlur(pixels(324, 244, 10), (9, 9), 3)
    ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    jpeg = enc.tobytes()
    head, body, foot = jpeg[:300], jpeg[300:-2], jpeg[-2:]
    wire = encode_frame([head, body, foot], 324, 244, FrameFormat.JPEG)
    header = ImageHeader.parse(wire[4:15])
    assert header is not None and header.size == len(jpeg) and header.fmt is FrameFormat.JPEG
    assert wire[15:19] == struct.pack("<H", 302) + b"\x63\x05"  # the JPEG header packet
    assert wire[-6:] == bytes.fromhex("04 00 63 05") + foot  # the footer packet
    (f,) = frames_of(feed(CPXParser(), wire, step=7))
    assert f.data == jpeg
    gray = f.to_gray()
    assert gray.shape == (244, 324)
    assert np.abs(gray.astype(int) - img).mean() < 3
    assert f.to_bgr().shape == (244, 324, 3)


def test_bad_jpeg_raises_frame_decode_error() -> None:
    (f,) = frames_of(feed(CPXParser(), encode_frame(b"not a jpeg", 40, 30, FrameFormat.JPEG)))
    with pytest.raises(FrameDecodeError):
        f.to_gray()


def test_bayer_frames_are_demosaiced() -> None:
    px = pixels(64, 48, 11)
    (f,) = frames_of(feed(CPXParser(bayer=True), encode_frame(px, 64, 48)))
    assert f.bayer
    bgr = f.to_bgr()
    assert bgr.shape == (48, 64, 3)
    assert np.array_equal(bgr, cv2.cvtColor(px, cv2.COLOR_BayerBG2BGR))
    assert f.to_gray().shape == (48, 64)
    assert np.array_equal(f.to_gray(), cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))


def test_mono_frame_to_bgr_replicates() -> None:
    px = pixels(16, 8, 12)
    (f,) = frames_of(feed(CPXParser(), encode_frame(px, 16, 8)))
    assert np.array_equal(f.to_bgr()[:, :, 1], px)


# --------------------------------------------------------------------------- robustness


@pytest.mark.parametrize("skip", [1, 2, 3, 4, 5, 14, 15, 16, 500, 1039, 1040, 50000])
def test_joining_mid_frame_recovers_on_next_header(skip: int) -> None:
    a, b = pixels(324, 244, 13), pixels(324, 244, 14)
    wire = encode_frame(a, 324, 244) + encode_frame(b, 324, 244)
    for step in (None, 1460):
        frames = frames_of(feed(CPXParser(), wire[skip:], step=step))
        assert [f.data for f in frames] == [b.tobytes()]


def test_non_image_packets_pass_through_without_breaking_a_frame() -> None:
    px = pixels(40, 30, 15)
    wire = encode_frame(px, 40, 30)
    crtp = encode_packet(CPXTarget.WIFI_HOST, CPXTarget.STM32, CPXFunction.CRTP, b"\x30\x01")
    mixed = wire[:15] + crtp + wire[15:]
    events = feed(CPXParser(), mixed)
    assert [type(e) for e in events] == [PacketReceived, FrameReceived, EndOfStream]
    assert events[0].packet.function is CPXFunction.CRTP
    assert events[1].frame.data == px.tobytes()

    strict = CPXParser(foreign_aborts_frame=True)
    events = feed(strict, mixed)
    assert frames_of(events) == []
    assert strict.stats.frames_dropped_corrupt == 1


def test_chunk_overflowing_size_aborts_frame() -> None:
    # Header says 1200 bytes, then a full 1020 chunk and another full 1020 chunk.
    header = encode_image_header(40, 30, FrameFormat.RAW, 1200)
    chunk = encode_packet(CPXTarget.WIFI_HOST, CPXTarget.GAP8, CPXFunction.APP, bytes(1020))
    good = encode_frame(pixels(40, 30, 16), 40, 30)
    parser = CPXParser()
    frames = frames_of(feed(parser, header + chunk + chunk + good))
    assert len(frames) == 1 and frames[0].seq == 1
    assert parser.stats.frames_dropped_corrupt == 1


def test_disconnect_mid_frame_drops_it_as_truncated() -> None:
    wire = encode_frame(pixels(40, 30, 17), 40, 30)
    parser = CPXParser()
    events = feed(parser, wire[:-10])
    assert FrameDropped(0, Drop.TRUNCATED) in events
    assert events[-1] == EndOfStream()
    assert parser.stats.frames_dropped_truncated == 1


@pytest.mark.parametrize("confirm", [True, False])
@pytest.mark.parametrize("trailing", [b"\x07", b"\x00\x00", b"\xff" * 3, b"\x00\x63\x05\xbc"])
def test_garbage_then_eof_after_a_complete_frame_keeps_it(confirm: bool, trailing: bytes) -> None:
    px = pixels(40, 30, 18)
    parser = CPXParser(confirm_frames=confirm)
    assert [f.data for f in frames_of(feed(parser, encode_frame(px, 40, 30) + trailing))] == [
        px.tobytes()
    ]
    assert parser.stats.frames_dropped_corrupt == 0


@pytest.mark.parametrize("confirm", [True, False])
def test_last_chunk_cut_before_an_eof_inside_the_next_header_is_dropped(confirm: bool) -> None:
    # The last chunk lost 6 bytes and swallowed the next header's first 6; the stream
    # ends 2 bytes later: 5 bytes of header evidence are inside the frame.
    wire = encode_frame(pixels(40, 30, 18), 40, 30)
    nxt = encode_frame(pixels(40, 30, 19), 40, 30)
    parser = CPXParser(confirm_frames=confirm)
    assert frames_of(feed(parser, wire[:-6] + nxt[:8])) == []
    assert parser.stats.frames_dropped_corrupt == 1


def test_receive_data_after_eof_is_a_local_error() -> None:
    parser = CPXParser()
    parser.receive_eof()
    with pytest.raises(CPXLocalError):
        parser.receive_data(b"\x00")


def _raw_header(width: int, height: int, depth: int, fmt: int, size: int, magic=0xBC) -> bytes:
    data = struct.pack("<BHHBBI", magic, width, height, depth, fmt, size)
    return encode_packet(CPXTarget.WIFI_HOST, CPXTarget.GAP8, CPXFunction.APP, data)


@pytest.mark.parametrize(
    "bad",
    [
        _raw_header(40, 30, 1, 0, 1200, magic=0xBD),  # wrong magic
        _raw_header(0, 30, 1, 0, 0),  # zero width
        _raw_header(40, MAX_DIMENSION + 1, 1, 0, 40 * (MAX_DIMENSION + 1)),  # too tall
        _raw_header(40, 30, 0, 0, 0),  # zero depth
        _raw_header(40, 30, 5, 0, 6000),  # depth 5
        _raw_header(40, 30, 1, 2, 1200),  # unknown type
        _raw_header(40, 30, 1, 0, 1201),  # RAW size must be exact
        _raw_header(40, 30, 1, 1, 0),  # empty JPEG
        _raw_header(40, 30, 1, 1, max_jpeg_size(40, 30, 1) + 1),  # huge JPEG
        _raw_header(40, 30, 1, 0, 0xFFFFFFFF),  # huge size
    ],
)
def test_invalid_image_headers_are_counted_and_skipped(bad: bytes) -> None:
    px = pixels(40, 30, 19)
    parser = CPXParser()
    frames = frames_of(feed(parser, bad + encode_frame(px, 40, 30)))
    assert [f.data for f in frames] == [px.tobytes()]


@pytest.mark.parametrize(
    "garbage",
    [
        b"\x00\x00\x00\x00",  # zero length
        b"\x01\x00\x63\x05",  # length below routing header
        b"\xff\xff\x63\x05" + bytes(100),  # huge length
        b"\xfe\x03\x63",  # truncated header
        b"\x0d\x00\x63\x05\xbc\x44\x01",  # truncated image header
        bytes(range(256)) * 8,
    ],
)
def test_garbage_between_frames_resyncs_on_next_header(garbage: bytes) -> None:
    a, b, c = (pixels(40, 30, s) for s in (20, 21, 22))
    wire = encode_frame(a, 40, 30) + garbage + encode_frame(b, 40, 30) + encode_frame(c, 40, 30)
    for step in (None, 1):
        parser = CPXParser()
        datas = [f.data for f in frames_of(feed(parser, wire, step=step))]
        # a may be dropped (its end cannot be confirmed), b and c must arrive.
        assert datas[-2:] == [b.tobytes(), c.tobytes()]
        assert set(datas) <= {a.tobytes(), b.tobytes(), c.tobytes()}
        assert parser.stats.resyncs >= 1


def test_resync_also_locks_onto_a_chain_of_plain_packets() -> None:
    crtp = [
        encode_packet(CPXTarget.WIFI_HOST, CPXTarget.STM32, CPXFunction.CRTP, bytes([i]) * 9)
        for i in range(6)
    ]
    parser = CPXParser()
    events = feed(parser, b"\xff\xff\xff" + b"".join(crtp))
    got = [e.packet.data for e in events if isinstance(e, PacketReceived)]
    assert got == [bytes([i]) * 9 for i in range(6)]
    assert parser.stats.garbage_bytes == 3


def test_buffer_stays_bounded_under_endless_garbage() -> None:
    parser = CPXParser()
    rng = np.random.default_rng(23)
    for _ in range(200):
        parser.receive_data(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
        assert parser.buffered <= 3 * (MAX_DATA_SIZE + 4)
    assert parser.stats.frames == 0
    assert parser.stats.garbage_bytes > 700_000


FRAME_W, FRAME_H = 48, 40  # 1920 B: a header, a full chunk and a partial one


@pytest.fixture(scope="module")
def stream_frames() -> list[tuple[bytes, bytes]]:
    out = []
    for s in range(5):
        px = pixels(FRAME_W, FRAME_H, 100 + s).tobytes()
        out.append((px, encode_frame(px, FRAME_W, FRAME_H)))
    return out


@settings(
    max_examples=300,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(
    insertions=st.lists(
        st.tuples(st.integers(min_value=0), st.binary(min_size=1, max_size=64)),
        min_size=1,
        max_size=3,
    ),
    step=st.sampled_from([None, 1, 7, 1460]),
)
def test_random_garbage_never_yields_a_corrupt_frame(
    stream_frames: list[tuple[bytes, bytes]],
    insertions: list[tuple[int, bytes]],
    step: int | None,
) -> None:
    wire = b"".join(w for _, w in stream_frames)
    bounds, pos = [], 0
    for _, w in stream_frames:
        # A frame is 15 header bytes, a full chunk and a partial one; its last chunk's
        # data starts 4 bytes after that chunk's own start.
        last_data = pos + 15 + (MAX_DATA_SIZE + 4) + 4
        bounds.append((pos, pos + len(w), last_data))
        pos += len(w)
    # Insert from the back so earlier offsets stay valid; remember which frame was hit.
    # Garbage exactly between two frames hits neither: both must arrive.
    hit: set[int] = set()
    # Bytes inserted inside a last chunk read exactly like an intact frame (with other
    # last bytes) followed by garbage: the one damage no check can see (CPXParser).
    unguarded = 0
    damaged = bytearray(wire)
    for offset, junk in sorted(((o % (len(wire) + 1), j) for o, j in insertions), reverse=True):
        damaged[offset:offset] = junk
        for i, (lo, hi, last_data) in enumerate(bounds):
            if lo < offset < hi:
                hit.add(i)
                unguarded += last_data <= offset
    parser = CPXParser()
    frames = frames_of(feed(parser, bytes(damaged), step=step))
    originals = {px for px, _ in stream_frames}
    corrupt = [f for f in frames if f.data not in originals]
    assert len(corrupt) <= unguarded
    got = {f.data for f in frames}
    for i in range(len(stream_frames)):
        if i not in hit:
            assert stream_frames[i][0] in got, f"intact frame {i} lost"


@settings(max_examples=200, deadline=None)
@given(data=st.binary(max_size=4096), step=st.integers(min_value=1, max_value=2048))
def test_arbitrary_bytes_never_raise(data: bytes, step: int) -> None:
    parser = CPXParser()
    feed(parser, data, step=step)
    assert parser.stats.bytes == len(data)
