"""kdiff.optim.distribution: batches resampled per step, validation-kept best."""

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from kdiff import optim
from kdiff.model.controllers import Conclusions
from kdiff.optim import distribution as dist
from kdiff.optim.distribution_adam import distribution_adam
from kdiff.optim.distribution_ga import distribution_ga
from kdiff.optim.genetic import default_ga_params
from kdiff.optim.objective import conclusion_cost
from kdiff.world.scenario import make_scenario, stack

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
    b = kdiff.world.random_scenarios(
        jax.random.key(0), 8, robot_radius_mm=kdiff.config.KHEPERA_RADIUS_MM
    )
    leaves = jax.tree_util.tree_leaves
    for x, y in zip(leaves(a), leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.slow
def test_population_outcomes_costs_match_the_reference_episode_cost(problem):
    cfg, pool, _ = problem
    x0 = Conclusions.of(cfg.controller)
    other = Conclusions(avoid=x0.avoid + 5.0, goal=x0.goal - 3.0)
    pop = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), x0, other)
    batch = dist.take(pool, slice(0, 4))
    costs = dist.population_outcomes(cfg, batch, pop)[0]
    assert costs.shape == (2, 4)
    for p, c in enumerate((x0, other)):
        want = conclusion_cost(c, cfg, batch)
        np.testing.assert_allclose(jnp.mean(costs[p]), want, rtol=1e-4)


def _optimiser(problem, method, **kw):
    cfg, pool, validation = problem
    if method == "ga":
        params = default_ga_params(population_size=4)
        opt = distribution_ga(cfg, pool, validation, batch_size=2, params=params, **kw)
        return opt, 4 * 2 * MAX_STEPS
    opt = distribution_adam(cfg, pool, validation, batch_size=2, num_samples=2, **kw)
    return opt, 2 * 2 * MAX_STEPS


@pytest.mark.parametrize("method", ["ga", "smoothed_adam"])
@pytest.mark.slow
def test_best_is_the_lowest_validation_cost_and_robot_steps_are_counted(
    problem, method
):
    cfg, _, validation = problem
    opt, per_step = _optimiser(problem, method, bound_failures=False)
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


def _failures(cfg, validation, conclusions):
    pop = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], conclusions)
    return int(jnp.sum(dist.population_outcomes(cfg, validation, pop)[1]))


def test_a_bounded_best_fails_on_no_more_validation_tasks_than_the_seed(problem):
    cfg, pool, _ = problem
    # Targets 60 mm ahead: the defaults reach them within the 30 steps, while
    # conclusions that spin the robot on the spot time out on every one.
    validation = stack(
        [make_scenario((0, 0), (60, y), [(400, 400)]) for y in (-10.0, 0.0, 10.0)]
    )
    x0 = Conclusions.of(cfg.controller)
    spin = Conclusions(
        avoid=jnp.tile(jnp.array([-50.0, 50.0]), (27, 1)),
        goal=jnp.tile(jnp.array([-50.0, 50.0]), (9, 1)),
    )
    assert (_failures(cfg, validation, x0), _failures(cfg, validation, spin)) == (0, 3)
    params = default_ga_params(population_size=4)
    opt = distribution_ga(cfg, pool, validation, batch_size=2, params=params)
    state = opt.init(jax.random.key(0), x0)
    assert (int(state.allowed_failures), int(state.best_failures)) == (0, 0)
    # Even at a (pretended) lower cost, the failing candidate is not kept...
    dear = state._replace(best_cost=state.best_cost + 1e6)
    args = (cfg, validation, dist.ObjectiveWeights(), 0.0, True)
    kept, _ = dist.validated(dear, spin, *args)
    np.testing.assert_array_equal(kept.best.avoid, x0.avoid)
    # ...unless unbounded, as the plain lowest cost.
    unbounded = dear._replace(allowed_failures=jnp.int32(3))
    taken, _ = dist.validated(unbounded, spin, *args)
    np.testing.assert_array_equal(taken.best.avoid, spin.avoid)
    assert int(taken.best_failures) == 3


