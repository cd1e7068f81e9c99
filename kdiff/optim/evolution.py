"""Evolution strategies from evosax on the conclusions: the strongest baselines.

For tens to hundreds of continuous parameters the field's standard
derivative-free optimiser is CMA-ES (Hansen, "The CMA Evolution Strategy: A
Tutorial", 2016). :func:`evolution_strategy` runs one of evosax's strategies
on the flattened conclusions (mm/s) as a :class:`kdiff.optim.Optimizer`,
scored by the GA's fitness (:func:`kdiff.optim.genetic.population_fitness`,
one batched rollout of the population, NaN -> inf):

- ``"cma_es"`` (evosax's ``CMA_ES``), ``"sep_cma_es"`` (diagonal, Ros and
  Hansen 2008), ``"open_es"`` (OpenAI-ES, Salimans et al. 2017: antithetic
  pairs, centred ranks, Adam): the derivative-free baselines;
- ``"guided_es"`` (Maheswaranathan et al., ICML 2019): samples mixing the full
  space (share ``alpha``) with the span of the last ``subspace_dims``
  simulator gradients at the mean, taken through ``gradient_gate``;
- ``"cma_refine"``: CMA-ES whose mean takes ``refine_steps`` normalised
  gradient steps (``refine_rate_mm_s`` RMS per conclusion) each generation,
  beside the population's evaluation, as the memetic GA refines its elites.

``x0`` is evaluated first (one rollout), so no strategy ends above it; then
``population_size`` rollouts a generation, and for the gradient strategies
one value-and-gradient rollout per gradient, counted in ``robot_steps`` once
and in ``gradient_robot_steps`` (:class:`kdiff.optim.StepInfo`). A gradient
rollout's value (through the straight-through gate, the hard switch's
forward bit for bit) is the mean's cost, so it may become the best.

As the GA's, a generation runs as jitted stages called from Python
(``jit_step=False``, why: :mod:`kdiff.optim.genetic`); ``init`` and ``step``
are :class:`jax.tree_util.Partial` of cached kernels with the problem's
arrays as arguments, so problems of the same shapes share one compilation
and :func:`kdiff.optim.warm_start.warm_start` can start a strategy at a
gradient's best. The state (evosax's pytree) resumes bit for bit.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from kdiff.config import Config, with_gradient_gate
from kdiff.model import controllers
from kdiff.model.controllers import Conclusions
from kdiff.optim.base import Optimizer, StepInfo, describe
from kdiff.optim.genetic import population_fitness
from kdiff.optim.objective import (
    ObjectiveWeights,
    conclusion_cost,
    robot_steps_per_evaluation,
)
from kdiff.world.scenario import Scenario

ALGORITHMS = ("cma_es", "sep_cma_es", "open_es", "guided_es", "cma_refine")
"""The strategies :func:`evolution_strategy` runs (see the module doc)."""

GRADIENT_ALGORITHMS = ("guided_es", "cma_refine")
"""Those of :data:`ALGORITHMS` that take the simulator's gradient."""


class ESSettings(NamedTuple):
    """The static settings of one strategy (hashable: the kernels' cache key).

    Attributes:
        algorithm: one of :data:`ALGORITHMS`.
        population_size: candidates a generation (lambda).
        num_dims: conclusions searched (the flattened ``x0``).
        sigma: initial step size, mm/s.
        learning_rate: Adam's rate on the ES gradient (``open_es``,
            ``guided_es``), mm/s per step.
        subspace_dims: gradients kept (``guided_es``).
        alpha: share of the full space in the sampling (``guided_es``).
        gradient_gate: gate the gradients are taken through.
        refine_steps: gradient steps on the mean a generation (``cma_refine``).
        refine_rate: their length, RMS mm/s per conclusion (``cma_refine``).
        value_is_cost: the gradient rollout's value is the evaluated cost
            (its gate's forward is the config's), so it may become the best.
        shape_alpha: share of the initial variance along a direction handed
            to ``init`` (``cma_es``, ``cma_refine``; 0: isotropic), see
            :func:`shaped_covariance`.
    """

    algorithm: str
    population_size: int
    num_dims: int
    sigma: float
    learning_rate: float = 2.0
    subspace_dims: int = 1
    alpha: float = 0.5
    gradient_gate: str | None = None
    refine_steps: int = 1
    refine_rate: float = 1.0
    value_is_cost: bool = False
    shape_alpha: float = 0.0


