"""Run telemetry: percentiles, the summary, JSON Lines files and their flushing."""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from ocu.telemetry import (
    EventKind,
    EventRecord,
    FrameRecord,
    PoseRecord,
    RunLog,
    RunSummary,
    SentDetection,
    format_summary,
    latency_stats,
    load_jsonl,
    percentile,
    run_folder_name,
    summarize_frames,
    summarize_run,
)

pytestmark = pytest.mark.unit


# --- percentiles ------------------------------------------------------------------------


def test_percentile_interpolates_between_ranks() -> None:
    data = [4.0, 1.0, 3.0, 2.0]  # unsorted on purpose
    assert percentile(data, 50) == 2.5
    assert percentile(data, 0) == 1.0
    assert percentile(data, 100) == 4.0
    assert percentile(data, 90) == pytest.approx(3.7)
    assert percentile([7.0], 99) == 7.0


@pytest.mark.parametrize("q", [1, 50, 90, 99, 99.9])
def test_percentile_agrees_with_numpy(q: float) -> None:
    rng = np.random.default_rng(7)
    data = rng.exponential(10.0, size=257).tolist()
    assert percentile(data, q) == pytest.approx(float(np.percentile(data, q)))


def test_percentile_refuses_no_data_and_bad_q() -> None:
    with pytest.raises(ValueError):
        percentile([], 50)
    with pytest.raises(ValueError):
        percentile([1.0], 101)


def test_latency_stats_are_in_ms() -> None:
    # 1 .. 100 ms, as seconds.
    stats = latency_stats([i / 1000 for i in range(1, 101)])
    assert stats.count == 100
    assert stats.p50_ms == pytest.approx(50.5)
    assert stats.p90_ms == pytest.approx(90.1)
    assert stats.p99_ms == pytest.approx(99.01)
    assert stats.max_ms == pytest.approx(100.0)
    assert stats.mean_ms == pytest.approx(50.5)


def test_latency_stats_of_nothing_are_empty() -> None:
    stats = latency_stats([])
    assert (stats.count, stats.p50_ms, stats.max_ms) == (0, None, None)


# --- summary ------------------------------------------------------------------------------


def make_frames() -> list[FrameRecord]:
    """Ten frames 0.1 s apart: frames 3 and 7 dropped, the rest processed with
    decode 2 ms, wait 1 ms, inference 10 ms + seq ms, send 1 ms later; capture
    known for even frames (5 ms before arrival), which also carry a box."""
    frames = []
    for seq in range(10):
        t = 100.0 + 0.1 * seq
        if seq in (3, 7):
            frames.append(
                FrameRecord(drone_id=1, seq=seq, arrival=t, decoded=t + 0.002, dropped=True)
            )
            continue
        start = t + 0.003
        done = start + 0.010 + seq / 1000
        frames.append(
            FrameRecord(
                drone_id=1,
                seq=seq,
                arrival=t,
                capture=t - 0.005 if seq % 2 == 0 else None,
                decoded=t + 0.002,
                infer_start=start,
                infer_done=done,
                sent=done + 0.001,
                detection=SentDetection(0, 0.9, 1, 2, 3, 4) if seq % 2 == 0 else None,
            )
        )
    return frames


def test_summary_counts_frames() -> None:
    s = summarize_frames(make_frames())
    assert s.frames_received == 10
    assert s.frames_processed == 8
    assert s.frames_dropped == 2
    assert s.drop_rate == pytest.approx(0.2)
    assert s.messages_sent == 8
    assert s.detections_sent == 5  # the even frames 0, 2, 4, 6, 8
    assert s.duration_s == pytest.approx(0.9)
    assert s.fps_received == pytest.approx(10.0)
    assert s.fps_processed == pytest.approx(8.0)


def test_summary_latencies() -> None:
    s = summarize_frames(make_frames())
    seqs = [0, 1, 2, 4, 5, 6, 8, 9]
    inference_ms = [10.0 + q for q in seqs]
    assert s.inference.count == 8
    assert s.inference.max_ms == pytest.approx(19.0)
    assert s.inference.p50_ms == pytest.approx(float(np.percentile(inference_ms, 50)))
    # arrival -> send = 3 ms of decode and wait + inference + 1 ms.
    assert s.arrival_to_send.p90_ms == pytest.approx(float(np.percentile(inference_ms, 90)) + 4)
    # Decode is measured on dropped frames too: it happened.
    assert s.decode.count == 10
    assert s.decode.p99_ms == pytest.approx(2.0)
    # Capture is known on the even frames 0 .. 8, 5 ms before arrival; the worst
    # is frame 8: 5 + 3 (decode, wait) + 18 (inference) + 1 (send).
    assert s.capture_to_send.count == 5
    assert s.capture_to_send.max_ms == pytest.approx(5 + 3 + 18 + 1)


def test_summary_of_no_frames_is_all_zero() -> None:
    s = summarize_frames([])
    assert (s.frames_received, s.drop_rate, s.fps_received, s.inference.count) == (0, 0.0, 0.0, 0)


def test_summary_round_trips_through_json() -> None:
    s = summarize_frames(make_frames())
    assert RunSummary.from_dict(json.loads(json.dumps(asdict(s)))) == s


