"""The C planner's guard mode (through cffi) against worked vectors that an
independent float64 model computed (tests/guard_reference.py, written out by
tests/gen_guard_vectors.py), and direct properties of the C."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from dataclasses import fields

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ocu._firmware import ffi, lib
from ocu.firmware import Planner, PlannerConfig, PlannerMode
from tests import gen_guard_vectors, guard_reference
from tests.conftest import ROOT

pytestmark = pytest.mark.unit

GUARD_VECTORS = ROOT / "tests" / "vectors" / "guard_vectors.json"
FLOAT_FIELDS = gen_guard_vectors.FLOAT_FIELDS
INT_FIELDS = gen_guard_vectors.INT_FIELDS
IMG = (324.0, 244.0)

# What the vectors must show (the reference's names for the behaviours).
BEHAVIOURS = {
    # ranging and placing a box
    "range_from_width",
    "range_from_height",
    "range_smaller_of_both",
    "cut_by_left_edge",
    "cut_by_right_edge",
    "box_fills_view",
    "sliver_ranges_nothing",
    "front_corners_held",
    "two_side_by_side",
    "askew_average",
    # latency compensation
    "pose_interpolated",
    "pose_oldest",
    "pose_newest",
    "pose_dropped",
    "observe_without_pose",
    # memory
    "new_disc",
    "another_disc",
    "refined",
    "kept_class",
    "class_set_by_better_box",
    "nearer_duplicate_kept",
    "weak_box_places_nothing",
    "duplicate_dropped",
    "replaced_least_recent",
    "expired",
    "miss_in_view",
    "forgotten_in_view",
    "empty_frame_out_of_view",
    # steering
    "blocked",
    "gated_beyond_target",
    "inside_inflated",
    "target_inside_shrinks",
    "target_on_disc",
    "hemmed_in_backs_away",
    "side_chosen_left",
    "side_chosen_right",
    "side_tie_goes_left",
    "side_held_against_smaller_sweep",
    "side_switched",
    "bearing_free",
    "side_released",
    "turn_in_place",
    "speed_capped_by_free_run",
    # the operator's map: fence and keep-outs
    "fence_blocks",
    "fence_off_target_outside",
    "speed_capped_by_fence",
    "keepout_blocks",
    "inside_keepout",
    "keepout_off_target_inside",
    "known_ground_dropped",
    "cut_box_keeps_disc",
    "cut_box_places_nothing",
    "near_side_ranges_nothing",
    # waypoints and refusals
    "waypoint_reached",
    "final_reached",
    "tick_done",
    "tick_without_plan",
    "observe_invalid",
    "pose_ignored_invalid",
    "tick_invalid",
}


@pytest.fixture(scope="module")
def guard_vectors() -> dict:
    if not GUARD_VECTORS.exists():
        pytest.fail(f"guard vectors not found at {GUARD_VECTORS}")
    return json.loads(GUARD_VECTORS.read_text())


def _close(got: float, want: float) -> bool:
    # The vectors are float64; the planner runs in float32.
    if math.isnan(want):
        return math.isnan(got)
    return math.isclose(got, want, rel_tol=1e-3, abs_tol=1e-3)


def _guard_config(overrides: dict) -> PlannerConfig:
    as_tuples = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    return PlannerConfig.default(PlannerMode.GUARD).replace(**as_tuples)


def _guard_planner(waypoints=((3.0, 0.0),), **overrides) -> Planner:
    planner = Planner(_guard_config(overrides))
    if waypoints:
        planner.set_waypoints(list(waypoints))
    return planner


def _state(planner: Planner) -> bytes:
    return bytes(ffi.buffer(planner._p))


def _tick(planner: Planner, t: int, x: float, y: float, yaw: float):
    out = ffi.new("planner_output_t *")
    rc = lib.planner_tick(planner._p, t & 0xFFFFFFFF, x, y, yaw, out)
    return rc, out


def _replay(scenario: dict) -> tuple[int, list[tuple]]:
    """Runs one scenario through the C; (values checked, mismatches)."""
    planner = Planner(_guard_config(scenario["config"]))
    wp = scenario["waypoints"]
    if wp:
        planner.set_waypoints(list(zip(wp[0::2], wp[1::2], strict=True)))
    checked, bad = 0, []
    for i, call in enumerate(scenario["calls"]):
        if call["op"] == "pose":
            planner.record_pose(call["t"], *call["args"])
            continue
        if call["op"] == "observe":
            rc = lib.planner_observe(planner._p, call["cls"], *call["args"], call["t"])
        else:
            rc, out = _tick(planner, call["t"], *call["args"])
            for name in FLOAT_FIELDS + INT_FIELDS:
                got, want = getattr(out, name), call["expect"][name]
                checked += 1
                if not (_close(got, want) if name in FLOAT_FIELDS else got == want):
                    bad.append((i, name, got, want))
        checked += 1
        if rc != call["rc"]:
            bad.append((i, "status", rc, call["rc"]))
        if "discs" in call:
            got_discs = planner.discs()
            checked += 1 + 3 * len(call["discs"])
            if len(got_discs) != len(call["discs"]):
                bad.append((i, "discs", got_discs, call["discs"]))
            else:
                for got, want in zip(got_discs, call["discs"], strict=True):
                    if not all(_close(g, w) for g, w in zip(got, want, strict=True)):
                        bad.append((i, "disc", got, want))
    return checked, bad


def test_every_guard_vector_matches(guard_vectors):
    mismatches, checked = [], 0
    for scenario in guard_vectors["scenarios"]:
        n, bad = _replay(scenario)
        checked += n
        mismatches += [(scenario["name"], *b) for b in bad]
    assert checked > 8000
    assert mismatches[:20] == []


def test_guard_vectors_cover_every_behaviour(guard_vectors):
    """The vectors exercise each documented choice, so replaying them means
    something; the outputs confirm what the reference says it covered."""
    scenarios = guard_vectors["scenarios"]
    covered = set().union(*(s["covers"] for s in scenarios))
    assert covered >= BEHAVIOURS, f"not covered: {sorted(BEHAVIOURS - covered)}"
    assert all(s["config"]["mode"] == lib.PLANNER_MODE_GUARD for s in scenarios)
    assert all(s["margin"] >= gen_guard_vectors.MIN_MARGIN for s in scenarios)

    calls = [c for s in scenarios for c in s["calls"]]
    ticks = [c for c in calls if c["op"] == "tick"]
    outs = [c["expect"] for c in ticks if c["rc"] == lib.PLANNER_OK]
    assert {o["event"] for o in outs} == {0, 1, 2}
    assert {o["v_rep"] for o in outs} == {-1.0, 0.0, 1.0}
    turning_in_place = [o for o in outs if o["v_forward"] == 0.0 and o["yaw_rate"] != 0.0]
    assert any(o["risk"] == 1.0 for o in turning_in_place)
    assert any(abs(o["yaw_rate"]) == 60.0 for o in outs)
    assert any(0.0 < abs(o["yaw_rate"]) < 60.0 for o in outs)
    assert any(0.0 < o["risk"] < 1.0 for o in outs)
    assert any(o["psi_rep"] > 0.0 for o in outs) and any(o["psi_rep"] < 0.0 for o in outs)
    assert any(c["rc"] == lib.PLANNER_ERR_INVALID for c in ticks)
    assert any(c["rc"] == lib.PLANNER_ERR_INVALID for c in calls if c["op"] == "observe")
    assert any("discs" in c for c in ticks), "no tick shows a disc expiring"
    # The clock wraps in a scenario; configurations other than the default.
    assert any(
        max(c["t"] for c in s["calls"]) > 0xFFFF0000 and min(c["t"] for c in s["calls"]) < 0x10000
        for s in scenarios
    )
    overridden = set().union(*(s["config"] for s in scenarios))
    assert {"memory_ms", "forget_frames", "v_max"} <= overridden


def test_guard_vectors_are_the_generator_s():
    """tests/gen_guard_vectors.py writes the committed file (floats to 1e-9:
    the last digits of libm's float64 may differ between machines)."""
    committed = json.loads(GUARD_VECTORS.read_text())
    fresh = json.loads(gen_guard_vectors.dumps(gen_guard_vectors.build()))

    def same(a, b, where="") -> list[str]:
        if isinstance(a, dict) and isinstance(b, dict):
            if a.keys() != b.keys():
                return [f"{where}: keys {sorted(a)} != {sorted(b)}"]
            return [d for k in a for d in same(a[k], b[k], f"{where}.{k}")]
        if isinstance(a, list) and isinstance(b, list):
            if len(a) != len(b):
                return [f"{where}: {len(a)} items != {len(b)}"]
            return [
                d
                for i, (x, y) in enumerate(zip(a, b, strict=True))
                for d in same(x, y, f"{where}[{i}]")
            ]
        if isinstance(a, float) and isinstance(b, float):
            ok = (math.isnan(a) and math.isnan(b)) or math.isclose(
                a, b, rel_tol=1e-9, abs_tol=1e-12
            )
            return [] if ok else [f"{where}: {a!r} != {b!r}"]
        return [] if a == b and type(a) is type(b) else [f"{where}: {a!r} != {b!r}"]

    assert same(fresh, committed)[:10] == [], "run python tests/gen_guard_vectors.py"


def test_reference_shares_the_header_s_constants_and_the_c_s_defaults():
    ref = guard_reference
    assert ref.MEMORY_SLOTS == lib.PLANNER_MEMORY_SLOTS
    assert ref.HISTORY == lib.PLANNER_HISTORY
    assert ref.HISTORY_PERIOD_MS == lib.PLANNER_HISTORY_PERIOD_MS
    assert ref.CLASS_NONE == lib.PLANNER_CLASS_NONE
    assert ref.CLASSES == lib.PLANNER_CLASSES
    assert ref.MODE_GUARD == lib.PLANNER_MODE_GUARD
    assert ref.KEEPOUTS == lib.PLANNER_KEEPOUTS
    c_default = PlannerConfig.default(PlannerMode.GUARD)
    for f in fields(ref.GuardConfig):
        want, got = getattr(ref.GuardConfig(), f.name), getattr(c_default, f.name)
        if isinstance(want, tuple):
            assert all(math.isclose(a, b, rel_tol=1e-6) for a, b in zip(got, want, strict=True))
        else:
            assert math.isclose(got, want, rel_tol=1e-6), f.name


# ---- direct properties of the C ------------------------------------------------------


def _seen(planner: Planner, t: int = 1000) -> None:
    """A pose and a cube 2 m ahead, so that the guard has state to lose."""
    planner.record_pose(t, 0.0, 0.0, 0.0)
    planner.observe(0, (140.0, 100.0, 184.0, 144.0), *IMG, capture_ms=t)


_finite = st.floats(-1e3, 1e3, allow_nan=False)
_any = st.one_of(st.floats(allow_nan=True, allow_infinity=True), _finite)


@settings(max_examples=300, deadline=None)
@given(
    cls=st.one_of(st.integers(-3, 10), st.integers(250, 260), st.sampled_from([0, 1, 2, 3])),
    box=st.tuples(_any, _any, _any, _any),
    img=st.tuples(_any, _any),
    score=st.one_of(st.floats(0.0, 1.0), _any),
)
def test_an_invalid_observation_changes_nothing(cls, box, img, score):
    planner = _guard_planner()
    _seen(planner)
    before = _state(planner)
    rc = lib.planner_observe(planner._p, cls, *box, *img, score, 1100)
    if rc != lib.PLANNER_OK:
        assert rc == lib.PLANNER_ERR_INVALID
        assert _state(planner) == before
    # The C sees floats: judge the values as float32 (a denormal double may
    # round to 0 and make an inverted box a valid empty one).
    with np.errstate(over="ignore"):  # beyond float32's range is inf, as in the C
        img = tuple(float(np.float32(v)) for v in img)
        box = tuple(float(np.float32(v)) for v in box)
        score = float(np.float32(score))
    valid_image = all(math.isfinite(v) and v >= 1.0 for v in img)
    valid_box = all(math.isfinite(v) for v in box) and box[2] >= box[0] and box[3] >= box[1]
    valid_score = 0.0 <= score <= 1.0
    if cls == lib.PLANNER_CLASS_NONE:
        assert rc == lib.PLANNER_OK
    elif not (0 <= cls < lib.PLANNER_CLASSES and valid_image and valid_box and valid_score):
        assert rc == lib.PLANNER_ERR_INVALID
    else:
        assert rc == lib.PLANNER_OK


@pytest.mark.parametrize("mode", [2, -1, 255])
def test_a_config_with_an_unknown_mode_is_refused(mode):
    cfg = PlannerConfig.default(PlannerMode.GUARD).replace(mode=mode)
    with pytest.raises(ValueError, match="invalid planner configuration"):
        cfg.to_c()
    planner = _guard_planner()
    before = _state(planner)
    c_cfg = ffi.new("planner_config_t *")
    lib.planner_config_default(c_cfg)
    c_cfg.mode = mode
    assert lib.planner_config_check(c_cfg) == lib.PLANNER_ERR_INVALID
    assert lib.planner_set_config(planner._p, c_cfg) == lib.PLANNER_ERR_INVALID
    assert _state(planner) == before


@pytest.mark.parametrize(
    "pose", [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, -math.inf)]
)
def test_a_tick_at_a_non_finite_pose_outputs_zeros_and_changes_nothing(pose):
    planner = _guard_planner()
    _seen(planner)
    _tick(planner, 1100, 0.0, 0.0, 0.0)  # the side is committed, a risk reported
    before = _state(planner)
    rc, out = _tick(planner, 1200, *pose)
    assert rc == lib.PLANNER_ERR_INVALID
    assert (out.v_forward, out.yaw_rate, out.psi_r, out.psi_rep, out.event) == (0, 0, 0, 0, 0)
    assert _state(planner) == before


