"""The GA with a gradient line search (kdiff.optim.gradient_ga) at toy size:
the GA's budget, the GA's own costs, the gradient at the best,
the line-search slots, bit-identical resume, and clear errors."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import TOY_MAX_STEPS, toy_problem
from jax.flatten_util import ravel_pytree

import kdiff
from kdiff.model.controllers import Conclusions
from kdiff.optim import run
from kdiff.optim.genetic import conclusion_fitness, default_ga_params, genetic
from kdiff.optim.gradient_ga import gradient_ga, line_search_points
from kdiff.optim.objective import conclusion_cost

MAX_STEPS = TOY_MAX_STEPS
KEY = jax.random.key(7)
PARAMS = default_ga_params(population_size=8)


problem = toy_problem  # shared with the other optimiser tests


def x0():
    return Conclusions.of(problem()[0].controller)


def optimizer(**options):
    # One setting for every run below, so they share one compiled kernel.
    cfg, sc = problem()
    return gradient_ga(
        cfg,
        sc,
        x0(),
        ga_params=PARAMS,
        num_line_search=3,
        step_range_mm_s=(1.0, 9.0),
        **options,
    )


@functools.cache
def runs(num_steps):
    return run(optimizer(), KEY, x0(), num_steps)


def test_line_search_points_move_by_the_rms_step_against_the_gradient():
    x = jnp.array([0.0, 10.0, -5.0, 2.0])
    g = jnp.array([3.0, 0.0, -4.0, 0.0])
    pts = line_search_points(x, g, jnp.array([1.0, 4.0]), -100.0, 100.0)
    step = np.asarray(pts - x)
    np.testing.assert_allclose(np.sqrt(np.mean(step**2, axis=1)), [1.0, 4.0], 1e-6)
    np.testing.assert_allclose(step[1], -4.0 * 2.0 * np.array([0.6, 0, -0.8, 0]), 1e-6)
    still = line_search_points(x, jnp.zeros(4), jnp.array([1.0, 4.0]), -100.0, 100.0)
    np.testing.assert_array_equal(np.asarray(still), np.tile(np.asarray(x), (2, 1)))
    clipped = line_search_points(x, g, jnp.array([100.0]), -20.0, 20.0)
    assert float(jnp.max(jnp.abs(clipped))) <= 20.0


@pytest.mark.slow
def test_budget_is_the_ga_s_and_the_best_never_gets_worse():
    cfg, sc = problem()
    res = runs(3)
    ga_res = run(genetic(cfg, sc, PARAMS), KEY, x0(), 3)
    np.testing.assert_array_equal(
        res.history["robot_steps"], ga_res.history["robot_steps"]
    )
    np.testing.assert_array_equal(
        res.history["robot_steps"], MAX_STEPS * (8 + 6 * np.arange(1, 4))
    )
    assert int(res.state.ga.evaluations) == 8 + 3 * 6
    assert np.all(np.diff(res.history["best_cost"]) <= 0)
    assert res.best_cost <= float(conclusion_cost(x0(), cfg, sc))


@pytest.mark.slow
def test_costs_are_the_ga_s_fitness_and_grad_the_best_s_own_gradient():
    cfg, sc = problem()
    _, unravel = ravel_pytree(x0())
    st = dataclasses.replace(
        cfg, controller=dataclasses.replace(cfg.controller, gate="straight_through")
    )
    fitness, _, _ = conclusion_fitness(cfg, sc, x0())
    for num_steps in (1, 2, 3, 4):  # each step finds a new best: a fresh gradient
        state = runs(num_steps).state
        # Scored by the GA's own (hard-gate, forward-only) fitness; the batch
        # sizes differ (children vs the whole population): an ulp apart.
        np.testing.assert_allclose(
            state.ga.fitness, fitness(state.ga.population), rtol=1e-6
        )
        best = state.ga.population[jnp.argmin(state.ga.fitness)]
        ref = jax.grad(lambda f: conclusion_cost(unravel(f), st, sc))(best)
        np.testing.assert_allclose(state.grad, ref, rtol=1e-4, atol=1e-4)
        assert float(jnp.linalg.norm(state.grad)) > 0


def test_the_best_s_gradient_is_kept_while_no_child_beats_it():
    state = runs(1).state
    b = int(jnp.argmin(state.ga.fitness))
    unbeatable = state.ga.fitness.at[b].set(-1e9)
    marker = jnp.arange(state.grad.shape[0], dtype=state.grad.dtype) - 10.0
    state = state._replace(ga=state.ga._replace(fitness=unbeatable), grad=marker)
    new, info = jax.jit(optimizer().step)(jax.random.key(5), state)
    assert int(jnp.argmin(new.ga.fitness)) == 0  # the old best leads, unbeaten
    np.testing.assert_array_equal(new.grad, marker)  # not re-taken
    assert not bool(info.nan_gradient)
    expected = line_search_points(
        state.ga.population[b],
        marker,
        jnp.array([1.0, 3.0, 9.0]),
        PARAMS.lower,
        PARAMS.upper,
    )
    np.testing.assert_allclose(new.ga.population[-3:], expected, rtol=1e-5, atol=1e-4)


def test_the_last_slots_are_the_line_search_from_the_best():
    before, after = runs(1).state, runs(2).state
    b = int(jnp.argmin(before.ga.fitness))
    expected = line_search_points(
        before.ga.population[b],
        before.grad,
        jnp.array([1.0, 3.0, 9.0]),
        PARAMS.lower,
        PARAMS.upper,
    )
    np.testing.assert_allclose(after.ga.population[-3:], expected, rtol=1e-5, atol=1e-4)
    assert float(jnp.linalg.norm(before.grad)) > 0


def test_resumed_runs_are_bit_identical(assert_resumes_bit_identical):
    assert_resumes_bit_identical(optimizer(), KEY, x0(), 4, plain=runs(4))


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"num_line_search": 0}, "num_line_search"),
        ({"num_line_search": 6}, "num_line_search"),
        ({"num_line_search": 2.0}, "num_line_search"),
        ({"step_range_mm_s": (4.0, 2.0)}, "step_range_mm_s"),
        ({"step_range_mm_s": (0.0, 2.0)}, "step_range_mm_s"),
        ({"step_range_mm_s": (1.0, float("inf"))}, "step_range_mm_s"),
        ({"step_range_mm_s": 3.0}, "step_range_mm_s"),
        ({"gradient_gate": "soft"}, "gradient_gate"),
        ({"gradient_sharpness": 0.0}, "gradient_sharpness"),
        ({"gradient_sharpness": float("nan")}, "gradient_sharpness"),
        ({"gradient_sharpness": "40"}, "gradient_sharpness"),
        ({"direction": "sideways"}, "direction"),
        ({"init_std_mm_s": 0.0}, "init_std_mm_s"),
        ({"init_std_mm_s": float("inf")}, "init_std_mm_s"),
        ({"init_std_mm_s": True}, "init_std_mm_s"),
        ({"both_signs": True, "num_line_search": 3}, "num_line_search"),
        ({"both_signs": 1}, "both_signs"),
    ],
)
def test_bad_settings_raise_naming_the_field(kwargs, field):
    cfg, sc = problem()
    with pytest.raises(ValueError, match=field):
        gradient_ga(cfg, sc, x0(), ga_params=PARAMS, **kwargs)


def test_the_random_direction_control_steps_the_same_lengths_off_the_gradient():
    opt = optimizer(direction="random")
    before = runs(1).state  # the same first population (same key, same init)
    after, _ = jax.jit(opt.step)(jax.random.key(3), before)
    b = int(jnp.argmin(before.ga.fitness))
    moved = np.asarray(after.ga.population[-3:] - before.ga.population[b])
    np.testing.assert_allclose(np.sqrt(np.mean(moved**2, axis=1)), [1, 3, 9], 1e-4)
    g = np.asarray(before.grad)
    cosine = moved[0] @ g / (np.linalg.norm(moved[0]) * np.linalg.norm(g))
    assert abs(cosine) < 0.9


def test_both_signs_steps_the_same_lengths_both_ways():
    from kdiff.optim.gradient_ga import LineSearchSettings, step_lengths

    one = LineSearchSettings(2, (2.0, 8.0), "straight_through", "gradient", False)
    both = one._replace(num_line_search=4, both_signs=True)
    np.testing.assert_allclose(step_lengths(one), [2.0, 8.0], rtol=1e-6)
    np.testing.assert_allclose(step_lengths(both), [2.0, 8.0, -2.0, -8.0], rtol=1e-6)
    x, g = jnp.zeros(4), jnp.array([1.0, 0.0, 0.0, 0.0])
    pts = line_search_points(x, g, step_lengths(both), -100.0, 100.0)
    np.testing.assert_allclose(pts[:, 0], [-4.0, -16.0, 4.0, 16.0], rtol=1e-6)


def test_a_smooth_gradient_gate_gives_the_smooth_rollout_s_gradient():
    # Only the direction comes from the gradient gate: its forward may differ.
    from kdiff.optim.gradient_ga import LineSearchSettings, _gradient_at

    cfg, sc = problem()
    flat, unravel = ravel_pytree(x0())
    settings = LineSearchSettings(2, (2.0, 8.0), "smooth", "gradient", False, 10.0)
    smooth = dataclasses.replace(
        cfg,
        controller=dataclasses.replace(
            cfg.controller, gate="smooth", gate_sharpness=10.0
        ),
    )
    grad, bad = _gradient_at(
        cfg, sc, kdiff.optim.objective.ObjectiveWeights(), settings, x0(), flat
    )
    ref = jax.grad(lambda f: conclusion_cost(unravel(f), smooth, sc))(flat)
    np.testing.assert_allclose(grad, ref, rtol=1e-5, atol=1e-5)
    assert not bool(bad) and float(jnp.linalg.norm(ref)) > 0


def test_a_second_anchor_draws_half_the_first_population_around_it():
    cfg, sc = problem()
    flat, unravel = ravel_pytree(x0())
    anchor = unravel(flat + 5.0)
    opt = optimizer(second_anchor=anchor)
    assert opt.settings["second_anchor"] is True
    state = opt.init(KEY, x0())
    expected = kdiff.optim.ga.core.initial_population(
        KEY, flat, PARAMS, second_anchor=ravel_pytree(anchor)[0]
    )
    # Jitted in the init: equal to rounding; the anchors exactly.
    np.testing.assert_allclose(state.ga.population, expected, rtol=1e-6, atol=1e-4)
    np.testing.assert_array_equal(state.ga.population[0], flat)
    np.testing.assert_array_equal(state.ga.population[4], flat + 5.0)
    fitness, _, _ = conclusion_fitness(cfg, sc, x0())
    np.testing.assert_allclose(state.ga.fitness, fitness(expected), rtol=1e-6)


def test_a_second_anchor_of_another_structure_is_rejected():
    cfg, sc = problem()
    with pytest.raises(ValueError, match="second_anchor"):
        gradient_ga(cfg, sc, x0(), ga_params=PARAMS, second_anchor=x0().avoid)


def test_init_std_spreads_the_first_population_and_keeps_its_anchor():
    flat, _ = ravel_pytree(x0())
    # The same noise, scaled: 4x the mutation std (8 mm/s) moves every
    # row but the seed 4x as far (the bounds, 300 mm/s, are not reached).
    default = optimizer().init(KEY, x0()).ga.population
    wide = optimizer(init_std_mm_s=32.0)
    assert wide.settings["init_std_mm_s"] == 32.0
    population = wide.init(KEY, x0()).ga.population
    np.testing.assert_array_equal(population[0], flat)
    np.testing.assert_allclose(
        population[1:] - flat, 4.0 * (default[1:] - flat), rtol=1e-4, atol=1e-3
    )
    expected = kdiff.optim.ga.core.initial_population(KEY, flat, PARAMS, 32.0)
    np.testing.assert_allclose(population, expected, rtol=1e-6, atol=1e-4)


def test_the_staged_step_is_the_step_traced_whole():
    """The step runs three jitted stages from Python (jit_step=False); traced
    whole (as kdiff.optim.warm_start traces it) it gives the same state."""
    opt = optimizer()
    assert opt.jit_step is False
    state = opt.init(jax.random.key(0), x0())
    key = jax.random.key(5)
    staged, info = opt.step(key, state)
    whole, whole_info = jax.jit(opt.step)(key, state)
    for a, b in zip(jax.tree.leaves(staged), jax.tree.leaves(whole), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(info.best_cost, whole_info.best_cost, rtol=1e-6)
