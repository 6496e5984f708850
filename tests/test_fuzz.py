"""Bounded fuzzing of the peer-facing decoders: the CPX stream parser, the app-channel
codec (through the C bindings) and the onboard state machine's packet handler.

Each test runs a fixed number of hypothesis examples (no deadline, derandomised, so the
run is reproducible and its time bounded); the module prints one summary line with the
counts and the time (``pytest -s``). About 10 s on a 2-core machine.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterator

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ocu._firmware import ffi
from ocu.cpx import (
    CPXFunction,
    CPXParser,
    CPXTarget,
    EndOfStream,
    FrameDropped,
    FrameFormat,
    FrameReceived,
    ImageHeader,
    PacketReceived,
    encode_frame,
    encode_packet,
    max_jpeg_size,
)
from ocu.firmware import Pose as OnboardPose
from ocu.firmware import StateMachine
from ocu.protocol import (
    Command,
    CommandKind,
    Detection,
    ObstacleClass,
    Plan,
    Pose,
    ProtocolError,
    State,
    Waypoints,
    parse_downlink,
    parse_uplink,
    waypoint_chunks,
)

pytestmark = pytest.mark.unit

#: Examples per test: enough to reach every decoder branch, few enough for `make test`.
CPX_EXAMPLES = 250  # x 2 tests = 500 streams
CODEC_EXAMPLES = 300
SM_EXAMPLES = 300
FUZZ = settings(
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

_counts: Counter[str] = Counter()
_times: Counter[str] = Counter()
_delivered: Counter[str] = Counter()  # frames the CPX fuzz saw delivered (not vacuous)


@pytest.fixture(scope="module", autouse=True)
def _summary() -> Iterator[None]:
    t0 = time.perf_counter()
    yield
    parts = ", ".join(f"{k} {_counts[k]} in {_times[k]:.1f} s" for k in sorted(_counts))
    print(
        f"\nfuzz: {sum(_counts.values())} examples in {time.perf_counter() - t0:.1f} s "
        f"with generation ({parts}); frames delivered: {dict(_delivered)}"
    )


def _timed(name: str, fn: Callable[[], None]) -> None:
    t0 = time.perf_counter()
    try:
        fn()
    finally:
        _counts[name] += 1
        _times[name] += time.perf_counter() - t0


# --------------------------------------------------------------------------- CPX


def _base_stream() -> tuple[bytes, set[bytes]]:
    rng = np.random.default_rng(7)
    a = rng.integers(0, 256, (30, 40), dtype=np.uint8)
    b = rng.integers(0, 256, (7, 5), dtype=np.uint8)
    jpeg = bytes(rng.integers(0, 256, 700, dtype=np.uint8))  # only its framing matters
    crtp = encode_packet(CPXTarget.WIFI_HOST, CPXTarget.STM32, CPXFunction.CRTP, b"\x01\x02")
    wire = (
        encode_frame(a, 40, 30)
        + crtp
        + encode_frame([jpeg[:100], jpeg[100:-2], jpeg[-2:]], 64, 48, FrameFormat.JPEG)
        + encode_frame(b, 5, 7)
    )
    return wire, {a.tobytes(), b.tobytes(), jpeg}


BASE_WIRE, BASE_FRAMES = _base_stream()

mutations = st.lists(
    st.tuples(
        st.sampled_from(["insert", "delete", "overwrite", "flip"]),
        st.integers(min_value=0, max_value=len(BASE_WIRE)),
        st.binary(min_size=1, max_size=32),
    ),
    min_size=1,
    max_size=4,
)
chunkings = st.lists(st.integers(min_value=1, max_value=2000), min_size=1, max_size=8)


def _mutate(wire: bytes, muts: list[tuple[str, int, bytes]]) -> bytes:
    out = bytearray(wire)
    for kind, at, junk in muts:
        at %= len(out) + 1
        if kind == "insert":
            out[at:at] = junk
        elif kind == "delete":
            del out[at : at + len(junk)]
        elif kind == "overwrite":
            out[at : at + len(junk)] = junk
        elif out and at < len(out):
            out[at] ^= 1 << (junk[0] % 8)
    return bytes(out)


def _run_parser(data: bytes, sizes: list[int], confirm: bool) -> list[FrameReceived]:
    """Feed ``data`` in reads of the given sizes (cycled); check the parser's invariants
    on everything it emits; return the delivered frames."""
    parser = CPXParser(confirm_frames=confirm)
    events = []
    pos = i = 0
    while pos < len(data):
        n = sizes[i % len(sizes)]
        parser.receive_data(data[pos : pos + n])
        pos += n
        i += 1
        events += parser.events()
        # Bounded: the look-back packet, a chain of 3 being checked, an incomplete one.
        assert parser.buffered <= 4 * (1022 + 2)
    parser.receive_eof()
    events += parser.events()
    assert isinstance(events[-1], EndOfStream)
    assert sum(isinstance(e, EndOfStream) for e in events) == 1
    frames = [e for e in events if isinstance(e, FrameReceived)]
    seqs = [e.frame.seq for e in frames] + [e.seq for e in events if isinstance(e, FrameDropped)]
    assert len(seqs) == len(set(seqs))  # each header ends at most once: no duplicates
    assert parser.stats.frames == len(frames)
    assert parser.stats.bytes == len(data)
    for e in frames:
        f = e.frame
        # What is delivered is a frame its own header allows, of exactly that size.
        header = ImageHeader(f.width, f.height, f.depth, f.fmt, len(f.data))
        assert ImageHeader.parse(header.serialize()) == header
        if f.fmt == FrameFormat.RAW:
            assert len(f.data) == f.width * f.height * f.depth
        else:
            assert 1 <= len(f.data) <= max_jpeg_size(f.width, f.height, f.depth)
    for e in events:
        if isinstance(e, PacketReceived):
            assert len(e.packet.serialize()) <= 1024
    return frames


@settings(FUZZ, max_examples=CPX_EXAMPLES)
@given(data=st.binary(max_size=6000), sizes=chunkings, confirm=st.booleans())
def test_cpx_parser_on_random_bytes(data: bytes, sizes: list[int], confirm: bool) -> None:
    _timed("cpx-random", lambda: _run_parser(data, sizes, confirm))


@settings(FUZZ, max_examples=CPX_EXAMPLES)
@given(muts=mutations, sizes=chunkings, confirm=st.booleans())
def test_cpx_parser_on_mutated_streams(
    muts: list[tuple[str, int, bytes]], sizes: list[int], confirm: bool
) -> None:
    def check() -> None:
        frames = _run_parser(_mutate(BASE_WIRE, muts), sizes, confirm)
        # One mutation can damage one frame; it cannot make several corrupt ones.
        corrupt = [e for e in frames if e.frame.data not in BASE_FRAMES]
        _delivered["mutated"] += len(frames)
        assert len(corrupt) <= len(muts)

    _timed("cpx-mutated", check)


# --------------------------------------------------------------------------- app channel

UPLINK_SAMPLES = [
    Command(7, CommandKind.TAKEOFF, 1.0).serialize(),
    Command(8, CommandKind.STOP).serialize(),
    Detection(3, 120, ObstacleClass.CUBE, 0.9, 10.0, 20.0, 80.0, 90.0, 324, 244).serialize(),
    Detection.none(4, 125, 324, 244).serialize(),
    *(w.serialize() for w in waypoint_chunks(5, [(float(i), 0.5 * i) for i in range(9)])),
]


def _downlink_samples() -> list[bytes]:
    sm = StateMachine()
    sm.step(100, OnboardPose(0.1, 0.2, 0.3, 4.0))
    return [sm.state_packet(100), sm.plan_packet(100), *sm.downlink(100)]


DOWNLINK_SAMPLES = _downlink_samples()
ALL_SAMPLES = UPLINK_SAMPLES + DOWNLINK_SAMPLES

packets = st.one_of(
    st.binary(max_size=80),
    st.tuples(st.sampled_from(ALL_SAMPLES), mutations).map(lambda t: _mutate(t[0], t[1])),
)

DECODERS: list[tuple[Callable[[bytes], object], tuple[type, ...]]] = [
    (parse_uplink, (Command, Detection, Waypoints)),
    (parse_downlink, (State, Pose, Plan)),
    *((cls.parse, (cls,)) for cls in (Command, Detection, Waypoints, State, Pose, Plan)),
]


@settings(FUZZ, max_examples=CODEC_EXAMPLES)
@given(data=packets)
def test_app_channel_decoders_raise_only_protocol_errors(data: bytes) -> None:
    def check() -> None:
        for decode, types in DECODERS:
            try:
                msg = decode(data)
            except ProtocolError:
                continue
            assert isinstance(msg, types)
            # What a decoder accepts, the encoder reproduces and the decoder reads back.
            again = decode(msg.serialize())  # type: ignore[attr-defined]
            assert again == msg

    _timed("app-decoders", check)


def _sm_field_span(name: str) -> tuple[int, int]:
    field = dict(ffi.typeof("sm_t").fields)[name]
    return field.offset, field.offset + ffi.sizeof(field.type)


RX_ERRORS = _sm_field_span("rx_errors")


def _without_rx_errors(snapshot: bytes) -> bytes:
    lo, hi = RX_ERRORS
    return snapshot[:lo] + snapshot[hi:]


def _primed_machine() -> StateMachine:
    """A machine with a plan loaded and a few steps taken, so that packets meet more
    than the power-on state."""
    sm = StateMachine()
    for now, data in enumerate(UPLINK_SAMPLES[4:], start=1):
        assert sm.handle_packet(now, data) == 0
    for now in range(10, 60, 10):
        sm.step(now, OnboardPose(0.0, 0.0, 0.0, 0.0))
    return sm


@settings(FUZZ, max_examples=SM_EXAMPLES)
@given(data=packets, now=st.integers(min_value=60, max_value=2**32 - 1))
def test_state_machine_ignores_malformed_packets(data: bytes, now: int) -> None:
    def check() -> None:
        sm = _primed_machine()
        before, errors = sm.snapshot(), sm.rx_errors
        rc = sm.handle_packet(now, data)
        assert rc in (0, -1, -2, -3, -4, -5, -6)  # NAV_OK or a NAV_ERR_* code
        if rc != 0:
            # Rejected: counted, and nothing else in the whole C state moved.
            assert sm.rx_errors == (errors + 1) & 0xFFFF
            assert _without_rx_errors(sm.snapshot()) == _without_rx_errors(before)
        else:
            assert sm.rx_errors == errors
            parse_uplink(data)  # the C machine and the Python decoder agree

    _timed("state-machine", check)
