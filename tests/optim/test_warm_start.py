"""Two optimisers in sequence (kdiff.optim.warm_start) at toy size: the first
phase is the first optimiser's run, the second starts at its best, the budget
is the sum (the GA's exactly through WarmStartSpec), bit-identical resume,
one shared compilation, clear errors; and the per-step wall times of
fair_comparison.run_seeds."""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np
import pytest
from helpers import TOY_MAX_STEPS, toy_problem
from jax.flatten_util import ravel_pytree

import kdiff
from kdiff.model.controllers import Conclusions
from kdiff.optim import run
from kdiff.optim.full_horizon import cosine_adam, full_horizon
from kdiff.optim.genetic import default_ga_params, genetic
from kdiff.optim.gradient_ga import gradient_ga
from kdiff.optim.objective import conclusion_cost
from kdiff.optim.warm_start import warm_start
from kdiff.studies import protocol as fair_comparison

MAX_STEPS = TOY_MAX_STEPS
KEY = jax.random.key(7)
PARAMS = default_ga_params(population_size=8)  # 6 children a generation
FIRST = 3


def problem(target=None, obstacle=None):
    """The shared toy problem, or its configuration on another scenario."""
    cfg, sc = toy_problem()
    if target is None:
        return cfg, sc
    return cfg, kdiff.make_scenario((0.0, 0.0), target, [obstacle])


def x0():
    return Conclusions.of(problem()[0].controller)


def parts(cfg, sc):
    first = full_horizon(cfg, sc, optimizer=cosine_adam(5.0, FIRST))
    then = gradient_ga(
        cfg, sc, x0(), ga_params=PARAMS, num_line_search=2, step_range_mm_s=(1.0, 4.0)
    )
    return first, then


def optimizer(cfg=None, sc=None):
    if cfg is None:
        cfg, sc = problem()
    return warm_start(*parts(cfg, sc), FIRST)


@functools.cache
def runs(num_steps):
    return run(optimizer(), KEY, x0(), num_steps)


@pytest.mark.slow
def test_first_phase_is_the_first_optimiser_s_run_and_the_second_starts_at_its_best():
    cfg, sc = problem()
    first, _ = parts(cfg, sc)
    alone = run(first, jax.random.key(0), x0(), FIRST)  # deterministic: key unused
    res = runs(FIRST + 3)
    for field in ("cost", "best_cost", "robot_steps"):
        np.testing.assert_array_equal(res.history[field][:FIRST], alone.history[field])
    # Step FIRST: the gradient GA's init at the gradient's best (key folded
    # with 1), then its first generation, with the driver's step key.
    at_switch = run(optimizer(), KEY, x0(), FIRST + 1).state
    _, then = parts(cfg, sc)
    step_key = jax.random.fold_in(jax.random.split(KEY)[1], FIRST)
    seeded = then.init(jax.random.fold_in(step_key, 1), alone.best)
    np.testing.assert_array_equal(
        np.asarray(seeded.ga.population[0]), ravel_pytree(alone.best)[0]
    )
    expected, _ = jax.jit(then.step)(step_key, seeded)
    for a, b in zip(
        jax.tree.leaves(at_switch.then), jax.tree.leaves(expected), strict=True
    ):
        # Fused differently inside the warm start's kernel: equal to rounding.
        b = np.asarray(b)
        scale = float(np.max(np.abs(b))) if b.size else 0.0
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-5, atol=1e-5 * scale)
    assert int(at_switch.then.ga.generation) == 1
    assert int(res.state.then.ga.generation) == 3
    assert int(res.state.taken) == FIRST + 3


def test_budget_is_the_sum_and_the_best_never_gets_worse():
    res = runs(FIRST + 3)
    first_steps = MAX_STEPS * np.arange(1, FIRST + 1)
    ga_steps = MAX_STEPS * (FIRST + 8 + 6 * np.arange(1, 4))  # init + generations
    np.testing.assert_array_equal(
        res.history["robot_steps"], np.concatenate([first_steps, ga_steps])
    )
    assert np.all(np.diff(res.history["best_cost"]) <= 0)
    cfg, sc = problem()
    assert res.best_cost == pytest.approx(float(res.history["best_cost"][-1]))
    assert float(conclusion_cost(res.best, cfg, sc)) == pytest.approx(
        res.best_cost, rel=1e-5
    )


