"""Genetic-algorithm optimisation of the rule conclusions (the paper's baseline).

The paper compares its gradient rule with a genetic algorithm (section 5.2,
Table 2) without describing it. Here the GA of :mod:`kdiff.optim.ga.core` (real-coded:
tournaments, BLX-alpha crossover, Gaussian mutation within bounds, elitism)
searches the flattened conclusions (mm/s) of the adapted rule bases, and each
generation's population is scored by ONE batched rollout
(:func:`kdiff.sim.rollout_batch` through :func:`kdiff.optim.objective.population_cost`)
of the same episode cost the gradient methods minimise
(:func:`kdiff.optim.objective.conclusion_cost`, lower is better). The seed ``x0``
(the hand-designed conclusions) is individual 0 of the first population, so
the GA never returns worse than the unoptimised controller. No gradient is
taken: the cost may jump (switch, ray hit/miss, arrival).

:func:`genetic` is the GA as an :class:`kdiff.optim.Optimizer` (one step = one
generation, :func:`kdiff.optim.ga.core.generation`), driven with progress, checkpoints
and bit-identical resume by :func:`kdiff.optim.run`; :func:`optimize_ga` is
that call in one line. The settings are :class:`kdiff.optim.ga.core.GAParams`, whose
defaults for conclusions in mm/s are :func:`default_ga_params`.

Speed: a generation runs as three jitted programs called in turn from
Python (the children: selection, crossover, mutation; their fitness,
:func:`population_fitness`, one batched rollout; the replacement), so
:func:`genetic` says ``jit_step=False``: on XLA:CPU a rollout in one program
with the GA's random draws ran on one core (measurements:
docs/performance_modules.md). Same results as one jitted
:func:`kdiff.optim.ga.core.generation`, bit for bit (tests/optim/test_genetic.py);
under an outer ``jax.jit`` the stages fuse back into one program.

Budget: a generation evaluates ``population_size - num_elites`` rollouts of
``max_steps`` robot-steps (elites keep their fitness); the history counts the
robot-steps spent so methods compare at equal simulation budgets.

:func:`optimize_evosax` runs evosax's ``SimpleGA`` (evosax is a dependency:
:mod:`kdiff.optim.evolution`) on the same fitness, with an explicit mutation
std, as an outside check that our GA is a fair baseline.
"""

from __future__ import annotations

import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from kdiff.config import Config
from kdiff.model.controllers import Conclusions
from kdiff.optim import base, driver
from kdiff.optim.ga import core as ga
from kdiff.optim.objective import (
    ObjectiveWeights,
    paired_cost,
    population_cost,
    robot_steps_per_evaluation,
)
from kdiff.sim import kernel
from kdiff.world.scenario import Scenario


def default_ga_params(
    population_size: int = 64,
    mutation_std_mm_s: float = 8.0,
    bound_mm_s: float = 300.0,
) -> ga.GAParams:
    """The GA settings for conclusions in mm/s: the default :class:`ga.GAParams`
    of every GA over conclusions (:func:`genetic`, :mod:`kdiff.studies.compare`).

    Mutation std 8 mm/s (one speed quantum of the real robot) on EVERY gene of
    every child, as evosax's SimpleGA mutates; conclusions bounded to
    ``[-bound, bound]``; crossover rate 0.9, BLX-alpha 0.3, 2 elites,
    tournaments of 3. Measured on the khepera preset, Table 2 row 1 (40
    generations of 32): a per-gene mutation rate of 0.05 ended at 619 +- 2 mm
    (3 seeds), 0.3 at 551 and 614 mm, 1.0 at 530 and 531 mm (2 seeds), evosax's
    SimpleGA at 548 mm; the weaker settings would make the GA an unfair
    baseline.
    """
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
    x0: Conclusions,
    weights: ObjectiveWeights = ObjectiveWeights(),
):
    """``(fitness_fn, flat_x0, unravel)``: a batched fitness over flat conclusions.

    ``fitness_fn`` maps ``(N, D)`` to ``(N,)`` costs with one batched rollout
    of the whole population (:func:`kdiff.optim.objective.population_cost`);
    ``flat_x0`` is ``x0`` flattened (its None fields are not adapted);
    ``unravel`` turns a flat vector back into :class:`Conclusions`.
    """
    flat, unravel = ravel_pytree(x0)

    def fitness(genes: jax.Array) -> jax.Array:
        return population_cost(jax.vmap(unravel)(genes), config, scenario, weights)

    return fitness, flat, unravel


class GeneticState(NamedTuple):
    """State of :func:`genetic`: the GA's state and the seed it started from
    (whose structure says which rule bases the genes are)."""

    ga: ga.GAState
    x0: Conclusions


@jax.jit
def _genetic_init(config, scenario, weights, params, init_std, key, x0):
    # Module-level and jitted with the problem traced: one compilation per
    # problem shape, shared by every scenario and seed.
    fitness, flat, _ = conclusion_fitness(config, scenario, x0, weights)
    return GeneticState(ga.init(key, flat, params, fitness, init_std), x0)


