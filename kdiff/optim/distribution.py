"""Fitting the rule conclusions to a distribution of tasks, not to one task.

Table 2 of the paper optimises the conclusions on ONE scenario; on tasks they
were not fitted to, such conclusions can fail (results/montecarlo.md). Here
the objective is instead the expected episode cost over the task distribution
of the Monte-Carlo study (:func:`random_tasks`),

    J(theta) = E_{s ~ tasks}[cost(theta, s)]      (cost: kdiff.objective),

estimated at every iteration by the mean over a fresh batch of ``B``
scenarios. The batch is drawn from the step key, by index, out of a pool of
tasks from :func:`random_tasks` (the sampler rejects candidates on the host,
so it cannot run inside a jitted step; a pool of many thousand i.i.d. tasks
stands for the distribution). Every rollout goes through
:func:`kdiff.sim.rollout_batch` with a :class:`Conclusions` population (the
batch-minor kernel), outputs (P, B).

Two optimisers, both :class:`kdiff.optim.Optimizer` (init / step / best, run
by :func:`kdiff.optim.run` with checkpoints and progress):

- :func:`genetic`: the GA of :mod:`kdiff.ga` with
  :func:`kdiff.evolve.default_ga_params`; fitness = mean cost on the
  iteration's batch. The elites are re-scored on the same batch (their old
  fitness was measured on another batch, and a lucky batch would otherwise
  keep a mediocre elite forever); those evaluations are counted.
- :func:`smoothed_adam`: Adam on the randomized-smoothing first-order
  estimate (:func:`kdiff.estimators.smoothed_first_order`, Suh et al. 2022)
  of ``J``, the mean exact gradient at ``N`` antithetic perturbations, each
  averaged over the batch; the gradient is taken with the straight-through
  gate (hard switch forward, the smooth gate's derivative backward).

Which iterate to return: every step scores its candidate (the GA's best of
the batch, Adam's current iterate) on a FIXED validation batch, drawn apart
from the training pool and from any held-out test set, and ``best`` is the
candidate with the lowest validation cost. Those rollouts are counted in the
robot-steps too, so methods compare at equal simulation budgets.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from kdiff import estimators, ga, optim, sim
from kdiff.config import KHEPERA_RADIUS_MM, Config
from kdiff.controllers import Conclusions
from kdiff.evolve import default_ga_params
from kdiff.objective import ObjectiveWeights, episode_cost
from kdiff.scenario import Scenario, random_scenarios

# The task distribution of the Monte-Carlo study: scenarios drawn clear of the
# largest body (Khepera's), so every preset runs the very same tasks; 400 steps
# (20 s at T = 0.05 s) per task.
SCENE_RADIUS_MM = KHEPERA_RADIUS_MM
MAX_STEPS = 400


def random_tasks(key: jax.Array, num: int) -> Scenario:
    """``num`` tasks of the Monte-Carlo distribution (leading axis ``num``).

    :func:`kdiff.scenario.random_scenarios` with its defaults, clear of the
    35 mm Khepera body (:data:`SCENE_RADIUS_MM`).
    """
    return random_scenarios(key, num, robot_radius_mm=SCENE_RADIUS_MM)


def take(scenarios: Scenario, idx) -> Scenario:
    """The scenarios at ``idx`` (an index array or a slice)."""
    return jax.tree_util.tree_map(lambda x: x[idx], scenarios)


def population_costs(
    config: Config,
    scenarios: Scenario,
    population: Conclusions,
    weights: ObjectiveWeights = ObjectiveWeights(),
) -> jax.Array:
    """Episode costs (P, B) of P conclusion sets on B scenarios.

    One :func:`kdiff.sim.rollout_batch` call; the cost of each rollout is
    :func:`kdiff.objective.episode_cost`.
    """
    trajectory, metrics = sim.rollout_batch(config, scenarios, population)
    cost = jax.vmap(
        jax.vmap(episode_cost, in_axes=(0, 0, None, None)),
        in_axes=(0, 0, None, None),
    )
    return cost(trajectory, metrics, weights, config.sim.goal_tolerance_mm)


def _draw(key: jax.Array, pool: Scenario, batch_size: int) -> Scenario:
    n = pool.start.shape[0]
    return take(pool, jax.random.randint(key, (batch_size,), 0, n))


class DistributionState(NamedTuple):
    """State of a distribution optimiser.

    Attributes:
        inner: the method's own state (GA state, or params and Adam state).
        best: the candidate with the lowest validation cost so far.
        best_cost: that validation cost (mean over the validation batch).
        robot_steps: robot-steps simulated so far (training + validation).
    """

    inner: Any
    best: Conclusions
    best_cost: jax.Array  # shape=()
    robot_steps: jax.Array  # shape=(), float32


def _check(batch_size: int, pool: Scenario, validation: Scenario) -> None:
    optim.check_count("batch_size", batch_size)
    for name, sc in (("pool", pool), ("validation", validation)):
        if sc.start.ndim != 2 or sc.start.shape[0] < 1:
            raise ValueError(
                f"{name} must be a batch of scenarios (start (B, 3)), got start "
                f"shape {tuple(sc.start.shape)}"
            )


def _validated(state, candidate, config, validation, weights, spent):
    """Scores ``candidate`` on the validation batch and keeps the better."""
    pop = jax.tree_util.tree_map(lambda x: x[None], candidate)
    cost = jnp.mean(population_costs(config, validation, pop, weights))
    better = cost < state.best_cost
    best = jax.tree_util.tree_map(
        lambda b, c: jnp.where(better, c, b), state.best, candidate
    )
    steps = spent + validation.start.shape[0] * config.sim.max_steps
    return best, jnp.where(better, cost, state.best_cost), cost, steps


def _best(state: DistributionState) -> tuple[Conclusions, jax.Array]:
    return state.best, state.best_cost


def genetic(
    config: Config,
    pool: Scenario,
    validation: Scenario,
    *,
    batch_size: int,
    params: ga.GAParams | None = None,
    weights: ObjectiveWeights = ObjectiveWeights(),
) -> optim.Optimizer:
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
        params: GA settings (default :func:`kdiff.evolve.default_ga_params`).
        weights: episode cost weights.
    """
    _check(batch_size, pool, validation)
    params = default_ga_params() if params is None else params
    max_steps = config.sim.max_steps

    def fitness_on(batch, unravel):
        def fitness(flat_pop):
            pop = jax.vmap(unravel)(flat_pop)
            return jnp.mean(population_costs(config, batch, pop, weights), axis=1)

        return fitness

    def init(key, x0):
        flat, unravel = ravel_pytree(x0)
        k_batch, k_pop = jax.random.split(key)
        fitness = fitness_on(_draw(k_batch, pool, batch_size), unravel)
        state = ga.init(k_pop, flat, params, fitness)
        spent = jnp.asarray(params.population_size * batch_size * max_steps, "f4")
        # Row 0 of the first population is x0: score it on the validation
        # batch too, so the returned best is never worse there than the seed.
        empty = DistributionState(state, x0, jnp.asarray(jnp.inf, flat.dtype), spent)
        best, best_cost, _, spent = _validated(
            empty, x0, config, validation, weights, spent
        )
        return DistributionState(state, best, best_cost, spent)

    def step(key, state):
        flat0, unravel = ravel_pytree(state.best)
        k_batch, k_gen = jax.random.split(key)
        fitness = fitness_on(_draw(k_batch, pool, batch_size), unravel)
        new = ga.generation(k_gen, state.inner, params, fitness)
        e = params.num_elites
        new = new._replace(fitness=new.fitness.at[:e].set(fitness(new.population[:e])))
        i = jnp.argmin(new.fitness)
        spent = state.robot_steps + params.population_size * batch_size * max_steps
        best, best_cost, cost, spent = _validated(
            state, unravel(new.population[i]), config, validation, weights, spent
        )
        info = optim.StepInfo(cost=cost, best_cost=best_cost, robot_steps=spent)
        return DistributionState(new, best, best_cost, spent), info

    settings = {
        "params": optim.describe(params),
        "batch_size": batch_size,
        "weights": optim.describe(weights),
    }
    return optim.Optimizer(init, step, _best, "distribution_ga", settings)