def test_format_summary_shows_the_key_figures() -> None:
    text = format_summary(summarize_frames(make_frames()))
    assert "10 received" in text
    assert "8 processed" in text
    assert "2 dropped (20.0 %)" in text
    assert "5 with an obstacle" in text
    assert "10.0 frames/s" in text
    inference = next(line for line in text.splitlines() if line.startswith("inference"))
    assert inference.split() == ["inference", "8", "14.5", "18.3", "18.9", "19.0"]
    for label in ("p50", "p90", "p99", "max", "arrival->send", "capture->send", "decode"):
        assert label in text


def test_format_summary_marks_missing_latencies() -> None:
    text = format_summary(summarize_frames([FrameRecord(1, 0, arrival=1.0)]))
    capture = next(line for line in text.splitlines() if line.startswith("capture->send"))
    assert capture.split() == ["capture->send", "0", "-", "-", "-", "-"]


# --- files ------------------------------------------------------------------------------------


def test_jsonl_round_trip(tmp_path: Path) -> None:
    frames = make_frames()
    pose = PoseRecord(drone_id=1, time_ms=1234, x=0.5, y=-1.25, z=0.75, yaw_deg=90.0, arrival=3.5)
    with RunLog(tmp_path / "run", wall_clock=lambda: 1_700_000_000.0) as log:
        for f in frames:
            log.frame(f)
        log.pose(pose)
        ev = log.event(EventKind.STATE, "TAKEOFF -> NAVIGATE", drone_id=1, waypoint=2)
    folder = tmp_path / "run"
    assert [FrameRecord.from_dict(d) for d in load_jsonl(folder / "frames.jsonl")] == frames
    assert [PoseRecord(**d) for d in load_jsonl(folder / "pose.jsonl")] == [pose]
    assert [EventRecord(**d) for d in load_jsonl(folder / "events.jsonl")] == [ev]
    assert ev == EventRecord(1_700_000_000.0, "state", "TAKEOFF -> NAVIGATE", 1, {"waypoint": 2})


def test_close_writes_the_summary(tmp_path: Path) -> None:
    log = RunLog(tmp_path / "run")
    for f in make_frames():
        log.frame(f)
    summary = log.close()
    assert summary == summarize_frames(make_frames())
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert RunSummary.from_dict(on_disk) == summary
    assert summarize_run(tmp_path / "run") == summary
    assert log.close() == summary  # idempotent
    with pytest.raises(ValueError, match="closed"):
        log.frame(make_frames()[0])


def test_lines_survive_an_exception_in_the_with_block(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    # A long flush interval: only close() can have flushed these lines.
    with pytest.raises(RuntimeError, match="motor"), RunLog(folder, flush_interval_s=60) as log:
        log.frame(FrameRecord(1, 0, arrival=1.0))
        log.pose(PoseRecord(1, 10, 0.0, 0.0, 0.5, 0.0))
        log.event(EventKind.COMMAND, "takeoff")
        raise RuntimeError("motor fault")
    assert log.closed
    assert len(load_jsonl(folder / "frames.jsonl")) == 1
    assert len(load_jsonl(folder / "pose.jsonl")) == 1
    events = load_jsonl(folder / "events.jsonl")
    assert [e["message"] for e in events] == ["takeoff", events[-1]["message"]]
    assert events[-1]["kind"] == "error"
    assert "RuntimeError" in events[-1]["message"] and "motor fault" in events[-1]["message"]
    assert (folder / "summary.json").exists()


def test_buffered_lines_are_flushed_within_the_interval(tmp_path: Path) -> None:
    folder = tmp_path / "run"
    log = RunLog(folder, flush_interval_s=0.05)
    try:
        log.pose(PoseRecord(1, 10, 0.0, 0.0, 0.5, 0.0))
        # No further writes: the background flusher must move the line out.
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and not (folder / "pose.jsonl").read_text():
            time.sleep(0.01)
        assert len(load_jsonl(folder / "pose.jsonl")) == 1
    finally:
        log.close()


def test_reopening_a_folder_appends(tmp_path: Path) -> None:
    for seq in range(2):
        with RunLog(tmp_path / "run") as log:
            log.frame(FrameRecord(1, seq, arrival=float(seq)))
    assert [d["seq"] for d in load_jsonl(tmp_path / "run" / "frames.jsonl")] == [0, 1]


def test_load_jsonl_skips_a_cut_off_last_line_only(tmp_path: Path) -> None:
    path = tmp_path / "x.jsonl"
    path.write_text('{"a": 1}\n\n{"a": 2}\n{"a": ')
    assert load_jsonl(path) == [{"a": 1}, {"a": 2}]
    path.write_text('{"a": 1}\n{"a": 2}')  # complete, only the newline missing
    assert load_jsonl(path) == [{"a": 1}, {"a": 2}]
    path.write_text('{"a": 1}\n{"a": \n{"a": 3}\n')
    with pytest.raises(ValueError, match="line 2"):
        load_jsonl(path)


def test_run_folder_name_is_sortable_and_safe(tmp_path: Path) -> None:
    when = datetime(2026, 12, 13, 20, 15, 0)
    assert run_folder_name("corridor", when) == "2026-12-13T20-15-00_corridor"
    assert run_folder_name("two drones/../x", when) == "2026-12-13T20-15-00_two-drones-..-x"
    assert run_folder_name("::", when) == "2026-12-13T20-15-00_run"
    log = RunLog.create(tmp_path / "runs", "test")
    log.close()
    (folder,) = (tmp_path / "runs").iterdir()
    assert folder.name.endswith("_test")
    assert (folder / "summary.json").exists()
