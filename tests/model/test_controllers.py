"""Tests of the goal-seeking and avoidance controllers and the switch."""

from __future__ import annotations

import dataclasses
import math

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import jax.test_util
import numpy as np
import pytest
from hypothesis import given, settings

import kdiff
from kdiff.model import controllers, fuzzy, sensors
from kdiff.model.robot import Pose

pytestmark = pytest.mark.usefixtures("x64_module")

FAR_TARGET = (1000.0, 0.0)


@pytest.fixture(scope="module", params=["short", "long"])
def setup(request, x64_module):
    """(controller params, input ranges) of the paper preset for one sensor."""
    cfg = kdiff.preset("paper", request.param)
    return cfg.controller, sensors.input_ranges(cfg.sensors)


@jax.jit
def goal_speeds(params, x, y, heading, target):
    inputs = controllers.goal_inputs(Pose(x, y, heading), target)
    return fuzzy.infer(params, inputs)[0]


@jax.jit
def avoid_speeds(params, readings):
    return fuzzy.infer(params, readings)[0]


@jax.jit
def speeds(params, pose, target, readings, ranges):
    return controllers.wheel_speeds(pose, target, readings, ranges, params)


def _target_loss(x, y, heading, target, params, ranges):
    v, _ = controllers.wheel_speeds(Pose(x, y, heading), target, ranges, ranges, params)
    e, rho = controllers.goal_inputs(Pose(x, y, heading), target)
    return jnp.sum(v) + e + rho


target_loss_and_grad = jax.jit(jax.value_and_grad(_target_loss, argnums=(0, 1, 2, 3)))


@jax.jit
def gate(readings, ranges, params):
    return controllers.gate_weight(readings, ranges, params)


def pose(x=0.0, y=0.0, a=0.0) -> Pose:
    return Pose(jnp.asarray(x), jnp.asarray(y), jnp.asarray(a))


def turn_right(v) -> float:
    """Positive when the robot turns right (clockwise): vL > vR."""
    return float(v[0] - v[1])


# --- goal seeking --------------------------------------------------------------


@given(
    x=st.floats(-300, 300),
    y=st.floats(-300, 300),
    heading=st.floats(-math.pi, math.pi),
    bearing=st.floats(0.05, math.pi - 0.05),
    side=st.sampled_from([1.0, -1.0]),
    distance=st.floats(5.0, 500.0),
)
@settings(max_examples=60, deadline=None)
def test_goal_controller_turns_toward_the_side_of_the_target(
    x, y, heading, bearing, side, distance
):
    goal = controllers.default_goal_params()
    angle = heading + side * bearing  # target on the left for side = +1
    target = jnp.array([x + distance * math.cos(angle), y + distance * math.sin(angle)])
    v = goal_speeds(goal, jnp.asarray(x), jnp.asarray(y), jnp.asarray(heading), target)
    # Target on the left: the right wheel is faster (vR > vL).
    assert side * float(v[1] - v[0]) > 0.0


@pytest.mark.parametrize("distance", [20.0, 100.0, 400.0])
def test_goal_controller_drives_straight_at_a_target_ahead(distance):
    goal = controllers.default_goal_params()
    v = goal_speeds(
        goal,
        1.0,
        2.0,
        0.3,
        jnp.array([1.0, 2.0]) + distance * jnp.array([math.cos(0.3), math.sin(0.3)]),
    )
    assert float(v[0]) == pytest.approx(float(v[1]), abs=1e-9)
    assert float(v[0]) > 0.0


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_goal_controller_has_no_forward_speed_with_the_target_abeam(side):
    # The documented anti-orbit design: forward speed crosses 0 at |e| = pi/2.
    goal = controllers.default_goal_params()
    v = goal_speeds(goal, 0.0, 0.0, 0.0, jnp.array([0.0, side * 200.0]))
    assert abs(float(v[0] + v[1]) / 2) < 0.05
    assert side * float(v[1] - v[0]) > 50.0


def test_goal_controller_forward_speed_grows_with_distance_to_its_plateau():
    goal = controllers.default_goal_params()
    forward = [
        float(jnp.mean(goal_speeds(goal, 0.0, 0.0, 0.0, jnp.array([d, 0.0]))))
        for d in (0.0, 50.0, 100.0, 200.0, 300.0, 600.0)
    ]
    assert forward == sorted(forward)
    # Far and dead ahead, the off-axis sets (membership exp(-2) each, forward
    # -exp(-2) of cruise) still pull the blend below the 120 mm/s cruise.
    e2 = math.exp(-2.0)
    plateau = 120.0 * (1.0 - 2.0 * e2 * e2) / (1.0 + 2.0 * e2)
    assert forward[-1] == pytest.approx(plateau, rel=1e-9)


