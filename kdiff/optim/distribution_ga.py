"""The GA fitted to the task distribution (:mod:`kdiff.optim.distribution`).

Each step is one generation of :mod:`kdiff.optim.ga.core`
(:func:`kdiff.optim.genetic.default_ga_params`) whose fitness is the mean
episode cost on the step's fresh batch of tasks; the elites are re-scored on
the same batch (counted in the robot-steps). ``best`` is the validated
candidate (:func:`kdiff.optim.distribution.validated`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from kdiff.config import Config
from kdiff.optim import base

# The task distribution of the Monte-Carlo study: scenarios drawn clear of the
# largest body (Khepera's), so every preset runs the very same tasks; 400 steps
# (20 s at T = 0.05 s) per task.
from kdiff.optim.distribution import (
    best_of,
    check_batches,
    draw,
    start_state,
    validated,
)
from kdiff.optim.ga import core as ga
from kdiff.optim.genetic import default_ga_params
from kdiff.optim.objective import ObjectiveWeights, population_cost
from kdiff.world.scenario import Scenario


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
    check_batches(batch_size, pool, validation)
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
        fitness = fitness_on(draw(k_batch, pool, batch_size), unravel)
        # Row 0 of the first population is x0: score it on the validation
        # batch too, so the returned best is never worse there than the seed.
        state = start_state(ga.init(k_pop, flat, params, fitness), x0, per_step)
        args = (config, validation, weights, state.robot_steps, bound_failures)
        return validated(state, x0, *args)[0]

    def step(key, state):
        _, unravel = ravel_pytree(state.best)
        k_batch, k_gen = jax.random.split(key)
        fitness = fitness_on(draw(k_batch, pool, batch_size), unravel)
        new = ga.generation(k_gen, state.inner, params, fitness)
        e = params.num_elites
        new = new._replace(fitness=new.fitness.at[:e].set(fitness(new.population[:e])))
        spent = state.robot_steps + per_step
        state, cost = validated(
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
    # init jitted (once per factory call): eagerly its population's cost
    # dispatches op by op, seconds a run where a compiled call takes
    # milliseconds.
    return base.Optimizer(jax.jit(init), step, best_of, "distribution_ga", settings)
