"""Fitting the rule conclusions to a distribution of tasks, not to one task.

Table 2 of the paper optimises the conclusions on ONE scenario; on tasks they
were not fitted to, such conclusions can fail (results/montecarlo.md). Here
the objective is instead the expected episode cost over the task distribution
of the Monte-Carlo study (:func:`random_tasks`),

    J(theta) = E_{s ~ tasks}[cost(theta, s)]      (cost: kdiff.optim.objective),

estimated at every iteration by the mean over a fresh batch of ``B``
scenarios, drawn from the step key, by index, out of a pool of tasks from
:func:`random_tasks` (the sampler rejects candidates on the host, so it
cannot run inside a jitted step; a pool of many thousand i.i.d. tasks stands
for the distribution). Every rollout goes through
:func:`kdiff.sim.rollout_batch` with a :class:`Conclusions` population (the
batch-minor kernel), outputs (P, B).

Two optimisers, both :class:`kdiff.optim.Optimizer` (init / step / best, run
by :func:`kdiff.optim.run` with checkpoints and progress):

- :func:`distribution_ga`: the GA of :mod:`kdiff.optim.ga.core`
  (:func:`kdiff.optim.genetic.default_ga_params`), fitness = mean cost on the
  iteration's batch; the elites are re-scored on the same batch (counted).
- :func:`smoothed_adam`: Adam on an estimate of the gradient of the
  Gaussian-smoothed ``J`` from ``N`` antithetic perturbations, each averaged
  over the batch (:mod:`kdiff.optim.estimators`, Suh et al. 2022): zeroth-order
  by default (no gradient through the rollout), or the first- or alpha-order
  estimate through the straight-through gate.

Which iterate: ``best`` is the candidate with the lowest cost on a FIXED
validation batch among those failing (collide or time out) on no more
validation tasks than the seed (``bound_failures``); those rollouts count in
the robot-steps. Which run: :func:`select` chooses among finished runs on a
second, larger selection set (:func:`selection_scores`): the lowest mean cost
among runs failing on at most ``max_failure_rate`` of its tasks, else the
fewest failures. Measured results: docs/performance_modules.md.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.flatten_util import ravel_pytree

from kdiff import sim
from kdiff.config import KHEPERA_RADIUS_MM, Config
from kdiff.model.controllers import Conclusions
from kdiff.optim import base, driver, estimators
from kdiff.optim.ga import core as ga
from kdiff.optim.genetic import default_ga_params
from kdiff.optim.objective import ObjectiveWeights, episode_cost, population_cost
from kdiff.world.sampler import random_scenarios
from kdiff.world.scenario import Scenario

# The task distribution of the Monte-Carlo study: scenarios drawn clear of the
# largest body (Khepera's), so every preset runs the very same tasks; 400 steps
# (20 s at T = 0.05 s) per task.
SCENE_RADIUS_MM = KHEPERA_RADIUS_MM
MAX_STEPS = 400


def random_tasks(key: jax.Array, num: int) -> Scenario:
    """``num`` tasks of the Monte-Carlo distribution (leading axis ``num``).

    :func:`kdiff.world.random_scenarios` with its defaults, clear of the
    35 mm Khepera body (:data:`SCENE_RADIUS_MM`).
    """
    return random_scenarios(key, num, robot_radius_mm=SCENE_RADIUS_MM)


def take(scenarios: Scenario, idx) -> Scenario:
    """The scenarios at ``idx`` (an index array or a slice)."""
    return jax.tree_util.tree_map(lambda x: x[idx], scenarios)


def population_outcomes(
    config: Config,
    scenarios: Scenario,
    population: Conclusions,
    weights: ObjectiveWeights = ObjectiveWeights(),
) -> tuple[jax.Array, jax.Array]:
    """Episode costs (P, B) of P conclusion sets on B scenarios, and failures.

    One :func:`kdiff.sim.rollout_batch` call; the cost of each rollout is
    :func:`kdiff.optim.objective.episode_cost`, a failure (bool, (P, B)) a rollout
    that does not reach the target without collision (a collision or a
    timeout: what the held-out success rate counts).
    """
    trajectory, metrics = sim.rollout_batch(config, scenarios, population)
    cost = jax.vmap(
        jax.vmap(episode_cost, in_axes=(0, 0, None, None)),
        in_axes=(0, 0, None, None),
    )
    failed = ~(metrics.reached & ~metrics.collided)
    return cost(trajectory, metrics, weights, config.sim.goal_tolerance_mm), failed


@jax.jit
def _scores(config, scenarios, candidate, weights):
    pop = jax.tree_util.tree_map(lambda x: jnp.asarray(x)[None], candidate)
    costs, failed = population_outcomes(config, scenarios, pop, weights)
    return jnp.mean(costs), jnp.sum(failed).astype(jnp.int32)


def selection_scores(
    config: Config,
    scenarios: Scenario,
    candidates,
    weights: ObjectiveWeights = ObjectiveWeights(),
) -> tuple[np.ndarray, np.ndarray]:
    """Mean episode cost and failure count of each candidate on ``scenarios``.

    ``candidates``: a sequence of :class:`Conclusions` (e.g. the best of
    several finished runs). Each runs alone on the whole batch (one jitted
    :func:`population_outcomes` call per candidate, so a large selection set
    never holds more than one candidate's trajectories). Returns NumPy
    arrays, cost (C,) float and failures (C,) int: the inputs of
    :func:`select`.
    """
    if not len(candidates):
        raise ValueError("candidates must hold at least one Conclusions")
    _check_batch("scenarios", scenarios)
    out = [jax.device_get(_scores(config, scenarios, c, weights)) for c in candidates]
    costs = np.array([float(c) for c, _ in out])
    failures = np.array([int(f) for _, f in out])
    return costs, failures


def select(costs, failures, num_tasks: int, max_failure_rate: float = 0.001) -> int:
    """Index of the candidate to keep, from :func:`selection_scores`.

    The lowest mean cost among the candidates whose failures are at most
    ``max_failure_rate * num_tasks`` (a success target, e.g. issue 11's
    99.9 %: 0.001); when none qualifies, the fewest failures, ties broken by
    cost. A NaN cost never wins. ``max_failure_rate`` is in ``[0, 1]``.
    """
    costs = np.asarray(costs, float)
    failures = np.asarray(failures)
    if costs.ndim != 1 or costs.shape != failures.shape or not costs.size:
        raise ValueError(
            "costs and failures must be 1-D of one length >= 1, got shapes "
            f"{costs.shape} and {failures.shape}"
        )
    driver.check_count("num_tasks", num_tasks)
    if not (0.0 <= max_failure_rate <= 1.0):
        raise ValueError(
            f"max_failure_rate must be in [0, 1], got {max_failure_rate!r}"
        )
    costs = np.where(np.isnan(costs), np.inf, costs)
    allowed = failures <= max_failure_rate * num_tasks
    if allowed.any():
        return int(np.argmin(np.where(allowed, costs, np.inf)))
    fewest = failures == failures.min()
    return int(np.argmin(np.where(fewest, costs, np.inf)))


def _draw(key: jax.Array, pool: Scenario, batch_size: int) -> Scenario:
    n = pool.start.shape[0]
    return take(pool, jax.random.randint(key, (batch_size,), 0, n))


class DistributionState(NamedTuple):
    """State of a distribution optimiser.

    Attributes:
        inner: the method's own state (GA state, or params and Adam state).
        best: the candidate with the lowest validation cost so far among those
            allowed (see :func:`distribution_ga`'s ``bound_failures``).
        best_cost: that validation cost (mean over the validation batch).
        robot_steps: robot-steps simulated so far (training + validation).
        best_failures: validation failures of ``best``.
        allowed_failures: validation failures a candidate may have to be
            kept: the seed's (the first candidate scored), or the batch size
            when unbounded.
    """

    inner: Any
    best: Conclusions
    best_cost: jax.Array  # shape=()
    robot_steps: jax.Array  # shape=(), float32
    best_failures: jax.Array  # shape=(), int32
    allowed_failures: jax.Array  # shape=(), int32


def _start(inner, x0: Conclusions, spent) -> DistributionState:
    """A state with no candidate scored yet (``best`` holds ``x0``)."""
    inf = jnp.asarray(jnp.inf, ravel_pytree(x0)[0].dtype)
    zero = jnp.zeros((), jnp.int32)
    return DistributionState(inner, x0, inf, jnp.asarray(spent, "f4"), zero, zero)


def _check_batch(name: str, sc: Scenario) -> None:
    """A ValueError naming ``name`` unless ``sc`` is a batch (start (B, 3))."""
    if sc.start.ndim != 2 or sc.start.shape[0] < 1:
        raise ValueError(
            f"{name} must be a batch of scenarios (start (B, 3)), got start "
            f"shape {tuple(sc.start.shape)}"
        )


def _check(batch_size: int, pool: Scenario, validation: Scenario) -> None:
    driver.check_count("batch_size", batch_size)
    _check_batch("pool", pool)
    _check_batch("validation", validation)


def _validated(state, candidate, config, validation, weights, spent, bounded):
    """Scores ``candidate`` on the validation batch and keeps the better.

    The first candidate scored (``best_cost`` still inf: the seed) is always
    kept and, when ``bounded``, its failure count becomes the bound: a later
    candidate is kept only if it beats the best cost AND fails on no more
    validation tasks. Returns the new state (inner unchanged) and the
    candidate's validation cost.
    """
    pop = jax.tree_util.tree_map(lambda x: x[None], candidate)
    costs, failed = population_outcomes(config, validation, pop, weights)
    cost, fails = jnp.mean(costs), jnp.sum(failed).astype(jnp.int32)
    first = ~jnp.isfinite(state.best_cost)
    n = jnp.asarray(validation.start.shape[0], jnp.int32)
    allowed = jnp.where(first, fails if bounded else n, state.allowed_failures)
    better = (cost < state.best_cost) & (fails <= allowed)
    best = jax.tree_util.tree_map(
        lambda b, c: jnp.where(better, c, b), state.best, candidate
    )
    new = state._replace(
        best=best,
        best_cost=jnp.where(better, cost, state.best_cost),
        robot_steps=spent + validation.start.shape[0] * config.sim.max_steps,
        best_failures=jnp.where(better, fails, state.best_failures),
        allowed_failures=allowed,
    )
    return new, cost


def _best(state: DistributionState) -> tuple[Conclusions, jax.Array]:
    return state.best, state.best_cost


def distribution_ga(
    config: Config,
    pool: Scenario,
    validation: Scenario,
    *,
    batch_size: int,
    params: ga.GAParams | None = None,
    weights: ObjectiveWeights = ObjectiveWeights(),
    bound_failures: bool = True,
) -> base.Optimizer:
    """The GA on the mean cost over a fresh batch of ``batch_size`` tasks.

    ``init`` scores the first population (``x0`` and its neighbours) on one
    batch and ``x0`` on the validation batch; one step = one generation:
    ``P - E`` children and the ``E`` elites scored on the step's batch
    (``P * batch_size`` rollouts), then the generation's best on the
    validation batch. So ``init`` costs as much as a step: with Adam run for
    one step more (its init simulates nothing), both spend the same.

    Args:
        config: evaluated configuration (its gate is the paper's).
        pool: tasks the batches are drawn from (leading axis).
        validation: the fixed validation batch.
        batch_size: tasks per batch, >= 1.
        params: GA settings (default :func:`kdiff.optim.genetic.default_ga_params`).
        weights: episode cost weights.
        bound_failures: keep only candidates that fail on no more validation
            tasks than ``x0`` (the cost's failure penalty is one constant:
            a shorter path on the other tasks can outweigh one more failure,
            and the success rate is a target of its own).
    """
    _check(batch_size, pool, validation)
    params = default_ga_params() if params is None else params
    per_step = params.population_size * batch_size * config.sim.max_steps

    def fitness_on(batch, unravel):
        def fitness(flat_pop):
            pop = jax.vmap(unravel)(flat_pop)
            return population_cost(pop, config, batch, weights)

        return fitness

    def init(key, x0):
        flat, unravel = ravel_pytree(x0)
        k_batch, k_pop = jax.random.split(key)
        fitness = fitness_on(_draw(k_batch, pool, batch_size), unravel)
        # Row 0 of the first population is x0: score it on the validation
        # batch too, so the returned best is never worse there than the seed.
        state = _start(ga.init(k_pop, flat, params, fitness), x0, per_step)
        args = (config, validation, weights, state.robot_steps, bound_failures)
        return _validated(state, x0, *args)[0]

    def step(key, state):
        _, unravel = ravel_pytree(state.best)
        k_batch, k_gen = jax.random.split(key)
        fitness = fitness_on(_draw(k_batch, pool, batch_size), unravel)
        new = ga.generation(k_gen, state.inner, params, fitness)
        e = params.num_elites
        new = new._replace(fitness=new.fitness.at[:e].set(fitness(new.population[:e])))
        spent = state.robot_steps + per_step
        state, cost = _validated(
            state._replace(inner=new),
            unravel(new.population[jnp.argmin(new.fitness)]),
            *(config, validation, weights, spent, bound_failures),
        )
        info = base.StepInfo(cost, state.best_cost, state.robot_steps)
        return state, info

    settings = {
        "params": base.describe(params),
        "batch_size": batch_size,
        "weights": base.describe(weights),
        "bound_failures": bound_failures,
    }
    return base.Optimizer(init, step, _best, "distribution_ga", settings)


ESTIMATORS = (
    "zeroth_order",
    "ranked_zeroth_order",
    "alpha_order",
    "smoothed_first_order",
)


def _estimator(config, weights, estimator, gradient_gate, num_samples, sigma):
    """``(key, params, batch) -> Estimate``: the batch-mean cost's gradient.

    ``estimator`` names one of :data:`ESTIMATORS` of :mod:`kdiff.optim.estimators`;
    the ``num_samples`` perturbed points run as ONE population on the batch
    (``num_samples * B`` rollouts). First-order estimators differentiate
    rollouts whose gate is ``gradient_gate``; the zeroth-order ones run
    ``config``'s own gate and needs no backward pass.
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    estimators.check_settings(num_samples, sigma)
    if estimator not in estimators.COST_ONLY:
        ctrl = dataclasses.replace(config.controller, gate=gradient_gate)
        config = dataclasses.replace(config, controller=ctrl)
    fn = getattr(estimators, estimator)

    def estimate(key, params, batch):
        def mean_costs(pop):
            return population_cost(pop, config, batch, weights)

        def total(pop):
            costs = mean_costs(pop)
            return jnp.sum(costs), costs

        def value_and_grad(pop):
            grads, costs = jax.grad(total, has_aux=True)(pop)
            return costs, grads

        batched = mean_costs if estimator in estimators.COST_ONLY else value_and_grad
        return fn(key, params, batched, num_samples=num_samples, sigma=sigma)

    return estimate


def _adam_update(adam, grad, opt_state, params):
    """Adam's update, skipped (params and state kept) if ``grad`` is not finite."""
    bad = ~jnp.all(jnp.isfinite(ravel_pytree(grad)[0]))
    updates, new_opt = adam.update(grad, opt_state, params)
    new_params = optax.apply_updates(params, updates)
    keep = jax.tree_util.tree_map
    new_params = keep(lambda o, n: jnp.where(bad, o, n), params, new_params)
    new_opt = keep(lambda o, n: jnp.where(bad, o, n), opt_state, new_opt)
    return new_params, new_opt, bad


def smoothed_adam(
    config: Config,
    pool: Scenario,
    validation: Scenario,
    *,
    batch_size: int,
    num_samples: int = 8,
    sigma_mm_s: float = 5.0,
    learning_rate: float = 1.0,
    decay_steps: int = 100,
    estimator: str = "zeroth_order",
    gradient_gate: str = "straight_through",
    weights: ObjectiveWeights = ObjectiveWeights(),
    bound_failures: bool = True,
) -> base.Optimizer:
    """Adam on a gradient estimate of the Gaussian-smoothed mean batch cost.

    Each step draws a batch of ``batch_size`` tasks and ``num_samples``
    antithetic perturbations ``theta +- sigma w``, run as ONE population; the
    gradient is the ``estimator`` of :mod:`kdiff.optim.estimators` (see
    :func:`_estimator`), fed to Adam whose rate decays by a cosine from
    ``learning_rate`` to a tenth over ``decay_steps`` (mm/s per step). A step
    whose gradient is not finite is skipped (``nan_gradient``).

    Why zeroth-order by default: over 400-step rollouts the exact gradient
    explodes (the smoothed first-order mean at the defaults, 8 x 128 paper
    tasks, had a norm of 2e13, one antithetic pair carrying it), so Adam
    followed the sign of one rollout's explosion; the alpha-order mix then
    weighs the first-order part at about 0.

    Args:
        config: evaluated configuration (validation runs its gate).
        pool, validation, batch_size, weights, bound_failures: as for
            :func:`distribution_ga`.
        num_samples: perturbed points per step (even, >= 2; a multiple of 4
            and >= 8 for ``alpha_order``).
        sigma_mm_s: smoothing std in mm/s.
        learning_rate, decay_steps: Adam's schedule.
        estimator, gradient_gate: see :func:`_estimator`.
    """
    _check(batch_size, pool, validation)
    driver.check_count("decay_steps", decay_steps)
    estimate = _estimator(
        config, weights, estimator, gradient_gate, num_samples, sigma_mm_s
    )
    schedule = optax.cosine_decay_schedule(learning_rate, decay_steps, alpha=0.1)
    adam = optax.adam(schedule)
    per_step = num_samples * batch_size * config.sim.max_steps

    def init(key, x0):
        del key
        return _start((x0, adam.init(x0)), x0, 0.0)

    def step(key, state):
        params, opt_state = state.inner
        k_batch, k_est = jax.random.split(key)
        est = estimate(k_est, params, _draw(k_batch, pool, batch_size))
        new_params, new_opt, bad = _adam_update(adam, est.grad, opt_state, params)
        state, cost = _validated(
            state._replace(inner=(new_params, new_opt)),
            params,
            *(config, validation, weights, state.robot_steps + per_step),
            bound_failures,
        )
        info = base.StepInfo(cost, state.best_cost, state.robot_steps, bad)
        return state, info

    settings = dict(
        batch_size=batch_size,
        num_samples=num_samples,
        sigma_mm_s=sigma_mm_s,
        learning_rate=learning_rate,
        decay_steps=decay_steps,
        estimator=estimator,
        gradient_gate=gradient_gate,
        weights=base.describe(weights),
        bound_failures=bound_failures,
    )
    return base.Optimizer(init, step, _best, "distribution_smoothed_adam", settings)


__all__ = [
    "MAX_STEPS",
    "SCENE_RADIUS_MM",
    "DistributionState",
    "ESTIMATORS",
    "distribution_ga",
    "population_outcomes",
    "random_tasks",
    "select",
    "selection_scores",
    "smoothed_adam",
    "take",
]