def test_best_is_the_first_s_until_the_second_has_stepped():
    res = run(optimizer(), KEY, x0(), FIRST)
    _, cost = optimizer().best(res.state)
    assert float(cost) == pytest.approx(float(res.history["best_cost"][-1]))


@pytest.mark.slow
def test_best_traces_so_a_warm_start_can_be_another_s_first_phase():
    cfg, sc = problem()
    res = runs(FIRST + 2)
    opt = optimizer()
    x_jit, c_jit = jax.jit(opt.best)(res.state)
    x, c = opt.best(res.state)
    assert float(c_jit) == float(c) == pytest.approx(res.best_cost)
    np.testing.assert_array_equal(ravel_pytree(x_jit)[0], ravel_pytree(x)[0])
    # Three phases: the warm start's FIRST + 2 steps, then the GA from its best.
    ga = genetic(cfg, sc, PARAMS)
    nested = run(warm_start(opt, ga, FIRST + 2), KEY, x0(), FIRST + 4)
    first_part = runs(FIRST + 2).history
    for field in ("cost", "best_cost", "robot_steps"):
        np.testing.assert_array_equal(
            nested.history[field][: FIRST + 2], first_part[field]
        )
    # The GA's first population holds the first phases' best as its row 0.
    assert nested.best_cost <= res.best_cost
    assert nested.history["robot_steps"][-1] == (
        first_part["robot_steps"][-1] + MAX_STEPS * (8 + 6 * 2)
    )


def test_resumed_runs_are_bit_identical(assert_resumes_bit_identical):
    # Checkpoints every 2 steps: the crash falls in the first phase, the
    # resumed run crosses the switch.
    assert_resumes_bit_identical(optimizer(), KEY, x0(), FIRST + 2, plain=runs(5))


def test_problems_of_the_same_shapes_share_one_kernel():
    a = optimizer()
    b = optimizer(*problem(target=(80.0, 70.0), obstacle=(40.0, 30.0)))
    assert isinstance(a.step, jax.tree_util.Partial)
    assert a.step.func is b.step.func


@pytest.mark.parametrize("bad", [0, -1, 2.0, True, "3"])
def test_bad_first_steps_raise_naming_the_field(bad):
    with pytest.raises(ValueError, match="first_steps"):
        warm_start(*parts(*problem()), bad)


@pytest.mark.slow
def test_the_spec_spends_exactly_the_ga_s_robot_steps():
    cfg, sc = problem()
    spec = fair_comparison.WarmStartSpec(
        "w",
        then=fair_comparison.GradientGASpec(
            "g", num_line_search=1, step_range_mm_s=(1.0, 2.0), ga_params=PARAMS
        ),
        first_steps=6,  # one generation's worth of rollouts
    )
    generations = 3
    ga_budget = MAX_STEPS * (8 + 6 * generations)
    n = spec.num_steps(cfg, sc, ga_budget)
    assert n == 6 + generations - 1
    res = run(spec.optimizer(cfg, sc, n, x0=x0()), KEY, x0(), n)
    assert res.robot_steps == ga_budget
    assert res.history["robot_steps"][5] == 6 * MAX_STEPS
    g = fair_comparison.matching_generations(
        PARAMS,
        generations,
        spec.robot_steps_per_step(cfg, sc) // MAX_STEPS,
        spec.initial_robot_steps(cfg, sc) // MAX_STEPS,
    )
    assert g == generations


@pytest.mark.parametrize("gate, per_step", [("hard", 1), ("smooth", 2)])
def test_the_spec_counts_one_or_two_rollouts_per_adam_step(gate, per_step):
    # A gradient gate other than the evaluated one (hard) costs a second
    # rollout per Adam step (full_horizon); the config's own, one.
    cfg, sc = problem()
    spec = fair_comparison.WarmStartSpec(
        "w",
        then=fair_comparison.GradientGASpec("g", num_line_search=1, ga_params=PARAMS),
        first_steps=6,
        gradient_gate=gate,
    )
    assert spec.initial_robot_steps(cfg, sc) == MAX_STEPS * (6 * per_step + 8)


