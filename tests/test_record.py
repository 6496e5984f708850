"""`nanonav record`: a wall-clock limit, an unreachable deck reported, the COCO
file kept current and whole, SIGTERM handled like Ctrl-C, bad JPEGs skipped."""

from __future__ import annotations

import asyncio
import json
import logging
import os
import signal
import socket
import sys
import time
from collections.abc import AsyncIterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from ocu.cpx import FrameFormat, encode_frame
from ocu.deck import FrameStreamer
from ocu.train.record import NoFrames, _record, cli, get_args_parser, record_frames

W, H = 324, 244


class _Frame:
    def __init__(self, k: int) -> None:
        self.seq = k

    def to_gray(self) -> np.ndarray:
        return np.full((H, W), self.seq, dtype=np.uint8)


def _images(out: Path) -> list[dict]:
    return json.loads((out / "annotations.json").read_text())["images"]


def _free_port() -> int:
    """A loopback port where nothing listens (bound, then released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.unit
async def test_duration_is_wall_clock_even_when_frames_stop(tmp_path) -> None:
    async def one_then_silence() -> AsyncIterator[_Frame]:
        yield _Frame(0)
        await asyncio.Event().wait()  # a deck that went quiet
        yield _Frame(1)

    start = time.monotonic()
    path = await record_frames(one_then_silence(), tmp_path, max_frames=10, duration_s=0.3)
    assert time.monotonic() - start < 2.0
    assert len(json.loads(path.read_text())["images"]) == 1


@pytest.mark.unit
async def test_no_frame_at_all_is_an_error(tmp_path) -> None:
    async def silence() -> AsyncIterator[_Frame]:
        await asyncio.Event().wait()
        yield _Frame(0)

    with pytest.raises(NoFrames, match="no frame"):
        await asyncio.wait_for(
            record_frames(silence(), tmp_path, max_frames=10, first_frame_timeout_s=0.3), 5
        )
    assert _images(tmp_path) == []  # the (empty) COCO file is there all the same


@pytest.mark.unit
async def test_the_coco_file_is_current_after_every_batch(tmp_path) -> None:
    on_disk: list[int] = []

    async def frames() -> AsyncIterator[_Frame]:
        for k in range(25):
            on_disk.append(len(_images(tmp_path)))  # what a kill -9 now would leave
            yield _Frame(k)

    await record_frames(frames(), tmp_path, max_frames=25, save_every=10)
    assert on_disk[11] == 10 and on_disk[21] == 20
    assert len(_images(tmp_path)) == 25
    assert not list(tmp_path.glob("*.tmp"))


@pytest.mark.integration
@pytest.mark.timeout(30)
def test_an_unreachable_deck_is_reported_and_exits_1(tmp_path, capsys, caplog) -> None:
    caplog.set_level(logging.WARNING, "ocu.train.record")
    port = _free_port()
    start = time.monotonic()
    code = cli([str(tmp_path), "--deck", f"127.0.0.1:{port}", "--connect-timeout", "1"])
    assert code == 1 and time.monotonic() - start < 5
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no frame" in err and str(port) in err
    failed = [r for r in caplog.records if "connect failed" in r.getMessage()]
    assert failed  # one warning per failed attempt, not silence


@pytest.mark.integration
@pytest.mark.timeout(30)
async def test_a_cpx_frame_with_a_garbage_jpeg_is_skipped(tmp_path, caplog) -> None:
    def jpeg(level: int) -> bytes:
        ok, buf = cv2.imencode(".jpg", np.full((H, W), level, np.uint8))
        assert ok
        wire = buf.tobytes()
        return encode_frame([wire[:200], wire[200:-2], wire[-2:]], W, H, FrameFormat.JPEG)

    garbage = encode_frame(b"\xff\xd8 not a jpeg at all " * 50, W, H, FrameFormat.JPEG)
    async with FrameStreamer([jpeg(60), garbage, jpeg(180)], fps=30) as deck:
        host, port = deck.address
        args = get_args_parser().parse_args(
            [str(tmp_path), "--deck", f"{host}:{port}", "--frames", "2"]
        )
        path = await _record(args)
    coco = json.loads(path.read_text())
    assert len(coco["images"]) == 2 and coco["info"]["undecodable"] >= 1
    saved = [cv2.imread(str(tmp_path / "images" / i["file_name"]), 0) for i in coco["images"]]
    means = sorted(round(float(s.mean()) / 10) * 10 for s in saved)
    assert means == [60, 180]  # both good frames, the garbage one skipped
    assert any("undecodable" in r.getMessage() for r in caplog.records)


@pytest.mark.integration
@pytest.mark.timeout(60)
async def test_sigterm_finishes_the_coco_file_and_exits_143(tmp_path) -> None:
    frame = encode_frame(np.full((H, W), 90, np.uint8), W, H)
    out = tmp_path / "rec"
    async with FrameStreamer([frame], fps=60) as deck:
        host, port = deck.address
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            *("-m", "ocu.cli", "record", str(out), "--deck", f"{host}:{port}"),
            *("--frames", "100000"),
            stderr=asyncio.subprocess.PIPE,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        try:
            deadline = time.monotonic() + 30
            while len(list(out.glob("images/*.png"))) < 15:
                assert time.monotonic() < deadline, "no frames recorded"
                await asyncio.sleep(0.05)
            proc.send_signal(signal.SIGTERM)
            _, err = await asyncio.wait_for(proc.communicate(), 15)
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    assert proc.returncode == 143, err
    assert b"Traceback" not in err and b"SIGTERM" in err
    # Every saved PNG is in the file, the last batch included.
    assert len(_images(out)) == len(list(out.glob("images/*.png")))
