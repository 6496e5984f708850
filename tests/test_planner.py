"""The C planner (through cffi) against the specification's worked vectors,
and its invariants for any finite input."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ocu._firmware import ffi, lib
from ocu.firmware import Planner, PlannerConfig

pytestmark = pytest.mark.unit

FLOAT_FIELDS = ("v_forward", "yaw_rate", "safety", "v_rep", "risk", "psi_r", "psi_rep")
INT_FIELDS = ("waypoint_index", "event", "done")


def _close(got: float, want: float) -> bool:
    # The vectors are float64; the planner runs in float32.
    return math.isclose(got, want, rel_tol=1e-3, abs_tol=1e-3)


def test_vectors_copy_is_the_spec_s():
    """The repository's copy of the worked vectors is the spec's file, byte for byte."""
    from tests.conftest import SPEC_VECTORS, VECTORS
    from tests.fil_support import require

    # Skipped without the spec beside the repository; with CI=true (CI has it) a failure.
    require(
        SPEC_VECTORS.exists(),
        f"needs the spec's vectors at {SPEC_VECTORS} (NANONAV_SHARED or ../shared)",
    )
    assert VECTORS.read_bytes() == SPEC_VECTORS.read_bytes()


def test_vectors_cover_every_branch(planner_vectors):
    """The vectors exercise each decided point, so replaying them is meaningful."""
    steps = [c for s in planner_vectors["scenarios"] for c in s["calls"] if c["op"] == "step"]
    events = {c["expect"]["event"] for c in steps}
    assert events == {0, 1, 2}
    assert any(c["expect"]["v_rep"] > 0 for c in steps)
    assert any(c["expect"]["v_rep"] < 0 for c in steps)
    assert any(abs(c["expect"]["yaw_rate"]) == 60.0 for c in steps)
    assert any(0 < abs(c["expect"]["yaw_rate"]) < 60.0 for c in steps)


def test_every_vector_matches(planner_vectors):
    mismatches = []
    checked = 0
    for si, scenario in enumerate(planner_vectors["scenarios"]):
        planner = Planner(PlannerConfig.default().replace(**scenario["config"]))
        wp = scenario["waypoints"]
        planner.set_waypoints(list(zip(wp[0::2], wp[1::2], strict=True)))
        for ci, call in enumerate(scenario["calls"]):
            if call["op"] == "none":
                planner.observe_none()
            elif call["op"] == "box":
                planner.observe_box(*call["args"])
            else:
                out = planner.step(*call["args"])
                for name in FLOAT_FIELDS:
                    checked += 1
                    if not _close(getattr(out, name), call["expect"][name]):
                        mismatches.append((si, ci, name, getattr(out, name), call["expect"][name]))
                for name in INT_FIELDS:
                    checked += 1
                    if getattr(out, name) != call["expect"][name]:
                        mismatches.append((si, ci, name, getattr(out, name), call["expect"][name]))
    assert checked > 2000
    assert mismatches == []


def test_defaults_are_the_papers():
    cfg = PlannerConfig.default()
    assert cfg.k_vel == 1.5
    assert (cfg.alpha, cfg.beta, cfg.v_max, cfg.yaw_rate_max) == (0.5, 0.5, 1.0, 60.0)
    assert cfg.margin_px == 20.0
    assert math.isclose(cfg.dt, 0.2, rel_tol=1e-6)
    assert math.isclose(cfg.target_radius, 0.1, rel_tol=1e-6)


def test_centred_box_steers_towards_the_target():
    """L == R is decided by the sign of the last psi_r."""
    for target_y, expected_sign in ((1.0, 1.0), (-1.0, -1.0)):
        planner = Planner()
        planner.set_waypoints([(4.0, target_y)])
        planner.step(0.0, 0.0, 0.0)  # psi_r takes the target's side
        planner.observe_box(112.0, 50.0, 212.0, 150.0, 324.0)  # centred on 162
        assert math.copysign(1.0, planner.v_rep) == expected_sign


def test_no_obstacle_decays_the_repulsion():
    planner = Planner()
    planner.set_waypoints([(4.0, 0.0)])
    planner.observe_box(0.0, 0.0, 200.0, 100.0, 324.0)
    before = abs(planner.v_rep)
    planner.observe_none()
    assert before > 0
    assert abs(planner.v_rep) == pytest.approx(before / 2)
    assert planner.safety > 0.5


def test_waypoints_then_final_then_zeros():
    planner = Planner()
    planner.set_waypoints([(0.0, 0.0), (1.0, 0.0)])
    first = planner.step(0.0, 0.0, 0.0)
    assert (first.event, first.waypoint_index, first.done) == (1, 1, 0)
    moving = planner.step(0.5, 0.0, 0.0)
    assert moving.v_forward == pytest.approx(0.5, rel=1e-5)
    final = planner.step(0.95, 0.0, 0.0)
    assert (final.event, final.done) == (2, 1)
    after = planner.step(0.0, 0.0, 90.0)
    assert (after.v_forward, after.yaw_rate, after.event, after.done) == (0.0, 0.0, 0, 1)


def _raw_state(planner: Planner) -> bytes:
    return bytes(ffi.buffer(planner._p))


@pytest.mark.parametrize(
    "box",
    [
        (math.nan, 0, 10, 10, 324),
        (0, 0, math.inf, 10, 324),
        (20, 0, 10, 10, 324),  # xM < xm
        (0, 20, 10, 10, 324),  # yM < ym
        (0, 0, 10, 10, 0),
        (0, 0, 10, 10, -324),
    ],
)
def test_invalid_box_is_rejected_without_change(box):
    planner = Planner()
    planner.observe_box(0, 0, 200, 100, 324)
    before = _raw_state(planner)
    with pytest.raises(ValueError):
        planner.observe_box(*box)
    assert _raw_state(planner) == before


@pytest.mark.parametrize(
    "points",
    [[], [(0.0, math.nan)], [(float(i), 0.0) for i in range(lib.PLANNER_MAX_WAYPOINTS + 1)]],
)
def test_invalid_waypoints_are_rejected_without_change(points):
    planner = Planner()
    planner.set_waypoints([(1.0, 2.0)])
    before = _raw_state(planner)
    with pytest.raises(ValueError):
        planner.set_waypoints(points)
    assert _raw_state(planner) == before


def test_invalid_pose_outputs_zeros_without_change():
    planner = Planner()
    planner.set_waypoints([(3.0, 0.0)])
    before = _raw_state(planner)
    out = ffi.new("planner_output_t *")
    assert lib.planner_step(planner._p, math.nan, 0.0, 0.0, out) == lib.PLANNER_ERR_INVALID
    assert (out.v_forward, out.yaw_rate) == (0.0, 0.0)
    assert _raw_state(planner) == before


def test_invalid_config_is_refused():
    with pytest.raises(ValueError):
        PlannerConfig.default().replace(alpha=0.0).to_c()
    with pytest.raises(ValueError):
        PlannerConfig.default().replace(risk_max=0.1).to_c()
    with pytest.raises(ValueError):
        PlannerConfig.default().replace(dt=math.nan).to_c()
    with pytest.raises(ValueError):  # would overflow v_rep to inf
        PlannerConfig.default().replace(k_vel=1e30).to_c()
    with pytest.raises(ValueError):
        PlannerConfig.default().replace(v_max=math.inf).to_c()


# ---- properties for any finite input ----

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
pixel = st.floats(min_value=-1000, max_value=2000, allow_nan=False, allow_infinity=False)
width = st.floats(min_value=1.0, max_value=2000.0)
any_float = st.floats(allow_nan=True, allow_infinity=True, width=32)
k_vel = st.sampled_from([0.5, 0.7, 1.0, 1.5, 2.0])

box = st.tuples(pixel, pixel, pixel, pixel, width).map(
    lambda b: (min(b[0], b[2]), min(b[1], b[3]), max(b[0], b[2]), max(b[1], b[3]), b[4])
)
observation = st.one_of(st.none(), box)


@settings(max_examples=300, deadline=None)
@given(
    k=k_vel,
    waypoints=st.lists(st.tuples(finite, finite), min_size=1, max_size=4),
    script=st.lists(st.tuples(observation, st.tuples(finite, finite, finite)), max_size=20),
)
def test_outputs_are_finite_and_bounded(k, waypoints, script):
    planner = Planner(PlannerConfig.default().replace(k_vel=k))
    planner.set_waypoints(waypoints)
    cfg = planner.config
    for obs, pose in script:
        if obs is None:
            planner.observe_none()
        else:
            planner.observe_box(*obs)
        out = planner.step(*pose)
        values = [getattr(out, f) for f in FLOAT_FIELDS]
        assert all(math.isfinite(v) for v in values), out
        assert abs(out.yaw_rate) <= cfg.yaw_rate_max
        assert 0.0 <= out.v_forward <= cfg.v_max
        assert 0.0 <= out.safety <= 1.0
        assert 0.0 <= out.risk <= 1.0
        assert -180.0 < out.psi_r <= 180.0
        assert abs(out.v_rep) <= k * 1.0001  # |WoI| <= W/2


@settings(max_examples=300, deadline=None)
@given(args=st.tuples(any_float, any_float, any_float, any_float, any_float))
def test_any_box_either_applies_or_leaves_state_unchanged(args):
    planner = Planner()
    planner.observe_box(0, 0, 200, 100, 324)
    before = _raw_state(planner)
    rc = lib.planner_observe_box(planner._p, *args)
    if rc != lib.PLANNER_OK:
        assert _raw_state(planner) == before
    else:
        assert all(math.isfinite(a) for a in args)
        assert math.isfinite(planner.v_rep) and 0.0 <= planner.safety <= 1.0


@pytest.mark.parametrize("width", [1.401298464324817e-45, 1e-30, 0.5])
def test_an_image_under_a_pixel_wide_is_refused(width):
    # Half of a denormal width underflows to 0: the width of interest would be 0 / 0.
    planner = Planner()
    planner.observe_box(0, 0, 200, 100, 324)
    before = _raw_state(planner)
    assert lib.planner_observe_box(planner._p, 0.0, 0.0, 0.0, 0.0, width) == lib.PLANNER_ERR_INVALID
    assert _raw_state(planner) == before
