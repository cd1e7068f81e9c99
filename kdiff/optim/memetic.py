"""A memetic optimiser: the GA, its elites refined by a few gradient steps.

Each step is one generation of the GA of :mod:`kdiff.ga` (the operators of
the paper's baseline, :func:`kdiff.evolve.default_ga_params` by default: the
GA is never weakened) followed by a local search on its best individuals:
the ``num_refined`` fittest of the new population take ``refine_steps``
clipped-Adam steps (fresh state) on a gradient estimate of
:mod:`kdiff.estimators`, vmapped over the individuals, and each refined
individual replaces its parent in the population, with its evaluated cost,
when it is better (Lamarckian). The best individual so far is tracked as the
GA tracks it.

Budget: the generation's ``P - E`` children, plus per refined individual
``refine_steps N`` rollouts for the gradients and one for its evaluation,
each ``max_steps`` robot-steps per scenario (forward counted once, the
backward pass paid in wall time: the repo's rule).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from kdiff import controllers, estimators, ga
from kdiff.config import Config
from kdiff.controllers import Conclusions
from kdiff.evolve import default_ga_params
from kdiff.objective import (
    ObjectiveWeights,
    conclusion_cost,
    robot_steps_per_evaluation,
)
from kdiff.optim.base import Optimizer, StepInfo
from kdiff.optim.multistart import gradient_config
from kdiff.scenario import Scenario


class MemeticState(NamedTuple):
    """GA state (flat conclusions) and the budget spent."""

    ga: ga.GAState
    robot_steps: jax.Array  # shape=(), float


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
        ga_params: GA settings (default :func:`kdiff.evolve.default_ga_params`).
        num_refined: individuals refined per generation (<= population).
        refine_steps: gradient steps per refined individual, >= 1.
        estimator, num_samples, sigma_mm_s: the gradient estimate
            (:mod:`kdiff.estimators`; not ``"first_order"``'s settings).
        learning_rate, clip_norm: the refinement's Adam (mm/s per step).
        gradient_gate: gate the refinement's gradients are taken through
            (:mod:`kdiff.controllers`, e.g. ``"straight_through"``), or None
            for the config's own; the GA and every evaluation use the
            config's gate.
    """
    flat0, unravel = ravel_pytree(x0)
    params = ga_params or default_ga_params()
    params.validate(num_params=flat0.shape[0])
    if not (
        isinstance(num_refined, int) and 1 <= num_refined <= params.population_size
    ):
        raise ValueError(
            f"num_refined must be an int in [1, population_size], got {num_refined!r}"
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
    n = 1
    settings = {}
    if estimator != "first_order":
        estimators.check_settings(num_samples, sigma_mm_s)
        n, settings = num_samples, {"num_samples": num_samples, "sigma": sigma_mm_s}
    transform = optax.chain(
        optax.clip_by_global_norm(clip_norm), optax.adam(learning_rate)
    )
    per_rollout = robot_steps_per_evaluation(config, scenario)
    children = params.population_size - params.num_elites
    per_step = float((children + num_refined * (refine_steps * n + 1)) * per_rollout)

    def cost_flat(flat):
        return conclusion_cost(unravel(flat), config, scenario, weights)

    grad_config = gradient_config(config, gradient_gate, None)

    def grad_cost_flat(flat):
        return conclusion_cost(unravel(flat), grad_config, scenario, weights)

    fitness_fn = jax.vmap(cost_flat)
    fn = getattr(estimators, estimator)
    if estimator == "zeroth_order":
        estimate = functools.partial(fn, cost_fn=jax.vmap(grad_cost_flat), **settings)
    else:
        batch = estimators.vmapped_value_and_grad(grad_cost_flat)
        estimate = functools.partial(fn, value_and_grad_fn=batch, **settings)

    def refine(key, x):
        def body(carry, k):
            x, opt_state = carry
            g = estimate(k, x).grad
            g = jnp.where(jnp.all(jnp.isfinite(g)), g, 0.0)
            updates, opt_state = transform.update(g, opt_state, x)
            return (optax.apply_updates(x, updates), opt_state), None

        keys = jax.random.split(key, refine_steps)
        (x, _), _ = jax.lax.scan(body, (x, transform.init(x)), keys)
        return jnp.clip(x, params.lower, params.upper)

    def init(key, x: Conclusions) -> MemeticState:
        flat = ravel_pytree(x)[0]
        state = ga.init(key, flat, params, fitness_fn)
        spent = float(params.population_size * per_rollout)
        return MemeticState(state, jnp.asarray(spent, jnp.result_type(float)))

    def step(key, state: MemeticState):
        key_ga, key_refine = jax.random.split(key)
        g = ga.generation(key_ga, state.ga, params, fitness_fn)
        top = ga.select_elites(g.fitness, num_refined)
        keys = jax.random.split(key_refine, num_refined)
        refined = jax.vmap(refine)(keys, g.population[top])
        refined_cost = jnp.where(jnp.isnan(c := fitness_fn(refined)), jnp.inf, c)
        improved = refined_cost < g.fitness[top]
        population = g.population.at[top].set(
            jnp.where(improved[:, None], refined, g.population[top])
        )
        fitness = g.fitness.at[top].set(jnp.minimum(refined_cost, g.fitness[top]))
        best = jnp.argmin(fitness)
        better = fitness[best] < g.best_fitness
        g = g._replace(
            population=population,
            fitness=fitness,
            best_params=jnp.where(better, population[best], g.best_params),
            best_fitness=jnp.where(better, fitness[best], g.best_fitness),
            evaluations=g.evaluations + num_refined,
        )
        new = MemeticState(g, state.robot_steps + per_step)
        info = StepInfo(fitness[best], g.best_fitness, new.robot_steps, False)
        return new, info

    return Optimizer(
        init=init,
        step=step,
        best=lambda s: (unravel(s.ga.best_params), s.ga.best_fitness),
        name=name,
        settings={
            "ga": {
                f: float(getattr(params, f))
                if not isinstance(getattr(params, f), int)
                else getattr(params, f)
                for f in (
                    "mutation_std",
                    "mutation_rate",
                    "crossover_rate",
                    "blend_alpha",
                    "lower",
                    "upper",
                    "population_size",
                    "num_elites",
                    "tournament_size",
                )
            },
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
