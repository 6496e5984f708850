"""``--record-frames``: the camera frames the detector saw, as JPEG files in
the run folder, bounded, for ``nanonav view`` to replay.

``frames/index.jsonl`` has one line per file: the drone, the frame's sequence
number and arrival time (the keys of its line in frames.jsonl), its size and
every box the detector found. The OCU only offers frames (a rate check and a
put into a bounded queue); a worker thread encodes and writes them. Frames
beyond the rate, the queue or the bounds are skipped and counted, never
waited for.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ocu.telemetry import FrameRecord
from ocu.view.model import SeenFrame, box_dict, encode_jpeg

log = logging.getLogger(__name__)

FRAMES_DIR = "frames"
INDEX_FILE = "index.jsonl"
#: Frames per second recorded per drone: a replay at 10 frames/s reads well,
#: and a RAW stream's 8 frames/s is kept whole.
RECORD_FPS = 10.0
#: A 10-minute flight at RECORD_FPS; about 10 KB a frame, 60 MB.
MAX_FRAMES = 6000
#: However many frames: no run folder grows past this by its frames.
MAX_BYTES = 200 * 1024 * 1024
#: Frames waiting for the worker: a stalled disk costs frames, never the OCU.
QUEUE_SIZE = 16
JPEG_QUALITY = 80


@dataclass
class RecorderStats:
    recorded: int = 0
    bytes: int = 0
    skipped_rate: int = 0  # beyond RECORD_FPS
    skipped_queue: int = 0  # the worker was behind
    skipped_bound: int = 0  # MAX_FRAMES or MAX_BYTES reached
    errors: int = 0


class FrameRecorder:
    """Writes offered frames to ``folder/frames/`` (see the module docstring)."""

    def __init__(
        self,
        folder: str | Path,
        *,
        fps: float = RECORD_FPS,
        max_frames: int = MAX_FRAMES,
        max_bytes: int = MAX_BYTES,
        queue_size: int = QUEUE_SIZE,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if fps <= 0 or max_frames <= 0 or max_bytes <= 0:
            raise ValueError("the recorder's rate and bounds must be > 0")
        self.folder = Path(folder) / FRAMES_DIR
        self.folder.mkdir(parents=True, exist_ok=True)
        self.max_frames = max_frames
        self.max_bytes = max_bytes
        self.clock = clock
        self.stats = RecorderStats()
        self._accepted = 0  # frames queued so far (the bound is counted here)
        self.fps = fps
        # A token bucket per drone: (tokens, when counted). A second's worth of
        # frames may come in a burst; on average at most fps are kept.
        self._bucket: dict[int, tuple[float, float]] = {}
        self._queue: queue.Queue[tuple[SeenFrame, FrameRecord] | None] = queue.Queue(queue_size)
        self._index = open(self.folder / INDEX_FILE, "a", encoding="utf-8")  # noqa: SIM115
        self._thread = threading.Thread(target=self._work, name="frame-recorder", daemon=True)
        self._thread.start()
        self._closed = False

    def offer(self, seen: SeenFrame, record: FrameRecord) -> None:
        """Records the frame unless the rate, the queue or a bound says no."""
        if self._closed or seen.gray is None:
            return
        if self._accepted >= self.max_frames or self.stats.bytes >= self.max_bytes:
            self.stats.skipped_bound += 1
            return
        now = self.clock()
        tokens, then = self._bucket.get(record.drone_id, (self.fps, now))
        tokens = min(self.fps, tokens + (now - then) * self.fps)
        if tokens < 1.0:
            self._bucket[record.drone_id] = (tokens, now)
            self.stats.skipped_rate += 1
            return
        try:
            self._queue.put_nowait((seen, record))
        except queue.Full:
            self.stats.skipped_queue += 1
            self._bucket[record.drone_id] = (tokens, now)
            return
        self._bucket[record.drone_id] = (tokens - 1.0, now)
        self._accepted += 1

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            seen, record = item
            try:
                self._write(seen, record)
            except Exception as exc:  # a full disk: counted, the flight goes on
                self.stats.errors += 1
                if self.stats.errors <= 3:
                    log.error("frame recorder: %s", exc)

    def _write(self, seen: SeenFrame, record: FrameRecord) -> None:
        assert seen.gray is not None
        data = encode_jpeg(seen.gray, JPEG_QUALITY)
        name = f"d{record.drone_id}_{record.seq:07d}_{int(record.arrival * 1000):d}.jpg"
        (self.folder / name).write_bytes(data)
        line = {
            "drone_id": record.drone_id,
            "seq": record.seq,
            "arrival": record.arrival,
            "infer_done": record.infer_done,
            "file": name,
            "width": seen.width,
            "height": seen.height,
            "boxes": [box_dict(b) for b in seen.boxes],
        }
        self._index.write(json.dumps(line, separators=(",", ":")) + "\n")
        self._index.flush()
        self.stats.recorded += 1
        self.stats.bytes += len(data)

    def close(self) -> RecorderStats:
        """Writes what is queued, then stops; idempotent."""
        if not self._closed:
            self._closed = True
            self._queue.put(None)
            self._thread.join(timeout=10.0)
            self._index.close()
        return self.stats