def test_run_seeds_times_each_step_as_it_ends():
    cfg, sc = problem()
    ticks = iter(np.arange(0.0, 1000.0, 0.5))  # every clock() call: +0.5 s
    seeds = fair_comparison.run_seeds(
        optimizer(),
        [jax.random.key(1), jax.random.key(2)],
        x0(),
        FIRST + 2,
        clock=lambda: float(next(ticks)),
    )
    wall = seeds.history["wall_s"]
    assert wall.shape == (2, FIRST + 2)
    # One clock() at the start, one as each step ends: 0.5 s apart.
    np.testing.assert_array_equal(wall, np.tile(0.5 * np.arange(1, 6), (2, 1)))


@pytest.mark.slow
def test_two_anchors_draw_half_the_ga_s_start_around_the_run_s_start():
    cfg, sc = problem()
    then = fair_comparison.GradientGASpec("g", num_line_search=1, ga_params=PARAMS)
    spec = fair_comparison.WarmStartSpec("w", then=then, first_steps=FIRST)
    assert spec.optimizer(cfg, sc, FIRST + 2).settings["then"]["second_anchor"] is False
    two = dataclasses.replace(spec, two_anchors=True)
    assert two.optimizer(cfg, sc, FIRST + 2).settings["then"]["second_anchor"] is True
    # The GA's start: row 0 the gradient's best, row P // 2 the defaults.
    best = run(two.optimizer(cfg, sc, FIRST + 2), KEY, x0(), FIRST).best
    seeded = then.optimizer(cfg, sc, 2, x0=x0(), second_anchor=x0()).init(KEY, best)
    population = np.asarray(seeded.ga.population)
    np.testing.assert_array_equal(population[0], ravel_pytree(best)[0])
    np.testing.assert_array_equal(population[4], ravel_pytree(x0())[0])
    with pytest.raises(ValueError, match="two_anchors"):
        dataclasses.replace(spec, two_anchors="yes").optimizer(cfg, sc, FIRST + 2)


def test_the_first_phase_s_recent_steps_shape_cma_es_s_start():
    from kdiff.optim.full_horizon import recent_direction

    cfg, sc = problem()
    spec = fair_comparison.WarmStartSpec(
        "shaped",
        then=fair_comparison.ESSpec("c", population_size=4, shape_alpha=0.5),
        first_steps=FIRST,
    )
    opt = spec.optimizer(cfg, sc, FIRST + 1, x0=x0())
    assert opt.settings["handover"]["fn"].endswith("full_horizon.recent_direction")
    first_only = run(opt, KEY, x0(), FIRST).state.first
    direction = recent_direction(first_only)
    flat, _ = ravel_pytree(x0())
    assert direction.shape == flat.shape
    assert float(np.linalg.norm(direction)) == pytest.approx(1.0, rel=1e-5)
    # One generation after the handover, CMA-ES's covariance is still the
    # shaped start but for its small first update (c1, c_mu ~ 1e-3 at D = 72):
    # the variance along the direction is 0.5 + 0.5 D, across it 0.5.
    u = np.asarray(direction, np.float64)
    started = np.asarray(run(opt, KEY, x0(), FIRST + 1).state.then.es.C, np.float64)
    along = 0.5 + 0.5 * flat.size
    assert u @ started @ u == pytest.approx(along, rel=0.05)
    assert np.trace(started) == pytest.approx(flat.size, rel=0.05)
    # Unshaped, the CMA-ES starts isotropic and no handover is named.
    plain = dataclasses.replace(
        spec, then=dataclasses.replace(spec.then, shape_alpha=0)
    )
    opt = plain.optimizer(cfg, sc, FIRST + 1, x0=x0())
    assert "handover" not in opt.settings
    c = np.asarray(run(opt, KEY, x0(), FIRST + 1).state.then.es.C, np.float64)
    assert u @ c @ u == pytest.approx(1.0, rel=0.05)


def test_recent_direction_is_zero_without_adam_moments():
    import optax

    from kdiff.optim.full_horizon import recent_direction

    cfg, sc = problem()
    opt = full_horizon(cfg, sc, optimizer=optax.sgd(1.0))
    state = run(opt, KEY, x0(), 1).state
    np.testing.assert_array_equal(recent_direction(state), 0.0)