def test_goal_inputs_and_speeds_are_nan_free_at_the_target_itself(setup):
    params, ranges = setup
    target = jnp.array([40.0, -25.0])
    inputs = controllers.goal_inputs(pose(40.0, -25.0, 1.2), target)
    np.testing.assert_array_equal(inputs, [0.0, 0.0])

    args = (jnp.asarray(40.0), jnp.asarray(-25.0), jnp.asarray(1.2), target)
    value, grads = target_loss_and_grad(*args, params, ranges)
    assert np.isfinite(value)
    for g in grads:
        assert np.all(np.isfinite(g))


@given(dx=st.floats(-200, 200), dy=st.floats(-200, 200), heading=st.floats(-3.1, 3.1))
@settings(max_examples=40, deadline=None)
def test_goal_inputs_are_the_wrapped_bearing_error_and_the_distance(dx, dy, heading):
    rho = math.hypot(dx, dy)
    e, d = (
        float(v)
        for v in controllers.goal_inputs(pose(0.0, 0.0, heading), jnp.array([dx, dy]))
    )
    assert d == pytest.approx(rho, abs=1e-9)
    if rho > 1e-6:
        want = math.atan2(dy, dx) - heading
        assert math.cos(e - want) == pytest.approx(1.0, abs=1e-9)
        assert -math.pi <= e <= math.pi


# --- obstacle avoidance ------------------------------------------------------------


@pytest.mark.parametrize("front", [0.5, 1.0])
def test_avoidance_turns_away_from_the_closer_side(setup, front):
    params, ranges = setup
    f = front * float(ranges[1])
    left_close = avoid_speeds(params.avoid, jnp.array([10.0, f, 50.0]))
    right_close = avoid_speeds(params.avoid, jnp.array([50.0, f, 10.0]))
    assert turn_right(left_close) > 20.0
    assert turn_right(right_close) < -20.0


@given(
    near=st.floats(0.0, 50.0),
    gap=st.floats(0.0, 50.0),
    front=st.floats(0.0, 1.0),
)
@settings(max_examples=100, deadline=None)
def test_avoidance_never_turns_toward_a_closer_left_side(setup, near, gap, front):
    params, ranges = setup
    far = min(near + gap, 50.0)
    if far <= near:
        return
    v = avoid_speeds(params.avoid, jnp.array([near, front * float(ranges[1]), far]))
    assert turn_right(v) > 0.0


@given(
    near=st.floats(0.0, 50.0),
    gap=st.floats(25.0, 50.0),
    front=st.floats(0.0, 1.0),
)
@settings(max_examples=100, deadline=None)
def test_avoidance_turns_left_when_the_right_side_is_clearly_closer(
    setup, near, gap, front
):
    # The default right-turn tie-break outweighs a right side closer by less
    # than about 17 mm; beyond that the robot turns away from it.
    params, ranges = setup
    far = near + gap
    if far > 50.0:
        return
    v = avoid_speeds(params.avoid, jnp.array([far, front * float(ranges[1]), near]))
    assert turn_right(v) < 0.0


@pytest.mark.parametrize("side", [0.0, 20.0, 40.0])
@pytest.mark.parametrize("front", [0.0, 5.0, 15.0])
def test_avoidance_turns_on_a_symmetric_head_on_reading_instead_of_deadlocking(
    setup, side, front
):
    params, _ = setup
    v = avoid_speeds(params.avoid, jnp.array([side, front, side]))
    assert turn_right(v) > 30.0  # turns right by default, never (0, 0)


def test_avoidance_drives_straight_at_cruise_when_nothing_is_near():
    conclusions = controllers.default_avoidance_conclusions()
    assert conclusions.shape == (27, 2)
    np.testing.assert_allclose(conclusions[26], [120.0, 120.0])  # far, far, far
    # Near front, far sides: turn on the spot (zero forward speed).
    near_front = conclusions[2 * 9 + 0 * 3 + 2]
    assert near_front[0] == -near_front[1] != 0.0


def test_avoid_params_cover_each_input_universe_with_three_sets():
    params = controllers.default_avoid_params((50.0, 300.0, 50.0))
    np.testing.assert_allclose(
        params.centers, [[0, 25, 50], [0, 150, 300], [0, 25, 50]]
    )
    np.testing.assert_allclose(params.widths[1], [75.0] * 3)
    fuzzy.check_params(params)


# --- switching ----------------------------------------------------------------------