def gradients_per_generation(algorithm: str, refine_steps: int = 1) -> int:
    """Value-and-gradient rollouts a generation of ``algorithm`` takes:
    one for ``guided_es``, ``refine_steps`` for ``cma_refine``, none for the
    derivative-free ones."""
    return {"guided_es": 1, "cma_refine": refine_steps}.get(algorithm, 0)


class ESState(NamedTuple):
    """State of :func:`evolution_strategy`: evosax's state (flat
    conclusions), the seed whose structure the genes are, the counts."""

    es: Any  # evosax's State (a flax struct dataclass, a pytree)
    x0: Conclusions
    robot_steps: jax.Array  # shape=(), float: simulated so far
    gradient_robot_steps: jax.Array  # shape=(), float: under value_and_grad


@functools.cache
def evosax_strategy(s: ESSettings):
    """The evosax strategy object for ``s`` (cached: evosax jits its methods
    with the object static, so one object per settings is one compilation)."""
    import optax
    from evosax import algorithms

    solution = jnp.zeros(s.num_dims)
    if s.algorithm in ("cma_es", "cma_refine"):
        return algorithms.CMA_ES(s.population_size, solution)
    if s.algorithm == "sep_cma_es":
        return algorithms.Sep_CMA_ES(s.population_size, solution)
    std = optax.constant_schedule(s.sigma)
    if s.algorithm == "open_es":
        return algorithms.Open_ES(
            s.population_size,
            solution,
            optimizer=optax.adam(s.learning_rate),
            std_schedule=std,
        )
    return algorithms.GuidedES(
        s.population_size,
        solution,
        subspace_dims=s.subspace_dims,
        optimizer=optax.adam(s.learning_rate),
        std_schedule=std,
    )


def evosax_params(s: ESSettings):
    """The strategy's parameters: evosax's defaults, the step size ours."""
    params = evosax_strategy(s).default_params
    if s.algorithm in ("cma_es", "cma_refine", "sep_cma_es"):
        return params.replace(std_init=jnp.asarray(s.sigma))
    if s.algorithm == "guided_es":
        return params.replace(alpha=s.alpha)
    return params


def _value_and_grad(config, scenario, weights, s: ESSettings, x0, flat):
    """``(cost, dJ/dx)`` at ``flat`` through ``s.gradient_gate`` (one rollout
    under ``jax.value_and_grad``; a non-finite gradient returned as 0)."""
    _, unravel = ravel_pytree(x0)
    surrogate = with_gradient_gate(config, s.gradient_gate)
    value, grad = jax.value_and_grad(
        lambda f: conclusion_cost(unravel(f), surrogate, scenario, weights)
    )(flat)
    finite = jnp.all(jnp.isfinite(grad))
    return value, jnp.where(finite, grad, 0.0), ~finite


def shaped_covariance(direction: jax.Array, alpha: float) -> jax.Array:
    """CMA-ES's initial covariance with share ``alpha`` of its variance along
    ``direction``: ``(1 - alpha) I + alpha D u u^T``, ``u`` the unit
    direction, ``D`` its size.

    The trace stays ``D`` (the isotropic start's total variance), as Guided
    ES splits its samples' variance between the full space and a gradient
    subspace (Maheswaranathan et al., ICML 2019): with ``alpha = 0.5`` and
    ``D = 72`` the step along ``u`` is 6.0 times ``sigma``, across it 0.71
    times. A zero (or non-finite) direction gives the identity.
    """
    d = direction.shape[0]
    norm = jnp.linalg.norm(direction)
    ok = (norm > 0) & jnp.isfinite(norm)
    u = jnp.where(ok, direction / jnp.where(ok, norm, 1.0), 0.0)
    a = jnp.where(ok, alpha, 0.0)
    return (1 - a) * jnp.eye(d) + a * d * jnp.outer(u, u)


