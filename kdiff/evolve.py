"""Genetic-algorithm optimisation of the rule conclusions (the paper's baseline).

The paper compares its gradient rule with a genetic algorithm (section 5.2,
Table 2) without describing it. Here the GA of :mod:`kdiff.ga` (real-coded:
tournaments, BLX-alpha crossover, Gaussian mutation within bounds, elitism)
searches the flattened conclusions of the adapted rule bases, and each
generation's population is scored by ONE vmapped rollout of the same episode
cost the gradient methods minimise (:func:`kdiff.objective.conclusion_cost`,
lower is better). The seed ``x0`` (the hand-designed conclusions) is
individual 0 of the first population, so the GA never returns worse than the
unoptimised controller.

Budget: a generation evaluates ``population_size - num_elites`` rollouts of
``max_steps`` robot-steps (elites keep their fitness); :class:`GAResult`
reports the robot-steps spent so methods compare at equal simulation budgets.

:func:`optimize_evosax` runs evosax's ``SimpleGA`` (an optional dependency:
``pip install kdiff[evosax]``) on the same fitness, with an explicit mutation
std, as an outside check that our GA is a fair baseline.
"""

from __future__ import annotations

import functools
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from kdiff import ga
from kdiff.config import Config
from kdiff.controllers import Conclusions
from kdiff.objective import (
    ObjectiveWeights,
    conclusion_cost,
    default_conclusions,
    robot_steps_per_evaluation,
)
from kdiff.scenario import Scenario


class GAResult(NamedTuple):
    """Outcome of a GA run (fields gain a leading seed axis with num_seeds)."""

    best_params: dict  # conclusions of the adapted rule bases
    best_cost: np.ndarray  # shape=() or (seeds,)
    history: dict  # per generation: best_cost, median_cost, robot_steps
    robot_steps: np.ndarray  # shape=() or (seeds,), int64


def default_ga_params(
    num_params: int,
    population_size: int = 64,
    mutation_std_mm_s: float = 8.0,
    bound_mm_s: float = 300.0,
) -> ga.GAParams:
    """GA settings for conclusions in mm/s.

    Mutation std 8 mm/s (one speed quantum of the real robot) on EVERY gene of
    every child, as evosax's SimpleGA mutates; conclusions bounded to
    ``[-bound, bound]``. Measured on the khepera preset, Table 2 row 1 (40
    generations of 32): a per-gene mutation rate of 0.05 ended at 619 +- 2 mm
    (3 seeds), 0.3 at 551 and 614 mm, 1.0 at 530 and 531 mm (2 seeds), evosax's
    SimpleGA at 548 mm; the weaker settings would make the GA an unfair
    baseline. ``num_params`` is the
    number of genes D, checked to be >= 1.
    """
    if int(num_params) < 1:
        raise ValueError(f"num_params must be >= 1, got {num_params!r}")
    return ga.GAParams(
        mutation_std=mutation_std_mm_s,
        mutation_rate=1.0,
        crossover_rate=0.9,
        blend_alpha=0.3,
        lower=-bound_mm_s,
        upper=bound_mm_s,
        population_size=population_size,
        num_elites=2,
        tournament_size=3,
    )


def conclusion_fitness(
    config: Config,
    scenario: Scenario,
    adapt=("avoid", "goal"),
    weights: ObjectiveWeights = ObjectiveWeights(),
):
    """``(fitness_fn, x0, unravel)``: a batched fitness over flat conclusions.

    ``fitness_fn`` maps ``(N, D)`` to ``(N,)`` costs with one vmapped rollout;
    ``x0`` is the config's own conclusions, flattened; ``unravel`` turns a flat
    vector back into the ``{"avoid": ..., "goal": ...}`` dict.
    """
    x0, unravel = ravel_pytree(default_conclusions(config, adapt))

    def cost(flat: jax.Array) -> jax.Array:
        return conclusion_cost(Conclusions(**unravel(flat)), config, scenario, weights)

    return jax.vmap(cost), x0, unravel


@functools.partial(
    jax.jit, static_argnames=("adapt", "num_generations", "batched_keys")
)
def _ga_runs(
    keys, config, scenario, weights, params, adapt, num_generations, batched_keys
):
    # Built inside the trace with config and scenario as traced arguments, so
    # every scenario of the same shape shares one compilation.
    fitness_fn, x0, _ = conclusion_fitness(config, scenario, adapt, weights)

    def one(k):
        init_key, run_key = jax.random.split(k)
        state = ga.init(init_key, x0, params, fitness_fn)
        return ga.run(run_key, state, params, fitness_fn, num_generations)

    return jax.vmap(one)(keys) if batched_keys else one(keys)