# The three stages of a generation (see the module doc, Speed); each compiles
# once per problem shape: the problem's arrays are traced arguments.
@jax.jit
def _offspring_stage(params, key, g: ga.GAState) -> jax.Array:
    return ga.offspring(key, g, params, params.population_size - params.num_elites)


@jax.custom_batching.custom_vmap
def _fitness(config, scenario, weights, x0, genes) -> jax.Array:
    fitness, _, _ = conclusion_fitness(config, scenario, x0, weights)
    return ga.evaluate(fitness, genes)


@_fitness.def_vmap
def _fitness_over_runs(axis_size, in_batched, config, scenario, weights, x0, genes):
    # Independent runs (kdiff.optim.batch.run_batch) of one configuration,
    # each on its own scenario: their R x P robots as ONE flat batch of the
    # kernel (robot r*P + p runs run r's scenario with its gene p), not R
    # vmapped batches of P (the batch-minor kernel vmapped over runs ran at
    # half its flat rate). Each robot computes what it computes alone (the
    # kernel is elementwise over its batch). Anything else is plain vmap.
    shared = not any(jax.tree_util.tree_leaves((in_batched[0], in_batched[2])))
    # One scenario per run: start (R, 3) when batched, (3,) when shared.
    one_scenario = scenario.start.ndim == (2 if in_batched[1].start else 1)
    if shared and in_batched[4] and one_scenario and kernel.supports(config):
        # A leaf equal in every run may come unbatched (run_batch passes it
        # once): give every run its copy.
        scenario = jax.tree_util.tree_map(
            lambda a, b: a if b else jnp.broadcast_to(a, (axis_size,) + a.shape),
            scenario,
            in_batched[1],
        )
        pop = genes.shape[1]
        flat = jax.tree_util.tree_map(lambda a: jnp.repeat(a, pop, axis=0), scenario)
        if any(jax.tree_util.tree_leaves(in_batched[3])):
            x0 = jax.tree_util.tree_map(lambda a: a[0], x0)
        _, unravel = ravel_pytree(x0)

        def fitness(flat_genes):
            return paired_cost(jax.vmap(unravel)(flat_genes), config, flat, weights)

        costs = ga.evaluate(fitness, genes.reshape((-1,) + genes.shape[2:]))
        return costs.reshape(axis_size, pop), True
    axes = tuple(
        jax.tree_util.tree_map(lambda batched: 0 if batched else None, b)
        for b in in_batched
    )
    return jax.vmap(_fitness.fun, in_axes=axes)(
        config, scenario, weights, x0, genes
    ), True


@jax.jit
def population_fitness(config, scenario, weights, x0, genes) -> jax.Array:
    """The GA's fitness of flat ``genes`` (P, D): ``conclusion_fitness``'s
    batched rollout, NaN -> inf (:func:`kdiff.optim.ga.core.evaluate`), jitted as a
    program of its own with the problem traced (why: the module doc, Speed).

    Under ``jax.vmap`` over independent runs of one configuration, each on
    one scenario (:func:`kdiff.optim.batch.run_batch`), the runs' robots
    are one flat batch (:func:`kdiff.optim.objective.paired_cost`), each
    computing what it computes alone. Not differentiable (reverse mode):
    the GA's and the evolution strategies' fitness is forward only.

    Args:
        config, scenario, weights: the problem, as :func:`conclusion_fitness`.
        x0: the seed conclusions, whose structure says which rule bases the
            genes are.
        genes: (P, D) flattened conclusions.
    """
    return _fitness(config, scenario, weights, x0, genes)


@jax.jit
def _replace_stage(params, steps_per_eval, state: GeneticState, children, costs):
    new = ga.replace(state.ga, params, children, costs)
    info = base.StepInfo(
        cost=jnp.min(new.fitness[params.num_elites :]),  # this generation's best child
        best_cost=new.best_fitness,
        robot_steps=new.evaluations.astype(jnp.float32) * steps_per_eval,
    )
    return GeneticState(new, state.x0), info


def _genetic_step(config, scenario, weights, params, steps_per_eval, key, state):
    """One generation (:func:`kdiff.optim.ga.core.generation`), three jitted stages."""
    ga.check_population(state.ga, params)
    children = _offspring_stage(params, key, state.ga)
    costs = population_fitness(config, scenario, weights, state.x0, children)
    return _replace_stage(params, steps_per_eval, state, children, costs)


def _best(state: GeneticState) -> tuple[Conclusions, jax.Array]:
    _, unravel = ravel_pytree(state.x0)
    return unravel(state.ga.best_params), state.ga.best_fitness