def test_a_non_finite_pose_is_not_recorded():
    planner = _guard_planner()
    planner.record_pose(1000, 0.0, 0.0, 0.0)
    before = _state(planner)
    for pose in ((math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, math.nan)):
        planner.record_pose(1100, *pose)
    assert _state(planner) == before


def test_a_huge_yaw_returns():
    """1e30 deg is finite: the guard wraps it in bounded time (a loop
    subtracting 360 never ended). Run apart, so a hang fails, not stalls."""
    code = (
        "from ocu.firmware import Planner, PlannerConfig, PlannerMode\n"
        "p = Planner(PlannerConfig.default(PlannerMode.GUARD))\n"
        "p.set_waypoints([(3.0, 0.0)])\n"
        "for yaw in (1e30, -3.4e38, 7e5):\n"
        "    p.record_pose(1000, 0.0, 0.0, yaw)\n"
        "    p.observe(0, (140.0, 100.0, 184.0, 144.0), 324.0, 244.0, 1000)\n"
        "    out = p.tick(1000, 0.0, 0.0, yaw)\n"
        "    assert abs(out.yaw_rate) <= 60.0 and abs(out.psi_rep) <= 180.0, out\n"
        "print('ok')\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=30, cwd=ROOT
    )
    assert proc.returncode == 0 and "ok" in proc.stdout, proc.stderr


