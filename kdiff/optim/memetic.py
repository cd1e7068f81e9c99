"""A memetic optimiser: the GA, its elites refined by a few gradient steps.

Each step is one generation of the GA of :mod:`kdiff.optim.ga.core` (the operators of
the paper's baseline, :func:`kdiff.optim.genetic.default_ga_params` by default: the
GA is never weakened, and its children are scored by the GA's own fitness,
:func:`kdiff.optim.genetic.conclusion_fitness`) together with a local search on its
best individuals: the ``num_refined`` fittest of the parents' population take
``refine_steps`` clipped-Adam steps (fresh state) on a gradient estimate of
:mod:`kdiff.optim.estimators`, vmapped over the individuals, while the children
bred from that population are evaluated. The GA keeps the parents as elites
(``num_refined <= num_elites``), and each refined individual replaces its
parent in the new population, with its evaluated cost, when it is better
(Lamarckian). The best individual so far is tracked as the GA tracks it.
The price of running the two side by side is a lag of one generation: a
refinement's gain reaches the offspring a generation later.

The refinement's gradients may be taken through another gate than the
evaluated one (``gradient_gate``, :mod:`kdiff.model.controllers`); every cost that
ranks individuals is the evaluated configuration's.

Budget: the generation's ``P - E`` children, plus per refined individual
``refine_steps N`` rollouts for the gradients and one for its evaluation,
each ``max_steps`` robot-steps per scenario (forward counted once, the
backward pass paid in wall time: the repo's rule).

Like :func:`kdiff.optim.genetic.genetic`, the step is a :class:`jax.tree_util.Partial`
of a cached kernel with the problem (config, scenario, weights) traced, run
as jitted stages called from Python (``jit_step=False``; why:
:mod:`kdiff.optim.genetic` and :mod:`kdiff.optim.stages`): the children, then
their fitness on the calling thread and the refinement on a worker thread
(:func:`kdiff.optim.stages.side_by_side`), then the replacement. The results
do not depend on the threads; the step traced whole (``jax.jit(opt.step)``)
gives the same state to float rounding (tests/optim/test_batched_gradient.py).
Timings and the earlier sequential design: docs/performance_modules.md.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from kdiff.config import Config, with_gradient_gate
from kdiff.model import controllers
from kdiff.model.controllers import Conclusions
from kdiff.optim import estimators, stages
from kdiff.optim.base import Optimizer, StepInfo, describe
from kdiff.optim.ga import core as ga
from kdiff.optim.genetic import (
    conclusion_fitness,
    default_ga_params,
    population_fitness,
)
from kdiff.optim.objective import (
    ObjectiveWeights,
    conclusion_cost,
    robot_steps_per_evaluation,
)
from kdiff.world.scenario import Scenario


class MemeticState(NamedTuple):
    """GA state (flat conclusions), the seed's structure and the budget spent."""

    ga: ga.GAState
    x0: Conclusions  # the seed: its structure says which rule bases the genes are
    robot_steps: jax.Array  # shape=(), float


class RefineSettings(NamedTuple):
    """The static settings of the gradient refinement (hashable)."""

    num_refined: int
    refine_steps: int
    estimator: str
    estimator_settings: tuple  # sorted (name, value) pairs: num_samples, sigma
    learning_rate: float
    clip_norm: float
    gradient_gate: str | None


