"""kdiff.optim.distribution: batches resampled per step, validation-kept best."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from kdiff import optim
from kdiff.controllers import Conclusions
from kdiff.objective import conclusion_cost
from kdiff.optim import distribution as dist

MAX_STEPS = 30


@pytest.fixture(scope="module")
def problem():
    # The paper preset: it compiles fastest (three rays against eight).
    cfg = kdiff.preset("paper", "short", max_steps=MAX_STEPS)
    pool = dist.random_tasks(jax.random.key(1), 16)
    validation = dist.random_tasks(jax.random.key(2), 3)
    return cfg, pool, validation


def test_random_tasks_is_the_montecarlo_distribution_clear_of_the_khepera_body():
    a = dist.random_tasks(jax.random.key(0), 8)
    b = kdiff.scenario.random_scenarios(
        jax.random.key(0), 8, robot_radius_mm=kdiff.config.KHEPERA_RADIUS_MM
    )
    leaves = jax.tree_util.tree_leaves
    for x, y in zip(leaves(a), leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def test_population_costs_match_the_reference_episode_cost(problem):
    cfg, pool, _ = problem
    x0 = Conclusions.of(cfg.controller)
    other = Conclusions(avoid=x0.avoid + 5.0, goal=x0.goal - 3.0)
    pop = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), x0, other)
    batch = dist.take(pool, slice(0, 4))
    costs = dist.population_costs(cfg, batch, pop)
    assert costs.shape == (2, 4)
    for p, c in enumerate((x0, other)):
        want = conclusion_cost(c, cfg, batch)
        np.testing.assert_allclose(jnp.mean(costs[p]), want, rtol=1e-4)


@pytest.mark.parametrize("method", ["ga", "smoothed_adam"])
def test_best_is_the_lowest_validation_cost_and_robot_steps_are_counted(
    problem, method
):
    cfg, pool, validation = problem
    if method == "ga":
        params = kdiff.evolve.default_ga_params(population_size=4)
        opt = dist.genetic(cfg, pool, validation, batch_size=2, params=params)
        per_step = 4 * 2 * MAX_STEPS
    else:
        opt = dist.smoothed_adam(cfg, pool, validation, batch_size=2, num_samples=2)
        per_step = 2 * 2 * MAX_STEPS
    x0 = Conclusions.of(cfg.controller)
    r = optim.run(opt, jax.random.key(0), x0, 3)
    best_cost = r.history["best_cost"]
    # The GA's init already scored x0 on the validation batch.
    floor = np.minimum(r.history["cost"], best_cost[0])
    np.testing.assert_array_equal(best_cost, np.minimum.accumulate(floor))
    if method == "ga":
        assert r.best_cost <= float(conclusion_cost(x0, cfg, validation)) + 1e-3
    np.testing.assert_allclose(r.best_cost, best_cost[-1])
    # The returned best scores its recorded cost on the validation batch.
    np.testing.assert_allclose(
        conclusion_cost(r.best, cfg, validation), r.best_cost, rtol=1e-4
    )
    steps = np.diff(r.history["robot_steps"])
    np.testing.assert_array_equal(steps, per_step + 3 * MAX_STEPS)


def test_each_step_draws_a_different_batch(problem):
    cfg, pool, validation = problem
    a = dist._draw(jax.random.key(0), pool, 8)
    b = dist._draw(jax.random.key(1), pool, 8)
    assert not np.array_equal(a.target, b.target)


def test_bad_batch_size_is_refused_by_name(problem):
    cfg, pool, validation = problem
    with pytest.raises(ValueError, match="batch_size"):
        dist.genetic(cfg, pool, validation, batch_size=0)
    with pytest.raises(ValueError, match="validation"):
        dist.smoothed_adam(cfg, pool, dist.take(validation, 0), batch_size=2)