@functools.cache
def _init_kernel(s: ESSettings):
    @jax.jit
    def init(config, scenario, weights, per_rollout, key, x0, direction=None):
        flat, _ = ravel_pytree(x0)
        strategy = evosax_strategy(s)
        state = strategy.init(key, flat, evosax_params(s))
        if direction is not None and s.shape_alpha > 0:
            shaped = shaped_covariance(direction.astype(state.C.dtype), s.shape_alpha)
            state = state.replace(C=shaped.astype(state.C.dtype))
        cost = population_fitness(config, scenario, weights, x0, flat[None])[0]
        state = state.replace(best_solution=flat, best_fitness=cost)
        zero = jnp.zeros((), per_rollout.dtype)
        return ESState(state, x0, per_rollout, zero)

    return init


@functools.cache
def _step_kernel(s: ESSettings):
    """The step for these settings: ask, fitness, tell (and the gradients),
    jitted stages called from Python (see the module doc)."""
    strategy = evosax_strategy(s)
    params = evosax_params(s)
    real = jnp.result_type(float)

    @jax.jit
    def ask(config, scenario, weights, key, state: ESState):
        es = state.es
        grad_cost = jnp.asarray(jnp.inf, real)
        bad = jnp.array(False)
        if s.algorithm == "guided_es":
            value, grad, bad = _value_and_grad(
                config, scenario, weights, s, state.x0, es.mean
            )
            if s.value_is_cost:
                grad_cost = value
            es = es.replace(grad=grad.astype(es.mean.dtype))
        population, es = strategy.ask(key, es, params)
        return population, es, grad_cost, bad

    @jax.jit
    def tell(config, scenario, weights, per_rollout, key, state, es, pop, costs, extra):
        grad_cost, bad = extra
        es, _ = strategy.tell(key, pop, costs, es, params)
        gradients = gradients_per_generation(s.algorithm, s.refine_steps)
        if s.algorithm == "guided_es":
            better = grad_cost < es.best_fitness
            es = es.replace(
                best_solution=jnp.where(better, state.es.mean, es.best_solution),
                best_fitness=jnp.where(better, grad_cost, es.best_fitness),
            )
        step_cost = jnp.minimum(jnp.min(costs), grad_cost)
        if s.algorithm == "cma_refine":
            mean = es.mean
            scale = s.refine_rate * math.sqrt(s.num_dims)
            for _ in range(s.refine_steps):
                value, grad, nan = _value_and_grad(
                    config, scenario, weights, s, state.x0, mean
                )
                bad = bad | nan
                if s.value_is_cost:
                    better = value < es.best_fitness
                    es = es.replace(
                        best_solution=jnp.where(better, mean, es.best_solution),
                        best_fitness=jnp.where(better, value, es.best_fitness),
                    )
                    step_cost = jnp.minimum(step_cost, value)
                norm = jnp.linalg.norm(grad)
                ok = norm > 0
                mean = mean - scale * grad / jnp.where(ok, norm, 1.0)
            es = es.replace(mean=mean)
        spent = (s.population_size + gradients) * per_rollout
        new = ESState(
            es,
            state.x0,
            state.robot_steps + spent,
            state.gradient_robot_steps + gradients * per_rollout,
        )
        info = StepInfo(
            cost=jnp.asarray(step_cost, real),
            best_cost=jnp.asarray(es.best_fitness, real),
            robot_steps=new.robot_steps,
            nan_gradient=bad,
            gradient_robot_steps=new.gradient_robot_steps,
        )
        return new, info

    def step(config, scenario, weights, per_rollout, key, state: ESState):
        k_ask, k_tell = jax.random.split(key)
        population, es, grad_cost, bad = ask(config, scenario, weights, k_ask, state)
        costs = population_fitness(config, scenario, weights, state.x0, population)
        return tell(
            config,
            scenario,
            weights,
            per_rollout,
            k_tell,
            state,
            es,
            population,
            costs,
            (grad_cost, bad),
        )

    return step