def memetic(
    config: Config,
    scenario: Scenario,
    x0: Conclusions,
    *,
    ga_params: ga.GAParams | None = None,
    num_refined: int = 2,
    refine_steps: int = 3,
    estimator: str = "smoothed_first_order",
    num_samples: int = 8,
    sigma_mm_s: float = 40.0,
    learning_rate: float = 4.0,
    clip_norm: float = 50.0,
    gradient_gate: str | None = None,
    weights: ObjectiveWeights = ObjectiveWeights(),
    name: str = "memetic",
) -> Optimizer:
    """GA generations whose ``num_refined`` best are refined by gradient steps.

    Args:
        config, scenario, weights: the problem (the config's gate judges).
        x0: the conclusions whose structure is searched (the GA's genes are
            its flattened leaves); ``init`` must be given one of this shape.
        ga_params: GA settings (default :func:`kdiff.optim.genetic.default_ga_params`).
        num_refined: individuals refined per generation, in
            ``[1, ga_params.num_elites]``.
        refine_steps: gradient steps per refined individual, >= 1.
        estimator, num_samples, sigma_mm_s: the gradient estimate
            (:mod:`kdiff.optim.estimators`; not ``"first_order"``'s settings).
        learning_rate, clip_norm: the refinement's Adam (mm/s per step).
        gradient_gate: gate the refinement's gradients are taken through
            (:mod:`kdiff.model.controllers`, e.g. ``"straight_through"``), or None
            for the config's own.
    """
    params = ga_params or default_ga_params()
    params.check(num_params=ravel_pytree(x0)[0].shape[0])
    refine = _check(
        params,
        num_refined,
        refine_steps,
        estimator,
        num_samples,
        sigma_mm_s,
        learning_rate,
        clip_norm,
        gradient_gate,
    )
    n = dict(refine.estimator_settings).get("num_samples", 1)
    per_rollout = robot_steps_per_evaluation(config, scenario)
    children = params.population_size - params.num_elites
    per_step = float((children + num_refined * (refine_steps * n + 1)) * per_rollout)
    spent0 = float(params.population_size * per_rollout)
    dtype = jnp.result_type(float)

    init = jax.tree_util.Partial(
        _init_state, config, scenario, weights, params, jnp.asarray(spent0, dtype)
    )
    step = jax.tree_util.Partial(
        _step_kernel(refine),
        config,
        scenario,
        weights,
        params,
        jnp.asarray(per_step, dtype),
    )
    return Optimizer(
        init=init,
        step=step,
        jit_step=False,
        best=lambda s: (ravel_pytree(s.x0)[1](s.ga.best_params), s.ga.best_fitness),
        name=name,
        settings={
            "ga": describe(params),
            "num_refined": num_refined,
            "refine_steps": refine_steps,
            "estimator": estimator,
            "num_samples": n,
            "sigma_mm_s": 0.0 if estimator == "first_order" else sigma_mm_s,
            "learning_rate": learning_rate,
            "clip_norm": clip_norm,
            "gradient_gate": gradient_gate,
        },
    )


def _check(
    params,
    num_refined,
    refine_steps,
    estimator,
    num_samples,
    sigma_mm_s,
    learning_rate,
    clip_norm,
    gradient_gate,
) -> RefineSettings:
    """Validated :class:`RefineSettings` (ValueError naming the field)."""
    if not (isinstance(num_refined, int) and 1 <= num_refined <= params.num_elites):
        raise ValueError(
            f"num_refined must be an int in [1, num_elites] (the GA keeps the "
            f"refined individuals' parents as elites; num_elites = "
            f"{params.num_elites}), got {num_refined!r}"
        )
    if not (isinstance(refine_steps, int) and refine_steps >= 1):
        raise ValueError(f"refine_steps must be an int >= 1, got {refine_steps!r}")
    if gradient_gate is not None and gradient_gate not in controllers.GATES:
        raise ValueError(
            f"gradient_gate must be one of {controllers.GATES}, got {gradient_gate!r}"
        )
    if estimator not in estimators.ESTIMATORS:
        raise ValueError(
            f"estimator must be one of {estimators.ESTIMATORS}, got {estimator!r}"
        )
    for field, value in (("learning_rate", learning_rate), ("clip_norm", clip_norm)):
        if not (float(value) > 0 and float(value) < float("inf")):
            raise ValueError(f"{field} must be a positive finite number, got {value!r}")
    settings = ()
    if estimator != "first_order":
        estimators.check_settings(num_samples, sigma_mm_s)
        settings = (("num_samples", num_samples), ("sigma", float(sigma_mm_s)))
    return RefineSettings(
        num_refined,
        refine_steps,
        estimator,
        settings,
        float(learning_rate),
        float(clip_norm),
        gradient_gate,
    )


@jax.jit
def _init(config, scenario, weights, params, key, x0):
    """The GA's first population around ``x0``, scored by the GA's fitness."""
    fitness, flat, _ = conclusion_fitness(config, scenario, x0, weights)
    return ga.init(key, flat, params, fitness)


def _init_state(config, scenario, weights, params, spent0, key, x0) -> MemeticState:
    """The first :class:`MemeticState` (module-level: a Partial, so the
    optimisers of several problems stack, :mod:`kdiff.optim.batch`)."""
    return MemeticState(_init(config, scenario, weights, params, key, x0), x0, spent0)


@jax.jit
def _offspring(params, key, g: ga.GAState):
    """The generation's children and the refinement's key (stage 1)."""
    key_ga, key_refine = jax.random.split(key)
    children = ga.offspring(
        key_ga, g, params, params.population_size - params.num_elites
    )
    return children, key_refine


def _gradient_steps(refine: RefineSettings, params, per_step, state) -> jax.Array:
    """Robot-steps run under value_and_grad so far: the refinements' points
    (``num_refined * refine_steps * N`` rollouts a generation; none for a
    cost-only estimator), from the generations' robot-steps."""
    if refine.estimator in estimators.COST_ONLY:
        return jnp.zeros_like(state.robot_steps)
    n = dict(refine.estimator_settings).get("num_samples", 1)
    children = params.population_size - params.num_elites
    graded = refine.num_refined * refine.refine_steps * n
    rollouts = children + refine.num_refined * (refine.refine_steps * n + 1)
    first = params.population_size * per_step / rollouts
    return (state.robot_steps - first) * (graded / rollouts)