def test_release_ms_zero_releases_the_side_on_the_first_free_tick():
    planner = _guard_planner(waypoints=((3.0, 0.0),), release_ms=0)
    _seen(planner)
    rc, out = _tick(planner, 1000, 0.0, 0.0, 0.0)
    assert rc == lib.PLANNER_OK and out.v_rep != 0.0  # blocked: a side
    # Past the cube and beside it, the bearing is free at once.
    rc, out = _tick(planner, 1010, 2.5, 1.0, 0.0)
    assert rc == lib.PLANNER_OK and out.v_rep == 0.0


@pytest.mark.parametrize(("short_px", "placed"), [(5.0, False), (8.0, False), (9.0, True)])
def test_a_box_ranged_by_its_width_needs_both_sides_clear_of_the_border(short_px, placed):
    """Cut by the bottom, a box is ranged by its width; one side within 8 px
    of the border may be cut there too (a sliver taken for the whole width,
    ranged 1-2 m too far), so it places no disc."""
    planner = _guard_planner()
    planner.record_pose(1000, 0.0, 0.0, 0.0)
    right = IMG[0] - short_px
    planner.observe(0, (right - 86.0, 60.0, right, IMG[1]), *IMG, capture_ms=1000)
    assert (len(planner.discs()) == 1) is placed


