"""Every valid frame of a hostile stream arrives bit-identical, once, and nothing else
does: straight into the parser in random reads and over loopback TCP to DeckClient."""

from __future__ import annotations

import logging
import random

import numpy as np
import pytest

from ocu.cpx import CPXParser, FrameReceived, encode_frame
from tests.hostile import HostileStream, feed_parser, hostile_stream, over_tcp, score

SEEDS = range(20)


@pytest.fixture(scope="module")
def streams() -> dict[int, HostileStream]:
    return {seed: hostile_stream(seed) for seed in SEEDS}


@pytest.mark.unit
@pytest.mark.parametrize("confirm", [True, False])
@pytest.mark.parametrize("seed", SEEDS)
def test_parser_delivers_every_valid_frame_of_a_hostile_stream(
    streams: dict[int, HostileStream], seed: int, confirm: bool
) -> None:
    stream = streams[seed]
    frames, stats = feed_parser(stream, confirm_frames=confirm, seed=seed)
    s = score(stream, frames)
    assert (s.lost, s.corrupt, s.duplicate) == (0, 0, 0), s
    assert stats.frames == s.delivered == len(stream.valid)
    assert stats.frames_suspect == 0


@pytest.mark.integration
@pytest.mark.timeout(120)
@pytest.mark.parametrize("confirm", [True, False])
async def test_deck_client_delivers_every_valid_frame_of_a_hostile_stream(
    streams: dict[int, HostileStream], confirm: bool, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.ERROR, logger="ocu.deck")  # damage warnings are expected
    for seed in SEEDS:
        stream = streams[seed]
        frames, stats = await over_tcp(stream, confirm_frames=confirm, seed=seed)
        s = score(stream, frames)
        assert (s.lost, s.corrupt, s.duplicate) == (0, 0, 0), (seed, s)
        assert stats.resyncs > 0  # the damage did reach the parser


@pytest.mark.unit
@pytest.mark.parametrize("confirm", [True, False])
@pytest.mark.parametrize(
    "after",
    [b"\x00\x00", b"\x00\x00\x00\x00\x00\x00", b"\xff", bytes(range(256)), b"\x02\x00\x63\x05"],
    ids=["empty-packet", "3-empty-packets", "1-byte", "256-bytes", "zero-data-packet"],
)
def test_a_frame_followed_by_garbage_or_an_empty_packet_is_delivered(
    confirm: bool, after: bytes
) -> None:
    rng = np.random.default_rng(5)
    a, b = (rng.integers(0, 256, (30, 40), dtype=np.uint8) for _ in range(2))
    wire = encode_frame(a, 40, 30) + after + encode_frame(b, 40, 30)
    for step in (None, 1, 7):
        parser = CPXParser(confirm_frames=confirm)
        for i in range(0, len(wire), step or len(wire)):
            parser.receive_data(wire[i : i + (step or len(wire))])
        parser.receive_eof()
        got = [e.frame.data for e in parser.events() if isinstance(e, FrameReceived)]
        assert got == [a.tobytes(), b.tobytes()], step


@pytest.mark.unit
@pytest.mark.parametrize("confirm", [True, False])
@pytest.mark.parametrize("lost", [1, 3, 4, 6, 14, 15, 16, 100, 515])
def test_a_last_chunk_cut_short_before_the_next_header_is_dropped(confirm: bool, lost: int) -> None:
    # The last chunk's length field still counts the lost bytes, so it swallows the
    # next frame's first bytes: the frame would be delivered with them inside.
    rng = np.random.default_rng(lost)
    a, b = (rng.integers(0, 256, (244, 324), dtype=np.uint8) for _ in range(2))
    wire = encode_frame(a, 324, 244)[:-lost] + encode_frame(b, 324, 244)
    r = random.Random(lost)
    parser = CPXParser(confirm_frames=confirm)
    pos = 0
    while pos < len(wire):
        n = r.randint(1, 3000)
        parser.receive_data(wire[pos : pos + n])
        pos += n
    parser.receive_eof()
    got = [e.frame.data for e in parser.events() if isinstance(e, FrameReceived)]
    assert got == [b.tobytes()]
    assert parser.stats.frames_dropped_corrupt == 1