def _best(state: ESState) -> tuple[Conclusions, jax.Array]:
    _, unravel = ravel_pytree(state.x0)
    return unravel(state.es.best_solution), state.es.best_fitness


def _positive(field: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{field} must be a positive number, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{field} must be a positive number, got {value!r}")
    return float(value)


def _count(field: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{field} must be an int >= {minimum}, got {value!r}")
    return value


def evolution_strategy(
    config: Config,
    scenario: Scenario,
    x0: Conclusions,
    algorithm: str = "cma_es",
    *,
    population_size: int = 16,
    sigma_mm_s: float = 8.0,
    learning_rate: float = 2.0,
    subspace_dims: int = 1,
    alpha: float = 0.5,
    gradient_gate: str | None = "straight_through",
    refine_steps: int = 1,
    refine_rate_mm_s: float = 2.0,
    shape_alpha: float = 0.0,
    weights: ObjectiveWeights = ObjectiveWeights(),
    name: str | None = None,
) -> Optimizer:
    """One of evosax's strategies on the conclusions, as an optimiser.

    ``init(key, x0)`` evaluates ``x0`` (one rollout) and centres the search
    on it; each ``step`` is one generation (see the module doc).
    ``init(key, x0, direction)`` (a flat (D,) array: a warm start's handover,
    :func:`kdiff.optim.full_horizon.recent_direction`) also puts share
    ``shape_alpha`` of CMA-ES's initial variance along it
    (:func:`shaped_covariance`); CMA-ES then adapts the covariance as usual.

    Args:
        config, scenario, weights: the problem (the config's gate judges; a
            batch of scenarios: the mean cost).
        x0: conclusions whose structure is searched (None fields are not
            adapted); ``init`` must be given one of this shape.
        algorithm: one of :data:`ALGORITHMS`.
        population_size: candidates a generation, an int >= 2 (even for
            ``open_es`` and ``guided_es``, which sample antithetic pairs).
        sigma_mm_s: initial step size (mm/s), positive.
        learning_rate: Adam's rate (``open_es``, ``guided_es``), positive.
        subspace_dims: gradients the guided subspace keeps, in [1, D].
        alpha: share of the full space in guided sampling, in (0, 1].
        gradient_gate: gate of the gradient rollouts, one of
            :data:`kdiff.model.controllers.GATES` or None (the config's).
        refine_steps: gradient steps on the mean a generation, >= 1
            (``cma_refine``).
        refine_rate_mm_s: their RMS length per conclusion, positive.
        shape_alpha: share of the initial variance along ``init``'s
            direction, in [0, 1); above 0 only for ``cma_es`` and
            ``cma_refine`` (a full covariance).
        name: the optimiser's name (default ``algorithm``).

    Raises:
        ValueError: a bad setting, named with its value.
        ImportError: evosax is not installed (``pip install evosax``).
    """
    if algorithm not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {ALGORITHMS}, got {algorithm!r}")
    population_size = _count("population_size", population_size, 2)
    if algorithm in ("open_es", "guided_es") and population_size % 2:
        raise ValueError(
            f"population_size must be even for {algorithm} (antithetic pairs), "
            f"got {population_size}"
        )
    num_dims = int(ravel_pytree(x0)[0].shape[0])
    if num_dims < 1:
        raise ValueError("x0 must adapt at least one rule base (both are None)")
    if not 1 <= _count("subspace_dims", subspace_dims, 1) <= num_dims:
        raise ValueError(
            f"subspace_dims must be in [1, {num_dims}], got {subspace_dims!r}"
        )
    alpha = _positive("alpha", alpha)
    if alpha > 1:
        raise ValueError(f"alpha must be in (0, 1], got {alpha!r}")
    if gradient_gate is not None and gradient_gate not in controllers.GATES:
        raise ValueError(
            f"gradient_gate must be one of {controllers.GATES} or None, "
            f"got {gradient_gate!r}"
        )
    if (
        isinstance(shape_alpha, bool)
        or not isinstance(shape_alpha, int | float)
        or not 0 <= shape_alpha < 1
    ):
        raise ValueError(f"shape_alpha must be in [0, 1), got {shape_alpha!r}")
    if shape_alpha > 0 and algorithm not in ("cma_es", "cma_refine"):
        raise ValueError(
            f"shape_alpha shapes a full covariance (cma_es, cma_refine), not "
            f"{algorithm}'s; got shape_alpha={shape_alpha!r}"
        )
    own = config.controller.gate
    value_is_cost = gradient_gate in (None, own) or (
        gradient_gate == "straight_through" and own == "hard"
    )
    settings = ESSettings(
        algorithm=algorithm,
        population_size=population_size,
        num_dims=num_dims,
        sigma=_positive("sigma_mm_s", sigma_mm_s),
        learning_rate=_positive("learning_rate", learning_rate),
        subspace_dims=subspace_dims,
        alpha=alpha,
        gradient_gate=gradient_gate,
        refine_steps=_count("refine_steps", refine_steps, 1),
        refine_rate=_positive("refine_rate_mm_s", refine_rate_mm_s),
        value_is_cost=bool(value_is_cost),
        shape_alpha=float(shape_alpha),
    )
    evosax_strategy(settings)  # ImportError here, before any tracing
    per_rollout = jnp.asarray(
        float(robot_steps_per_evaluation(config, scenario)), jnp.result_type(float)
    )
    init = jax.tree_util.Partial(
        _init_kernel(settings), config, scenario, weights, per_rollout
    )
    step = jax.tree_util.Partial(
        _step_kernel(settings), config, scenario, weights, per_rollout
    )
    return Optimizer(
        init=init,
        step=step,
        best=_best,
        name=name or algorithm,
        settings={"es": settings._asdict(), "weights": describe(weights)},
        jit_step=False,
    )


def cma_es(config: Config, scenario: Scenario, x0: Conclusions, **kwargs) -> Optimizer:
    """:func:`evolution_strategy` with ``algorithm="cma_es"``."""
    return evolution_strategy(config, scenario, x0, "cma_es", **kwargs)


def sep_cma_es(
    config: Config, scenario: Scenario, x0: Conclusions, **kwargs
) -> Optimizer:
    """:func:`evolution_strategy` with ``algorithm="sep_cma_es"``."""
    return evolution_strategy(config, scenario, x0, "sep_cma_es", **kwargs)


def open_es(config: Config, scenario: Scenario, x0: Conclusions, **kwargs) -> Optimizer:
    """:func:`evolution_strategy` with ``algorithm="open_es"``."""
    return evolution_strategy(config, scenario, x0, "open_es", **kwargs)


def guided_es(
    config: Config, scenario: Scenario, x0: Conclusions, **kwargs
) -> Optimizer:
    """:func:`evolution_strategy` with ``algorithm="guided_es"``."""
    return evolution_strategy(config, scenario, x0, "guided_es", **kwargs)


def cma_refine(
    config: Config, scenario: Scenario, x0: Conclusions, **kwargs
) -> Optimizer:
    """:func:`evolution_strategy` with ``algorithm="cma_refine"``."""
    return evolution_strategy(config, scenario, x0, "cma_refine", **kwargs)


__all__ = [
    "ALGORITHMS",
    "evosax_params",
    "evosax_strategy",
    "GRADIENT_ALGORITHMS",
    "ESSettings",
    "ESState",
    "cma_es",
    "cma_refine",
    "evolution_strategy",
    "gradients_per_generation",
    "guided_es",
    "open_es",
    "sep_cma_es",
    "shaped_covariance",
]