def smoothed_adam(
    config: Config,
    pool: Scenario,
    validation: Scenario,
    *,
    batch_size: int,
    num_samples: int = 8,
    sigma_mm_s: float = 30.0,
    learning_rate: float = 4.0,
    decay_steps: int = 100,
    gradient_gate: str = "straight_through",
    weights: ObjectiveWeights = ObjectiveWeights(),
) -> optim.Optimizer:
    """Adam on the smoothed first-order gradient of the mean cost over a batch.

    Each step draws a batch of ``batch_size`` tasks and ``num_samples``
    antithetic perturbations ``theta +- sigma w`` and runs them as ONE
    population (``num_samples * batch_size`` rollouts with gradients); the
    gradient is :func:`kdiff.estimators.smoothed_first_order` of the
    batch-mean cost, fed to Adam whose rate decays by a cosine from
    ``learning_rate`` to a tenth over ``decay_steps`` (mm/s per step). A step
    whose gradient is not finite is skipped (``nan_gradient``).

    Args:
        config: evaluated configuration; the gradient runs with its gate
            replaced by ``gradient_gate``, validation with its own gate.
        pool, validation, batch_size, weights: as for :func:`genetic`.
        num_samples: perturbed points per step (even, >= 2).
        sigma_mm_s: smoothing std in mm/s.
        learning_rate, decay_steps: Adam's schedule.
        gradient_gate: gate of the differentiated rollouts.
    """
    _check(batch_size, pool, validation)
    estimators.check_settings(num_samples, sigma_mm_s)
    optim.check_count("decay_steps", decay_steps)
    ctrl = dataclasses.replace(config.controller, gate=gradient_gate)
    grad_config = dataclasses.replace(config, controller=ctrl)
    schedule = optax.cosine_decay_schedule(learning_rate, decay_steps, alpha=0.1)
    adam = optax.adam(schedule)
    per_step = num_samples * batch_size * config.sim.max_steps

    def init(key, x0):
        del key
        inf = jnp.asarray(jnp.inf, ravel_pytree(x0)[0].dtype)
        return DistributionState((x0, adam.init(x0)), x0, inf, jnp.zeros((), "f4"))

    def step(key, state):
        params, opt_state = state.inner
        k_batch, k_est = jax.random.split(key)
        batch = _draw(k_batch, pool, batch_size)

        def total(pop):
            costs = jnp.mean(population_costs(grad_config, batch, pop, weights), 1)
            return jnp.sum(costs), costs

        def value_and_grad(pop):
            grads, costs = jax.grad(total, has_aux=True)(pop)
            return costs, grads

        est = estimators.smoothed_first_order(
            k_est, params, value_and_grad, num_samples=num_samples, sigma=sigma_mm_s
        )
        bad = ~jnp.all(jnp.isfinite(ravel_pytree(est.grad)[0]))
        updates, new_opt = adam.update(est.grad, opt_state, params)
        new_params = optax.apply_updates(params, updates)
        keep = jax.tree_util.tree_map
        new_params = keep(lambda o, n: jnp.where(bad, o, n), params, new_params)
        new_opt = keep(lambda o, n: jnp.where(bad, o, n), opt_state, new_opt)
        best, best_cost, cost, spent = _validated(
            state, params, config, validation, weights, state.robot_steps + per_step
        )
        info = optim.StepInfo(
            cost=cost, best_cost=best_cost, robot_steps=spent, nan_gradient=bad
        )
        return DistributionState((new_params, new_opt), best, best_cost, spent), info

    settings = {
        "batch_size": batch_size,
        "num_samples": num_samples,
        "sigma_mm_s": sigma_mm_s,
        "learning_rate": learning_rate,
        "decay_steps": decay_steps,
        "gradient_gate": gradient_gate,
        "weights": optim.describe(weights),
    }
    return optim.Optimizer(init, step, _best, "distribution_smoothed_adam", settings)


__all__ = [
    "MAX_STEPS",
    "SCENE_RADIUS_MM",
    "DistributionState",
    "genetic",
    "population_costs",
    "random_tasks",
    "smoothed_adam",
    "take",
]
