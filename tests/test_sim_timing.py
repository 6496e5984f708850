"""The camera link's timing model: the paper's figures, in order, per seed."""

from __future__ import annotations

import itertools
import statistics

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ocu.cpx import FrameFormat
from ocu.sim.timing import FrameSchedule, LinkTiming

pytestmark = pytest.mark.unit

N = 5000


def delays(fmt: FrameFormat, seed: int = 0) -> list[float]:
    return [f.delay_s for f in FrameSchedule(LinkTiming.for_format(fmt), seed).take(N)]


@pytest.mark.parametrize(
    ("fmt", "mean", "sd"), [(FrameFormat.RAW, 0.326, 0.048), (FrameFormat.JPEG, 0.223, 0.054)]
)
def test_delays_match_the_paper(fmt, mean, sd):
    d = delays(fmt)
    # Keeping the order pushes a few frames back (a few ms on the mean).
    assert statistics.mean(d) == pytest.approx(mean, abs=0.008)
    assert statistics.stdev(d) == pytest.approx(sd, abs=0.008)
    assert min(d) >= 0.100


def test_frames_come_at_about_8_per_second():
    frames = FrameSchedule(LinkTiming(), seed=1).take(N)
    gaps = [b.capture_s - a.capture_s for a, b in itertools.pairwise(frames)]
    assert statistics.mean(gaps) == pytest.approx(0.120, abs=0.002)
    assert statistics.stdev(gaps) == pytest.approx(0.010, abs=0.002)
    assert min(gaps) >= 0.050
    rate = (N - 1) / (frames[-1].capture_s - frames[0].capture_s)
    assert rate == pytest.approx(8.3, abs=0.2)


def test_arrivals_stay_in_order_and_the_clamp_is_used():
    timing = LinkTiming.for_format(FrameFormat.JPEG)
    frames = FrameSchedule(timing, seed=2).take(N)
    for a, b in itertools.pairwise(frames):
        assert b.arrival_s >= a.arrival_s + timing.order_gap_s - 1e-12
    pushed = [f for f in frames if f.delay_s > f.drawn_delay_s + 1e-12]
    assert pushed  # the JPEG sd makes some drawn arrivals overtake their predecessor
    assert all(f.arrival_s >= f.capture_s + f.drawn_delay_s for f in frames)


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**32),
    sd=st.floats(0.0, 0.3),
    interval=st.floats(0.02, 0.5),
)
def test_order_is_kept_for_any_configuration(seed, sd, interval):
    timing = LinkTiming(
        interval_s=interval, interval_min_s=interval / 2, delay_sd_s=sd, delay_min_s=0.0
    )
    frames = FrameSchedule(timing, seed).take(200)
    assert all(b.arrival_s > a.arrival_s for a, b in itertools.pairwise(frames))
    assert all(b.capture_s > a.capture_s for a, b in itertools.pairwise(frames))
    assert [f.index for f in frames] == list(range(200))


def test_same_seed_same_schedule_other_seed_other_schedule():
    t = LinkTiming()
    assert FrameSchedule(t, 5).take(50) == FrameSchedule(t, 5).take(50)
    assert FrameSchedule(t, 5).take(50) != FrameSchedule(t, 6).take(50)


def test_start_offsets_the_captures():
    frames = FrameSchedule(LinkTiming(), 0, start_s=100.0).take(3)
    assert frames[0].capture_s == 100.0
    assert all(f.arrival_s > 100.1 for f in frames)


def test_presets_and_instant_timing():
    assert LinkTiming.for_format(FrameFormat.RAW).delay_mean_s == 0.326
    jpeg = LinkTiming.for_format(FrameFormat.JPEG, interval_s=0.2)
    assert (jpeg.delay_mean_s, jpeg.delay_sd_s, jpeg.interval_s) == (0.223, 0.054, 0.2)
    frames = FrameSchedule(LinkTiming.instant(0.1), 0).take(4)
    assert [round(f.capture_s, 9) for f in frames] == [0.0, 0.1, 0.2, 0.3]
    assert all(f.delay_s < 1e-5 for f in frames)


def test_bad_timing_fails_at_construction():
    with pytest.raises(ValueError, match="interval_s"):
        LinkTiming(interval_s=0.0)
    with pytest.raises(ValueError, match="delay_min_s"):
        LinkTiming(delay_mean_s=0.05, delay_min_s=0.1)
    with pytest.raises(ValueError, match="delay_sd_s"):
        LinkTiming(delay_sd_s=-1.0)