_script = st.lists(
    st.one_of(
        st.tuples(st.just("pose"), st.integers(0, 300), _finite, _finite, st.floats(-720, 720)),
        st.tuples(
            st.just("observe"),
            st.sampled_from([0, 1, 2, 3, 255]),
            st.tuples(st.floats(-50, 400), st.floats(-50, 300), st.floats(0, 400)),
            st.integers(0, 1000),
        ),
        st.tuples(st.just("tick"), st.integers(0, 300), _finite, _finite, st.floats(-720, 720)),
    ),
    max_size=40,
)


@settings(max_examples=150, deadline=None)
@given(
    script=_script,
    waypoints=st.lists(st.tuples(st.floats(-5, 5), st.floats(-5, 5)), min_size=1, max_size=4),
)
def test_guard_outputs_are_finite_and_bounded(script, waypoints):
    planner = _guard_planner(waypoints=waypoints)
    cfg = planner.config
    now = 0xFFFFF000  # the clock wraps during the script
    for step in script:
        if step[0] == "pose":
            now = (now + step[1]) & 0xFFFFFFFF
            planner.record_pose(now, step[2], step[3], step[4])
        elif step[0] == "observe":
            xm, ym, w = step[2]
            capture = (now - step[3]) & 0xFFFFFFFF
            lib.planner_observe(planner._p, step[1], xm, ym, xm + w, ym + w, *IMG, 1.0, capture)
        else:
            now = (now + step[1]) & 0xFFFFFFFF
            rc, out = _tick(planner, now, step[2], step[3], step[4])
            assert rc == lib.PLANNER_OK
            values = [getattr(out, f) for f in FLOAT_FIELDS]
            assert all(math.isfinite(v) for v in values), values
            assert 0.0 <= out.v_forward <= cfg.v_max
            assert abs(out.yaw_rate) <= cfg.yaw_rate_max
            assert 0.0 <= out.risk <= 1.0
            assert math.isclose(out.safety, 1.0 - out.risk, abs_tol=1e-6)
            assert out.v_rep in (-1.0, 0.0, 1.0)
            assert -180.0 < out.psi_r <= 180.0 and -180.0 < out.psi_rep <= 180.0
        assert len(planner.discs()) <= lib.PLANNER_MEMORY_SLOTS


@pytest.mark.parametrize(
    ("box", "whole"),
    [
        ((0.6, 4.1, 323.4, 239.9), True),  # just clear of every border
        ((0.5, 50.0, 100.0, 100.0), False),  # left side within 0.5 px
        ((10.0, 50.0, 323.5, 100.0), False),  # right side
        ((10.0, 4.0, 100.0, 100.0), False),  # top within 4 px
        ((10.0, 50.0, 100.0, 240.0), False),  # bottom
    ],
)
def test_a_box_in_full_view_touches_no_border_as_the_guard_counts_them(box, whole):
    """The state machine asks this of the climb's boxes (sm.c): the same
    borders (GUARD_EDGE_PX at the sides, GUARD_EDGE_V_PX at the top and
    bottom) that decide how the guard ranges a box."""
    assert lib.planner_box_in_full_view(*box, *IMG) == int(whole)