def optimize_ga(
    key: jax.Array,
    config: Config,
    scenario: Scenario,
    *,
    num_generations: int = 50,
    params: ga.GAParams | None = None,
    adapt=("avoid", "goal"),
    weights: ObjectiveWeights = ObjectiveWeights(),
    num_seeds: int | None = None,
    checkpoint_path: str | os.PathLike | None = None,
    progress: bool = False,
) -> GAResult:
    """Run our GA on the conclusions of ``adapt`` for one scenario (or a batch).

    Args:
        key: PRNG key (split into the init and run keys of each seed).
        config: evaluated configuration.
        scenario: one scenario or a batch (mean cost).
        num_generations: generations after the initial population.
        params: GA settings (default :func:`default_ga_params`).
        adapt: rule bases to optimise.
        weights: episode cost weights.
        num_seeds: if given, that many independent runs, vmapped into one
            compiled program (keys ``split(key, num_seeds)``); every field of
            the result then has a leading seed axis. Not combinable with
            checkpoints.
        checkpoint_path: resume from / checkpoint to this file
            (:func:`kdiff.ga.run_loop`); a resumed run equals an uninterrupted one.
        progress: show a progress bar (single run only).
    """
    fitness_fn, x0, unravel = conclusion_fitness(config, scenario, adapt, weights)
    params = params or default_ga_params(x0.shape[0])
    per_eval = robot_steps_per_evaluation(config, scenario)
    if num_seeds is not None or (checkpoint_path is None and not progress):
        if checkpoint_path is not None:
            raise ValueError("num_seeds runs are vmapped and cannot checkpoint")
        keys = jax.random.split(key, num_seeds) if num_seeds is not None else key
        state, history = _ga_runs(
            keys,
            config,
            scenario,
            weights,
            params,
            adapt,
            num_generations,
            num_seeds is not None,
        )
    else:
        init_key, run_key = jax.random.split(key)
        state = ga.init(init_key, x0, params, fitness_fn)
        state, history = ga.run_loop(
            run_key,
            state,
            params,
            fitness_fn,
            num_generations,
            progress=progress,
            checkpoint_path=checkpoint_path,
        )
    unravel_all = jax.vmap(unravel) if num_seeds is not None else unravel
    return GAResult(
        best_params=jax.tree_util.tree_map(np.asarray, unravel_all(state.best_params)),
        best_cost=np.asarray(state.best_fitness),
        history={
            "best_cost": np.asarray(history.best_fitness),
            "median_cost": np.asarray(history.median_fitness),
            "robot_steps": np.asarray(history.evaluations, dtype=float) * per_eval,
        },
        robot_steps=np.asarray(state.evaluations, dtype=np.int64) * per_eval,
    )


def optimize_evosax(
    key: jax.Array,
    config: Config,
    scenario: Scenario,
    *,
    num_generations: int = 50,
    population_size: int = 64,
    mutation_std_mm_s: float = 8.0,
    adapt=("avoid", "goal"),
    weights: ObjectiveWeights = ObjectiveWeights(),
) -> GAResult:
    """evosax's SimpleGA (truncation selection, Gaussian mutation with an
    explicit constant std) on the same fitness; raises ImportError without
    evosax. Its first population is ours (x0 and Gaussian neighbours)."""
    import optax
    from evosax.algorithms import SimpleGA

    fitness_fn, x0, unravel = conclusion_fitness(config, scenario, adapt, weights)
    strategy = SimpleGA(
        population_size=population_size,
        solution=x0,
        std_schedule=optax.constant_schedule(mutation_std_mm_s),
    )
    es_params = strategy.default_params
    init_key, run_key = jax.random.split(key)
    noise = jax.random.normal(init_key, (population_size, x0.shape[0]), x0.dtype)
    population = (x0 + mutation_std_mm_s * noise).at[0].set(x0)
    state = strategy.init(init_key, population, fitness_fn(population), es_params)

    def generation(state, k):
        k_ask, k_tell = jax.random.split(k)
        pop, state = strategy.ask(k_ask, state, es_params)
        fitness = fitness_fn(pop)
        state, _ = strategy.tell(k_tell, pop, fitness, state, es_params)
        return state, (state.best_fitness, jnp.median(fitness))

    keys = jax.random.split(run_key, num_generations)
    state, (best, median) = jax.jit(lambda s, ks: jax.lax.scan(generation, s, ks))(
        state, keys
    )
    per_eval = robot_steps_per_evaluation(config, scenario)
    evaluations = population_size * (1 + np.arange(1, num_generations + 1))
    return GAResult(
        best_params=jax.tree_util.tree_map(np.asarray, unravel(state.best_solution)),
        best_cost=float(state.best_fitness),
        history={
            "best_cost": np.asarray(best),
            "median_cost": np.asarray(median),
            "robot_steps": evaluations.astype(float) * per_eval,
        },
        robot_steps=int(evaluations[-1]) * per_eval,
    )