@functools.cache
def _step_kernel(refine: RefineSettings):
    """The step of :func:`memetic` for these static settings, cached.

    Four jitted stages called from Python, as :func:`kdiff.optim.genetic.genetic`
    runs its generation (why: there): the children; then, at the same time,
    their fitness (:func:`kdiff.optim.genetic.population_fitness`, on the calling
    thread) and the refinement of the parents' best (on a worker thread);
    then the replacement. Traced whole (``jax.jit(opt.step)``), the same
    stages run in turn in the one trace.
    """
    transform = optax.chain(
        optax.clip_by_global_norm(refine.clip_norm), optax.adam(refine.learning_rate)
    )
    fn = getattr(estimators, refine.estimator)

    @jax.jit
    def refine_best(config, scenario, weights, params, key, state: MemeticState):
        """The ``num_refined`` best of ``state``'s population, refined, and
        their costs under the evaluated configuration."""
        fitness_fn, _, unravel = conclusion_fitness(config, scenario, state.x0, weights)
        grad_cfg = with_gradient_gate(config, refine.gradient_gate, None)

        def grad_cost(flat):
            return conclusion_cost(unravel(flat), grad_cfg, scenario, weights)

        settings = dict(refine.estimator_settings)
        if refine.estimator in estimators.COST_ONLY:
            estimate = functools.partial(fn, cost_fn=jax.vmap(grad_cost), **settings)
        else:
            batch = estimators.vmapped_value_and_grad(grad_cost)
            estimate = functools.partial(fn, value_and_grad_fn=batch, **settings)

        def refine_one(key, x):
            def body(carry, k):
                x, opt_state = carry
                g = estimate(k, x).grad
                g = jnp.where(jnp.all(jnp.isfinite(g)), g, 0.0)
                updates, opt_state = transform.update(g, opt_state, x)
                return (optax.apply_updates(x, updates), opt_state), None

            keys = jax.random.split(key, refine.refine_steps)
            (x, _), _ = jax.lax.scan(body, (x, transform.init(x)), keys)
            return jnp.clip(x, params.lower, params.upper)

        top = ga.select_elites(state.ga.fitness, refine.num_refined)
        keys = jax.random.split(key, refine.num_refined)
        refined = jax.vmap(refine_one)(keys, state.ga.population[top])
        return refined, fitness_fn(refined)

    @jax.jit
    def finish(params, per_step, state, children, costs, refined, refined_cost):
        g = ga.replace(state.ga, params, children, costs)
        # The refined individuals' parents are the first num_refined of the
        # new population: ga.replace puts the elites first, best first, and
        # num_refined <= num_elites.
        top = jnp.arange(refine.num_refined)
        g = _replace_improved(g, top, refined, refined_cost)
        new = MemeticState(g, state.x0, state.robot_steps + per_step)
        info = StepInfo(
            jnp.min(g.fitness),
            g.best_fitness,
            new.robot_steps,
            False,
            gradient_robot_steps=_gradient_steps(refine, params, per_step, new),
        )
        return new, info

    def step(config, scenario, weights, params, per_step, key, state: MemeticState):
        ga.check_population(state.ga, params)
        children, key_refine = _offspring(params, key, state.ga)
        problem = (config, scenario, weights)
        # The refinement (small batches, sequential steps: bound by latency)
        # runs on a worker thread beside the children's fitness (a wide batch).
        costs, refined = stages.side_by_side(
            lambda: population_fitness(*problem, state.x0, children),
            lambda: refine_best(*problem, params, key_refine, state),
            inline=stages.traced((*problem, state, key)),
        )
        return finish(params, per_step, state, children, costs, *refined)

    return step


def _replace_improved(g: ga.GAState, top, refined, refined_cost) -> ga.GAState:
    """Refined individuals replace their parents where better (Lamarckian)."""
    refined_cost = jnp.where(jnp.isnan(refined_cost), jnp.inf, refined_cost)
    improved = refined_cost < g.fitness[top]
    population = g.population.at[top].set(
        jnp.where(improved[:, None], refined, g.population[top])
    )
    fitness = g.fitness.at[top].set(jnp.minimum(refined_cost, g.fitness[top]))
    best = jnp.argmin(fitness)
    better = fitness[best] < g.best_fitness
    return g._replace(
        population=population,
        fitness=fitness,
        best_params=jnp.where(better, population[best], g.best_params),
        best_fitness=jnp.where(better, fitness[best], g.best_fitness),
        evaluations=g.evaluations + refined.shape[0],
    )