@pytest.mark.parametrize(
    "estimator", ["zeroth_order", "ranked_zeroth_order", "alpha_order"]
)
@pytest.mark.slow
def test_every_estimator_takes_finite_adam_steps(problem, estimator):
    cfg, pool, validation = problem
    opt = distribution_adam(
        cfg, pool, validation, batch_size=2, num_samples=8, estimator=estimator
    )
    x0 = Conclusions.of(cfg.controller)
    state = opt.init(jax.random.key(0), x0)
    state, info = opt.step(jax.random.key(1), state)
    params, _ = state.inner
    flat = jax.flatten_util.ravel_pytree
    moved = np.abs(np.asarray(flat(params)[0] - flat(x0)[0])).max()
    assert not bool(info.nan_gradient) and 0 < moved <= 1.0 + 1e-4


def test_each_step_draws_a_different_batch(problem):
    cfg, pool, validation = problem
    a = dist.draw(jax.random.key(0), pool, 8)
    b = dist.draw(jax.random.key(1), pool, 8)
    assert not np.array_equal(a.target, b.target)


def test_bad_batch_size_is_refused_by_name(problem):
    cfg, pool, validation = problem
    with pytest.raises(ValueError, match="batch_size"):
        distribution_ga(cfg, pool, validation, batch_size=0)
    with pytest.raises(ValueError, match="validation"):
        distribution_adam(cfg, pool, dist.take(validation, 0), batch_size=2)
    with pytest.raises(ValueError, match="estimator"):
        distribution_adam(cfg, pool, validation, batch_size=2, estimator="exact")


def test_selection_scores_are_each_candidates_mean_cost_and_failures(problem):
    cfg, pool, _ = problem
    x0 = Conclusions.of(cfg.controller)
    # Every wheel speed 0: the robot never moves, so every task times out.
    still = Conclusions(avoid=jnp.zeros_like(x0.avoid), goal=jnp.zeros_like(x0.goal))
    batch = dist.take(pool, slice(0, 5))
    costs, failures = dist.selection_scores(cfg, batch, [x0, still])
    assert costs.shape == failures.shape == (2,)
    pop = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), x0, still)
    want_costs, failed = dist.population_outcomes(cfg, batch, pop)
    np.testing.assert_allclose(costs, np.mean(want_costs, axis=1), rtol=1e-6)
    np.testing.assert_array_equal(failures, np.sum(failed, axis=1))
    assert failures[1] == 5
    with pytest.raises(ValueError, match="candidates"):
        dist.selection_scores(cfg, batch, [])


def test_select_keeps_the_cheapest_within_the_failure_bound():
    # 1000 tasks at 0.1 %: at most one failure.
    costs = [300.0, 310.0, 290.0, float("nan")]
    assert dist.select(costs, [1, 0, 2, 0], 1000) == 0
    assert dist.select(costs, [1, 0, 1, 0], 1000) == 2
    # A NaN cost never wins, even with no failures.
    assert dist.select(costs, [3, 5, 2, 0], 1000, max_failure_rate=0.0) != 3
    # None within the bound: the fewest failures, then the cost.
    assert dist.select(costs, [4, 3, 3, 9], 1000) == 2
    assert dist.select([5.0, 4.0], [7, 7], 10, max_failure_rate=0.5) == 1
    for bad, match in (
        (dict(costs=[1.0], failures=[0, 1], num_tasks=3), "costs and failures"),
        (dict(costs=[1.0], failures=[0], num_tasks=0), "num_tasks"),
        (
            dict(costs=[1.0], failures=[0], num_tasks=3, max_failure_rate=1.5),
            "max_failure_rate",
        ),
    ):
        with pytest.raises(ValueError, match=match):
            dist.select(**bad)
