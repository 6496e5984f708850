"""The navigation benchmark: seeded scenario families, their validation, and the runner."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from ocu.cli import main
from ocu.firmware import PlannerConfig, PlannerMode
from ocu.protocol import ObstacleClass
from ocu.sim import bench
from ocu.sim.lockstep import run_lockstep
from ocu.sim.oracle import OracleErrors
from ocu.sim.world import Obstacle, Room, Scenario, paper_scenario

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
    "passage_m",
    "hit",
    "deck_stall_s",
    "deck_outage",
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


def test_field_seeds_that_need_hundreds_of_candidates_still_generate():
    # Seeds 34 and 66 draw no valid field in their first 200 candidates (the
    # field accepts about one in 50): a bench over 40 seeds must not stop there.
    for seed in (34, 66):
        sc = bench.field(seed)
        assert bench.layout_problems(sc) == []
        assert bench.field(seed) == sc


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


def _wall_with_gap(gap_m: float, waypoint=(4.0, 0.0)) -> Scenario:
    """A 2.8 m wide room walled across at x = 2 by two large obstacles (1 m along y)
    with gap_m between them on the A-B line, and 0.4 - gap_m / 2 at each wall."""
    half = gap_m / 2 + 0.5
    wall = (
        Obstacle(0, ObstacleClass.LARGE, 2.0, half, 0.0),
        Obstacle(1, ObstacleClass.LARGE, 2.0, -half, 0.0),
    )
    room = Room(-1.5, 5.5, -1.4, 1.4)
    return Scenario("gap", (0.0, 0.0, 0.0), (waypoint,), wall, room)


@pytest.mark.parametrize("gap_m", [0.4, 0.6, 0.8])
def test_passage_width_is_the_gap_the_widest_way_must_pass(gap_m):
    sc = _wall_with_gap(gap_m)
    assert bench.layout_problems(sc) == []
    width = bench.passage_width(sc)
    # The grid's cells are 0.05 m: the gap measured to a cell or two.
    assert width == pytest.approx(gap_m, abs=0.1)
    # The same clearance the validation tests: free just below half of it, not above.
    assert bench.path_exists(sc, width / 2 - 0.03)
    assert not bench.path_exists(sc, width / 2 + 0.03)


def test_passage_width_grows_with_the_gap_and_ignores_a_waypoint_near_a_box():
    widths = [bench.passage_width(_wall_with_gap(g)) for g in (0.3, 0.5, 0.7)]
    assert widths == sorted(widths) and widths[0] < widths[-1] - 0.3
    # A waypoint 0.35 m short of the wall's face stands no farther from it, yet
    # the way there is the gap: the waypoint's own clearance does not count.
    near = _wall_with_gap(0.7, waypoint=(1.4, 0.6))
    assert bench.passage_width(near) > 1.0  # open water before the wall
    assert bench.passage_width(_wall_with_gap(0.7)) == pytest.approx(0.7, abs=0.1)


def test_records_are_tabled_by_passage_bin():
    recs = [
        replace(_record("guard", s, outcome), passage_m=w)
        for s, (outcome, w) in enumerate(
            [("timeout", 0.35), ("timeout", 0.45), ("success", 0.48), ("success", 1.2)]
        )
    ]
    table = bench.format_by_passage(recs)
    assert "| guard | < 0.4 | 1 | 0 (0 %) | 0 | 0 | 1 |" in table
    assert "| guard | 0.4-0.5 | 2 | 1 (50 %) | 0 | 0 | 1 |" in table
    assert "| guard | >= 0.8 | 1 | 1 (100 %) |" in table
    assert "0.5-0.6" not in table  # empty bins are left out
    assert [bench.passage_bin(w) for w in (0.0, 0.4, 0.79, 0.8)] == [
        "< 0.4",
        "0.4-0.5",
        "0.7-0.8",
        ">= 0.8",
    ]


def test_bench_across_processes_matches_direct_runs(tmp_path, capsys):
    out = tmp_path / "bench"
    argv = ["bench", "--family", "head-on", "--family", "gap", "--runs", "2"]
    assert main([*argv, "--jobs", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| paper | head-on | 2 |" in printed and "| paper | gap | 2 |" in printed
    assert "Completion time" not in printed  # one planner: nothing to compare
    doc = json.loads((out / "results.json").read_text())
    (config,) = doc["header"]["configs"]
    assert config["planner"] == "paper" and config["deck_stall_s"] is None
    assert config["margin_px"] == PlannerConfig.default().margin_px  # the paper's
    records = doc["records"]
    assert len(records) == 4
    assert (out / "success.png").is_file() and (out / "paths_gap.png").is_file()
    assert (out / "success_by_passage.png").is_file()
    assert "| paper | >= 0.8 | 4 |" in printed  # head-on and gap: ways round, 0.9 m or more
    cfg = bench.BenchConfig()
    for rec, job in zip(records, bench.family_jobs(["head-on", "gap"], 2), strict=True):
        assert rec.keys() >= FIELDS
        assert rec["outcome"] in bench.OUTCOMES
        assert rec["passage_m"] == bench.passage_width(job.scenario)
        assert (rec["hit"] is not None) == (rec["outcome"] == "collision")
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
        (["--planner", "astar"], "unknown planner 'astar' (known: paper, guard)"),
        (["--family", "maze"], "unknown family 'maze'"),
        (["--scenario", "nowhere"], "no scenario file"),
        (["--planner", "guard", "--margin-px", "30"], "--margin-px is the paper planner's"),
        (["--detector", "model", "--oracle-noise", "3"], "not with --detector model"),
        (["--detector", "model", "--oracle-miss", "0.2"], "not with --detector model"),
        (["--detector", "model", "--false-alarms", "0.1"], "not with --detector model"),
        (["--param", "nope=1"], "unknown planner parameter 'nope'"),
        (["--param", "keepout=1"], "unknown planner parameter 'keepout'"),
        (["--planner", "guard", "--param", "clearance_m=-1"], "the planner refuses clearance_m=-1"),
        (["--param", "memory_ms=1.5"], "memory_ms takes a whole number >= 0, not 1.5"),
        (["--param", "margin_px=30"], "margin_px has its own setting"),
    ],
)
def test_cli_refuses_bad_choices_in_one_line(argv, message, capsys):
    assert main(["bench", *argv]) == 2
    out = capsys.readouterr().out
    assert len(out.strip().splitlines()) == 1
    assert message in out


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("2-1", "the shortest stall is longer than the longest"),
        ("0-1", "the shortest stall must be > 0 s"),
        ("1", "is not a range MIN-MAX"),
        ("1-2-3", "is not a range MIN-MAX"),
        ("a-2", "is not a number"),
        ("1-inf", "is not a finite number"),
    ],
)
def test_cli_rejects_a_bad_deck_stall_range(value, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--deck-stall", value])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    ("value", "message"),
    [("clearance_m", "is not NAME=VALUE"), ("=1", "is not NAME=VALUE"), ("v_max=inf", "finite")],
)
def test_cli_rejects_a_param_that_is_not_name_equals_number(value, message, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--param", value])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_params_reach_the_flights_as_the_c_takes_them():
    cfg = bench.BenchConfig(planner="guard", params=(("clearance_m", 0.3), ("memory_ms", 2e4)))
    assert cfg.params == (("clearance_m", 0.3), ("memory_ms", 20000))
    assert isinstance(dict(cfg.params)["memory_ms"], int)  # the C field is an integer
    job = bench.family_jobs(["head-on"], 1)[0]
    planner = dict(bench.run_config(job, cfg).planner)
    assert planner == {"mode": PlannerMode.GUARD, "clearance_m": 0.3, "memory_ms": 20000}
    assert cfg.header()["params"] == {"clearance_m": 0.3, "memory_ms": 20000}
    assert "clearance_m 0.3, memory_ms 20000" in cfg.condition()
    with pytest.raises(ValueError, match="set twice"):
        bench.BenchConfig(params=(("v_max", 1.0), ("v_max", 2.0)))
    with pytest.raises(ValueError, match="k_vel has its own setting"):
        bench.BenchConfig(params=(("k_vel", 1.0),))


def test_a_larger_clearance_set_by_param_keeps_the_guard_further_off():
    """The parameter is the C planner's: a wider clearance, a wider berth."""
    job = bench.family_jobs(["offset"], 1, 3)[0]
    closest = {}
    for clearance in (0.25, 0.5):
        cfg = bench.BenchConfig(planner="guard", params=(("clearance_m", clearance),))
        out = run_lockstep(bench.run_config(job, cfg))
        assert out.success
        closest[clearance] = out.min_clearance_m
    assert closest[0.5] > closest[0.25] + 0.1


