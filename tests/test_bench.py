"""The navigation benchmark: seeded scenario families, their validation, and the runner."""

from __future__ import annotations

import json

import pytest

from ocu.cli import main
from ocu.protocol import ObstacleClass
from ocu.sim import bench
from ocu.sim.lockstep import run_lockstep
from ocu.sim.world import Obstacle, paper_scenario

pytestmark = pytest.mark.unit

FIELDS = {
    "scenario",
    "family",
    "seed",
    "planner",
    "detector",
    "format",
    "outcome",
    "time_s",
    "path_m",
    "closest_m",
    "final_error_m",
}


@pytest.mark.parametrize("name", list(bench.FAMILIES))
def test_each_family_generates_valid_deterministic_scenarios(name):
    build = bench.FAMILIES[name].build
    scenarios = [build(seed) for seed in range(10)]
    for seed, sc in enumerate(scenarios):
        assert bench.layout_problems(sc) == []
        assert sc.validate() is sc
        assert build(seed) == sc  # same seed, same scenario
        assert sc.obstacles
    assert len(set(scenarios)) == 10  # different seeds, different scenarios


def test_validation_rejects_a_wall_of_obstacles_across_the_room():
    sc = paper_scenario(ObstacleClass.LARGE)
    # Four large obstacles and a cube across the 5 m room at x = 2, gaps of 0.08-0.1 m
    # (narrower than the drone): no way to B.
    large = [Obstacle(i, ObstacleClass.LARGE, 2.0, -1.92 + 1.08 * i, 0.0) for i in range(4)]
    wall = (*large, Obstacle(4, ObstacleClass.CUBE, 2.0, 2.15, 0.0))
    blocked = type(sc)(
        name="blocked",
        start=sc.start,
        waypoints=sc.waypoints,
        obstacles=wall,
        room=sc.room,
        seed=sc.seed,
    )
    assert blocked.problems(margin=bench.WAYPOINT_CLEARANCE_M) == []  # geometry is sound
    problems = bench.layout_problems(blocked)
    assert len(problems) == 1 and "no free path" in problems[0]
    assert bench.layout_problems(sc) == []


def test_bench_across_processes_matches_direct_runs(tmp_path, capsys):
    out = tmp_path / "bench"
    argv = ["bench", "--family", "head-on", "--family", "gap", "--runs", "2"]
    assert main([*argv, "--jobs", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| head-on | 2 |" in printed and "| gap | 2 |" in printed
    records = json.loads((out / "results.json").read_text())
    assert len(records) == 4
    assert (out / "success.png").is_file() and (out / "paths_gap.png").is_file()
    cfg = bench.BenchConfig()
    for rec, job in zip(records, bench.family_jobs(["head-on", "gap"], 2), strict=True):
        assert rec.keys() >= FIELDS
        assert rec["outcome"] in bench.OUTCOMES
        assert (rec["family"], rec["seed"], rec["scenario"]) == (
            job.family,
            job.seed,
            job.scenario.name,
        )
        assert (rec["planner"], rec["detector"], rec["format"]) == ("paper", "oracle", "raw")
        direct = run_lockstep(bench.run_config(job, cfg))
        assert rec["outcome"] == bench.classify(direct)
        assert rec["path_m"] == pytest.approx(direct.path_m, abs=1e-9)
        assert rec["final_error_m"] == pytest.approx(direct.final_error_m, abs=1e-9)


def test_named_scenarios_fly_alone():
    jobs = bench.scenario_jobs([paper_scenario()], 1)
    (rec,) = bench.run_bench(jobs, bench.BenchConfig(), workers=1)
    assert (rec.family, rec.scenario) == ("scenario", "paper-large")


def test_cli_lists_families(capsys):
    assert main(["bench", "--list"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == list(bench.FAMILIES)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--planner", "guard"], "unknown planner 'guard' (known: paper)"),
        (["--family", "maze"], "unknown family 'maze'"),
        (["--scenario", "nowhere"], "no scenario file"),
    ],
)
def test_cli_refuses_bad_choices_in_one_line(argv, message, capsys):
    assert main(["bench", *argv]) == 2
    out = capsys.readouterr().out
    assert len(out.strip().splitlines()) == 1
    assert message in out


def test_unknown_planner_is_refused_by_the_config_too():
    with pytest.raises(ValueError, match="unknown planner"):
        bench.BenchConfig(planner="guard")
