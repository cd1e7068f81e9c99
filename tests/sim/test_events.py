"""Differentiable events: the straight-through gate, continuation, time of impact.

Each option is off by default; each test checks the option's documented
gradient contract (kdiff.model.controllers, kdiff.sim) in float64 on a tiny problem.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from kdiff.config import SimParams
from kdiff.model import controllers
from kdiff.model.controllers import Conclusions

pytestmark = pytest.mark.usefixtures("x64_module")

RANGES = (50.0, 50.0, 50.0)


def controller(gate: str) -> controllers.ControllerParams:
    return controllers.ControllerParams(
        goal=controllers.default_goal_params(),
        avoid=controllers.default_avoid_params(RANGES),
        gate=gate,
    )


def readings_grid() -> jax.Array:
    """Readings inside, at and beyond the range, shape (K, 3) mm."""
    key = jax.random.key(3)
    inside = jax.random.uniform(key, (40, 3), jnp.float64, 5.0, 60.0)
    edge = jnp.array([[50.0, 50.0, 50.0], [49.9, 50.0, 50.0], [50.0, 20.0, 55.0]])
    return jnp.concatenate([inside, edge])


def test_straight_through_gate_is_the_hard_gate_forward():
    r, ranges = readings_grid(), jnp.asarray(RANGES)
    gate = jax.vmap(controllers.gate_weight, in_axes=(0, None, None))
    hard = gate(r, ranges, controller("hard"))
    st = gate(r, ranges, controller("straight_through"))
    np.testing.assert_array_equal(st, hard)
    assert set(np.unique(np.asarray(st))) == {0.0, 1.0}


def test_straight_through_gate_has_the_smooth_gate_s_derivative():
    r, ranges = readings_grid(), jnp.asarray(RANGES)

    def grad_of(gate):
        g = jax.grad(controllers.gate_weight)
        return jax.vmap(g, in_axes=(0, None, None))(r, ranges, controller(gate))

    smooth = grad_of("smooth")
    np.testing.assert_array_equal(grad_of("straight_through"), smooth)
    assert np.any(np.asarray(smooth) != 0.0)
    assert np.all(np.asarray(grad_of("hard")) == 0.0)


@pytest.mark.slow
def test_straight_through_speeds_are_hard_forward_plus_a_switch_term_backward():
    pose = kdiff.model.robot.Pose(jnp.array(0.0), jnp.array(0.0), jnp.array(0.3))
    target = jnp.array([300.0, 100.0])
    ranges = jnp.asarray(RANGES)
    ctrl = controller("smooth")

    def speeds(readings, gate):
        return controllers.wheel_speeds(
            pose, target, readings, ranges, controller(gate)
        )[0]

    v_goal = kdiff.model.fuzzy.infer(ctrl.goal, controllers.goal_inputs(pose, target))[
        0
    ]
    for readings in (jnp.array([45.0, 48.0, 50.0]), jnp.array([50.0, 50.0, 50.0])):
        hard, st = speeds(readings, "hard"), speeds(readings, "straight_through")
        np.testing.assert_array_equal(st, hard)
        # d v_st = d v_hard + (v_avoid - v_goal) d w_smooth (the contract).
        v_avoid = kdiff.model.fuzzy.infer(ctrl.avoid, readings)[0]
        dw = jax.grad(controllers.gate_weight)(readings, ranges, ctrl)
        expected = jax.jacobian(speeds)(readings, "hard") + jnp.outer(
            v_avoid - v_goal, dw
        )
        jac = jax.jacobian(speeds)(readings, "straight_through")
        np.testing.assert_allclose(jac, expected, rtol=1e-12, atol=1e-12)
        assert np.any(np.asarray(dw) != 0.0)


def rollout_case(gate: str, time_of_impact: bool = False, max_steps: int = 160):
    cfg = kdiff.preset("khepera", gate=gate, max_steps=max_steps)
    cfg = dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, time_of_impact=time_of_impact)
    )
    sc = kdiff.make_scenario(
        (0.0, 0.0), (100.0, 200.0), [(100.0, 100.0)], robot_radius_mm=35.0
    )
    return cfg, sc


def test_straight_through_rollout_is_bit_identical_to_the_hard_one():
    hard = jax.jit(kdiff.rollout)(*rollout_case("hard"))
    st = jax.jit(kdiff.rollout)(*rollout_case("straight_through"))
    assert np.any(np.asarray(hard[0].avoid_weight) == 1.0)  # it switched
    leaves = jax.tree_util.tree_leaves
    for a, b in zip(leaves(hard), leaves(st), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.slow
def test_straight_through_gradient_through_a_rollout_is_finite_and_sees_the_switch():
    def cost(avoid, gate):
        cfg, sc = rollout_case(gate)
        cfg = kdiff.config.with_conclusions(cfg, Conclusions(avoid=avoid))
        return kdiff.rollout(cfg, sc)[1].path_length_mm

    avoid = rollout_case("hard")[0].controller.avoid.conclusions
    g_st = jax.grad(cost)(avoid, "straight_through")
    g_hard = jax.grad(cost)(avoid, "hard")
    assert np.all(np.isfinite(g_st))
    assert not np.allclose(g_st, g_hard)


def test_preset_accepts_the_straight_through_gate_and_rejects_others():
    assert kdiff.preset(gate="straight_through").controller.gate == "straight_through"
    with pytest.raises(ValueError, match="gate"):
        kdiff.preset(gate="soft")


def test_continuation_sharpens_geometrically_from_start_to_end():
    k = jax.jit(controllers.continuation_sharpness, static_argnums=(1, 2, 3))
    values = np.array([k(i, 11, 5.0, 320.0) for i in range(13)])
    np.testing.assert_allclose(values[[0, 5, 10]], [5.0, 40.0, 320.0], rtol=1e-12)
    assert np.all(np.diff(values[:11]) > 0)
    np.testing.assert_array_equal(values[10:], 320.0)
    ctrl = controllers.with_gate_sharpness(controller("smooth"), values[3])
    assert float(ctrl.gate_sharpness) == values[3]


@pytest.mark.parametrize(
    "args, field",
    [((0, 0), "num_iterations"), ((0, 5, 0.0), "start"), ((0, 5, 1.0, -2.0), "end")],
)
def test_continuation_rejects_bad_settings_by_name(args, field):
    with pytest.raises(ValueError, match=field):
        controllers.continuation_sharpness(*args)


def test_time_of_impact_is_off_by_default_and_validated():
    assert SimParams().time_of_impact is False
    assert kdiff.preset().sim.time_of_impact is False
    with pytest.raises(ValueError, match="time_of_impact"):
        SimParams(time_of_impact=1)


def straight_run(time_of_impact: bool, heading_rad: float = 0.0):
    """Path length to a target 30 mm away, per speed scale of the goal rules.

    The robot starts facing the target (a straight run) or ``heading_rad`` off
    it (a curve whose length depends smoothly on the scale).
    """
    cfg = kdiff.preset("paper", max_steps=60)
    cfg = dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, time_of_impact=time_of_impact)
    )
    sc = kdiff.make_scenario(
        (0.0, 0.0), (30.0, 0.0), [(400.0, 400.0)], heading_rad=heading_rad
    )
    goal = cfg.controller.goal.conclusions

    def length(scale):
        c = kdiff.config.with_conclusions(cfg, Conclusions(goal=scale * goal))
        metrics = kdiff.rollout(c, sc)[1]
        return metrics.path_length_mm, metrics.steps

    return jax.jit(jax.vmap(length)), jax.jit(jax.grad(lambda s: length(s)[0]))


def test_time_of_impact_makes_the_path_length_continuous_at_arrival():
    scales = jnp.linspace(0.8, 1.2, 801)
    jumps, smooth = {}, {}
    for toi in (False, True):
        lengths, steps = straight_run(toi, 0.6)[0](scales)
        lengths, steps = np.asarray(lengths), np.asarray(steps)
        assert len(np.unique(steps)) >= 3  # the arrival step changes
        event = np.nonzero(np.diff(steps))[0]
        diffs = np.abs(np.diff(lengths))
        jumps[toi], smooth[toi] = diffs[event], np.delete(diffs, event).max()
    # Without it a piece of the last step (~0.2 mm at the slow arrival speed)
    # is gained or lost at every arrival event: far above the smooth change
    # between neighbouring scales.
    assert np.min(jumps[False]) > 10 * smooth[False]
    # With it the events are no larger than the smooth changes: continuous.
    assert np.max(jumps[True]) <= smooth[True]
    # Straight to the circle: the length is the distance minus the tolerance.
    lengths, _ = straight_run(True)[0](scales)
    np.testing.assert_allclose(lengths, 28.0, atol=1e-6)


def test_time_of_impact_gradient_matches_finite_differences():
    lengths, grad = straight_run(True, 0.6)
    for s in (0.9, 1.05):
        h = 1e-6
        fd = (lengths(jnp.array([s + h]))[0] - lengths(jnp.array([s - h]))[0]) / (2 * h)
        np.testing.assert_allclose(grad(jnp.array(s)), fd[0], atol=1e-6)