@pytest.mark.parametrize("option", ["--oracle-miss", "--false-alarms"])
def test_cli_rejects_a_probability_out_of_range(option, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", option, "1.5"])
    assert exc.value.code == 2
    assert "not a probability in 0..1" in capsys.readouterr().err


def test_the_config_refuses_what_it_cannot_fly():
    with pytest.raises(ValueError, match="unknown planner"):
        bench.BenchConfig(planner="astar")
    with pytest.raises(ValueError, match="margin_px is the paper planner's"):
        bench.BenchConfig(planner="guard", margin_px=30.0)
    with pytest.raises(ValueError, match="not with detector 'model'"):
        bench.BenchConfig(detector="model", oracle=OracleErrors(miss_rate=0.2))
    with pytest.raises(ValueError, match="0 < shortest <= longest"):
        bench.BenchConfig(deck_stall_s=(2.0, 1.0))
    # A deck stall is no oracle error: the learned detector meets it too.
    assert bench.BenchConfig(detector="model", deck_stall_s=(0.5, 2.0)).deck_stall_s


def test_planners_select_the_c_mode_and_the_margin_is_the_papers_alone():
    job = bench.family_jobs(["head-on"], 1)[0]
    paper = dict(bench.run_config(job, bench.BenchConfig(margin_px=30.0)).planner)
    assert paper == {"mode": PlannerMode.PAPER, "margin_px": 30.0}
    guard = dict(bench.run_config(job, bench.BenchConfig(planner="guard")).planner)
    assert guard == {"mode": PlannerMode.GUARD}
    assert bench.BenchConfig(planner="guard").header()["margin_px"] is None


def test_deck_stall_is_drawn_per_seed_in_its_range_and_happens_in_flight():
    cfg = bench.BenchConfig(deck_stall_s=(0.5, 1.0))
    jobs = bench.family_jobs(["head-on"], 6)
    lengths = [bench.stall_length(j, cfg) for j in jobs]
    assert all(0.5 <= s <= 1.0 for s in lengths) and len(set(lengths)) > 1
    assert lengths == [bench.stall_length(j, cfg) for j in jobs]  # same seed, same stall
    guard = replace(cfg, planner="guard")
    assert lengths == [bench.stall_length(j, guard) for j in jobs]  # planners meet the same
    assert bench.stall_length(jobs[0], bench.BenchConfig()) == 0.0
    rec = bench.fly(jobs[0], cfg, None)
    assert rec.deck_stall_s == lengths[0] and rec.deck_outage
    events = run_lockstep(bench.run_config(jobs[0], cfg)).events
    assert [name for _, name in events].count("DECK_OUTAGE") == 1
    assert not bench.fly(jobs[0], bench.BenchConfig(), None).deck_outage


def test_false_alarms_send_boxes_in_an_empty_room():
    # No obstacle: a perfect oracle reports nothing, so the planner never sees a
    # risk and the stall (which waits for one) never starts; one spurious box a
    # frame makes it react.
    empty = replace(paper_scenario(), name="empty", obstacles=())
    job = bench.Job(empty, "scenario", 0)
    stall = bench.BenchConfig(deck_stall_s=(0.2, 0.2))
    alarms = replace(stall, oracle=OracleErrors(false_positive_rate=1.0))
    assert bench.run_config(job, alarms).oracle.false_positive_rate == 1.0
    quiet, haunted = bench.fly(job, stall, None), bench.fly(job, alarms, None)
    assert not quiet.deck_outage and haunted.deck_outage
    assert haunted.path_m != pytest.approx(quiet.path_m, abs=1e-3)
    assert haunted == bench.fly(job, alarms, None)  # deterministic per seed


def test_bench_flies_both_planners_and_records_the_faults(tmp_path, capsys):
    out = tmp_path / "bench"
    argv = ["bench", "--family", "gap", "--runs", "1", "--jobs", "1", "--out", str(out)]
    faults = ["--deck-stall", "0.5-1", "--false-alarms", "0.1", "--oracle-noise", "1"]
    assert main([*argv, "--planner", "paper", "--planner", "guard", *faults]) == 0
    printed = capsys.readouterr().out
    assert "| paper | gap | 1 |" in printed and "| guard | gap | 1 |" in printed
    assert "Completion time on the flights both complete, guard / paper" in printed
    doc = json.loads((out / "results.json").read_text())
    configs = doc["header"]["configs"]
    assert [c["planner"] for c in configs] == ["paper", "guard"]
    for c in configs:
        assert c["deck_stall_s"] == [0.5, 1.0]
        assert c["oracle"]["false_positive_rate"] == 0.1
        assert c["oracle"]["box_noise_px"] == 1.0
    paper, guard = doc["records"]
    assert (paper["planner"], guard["planner"]) == ("paper", "guard")
    assert paper["deck_stall_s"] == guard["deck_stall_s"]
    assert paper["deck_outage"] and guard["deck_outage"]  # both report a risk to stall at
    job = bench.family_jobs(["gap"], 1)[0]
    cfg = bench.BenchConfig(
        planner="guard",
        oracle=OracleErrors(box_noise_px=1.0, false_positive_rate=0.1),
        deck_stall_s=(0.5, 1.0),
    )
    direct = run_lockstep(bench.run_config(job, cfg))
    assert guard["path_m"] == pytest.approx(direct.path_m, abs=1e-9)
    assert guard["path_m"] != pytest.approx(paper["path_m"], abs=1e-3)  # another planner


def _record(planner, seed, outcome="success", time_s=5.0, family="gap", detector="oracle"):
    return bench.FlightRecord(
        scenario=f"{family}-{seed}",
        family=family,
        seed=seed,
        planner=planner,
        detector=detector,
        format="raw",
        outcome=outcome,
        time_s=time_s,
        path_m=4.0,
        closest_m=0.2,
        final_error_m=0.1,
        passage_m=1.0,
        hit="large" if outcome == "collision" else None,
        deck_stall_s=0.0,
        deck_outage=False,
        truth_path=[],
    )


def test_completion_times_are_compared_over_flights_both_complete():
    records = [
        _record("paper", 0, time_s=5.0),
        _record("guard", 0, time_s=6.0),
        _record("paper", 1, time_s=4.0),
        _record("guard", 1, time_s=7.0),
        # Only one completes: left out, whichever it is.
        _record("paper", 2, time_s=1.0),
        _record("guard", 2, "collision", time_s=2.0),
        _record("paper", 3, "timeout", time_s=60.0),
        _record("guard", 3, time_s=9.0),
        # No partner of the same detector: left out.
        _record("guard", 0, time_s=30.0, detector="model"),
    ]
    c = bench.compare_times(records)
    assert (c.pairs, c.baseline_s, c.planner_s) == (2, 4.5, 6.5)
    assert c.ratio == pytest.approx(6.5 / 4.5)
    assert bench.compare_times(records[:1]).ratio is None
    with pytest.raises(ValueError, match="two guard records"):
        bench.compare_times([*records, _record("guard", 0)])
    table = bench.format_table(records)
    assert "| gap | 2 | 4.50 | 6.50 | 1.444 |" in table
    assert "| guard | gap | 5 | 4 (80 %) | 1 | 0 | 0 |" in table
    assert "Collisions by the class of the obstacle hit: guard large 1." in table
    assert "Completion time" not in bench.format_table(records[:1])
    assert "Collisions by" not in bench.format_table(records[:1])


def test_a_collision_names_the_class_of_the_obstacle_hit():
    sc = _wall_with_gap(0.5)
    assert bench._hit(sc, 1) == "large" and bench._hit(sc, None) is None
    cube = replace(sc, obstacles=(replace(sc.obstacles[0], cls=ObstacleClass.CUBE),))
    assert bench._hit(cube, 0) == "cube"
    assert bench._hit(cube, 1) is None  # no such obstacle


def test_summary_has_a_row_per_configuration():
    rows = [
        ("paper, oracle RAW", [_record("paper", 0), _record("paper", 1, "collision")]),
        ("guard, oracle RAW", [_record("guard", 0, "timeout")]),
        ("nothing", []),
    ]
    lines = bench.format_summary(rows).splitlines()
    assert lines[0].startswith("| configuration | runs | success |")
    assert lines[2].startswith("| paper, oracle RAW | 2 | 1 (50 %) | 1 | 0 | 0 | 5.00 |")
    assert lines[3].startswith("| guard, oracle RAW | 1 | 0 (0 %) | 0 | 0 | 1 | - |")
    assert len(lines) == 4  # no row for no records
    # Every row has as many cells as the header, the interval last.
    assert {line.count("|") for line in lines} == {lines[0].count("|")}
    assert lines[0].endswith("| success 95 % |")
    assert lines[2].endswith("| 9-91 % |") and lines[3].endswith("| 0-79 % |")


@pytest.mark.parametrize(
    ("successes", "runs", "low", "high"),
    # Wilson's 95 % intervals as tables of them print them (e.g. Newcombe 1998).
    [
        (0, 10, 0.0, 0.2775),
        (5, 10, 0.2366, 0.7634),
        (10, 10, 0.7225, 1.0),
        (81, 263, 0.2553, 0.3662),
        (20, 20, 0.8389, 1.0),
    ],
)
def test_the_success_interval_is_wilsons(successes, runs, low, high):
    lo, hi = bench.wilson_interval(successes, runs)
    assert lo == pytest.approx(low, abs=1e-4) and hi == pytest.approx(high, abs=1e-4)


def test_the_success_interval_narrows_with_the_runs_and_rejects_nonsense():
    wide = bench.wilson_interval(9, 10)
    narrow = bench.wilson_interval(270, 300)
    assert wide[0] < narrow[0] < 0.9 < narrow[1] < wide[1]
    for successes, runs in [(1, 0), (-1, 5), (6, 5)]:
        with pytest.raises(ValueError, match="successes"):
            bench.wilson_interval(successes, runs)


def test_the_fence_is_on_for_the_guard_and_named_when_off() -> None:
    on = bench.BenchConfig(planner="guard")
    off = bench.BenchConfig(planner="guard", fence=False)
    assert on.header()["fence"] is True and off.header()["fence"] is False
    assert "no fence" in off.condition() and "fence" not in on.condition()
    assert bench.BenchConfig(planner="paper").header()["fence"] is False
    job = bench.family_jobs(["wall"], 1)[0]
    assert bench.run_config(job, off).fence is False
    assert bench.run_config(job, on).fence is True
