"""Lockstep simulation and the paper's experiment: deterministic, faithful to
the real-time socket mode, and reported beside the paper's numbers."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from ocu.protocol import ObstacleClass
from ocu.sim import experiment as ex
from ocu.sim.demo import run_demo
from ocu.sim.lockstep import RunConfig, run_lockstep
from ocu.sim.world import paper_scenario

pytestmark = pytest.mark.unit

LARGE = paper_scenario(ObstacleClass.LARGE)


def test_same_seed_same_flight():
    a = run_lockstep(RunConfig(scenario=LARGE, seed=3))
    b = run_lockstep(RunConfig(scenario=LARGE, seed=3))
    assert a.truth_path == b.truth_path and a.events == b.events
    c = run_lockstep(RunConfig(scenario=LARGE, seed=4))
    assert c.truth_path != a.truth_path  # the seed matters (drift, timing, noise)


def test_empty_room_flies_straight_to_b():
    empty = dataclasses.replace(LARGE, obstacles=())
    out = run_lockstep(RunConfig(scenario=empty, seed=0))
    assert out.success and not out.collided
    assert 3.8 < out.path_m < 4.4  # straight (B less the 0.1 m radius), give or take drift
    names = [name for _, name in out.events]
    assert names.index("HOVERING") < names.index("FINAL_REACHED") < names.index("LANDED")


def test_paper_large_obstacle_is_avoided():
    out = run_lockstep(RunConfig(scenario=LARGE, k_vel=1.5, seed=0))
    assert out.success and not out.collided
    assert out.path_m > 4.1  # it went around (straight to the radius: 3.9)
    assert 4000 < out.completion_ms < 12000
    assert out.frames > 40 and out.detections_sent == out.frames


def test_experiment_table_sits_beside_the_papers():
    records = ex.run_experiment(runs=2, k_values=(1.5,), classes=(ObstacleClass.LARGE,))
    assert len(records) == 2 and {r.seed for r in records} == {0, 1}
    cells = ex.summarize(records)
    assert cells[0].runs == 2
    table = ex.format_table(cells)
    assert "6939" in table and "4.69" in table  # the paper's numbers for k_vel 1.5
    assert f"{cells[0].successes}/2" in table


def test_experiment_writes_results_and_plots(tmp_path):
    records = ex.run_experiment(runs=1, k_values=(2.0,), classes=(ObstacleClass.SHORT,))
    assert ex.save(records, tmp_path).exists()
    (png,) = ex.plot_paths(records, tmp_path)
    assert png.stat().st_size > 10_000


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_lockstep_and_real_time_agree_on_a_fixed_scenario(tmp_path):
    """The same scenario flown over the real sockets in real time and in
    lockstep: the same outcome, and close figures."""
    lock = run_lockstep(RunConfig(scenario=LARGE, k_vel=1.5, seed=0, planner=(("mode", 1),)))
    real = asyncio.run(run_demo(LARGE, planner="guard", seed=0, runs_root=tmp_path))
    o = real.outcome
    assert lock.success and real.ok
    assert o.reached_final and o.landed and not o.collided
    assert abs(o.path_length_m - lock.path_m) / lock.path_m < 0.15
    holds = [t for t, name in o.events if name == "perception_lost"]
    if not holds:
        # A loaded host can delay frames past the 0.5 s perception timeout:
        # the real-time drone then holds for a moment and is slower, safely.
        assert abs(o.completion_s * 1000 - lock.completion_ms) / lock.completion_ms < 0.25
    assert (real.folder / "topview.png").exists() and (real.folder / "latency.png").exists()


def test_a_deck_outage_at_the_worst_moment_holds_then_resumes():
    out = run_lockstep(RunConfig(scenario=LARGE, k_vel=1.5, seed=0, outage_s=2.0))
    names = [name for _, name in out.events]
    assert "DECK_OUTAGE" in names
    after = names[names.index("DECK_OUTAGE") :]
    assert after.index("PERCEPTION_LOST") < after.index("PERCEPTION_RESUMED")
    t = dict((name, ms) for ms, name in reversed(out.events))
    assert 2000 <= t["PERCEPTION_RESUMED"] - t["DECK_OUTAGE"] <= 3200  # outage + delay
    assert out.frames > out.detections_sent  # the frames of the outage never arrived


def test_touching_the_rooms_furniture_is_a_crash_not_a_success():
    """Clutter is no obstacle of the experiment (the oracle does not report
    it), but a flight through it ends as the real-time simulator's does."""
    from ocu.firmware import PlannerMode
    from ocu.sim.bench import classify
    from ocu.sim.world import Box

    sc = paper_scenario()
    cabinet = Box(center=(2.0, 0.0, 0.6), size=(0.5, 0.5, 1.2), material="metal", shade=0.6)
    sc = dataclasses.replace(sc, obstacles=(), distractors=(*sc.distractors, cabinet)).validate()
    # Not told of the cabinet (no keep-outs), the guard flies into it.
    cfg = RunConfig(
        scenario=sc, planner=(("mode", int(PlannerMode.GUARD)),), max_time_s=20.0, keepouts=False
    )
    out = run_lockstep(cfg)
    assert out.collided and out.crashed and out.collision_with is None
    assert not out.success
    assert classify(out) == "crash"
    assert out.min_clearance_m == float("inf")  # clearance is to obstacles only


def test_the_guard_told_of_the_furniture_flies_round_a_desk_across_its_line():
    """The furniture as keep-out boxes (ocu.sim.world.keepouts_of, the default):
    a desk across the straight line, which no detector reports, is flown round;
    not told of it, the guard flies into it."""
    from ocu.firmware import PlannerMode
    from ocu.sim.world import Box

    sc = paper_scenario()
    desk = Box(center=(2.0, 0.1, 0.37), size=(0.8, 1.2, 0.74), material="wood", shade=0.5)
    sc = dataclasses.replace(sc, obstacles=(), distractors=(*sc.distractors, desk)).validate()
    guard = (("mode", int(PlannerMode.GUARD)),)
    told = run_lockstep(RunConfig(scenario=sc, planner=guard, max_time_s=30.0))
    assert told.success, told.events[-3:]
    assert not told.collided
    # The path leaves the line to pass the desk, and keeps off it.
    assert max(abs(y) for _, y in told.truth_path) > 0.6
    blind = run_lockstep(RunConfig(scenario=sc, planner=guard, max_time_s=30.0, keepouts=False))
    assert blind.crashed and blind.collision_with is None
