"""An evolution strategy fitted to the task distribution (kdiff.optim.distribution).

The strongest derivative-free baselines of :mod:`kdiff.optim.evolution`
(evosax's CMA-ES, separable CMA-ES, OpenAI-ES) on the distribution fit, and
one gradient-guided strategy beside them: each step is one generation whose
``population_size`` candidates are scored by the mean episode cost on the
step's fresh batch of tasks; then the strategy's mean (its recommended
solution) is scored on the fixed validation batch and kept if better
(:func:`kdiff.optim.distribution.validated`). ``init`` scores ``x0`` on the
validation batch, so ``best`` is never worse there than the seed.

``"guided_es"`` (Maheswaranathan et al., "Guided evolutionary strategies",
ICML 2019; evosax's ``GuidedES``) is OpenAI-ES whose antithetic samples
are drawn from a covariance mixing the full space (share ``alpha``) with the
span of the last ``subspace_dims`` simulator gradients: each step first takes
the gradient of the mean cost on the step's batch at the mean, through
``gradient_gate`` (one value-and-gradient rollout of the batch; a non-finite
gradient counts as zero). The update itself stays the zeroth-order one (the
centred ranks of the candidates' costs, as OpenAI-ES), so a gradient that is
biased (the straight-through gate) or blind (the failure penalty is a
constant) shapes where the strategy looks but never where it goes.
``sigma_mm_s`` is the full space's std per conclusion at ``alpha = 1``, as
for OpenAI-ES: the strategy's total std is ``sigma_mm_s * sqrt(D)`` (evosax's
GuidedES scales each part by ``sqrt(alpha / D)`` and ``sqrt((1 - alpha) / k)``).

Budget: ``population_size * batch_size`` rollouts a step and one validation
batch (a step and ``init`` validate one candidate each), every rollout
``max_steps`` robot-steps, counted in the history as the GA's fit counts its
own (:func:`kdiff.optim.distribution_ga.distribution_ga`); ``guided_es``
adds ``batch_size`` value-and-gradient rollouts a step, counted in
``robot_steps`` and in ``gradient_robot_steps`` (what robot-step
equivalents charge).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from kdiff import validate
from kdiff.config import Config, with_gradient_gate
from kdiff.model import controllers
from kdiff.optim import base, driver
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

DISTRIBUTION_ALGORITHMS = ("cma_es", "sep_cma_es", "open_es", "guided_es")
"""The strategies :func:`distribution_es` runs."""

DISTRIBUTION_GRADIENT_ALGORITHMS = ("guided_es",)
"""Those of :data:`DISTRIBUTION_ALGORITHMS` that take the simulator's gradient."""