@given(fractions=st.lists(st.floats(0.0, 1.5), min_size=3, max_size=3))
@settings(max_examples=60, deadline=None)
def test_hard_gate_selects_avoidance_exactly_when_a_reading_is_below_range(
    setup, fractions
):
    params, ranges = setup
    params = dataclasses.replace(params, ignore_beyond_target=False)
    readings = jnp.minimum(jnp.asarray(fractions) * ranges, ranges)
    p = pose(0.0, 0.0, 0.4)
    target = jnp.array(FAR_TARGET)
    v, w = speeds(params, p, target, readings, ranges)
    seen = bool(np.any(np.asarray(readings) < np.asarray(ranges)))
    assert float(w) == float(seen)
    want = (
        avoid_speeds(params.avoid, readings)
        if seen
        else goal_speeds(params.goal, p.x_mm, p.y_mm, p.heading_rad, target)
    )
    np.testing.assert_array_equal(v, want)


def test_hard_gate_treats_a_reading_equal_to_its_range_as_nothing_seen(setup):
    params, ranges = setup
    assert float(gate(ranges, ranges, params)) == 0.0
    just_below = ranges.at[2].add(-1e-9)
    assert float(gate(just_below, ranges, params)) == 1.0


def smooth(params, sharpness=None):
    kwargs = {"gate": "smooth"}
    if sharpness is not None:
        kwargs["gate_sharpness"] = sharpness
    return dataclasses.replace(params, **kwargs)


@given(fractions=st.lists(st.floats(0.0, 1.0), min_size=3, max_size=3))
@settings(max_examples=60, deadline=None)
def test_smooth_gate_is_a_weight_in_zero_one(setup, fractions):
    params, ranges = setup
    w = float(gate(jnp.asarray(fractions) * ranges, ranges, smooth(params)))
    assert 0.0 <= w <= 1.0


def test_smooth_gate_is_near_zero_with_nothing_seen_and_one_deep_inside(setup):
    params, ranges = setup
    nothing = float(gate(ranges, ranges, smooth(params)))
    # Default sharpness 40: three sigmoid(-4) tails leak about 5 %.
    assert nothing < 0.06
    sharper = float(gate(ranges, ranges, smooth(params, 200.0)))
    assert sharper < 1e-8
    deep = jnp.array([float(ranges[0]), 0.0, float(ranges[2])])
    assert float(gate(deep, ranges, smooth(params))) > 0.999


def test_smooth_gate_rises_monotonically_as_an_obstacle_approaches(setup):
    params, ranges = setup
    ws = [
        float(
            gate(jnp.array([50.0, f * float(ranges[1]), 50.0]), ranges, smooth(params))
        )
        for f in np.linspace(1.0, 0.0, 11)
    ]
    assert all(b > a for a, b in zip(ws, ws[1:], strict=False))


def test_smooth_gate_is_differentiable_and_blends_the_two_controllers(setup):
    params, ranges = setup
    params = smooth(params)
    readings = jnp.array([50.0, 0.85 * float(ranges[1]), 50.0])
    p, target = pose(0.0, 0.0, 0.3), jnp.array(FAR_TARGET)

    def weight(readings):
        return gate(readings, ranges, params)

    grad = jax.grad(weight)(readings)
    assert np.all(np.isfinite(grad)) and float(grad[1]) < 0.0
    jax.test_util.check_grads(weight, (readings,), order=1, modes=("fwd", "rev"))
    v, w = speeds(params, p, target, readings, ranges)
    v_avoid = avoid_speeds(params.avoid, readings)
    v_goal = goal_speeds(params.goal, p.x_mm, p.y_mm, p.heading_rad, target)
    np.testing.assert_allclose(v, w * v_avoid + (1 - w) * v_goal, rtol=1e-12)
    assert 0.05 < float(w) < 0.95


@pytest.mark.parametrize(
    "ignore, reading, avoid_acts",
    [(True, 40.0, False), (False, 40.0, True), (True, 20.0, True), (False, 20.0, True)],
)
def test_readings_beyond_the_target_are_ignored_only_when_asked(
    setup, ignore, reading, avoid_acts
):
    params, ranges = setup
    params = dataclasses.replace(params, ignore_beyond_target=ignore)
    target = jnp.array([30.0, 0.0])  # 30 mm straight ahead
    readings = ranges.at[1].set(reading)
    v, w = speeds(params, pose(), target, readings, ranges)
    assert float(w) == float(avoid_acts)
    if not avoid_acts:
        np.testing.assert_array_equal(
            v, goal_speeds(params.goal, 0.0, 0.0, 0.0, target)
        )


def test_unknown_gate_is_rejected_naming_the_field():
    goal = controllers.default_goal_params()
    with pytest.raises(ValueError, match=r"ControllerParams.gate.*'soft'"):
        controllers.ControllerParams(goal, goal, gate="soft")
