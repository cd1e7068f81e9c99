"""K-Adam (kdiff.optim.k_adam) and the memetic GA (kdiff.optim.memetic) at
toy size: budgets counted as the repo counts them, the best never worse than
the start, bit-identical resume through the shared driver."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from helpers import TOY_MAX_STEPS, toy_problem

import kdiff
from kdiff.model.controllers import Conclusions
from kdiff.optim import run
from kdiff.optim.genetic import default_ga_params, population_fitness
from kdiff.optim.k_adam import k_adam
from kdiff.optim.memetic import memetic
from kdiff.optim.objective import conclusion_cost

MAX_STEPS = TOY_MAX_STEPS
KEY = jax.random.key(5)


problem = toy_problem  # shared with the other optimiser tests


def x0():
    cfg, _ = problem()
    return Conclusions.of(cfg.controller, avoid=True, goal=False)


def start_cost():
    cfg, sc = problem()
    return float(conclusion_cost(x0(), cfg, sc))


@pytest.mark.parametrize(
    "settings, rollouts",
    [
        ({"estimator": "first_order", "num_starts": 1, "evaluate_center": False}, 1),
        ({"estimator": "smoothed_first_order", "num_starts": 3, "num_samples": 4}, 15),
        ({"estimator": "zeroth_order", "num_starts": 2, "num_samples": 4}, 10),
        (
            {
                "estimator": "alpha_order",
                "num_starts": 2,
                "num_samples": 8,
                "gradient_gate": "straight_through",
                "sharpness": (5.0, 80.0),
                "alpha_settings": {"gamma": 1.0},
            },
            18,
        ),
    ],
)
@pytest.mark.slow
def test_k_adam_counts_its_robot_steps_and_never_returns_worse_than_x0(
    settings, rollouts
):
    cfg, sc = problem()
    opt = k_adam(cfg, sc, num_steps=3, **settings)
    res = run(opt, KEY, x0(), 3)
    np.testing.assert_array_equal(
        res.history["robot_steps"], rollouts * MAX_STEPS * np.arange(1, 4)
    )
    assert res.best_cost <= start_cost()
    assert np.all(np.diff(res.history["best_cost"]) <= 0)
    assert res.best.goal is None and res.best.avoid.shape == (27, 2)
    assert float(conclusion_cost(Conclusions(avoid=res.best.avoid), cfg, sc)) == (
        pytest.approx(res.best_cost, rel=1e-6)
    )


@pytest.mark.slow
def test_one_exact_gradient_run_takes_plain_adam_steps():
    cfg, sc = problem()
    opt = k_adam(
        cfg,
        sc,
        num_steps=2,
        estimator="first_order",
        num_starts=1,
        evaluate_center=False,
    )
    res = run(opt, KEY, x0(), 2)
    assert res.history["cost"][0] == pytest.approx(start_cost(), rel=1e-6)
    grad = jax.grad(conclusion_cost)(x0(), cfg, sc).avoid
    moved = np.asarray(res.state.params.avoid[0]) - np.asarray(x0().avoid)
    # Adam's first step is -lr * sign(g) wherever g != 0 (clipping aside).
    nonzero = np.abs(np.asarray(grad)) > 1e-6
    assert np.any(nonzero)
    np.testing.assert_allclose(
        np.sign(moved[nonzero]) * np.sign(np.asarray(grad)[nonzero]), -1.0
    )


@pytest.mark.slow
def test_memetic_counts_children_refinements_and_evaluations():
    cfg, sc = problem()
    params = default_ga_params(population_size=6)
    opt = memetic(
        cfg, sc, x0(), ga_params=params, num_refined=2, refine_steps=2, num_samples=4
    )
    res = run(opt, KEY, x0(), 3)
    per_step = (6 - 2) + 2 * (2 * 4 + 1)
    np.testing.assert_array_equal(
        res.history["robot_steps"], MAX_STEPS * (6 + per_step * np.arange(1, 4))
    )
    assert res.best_cost <= start_cost()
    assert np.all(np.diff(res.history["best_cost"]) <= 0)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(num_starts=2, num_samples=4),  # fast kernel, one flat batch
        dict(num_starts=2, num_samples=4, fast=False, gradient_gate="smooth"),
        dict(num_starts=1, estimator="zeroth_order", num_samples=8),
        dict(num_starts=3, estimator="first_order", evaluate_center=True),
    ],
)
@pytest.mark.slow
def test_k_adam_s_staged_step_is_the_step_in_turn_and_traced_whole(kwargs, monkeypatch):
    """Stages called from Python (the centre on a worker thread) give the
    state the same stages give in turn on one thread, bit for bit, and the
    step traced whole gives it to float rounding."""
    from kdiff.optim import stages

    cfg, sc = problem()
    opt = k_adam(cfg, sc, num_steps=3, **kwargs)
    assert opt.jit_step is False
    state = opt.init(jax.random.key(0), x0())
    staged = opt.step(jax.random.key(2), opt.step(jax.random.key(1), state)[0])
    whole = jax.jit(opt.step)(
        jax.random.key(2), jax.jit(opt.step)(jax.random.key(1), state)[0]
    )
    with monkeypatch.context() as m:
        m.setattr(stages, "traced", lambda tree: True)
        in_turn = opt.step(jax.random.key(2), opt.step(jax.random.key(1), state)[0])
    for a, b, c in zip(*map(jax.tree.leaves, (staged, in_turn, whole)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_memetic_s_staged_step_is_the_step_traced_whole():
    """Three jitted stages called from Python (jit_step=False); traced whole,
    the same state to float rounding."""
    cfg, sc = problem()
    params = default_ga_params(population_size=6)
    opt = memetic(
        cfg, sc, x0(), ga_params=params, num_refined=2, refine_steps=2, num_samples=4
    )
    assert opt.jit_step is False
    state = opt.init(jax.random.key(0), x0())
    staged, _ = opt.step(jax.random.key(2), state)
    whole, _ = jax.jit(opt.step)(jax.random.key(2), state)
    for a, b in zip(jax.tree.leaves(staged), jax.tree.leaves(whole), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-5)


def test_memetic_s_overlapped_stages_are_the_stages_in_turn_bit_for_bit(monkeypatch):
    """The refinement on its worker thread, beside the children's fitness,
    gives the state the same stages give called in turn on one thread."""
    from kdiff.optim import stages

    cfg, sc = problem()
    params = default_ga_params(population_size=6)
    opt = memetic(
        cfg, sc, x0(), ga_params=params, num_refined=2, refine_steps=2, num_samples=4
    )
    state = opt.init(jax.random.key(0), x0())
    overlapped = opt.step(jax.random.key(2), state)
    monkeypatch.setattr(stages, "traced", lambda tree: True)
    in_turn = opt.step(jax.random.key(2), state)
    for a, b in zip(jax.tree.leaves(overlapped), jax.tree.leaves(in_turn), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The head of the new population is the parents' best or their refined
    # versions, each with its own evaluated cost, never worse than the parent.
    new = overlapped[0].ga
    top = kdiff.optim.ga.core.select_elites(state.ga.fitness, 2)
    assert np.all(np.asarray(new.fitness[:2]) <= np.asarray(state.ga.fitness[top]))
    weights = kdiff.optim.objective.ObjectiveWeights()
    head = population_fitness(cfg, sc, weights, x0(), new.population[:2])
    np.testing.assert_allclose(np.asarray(head), np.asarray(new.fitness[:2]), rtol=1e-6)


@pytest.mark.parametrize("which", ["k_adam", "memetic"])
@pytest.mark.slow
def test_resumed_runs_are_bit_identical(which, assert_resumes_bit_identical):
    cfg, sc = problem()
    if which == "k_adam":
        opt = k_adam(cfg, sc, num_steps=4, num_starts=2, num_samples=4)
    else:
        params = default_ga_params(population_size=4)
        opt = memetic(cfg, sc, x0(), ga_params=params, num_refined=1, num_samples=4)
    assert_resumes_bit_identical(opt, KEY, x0(), 4)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"num_starts": 0}, "num_starts"),
        ({"estimator": "newton"}, "estimator"),
        ({"num_samples": 3}, "num_samples"),
        ({"sigma_mm_s": -1.0}, "sigma"),
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"gradient_gate": "soft"}, "gradient_gate"),
        ({"sharpness": (5.0, 50.0)}, "sharpness"),
        ({"gradient_gate": "smooth", "evaluate_center": False}, "evaluate_center"),
        ({"alpha_settings": {"gamma": 1.0}}, "alpha_settings"),
    ],
)
def test_bad_k_adam_settings_raise_naming_the_field(kwargs, field):
    cfg, sc = problem()
    with pytest.raises(ValueError, match=field):
        k_adam(cfg, sc, num_steps=2, **kwargs)


def test_bad_memetic_settings_raise_naming_the_field():
    cfg, sc = problem()
    with pytest.raises(ValueError, match="num_refined"):
        memetic(cfg, sc, x0(), num_refined=0)
    # The refined individuals' parents must survive as elites (2 by default).
    with pytest.raises(ValueError, match="num_refined.*num_elites = 2.*got 3"):
        memetic(cfg, sc, x0(), num_refined=3)
    with pytest.raises(ValueError, match="refine_steps"):
        memetic(cfg, sc, x0(), refine_steps=0)


@pytest.mark.slow
def test_population_value_and_grad_agrees_with_the_vmapped_reference():
    from kdiff.optim.k_adam import population_value_and_grad
    from kdiff.optim.objective import ObjectiveWeights

    cfg, sc = problem()
    base = x0()
    population = jax.tree_util.tree_map(
        lambda a: a[None] + np.array([0.0, 5.0, -5.0])[:, None, None], base.avoid
    )
    pop = Conclusions(avoid=population, goal=None)
    weights = ObjectiveWeights()
    costs, grads = population_value_and_grad(pop, cfg, sc, weights)
    ref_costs, ref_grads = jax.vmap(
        jax.value_and_grad(lambda c: conclusion_cost(c, cfg, sc, weights))
    )(pop)
    np.testing.assert_allclose(costs, ref_costs, rtol=1e-4)
    np.testing.assert_allclose(grads.avoid, ref_grads.avoid, rtol=1e-3, atol=1e-3)


def test_k_adam_steps_of_two_scenarios_share_one_kernel():
    cfg, sc = problem()
    other = kdiff.make_scenario((0.0, 0.0), (90.0, 60.0), [(40.0, 30.0)])
    a = k_adam(cfg, sc, num_steps=3, num_starts=1, num_samples=2)
    b = k_adam(cfg, other, num_steps=3, num_starts=1, num_samples=2)
    assert isinstance(a.step, jax.tree_util.Partial)
    assert a.step.func is b.step.func
    assert jax.tree_util.tree_structure(a.step) == jax.tree_util.tree_structure(b.step)


def test_k_adam_sigma_schedule_ending_where_it_starts_is_a_constant_sigma():
    # The schedule is the estimator's sigma whichever estimator reads it; the
    # zeroth-order one needs no backward pass, so three kernels compile fast.
    cfg, sc = problem()
    common = dict(
        num_steps=3,
        num_starts=2,
        num_samples=4,
        sigma_mm_s=20.0,
        estimator="zeroth_order",
    )
    const = run(k_adam(cfg, sc, **common), KEY, x0(), 3)
    flat = run(k_adam(cfg, sc, sigma_final_mm_s=20.0, **common), KEY, x0(), 3)
    annealed = run(k_adam(cfg, sc, sigma_final_mm_s=2.0, **common), KEY, x0(), 3)
    np.testing.assert_array_equal(const.history["cost"], flat.history["cost"])
    # Step 0 uses sigma_mm_s either way; later steps see the smaller sigma.
    assert annealed.history["cost"][0] == const.history["cost"][0]
    assert not np.array_equal(annealed.history["cost"], const.history["cost"])
    assert annealed.best_cost <= start_cost()


@pytest.mark.slow
def test_memetic_refines_through_another_gate_and_checks_it():
    cfg, sc = problem()
    params = default_ga_params(population_size=6)
    opt = memetic(
        cfg, sc, x0(), ga_params=params, num_samples=2, gradient_gate="straight_through"
    )
    res = run(opt, KEY, x0(), 2)
    assert res.best_cost <= start_cost()
    with pytest.raises(ValueError, match="gradient_gate"):
        memetic(cfg, sc, x0(), gradient_gate="soft")
    with pytest.raises(ValueError, match="sigma_final_mm_s"):
        k_adam(cfg, sc, num_steps=2, estimator="first_order", sigma_final_mm_s=1.0)