def genetic(
    config: Config,
    scenario: Scenario,
    params: ga.GAParams | None = None,
    *,
    weights: ObjectiveWeights = ObjectiveWeights(),
    init_std=None,
) -> base.Optimizer:
    """The GA of :mod:`kdiff.optim.ga.core` on the conclusions, as an optimiser.

    ``init(key, x0)`` samples the first population around the flattened ``x0``
    (row 0 is ``x0`` itself; None fields are not adapted); each ``step`` is one
    generation (:func:`kdiff.optim.ga.core.generation`, bit for bit), run as three
    jitted stages (children, their fitness, the replacement) called from
    Python, so the optimiser says ``jit_step=False`` (why: the module doc,
    Speed; under an outer ``jax.jit`` the stages fuse into one program).

    Args:
        config: evaluated configuration.
        scenario: one scenario or a batch (mean cost).
        params: GA settings (default :func:`default_ga_params`).
        weights: episode cost weights.
        init_std: spread of the first population (default the mutation std).
    """
    params = default_ga_params() if params is None else params
    steps_per_eval = jnp.asarray(
        robot_steps_per_evaluation(config, scenario), jnp.float32
    )

    init = jax.tree_util.Partial(
        _genetic_init, config, scenario, weights, params, init_std
    )
    step = jax.tree_util.Partial(
        _genetic_step, config, scenario, weights, params, steps_per_eval
    )
    settings = {
        "params": base.describe(params),
        "init_std": base.describe(init_std),
        "weights": base.describe(weights),
    }
    return base.Optimizer(init, step, _best, "ga", settings, jit_step=False)


def optimize_ga(
    key: jax.Array,
    config: Config,
    scenario: Scenario,
    *,
    num_generations: int = 50,
    params: ga.GAParams | None = None,
    x0: Conclusions | None = None,
    weights: ObjectiveWeights = ObjectiveWeights(),
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 10,
    progress: bool = False,
) -> driver.RunResult:
    """Run our GA on the conclusions for one scenario (or a batch):
    :func:`genetic` driven by :func:`kdiff.optim.run`.

    Args:
        key: PRNG key (split by the driver into the init and run keys).
        config: evaluated configuration.
        scenario: one scenario or a batch (mean cost).
        num_generations: generations after the initial population, >= 1.
        params: GA settings (default :func:`default_ga_params`).
        x0: the seed; None fields are not adapted (default: the config's own
            conclusions, both rule bases).
        weights: episode cost weights.
        checkpoint_path, checkpoint_every, progress: as for
            :func:`kdiff.optim.run`.
    """
    num_generations = driver.check_count("num_generations", num_generations)
    x0 = Conclusions.of(config.controller) if x0 is None else x0
    return driver.run(
        genetic(config, scenario, params, weights=weights),
        key,
        x0,
        num_generations,
        problem=(config, scenario, weights),
        checkpoint_path=checkpoint_path,
        checkpoint_every=checkpoint_every,
        progress=progress,
    )


def optimize_evosax(
    key: jax.Array,
    config: Config,
    scenario: Scenario,
    *,
    num_generations: int = 50,
    population_size: int = 64,
    mutation_std_mm_s: float = 8.0,
    x0: Conclusions | None = None,
    weights: ObjectiveWeights = ObjectiveWeights(),
) -> driver.RunResult:
    """evosax's SimpleGA (truncation selection, Gaussian mutation with an
    explicit constant std) on the same fitness; raises ImportError without
    evosax. Its first population is ours (x0 and Gaussian neighbours).

    An outside check, not a kdiff optimiser: one ``lax.scan``, no checkpoints;
    the result has the driver's :class:`kdiff.optim.RunResult` shape."""
    import optax
    from evosax.algorithms import SimpleGA

    x0 = Conclusions.of(config.controller) if x0 is None else x0
    fitness_fn, flat, unravel = conclusion_fitness(config, scenario, x0, weights)
    strategy = SimpleGA(
        population_size=population_size,
        solution=flat,
        std_schedule=optax.constant_schedule(mutation_std_mm_s),
    )
    es_params = strategy.default_params
    init_key, run_key = jax.random.split(key)
    noise = jax.random.normal(init_key, (population_size, flat.shape[0]), flat.dtype)
    population = (flat + mutation_std_mm_s * noise).at[0].set(flat)
    state = strategy.init(init_key, population, fitness_fn(population), es_params)

    def generation(state, k):
        k_ask, k_tell = jax.random.split(k)
        pop, state = strategy.ask(k_ask, state, es_params)
        fitness = fitness_fn(pop)
        state, _ = strategy.tell(k_tell, pop, fitness, state, es_params)
        return state, (state.best_fitness, jnp.min(fitness))

    keys = jax.random.split(run_key, num_generations)
    state, (best, cost) = jax.jit(lambda s, ks: jax.lax.scan(generation, s, ks))(
        state, keys
    )
    per_eval = robot_steps_per_evaluation(config, scenario)
    evaluations = population_size * (1 + np.arange(1, num_generations + 1))
    return driver.RunResult(
        best=jax.tree_util.tree_map(np.asarray, unravel(state.best_solution)),
        best_cost=float(state.best_fitness),
        history={
            "cost": np.asarray(cost),
            "best_cost": np.asarray(best),
            "robot_steps": evaluations.astype(float) * per_eval,
        },
        robot_steps=int(evaluations[-1]) * per_eval,
        state=state,
    )