@functools.cache
def _guided_strategy(population_size: int, num_dims: int, subspace_dims: int, rate):
    """evosax's GuidedES with OpenAI-ES's centred-rank fitness shaping (so the
    two differ only in where they sample) and Adam (cached: one object, one
    compilation, per settings)."""
    import optax
    from evosax import algorithms
    from evosax.core.fitness_shaping import centered_rank_fitness_shaping_fn

    return algorithms.GuidedES(
        population_size,
        jnp.zeros(num_dims),
        subspace_dims=subspace_dims,
        optimizer=optax.adam(rate),
        std_schedule=optax.constant_schedule(1.0),  # the std is the state's
        fitness_shaping_fn=centered_rank_fitness_shaping_fn,
    )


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
    gradient_gate: str = "straight_through",
    subspace_dims: int = 1,
    alpha: float = 0.5,
) -> base.Optimizer:
    """An evolution strategy on the mean cost over a fresh batch of tasks.

    Args:
        config: evaluated configuration (its gate is the paper's).
        pool: tasks the batches are drawn from (leading axis).
        validation: the fixed validation batch.
        batch_size: tasks per batch, >= 1.
        algorithm: one of :data:`DISTRIBUTION_ALGORITHMS`.
        population_size: candidates a generation, >= 2 (even for
            ``open_es`` and ``guided_es``).
        sigma_mm_s: initial step size (mm/s), positive (``guided_es``: see
            the module doc).
        learning_rate: Adam's rate of ``open_es`` and ``guided_es`` (mm/s
            per step), positive.
        weights: episode cost weights.
        bound_failures: as for :func:`kdiff.optim.distribution_ga.distribution_ga`.
        gradient_gate: the gate ``guided_es``'s gradients are taken through,
            one of :data:`kdiff.model.controllers.GATES`.
        subspace_dims: gradients ``guided_es`` keeps, >= 1 (at most the
            number of parameters).
        alpha: ``guided_es``'s share of the full space, in (0, 1].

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
        or (algorithm in ("open_es", "guided_es") and population_size % 2)
    ):
        raise ValueError(
            "population_size must be an int >= 2 (even for open_es and "
            f"guided_es), got {population_size!r}"
        )
    sigma = validate.number("sigma_mm_s", sigma_mm_s, 0.0, low_open=True)
    rate = validate.number("learning_rate", learning_rate, 0.0, low_open=True)
    guided = algorithm in DISTRIBUTION_GRADIENT_ALGORITHMS
    if gradient_gate not in controllers.GATES:
        raise ValueError(
            f"gradient_gate must be one of {controllers.GATES}, got {gradient_gate!r}"
        )
    subspace_dims = driver.check_count("subspace_dims", subspace_dims)
    alpha = validate.number("alpha", alpha, 0.0, 1.0, low_open=True)
    surrogate = with_gradient_gate(config, gradient_gate)
    per_step = population_size * batch_size * config.sim.max_steps
    graded_per_step = batch_size * config.sim.max_steps if guided else 0
    validation_steps = validation.start.shape[0] * config.sim.max_steps

    @functools.cache
    def settings_for(num_dims: int) -> ESSettings:
        return ESSettings(algorithm, population_size, num_dims, sigma, rate)

    def fitness_on(batch, unravel):
        def fitness(flat_pop):
            costs = population_cost(jax.vmap(unravel)(flat_pop), config, batch, weights)
            return jnp.where(jnp.isnan(costs), jnp.inf, costs)

        return fitness

    def strategy_of(num_dims: int):
        """The evosax strategy and its parameters for ``num_dims`` genes."""
        if not guided:
            s = settings_for(num_dims)
            return evosax_strategy(s), evosax_params(s)
        if subspace_dims > num_dims:
            raise ValueError(
                f"subspace_dims must be in [1, {num_dims}], got {subspace_dims!r}"
            )
        strategy = _guided_strategy(population_size, num_dims, subspace_dims, rate)
        return strategy, strategy.default_params.replace(alpha=alpha)

    def gradient_at(mean, unravel, batch):
        """dJ/dtheta of the batch's mean cost at ``mean`` through the
        surrogate gate (zero where not finite)."""

        def cost(flat):
            one = jax.tree_util.tree_map(lambda a: a[None], unravel(flat))
            return population_cost(one, surrogate, batch, weights)[0]

        grad = jax.grad(cost)(mean)
        finite = jnp.all(jnp.isfinite(grad))
        return jnp.where(finite, grad, 0.0), ~finite

    def init(key, x0):
        flat, _ = ravel_pytree(x0)
        strategy, params = strategy_of(int(flat.shape[0]))
        es = strategy.init(key, flat, params)
        if guided:
            es = es.replace(std=jnp.asarray(sigma * flat.shape[0] ** 0.5, flat.dtype))
        state = start_state(es, x0, 0.0)
        args = (config, validation, weights, state.robot_steps, bound_failures)
        return validated(state, x0, *args)[0]

    def step(key, state):
        flat, unravel = ravel_pytree(state.best)
        strategy, params = strategy_of(int(flat.shape[0]))
        k_batch, k_ask, k_tell = jax.random.split(key, 3)
        batch = draw(k_batch, pool, batch_size)
        fitness = fitness_on(batch, unravel)
        es, bad = state.inner, jnp.array(False)
        if guided:
            grad, bad = gradient_at(es.mean, unravel, batch)
            es = es.replace(grad=grad.astype(es.mean.dtype))
        population, es = strategy.ask(k_ask, es, params)
        es, _ = strategy.tell(k_tell, population, fitness(population), es, params)
        if guided:  # evosax's tell resets the std to its schedule's
            es = es.replace(std=state.inner.std)
        spent = state.robot_steps + per_step + graded_per_step
        state, cost = validated(
            state._replace(inner=es),
            unravel(es.mean),
            *(config, validation, weights, spent, bound_failures),
        )
        if not guided:
            return state, base.StepInfo(cost, state.best_cost, state.robot_steps)
        # The k-th step has spent k * (per_step + graded + validation) after
        # init's validation.
        every = per_step + graded_per_step + validation_steps
        done = jnp.round((state.robot_steps - validation_steps) / every)
        graded = done * graded_per_step
        return state, base.StepInfo(
            cost, state.best_cost, state.robot_steps, bad, graded
        )

    settings = {
        "algorithm": algorithm,
        "population_size": population_size,
        "sigma_mm_s": sigma,
        "learning_rate": rate,
        "batch_size": batch_size,
        "weights": base.describe(weights),
        "bound_failures": bound_failures,
    }
    if guided:  # only then, so the other strategies keep their fingerprints
        settings.update(
            gradient_gate=gradient_gate, subspace_dims=subspace_dims, alpha=alpha
        )
    return base.Optimizer(init, step, best_of, f"distribution_{algorithm}", settings)
