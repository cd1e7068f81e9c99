"""An evolution strategy fitted to the task distribution (kdiff.optim.distribution).

The strongest derivative-free baselines of :mod:`kdiff.optim.evolution`
(evosax's CMA-ES, separable CMA-ES, OpenAI-ES) on the distribution fit: each
step is one generation whose ``population_size`` candidates are scored by the
mean episode cost on the step's fresh batch of tasks; then the strategy's
mean (its recommended solution) is scored on the fixed validation batch and
kept if better (:func:`kdiff.optim.distribution.validated`). ``init`` scores
``x0`` on the validation batch, so ``best`` is never worse there than the
seed.

Budget: ``population_size * batch_size`` rollouts a step and one validation
batch (a step and ``init`` validate one candidate each), every rollout
``max_steps`` robot-steps, counted in the history as the GA's fit counts its
own (:func:`kdiff.optim.distribution_ga.distribution_ga`).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from kdiff import validate
from kdiff.config import Config
from kdiff.optim import base
from kdiff.optim.distribution import (
    best_of,
    check_batches,
    draw,
    start_state,
    validated,
)
from kdiff.optim.evolution import ESSettings, evosax_params, evosax_strategy
from kdiff.optim.objective import ObjectiveWeights, population_cost
from kdiff.world.scenario import Scenario

DISTRIBUTION_ALGORITHMS = ("cma_es", "sep_cma_es", "open_es")
"""The strategies :func:`distribution_es` runs (derivative-free ones)."""


def distribution_es(
    config: Config,
    pool: Scenario,
    validation: Scenario,
    *,
    batch_size: int,
    algorithm: str = "cma_es",
    population_size: int = 16,
    sigma_mm_s: float = 8.0,
    learning_rate: float = 2.0,
    weights: ObjectiveWeights = ObjectiveWeights(),
    bound_failures: bool = True,
) -> base.Optimizer:
    """An evolution strategy on the mean cost over a fresh batch of tasks.

    Args:
        config: evaluated configuration (its gate is the paper's).
        pool: tasks the batches are drawn from (leading axis).
        validation: the fixed validation batch.
        batch_size: tasks per batch, >= 1.
        algorithm: one of :data:`DISTRIBUTION_ALGORITHMS`.
        population_size: candidates a generation, >= 2 (even for
            ``open_es``).
        sigma_mm_s: initial step size (mm/s), positive.
        learning_rate: Adam's rate of ``open_es`` (mm/s per step), positive.
        weights: episode cost weights.
        bound_failures: as for :func:`kdiff.optim.distribution_ga.distribution_ga`.

    Raises:
        ValueError: a bad setting, named with its value.
    """
    check_batches(batch_size, pool, validation)
    if algorithm not in DISTRIBUTION_ALGORITHMS:
        raise ValueError(
            f"algorithm must be one of {DISTRIBUTION_ALGORITHMS}, got {algorithm!r}"
        )
    if (
        isinstance(population_size, bool)
        or not isinstance(population_size, int)
        or population_size < 2
        or (algorithm == "open_es" and population_size % 2)
    ):
        raise ValueError(
            "population_size must be an int >= 2 (even for open_es), got "
            f"{population_size!r}"
        )
    sigma = validate.number("sigma_mm_s", sigma_mm_s, 0.0, low_open=True)
    rate = validate.number("learning_rate", learning_rate, 0.0, low_open=True)
    per_step = population_size * batch_size * config.sim.max_steps

    @functools.cache
    def settings_for(num_dims: int) -> ESSettings:
        return ESSettings(algorithm, population_size, num_dims, sigma, rate)

    def fitness_on(batch, unravel):
        def fitness(flat_pop):
            costs = population_cost(jax.vmap(unravel)(flat_pop), config, batch, weights)
            return jnp.where(jnp.isnan(costs), jnp.inf, costs)

        return fitness

    def init(key, x0):
        flat, _ = ravel_pytree(x0)
        s = settings_for(int(flat.shape[0]))
        es = evosax_strategy(s).init(key, flat, evosax_params(s))
        state = start_state(es, x0, 0.0)
        args = (config, validation, weights, state.robot_steps, bound_failures)
        return validated(state, x0, *args)[0]

    def step(key, state):
        flat, unravel = ravel_pytree(state.best)
        s = settings_for(int(flat.shape[0]))
        strategy, params = evosax_strategy(s), evosax_params(s)
        k_batch, k_ask, k_tell = jax.random.split(key, 3)
        fitness = fitness_on(draw(k_batch, pool, batch_size), unravel)
        population, es = strategy.ask(k_ask, state.inner, params)
        es, _ = strategy.tell(k_tell, population, fitness(population), es, params)
        spent = state.robot_steps + per_step
        state, cost = validated(
            state._replace(inner=es),
            unravel(es.mean),
            *(config, validation, weights, spent, bound_failures),
        )
        info = base.StepInfo(cost, state.best_cost, state.robot_steps)
        return state, info

    settings = {
        "algorithm": algorithm,
        "population_size": population_size,
        "sigma_mm_s": sigma,
        "learning_rate": rate,
        "batch_size": batch_size,
        "weights": base.describe(weights),
        "bound_failures": bound_failures,
    }
    return base.Optimizer(init, step, best_of, f"distribution_{algorithm}", settings)
