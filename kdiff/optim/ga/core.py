"""Real-coded genetic algorithm in pure JAX: the gradient-free baseline.

SIGN CONVENTION: the GA **minimises** ``fitness``. Lower is better; pass a
cost (a loss), or negate a reward. A NaN fitness counts as ``+inf`` (worst): it
is stored as ``inf``, never wins a tournament against a finite value, and
never becomes ``best_params``.

``fitness_fn`` is *batched*: it maps a ``(N, D)`` population to ``(N,)``
fitness values, so the caller evaluates the whole population with one vmapped
simulator rollout, the same code path as the gradient loss. It must be a pure,
deterministic JAX function; it is traced, and it is called with ``N =
population_size`` by :func:`init` and ``N = population_size - num_elites`` by
every :func:`generation` (elites keep their fitness and are not re-evaluated).

One generation, with ``P = population_size`` and ``E = num_elites``:

1. elitism: the ``E`` best individuals are carried over unchanged (rows
   ``0..E-1`` of the new population, best first) with their fitness;
2. selection: ``2 (P - E)`` parents by tournaments of ``tournament_size``
   individuals drawn with replacement;
3. crossover: BLX-alpha (:func:`blend_crossover`) of each parent pair, applied
   with probability ``crossover_rate`` (otherwise the child copies the first
   parent);
4. mutation: each gene of each child, with probability ``mutation_rate``, gets
   ``N(0, mutation_std**2)`` noise (:func:`gaussian_mutation`);
5. every child is clipped to ``[lower, upper]`` and evaluated.

Randomness: the key of generation ``g`` (the generation that turns state
``g`` into ``g + 1``) is ``jax.random.fold_in(key, g)``, both in :func:`run`
(``lax.scan``) and in the checkpointed, resumable Python loop of
:func:`kdiff.optim.run` (through :func:`kdiff.optim.genetic.genetic`), so the two
agree bit for bit. Use a key for :func:`init` that differs from the run key, e.g.
``init_key, run_key = jax.random.split(jax.random.key(seed))``.
An example of the whole loop is in :func:`run`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from kdiff import validate
from kdiff.optim.ga.operators import (
    _clip,
    _concrete,
    _nan_to_inf,
    blend_crossover,
    gaussian_mutation,
    select_elites,
    tournament_select,
)
from kdiff.pytree import data_fields, pytree_dataclass, static_field

__all__ = [
    "FitnessFn",
    "GAHistory",
    "GAParams",
    "GAState",
    "blend_crossover",
    "check_population",
    "evaluate",
    "gaussian_mutation",
    "generation",
    "generation_keys",
    "init",
    "initial_population",
    "offspring",
    "replace",
    "run",
    "select_elites",
    "start",
    "tournament_select",
]

FitnessFn = Callable[[jax.Array], jax.Array]  # (N, D) -> (N,), lower is better


def _check_static_int(name: str, value: Any, minimum: int) -> int:
    """A static size: a Python/NumPy int (not a bool, not a float) >= minimum."""
    return validate.integer(f"GAParams.{name}", value, minimum)


@pytree_dataclass
@dataclasses.dataclass(frozen=True)
class GAParams:
    """Hyper-parameters of the GA (a pytree; the sizes are static meta fields).

    Attributes:
        mutation_std: standard deviation of the Gaussian mutation, *absolute*,
            in the units of the parameters (not relative to the bounds).
            Scalar or shape ``(D,)``; >= 0. Default 0.1.
        mutation_rate: probability that a given gene of a child is mutated,
            in ``[0, 1]``. Default 0.1; ``1 / D`` is a classic choice.
        crossover_rate: probability that a child is a BLX-alpha blend of its
            two parents rather than a copy of the first, in ``[0, 1]``.
            Default 0.9.
        blend_alpha: BLX-alpha's ``alpha`` >= 0: each gene is drawn uniformly
            from the parents' interval widened by ``alpha`` times its width on
            each side. 0 is intermediate (arithmetic) crossover with a random
            weight per gene; 0.5 (default) keeps the population's spread.
        lower: lower bound of the parameters, scalar or ``(D,)``; may be
            ``-inf``. Default ``-inf``.
        upper: upper bound, scalar or ``(D,)``, ``>= lower``; may be ``inf``.
            Default ``inf``.
        population_size: ``P`` >= 2, individuals per generation. Static.
            Default 64.
        num_elites: ``E`` in ``[0, P)``, best individuals carried over
            unchanged. With ``E >= 1`` the population's best fitness never
            increases. Static. Default 2.
        tournament_size: individuals per selection tournament, >= 1 (1 is
            uniform random selection; larger is greedier). Static. Default 3.

    Constructing the object validates every concrete value (Python numbers,
    numpy or concrete JAX arrays) and raises ValueError naming the field;
    traced values are skipped, so params may be built inside jit or vmap.
    :func:`init` calls :meth:`validate` again with the problem dimension,
    which also checks the shapes. For rule conclusions in mm/s the default
    settings are :func:`kdiff.optim.genetic.default_ga_params`.
    """

    mutation_std: Any = 0.1
    mutation_rate: Any = 0.1
    crossover_rate: Any = 0.9
    blend_alpha: Any = 0.5
    lower: Any = -float("inf")
    upper: Any = float("inf")
    population_size: int = static_field(64)
    num_elites: int = static_field(2)
    tournament_size: int = static_field(3)

    def __post_init__(self):
        for field in ("mutation_std", "lower", "upper"):
            value = getattr(self, field)
            if isinstance(value, list | tuple):
                object.__setattr__(self, field, np.asarray(value, dtype=float))
        self.check()

    def check(self, num_params: int | None = None) -> None:
        """Raises ValueError naming the first invalid field and its value.

        Values are checked where concrete (traced ones are skipped). Shapes
        are checked only with ``num_params``, so that batched params (leading
        axes to vmap over) can still be built.

        Args:
            num_params: the problem dimension ``D``; if given, ``mutation_std``,
                ``lower`` and ``upper`` must be scalars or shape ``(D,)`` and the
                other data fields scalars.
        """
        population_size = _check_static_int("population_size", self.population_size, 2)
        num_elites = _check_static_int("num_elites", self.num_elites, 0)
        if num_elites >= population_size:
            raise ValueError(
                f"GAParams.num_elites must be < population_size "
                f"({population_size}), got {self.num_elites!r}"
            )
        _check_static_int("tournament_size", self.tournament_size, 1)

        arrays = {}
        for field in _DATA_FIELDS:
            value = getattr(self, field)
            if num_params is not None:
                _check_shape(field, np.shape(value), num_params)
            array = _concrete(value)
            if array is None:
                continue
            if np.isnan(array).any():
                raise ValueError(f"GAParams.{field} contains NaN: {value!r}")
            arrays[field] = array

        def check(field, ok, requirement):
            if field in arrays and not np.all(ok(arrays[field])):
                raise ValueError(
                    f"GAParams.{field} must be {requirement}, got "
                    f"{getattr(self, field)!r}"
                )

        check("mutation_std", lambda a: (a >= 0) & np.isfinite(a), "finite and >= 0")
        check("mutation_rate", lambda a: (a >= 0) & (a <= 1), "in [0, 1]")
        check("crossover_rate", lambda a: (a >= 0) & (a <= 1), "in [0, 1]")
        check("blend_alpha", lambda a: (a >= 0) & np.isfinite(a), "finite and >= 0")
        if "lower" in arrays and "upper" in arrays:
            try:
                ordered = np.all(arrays["lower"] <= arrays["upper"])
            except ValueError:
                raise ValueError(
                    f"GAParams.lower (shape {arrays['lower'].shape}) and upper "
                    f"(shape {arrays['upper'].shape}) do not broadcast"
                ) from None
            if not ordered:
                raise ValueError(
                    f"GAParams.lower must be <= upper, got lower={self.lower!r}, "
                    f"upper={self.upper!r}"
                )


_DATA_FIELDS = data_fields(GAParams)
_PER_GENE_FIELDS = ("mutation_std", "lower", "upper")


def _check_shape(field: str, shape: tuple, num_params: int) -> None:
    allowed = [(), (1,), (num_params,)] if field in _PER_GENE_FIELDS else [()]
    if shape not in allowed:
        expected = "a scalar or shape (D,)" if field in _PER_GENE_FIELDS else "a scalar"
        raise ValueError(
            f"GAParams.{field} must be {expected} with D={num_params}, got shape "
            f"{shape}"
        )


class GAState(NamedTuple):
    """State of the GA after ``generation`` generations (the scan carry).

    Attributes:
        population: shape ``(P, D)``, every row within ``[lower, upper]``.
        fitness: shape ``(P,)``, fitness of each row; NaN stored as ``inf``.
        best_params: shape ``(D,)``, best individual seen so far.
        best_fitness: shape ``()``, its fitness (non-increasing over time).
        generation: shape ``()``, int32, generations done (0 after init).
        evaluations: shape ``()``, int32, individuals evaluated so far:
            ``P + generation * (P - E)``. Multiply by the rollout's steps (and
            scenarios) for a simulation budget.
    """

    population: jax.Array
    fitness: jax.Array
    best_params: jax.Array
    best_fitness: jax.Array
    generation: jax.Array
    evaluations: jax.Array


class GAHistory(NamedTuple):
    """Per-generation record; entry ``i`` describes the state after generation
    ``start + i + 1``. Each field has shape ``(num_generations,)``.

    Attributes:
        best_fitness: best fitness seen so far (``GAState.best_fitness``).
        median_fitness: median fitness of the population (``inf`` counts).
        evaluations: ``GAState.evaluations``, int32.
    """

    best_fitness: jax.Array
    median_fitness: jax.Array
    evaluations: jax.Array


def evaluate(fitness_fn: FitnessFn, population: jax.Array) -> jax.Array:
    """``fitness_fn(population)``, shape-checked, as floats with NaN -> inf
    (what :func:`init` and :func:`generation` store)."""
    fitness = jnp.asarray(fitness_fn(population))
    if fitness.shape != population.shape[:1]:
        raise ValueError(
            f"fitness_fn must map a population of shape {population.shape} to "
            f"shape {population.shape[:1]}, got shape {fitness.shape}"
        )
    if not jnp.issubdtype(fitness.dtype, jnp.floating):
        fitness = fitness.astype(population.dtype)
    return _nan_to_inf(fitness)


@functools.partial(jax.jit, static_argnames=("fitness_fn",))
def init(
    key: jax.Array,
    x0: jax.Array,
    params: GAParams,
    fitness_fn: FitnessFn,
    init_std: Any = None,
) -> GAState:
    """Samples and evaluates the initial population around ``x0`` (jitted).

    Row 0 is ``x0`` itself (clipped to the bounds, which leaves an in-bounds
    ``x0`` unchanged), so the GA never reports worse than its seed; the other
    rows are ``x0 + init_std * N(0, 1)``, clipped.

    Args:
        key: PRNG key.
        x0: shape ``(D,)``, the seed (e.g. the hand-designed rule conclusions).
            Integer seeds are promoted to float.
        params: GA hyper-parameters.
        fitness_fn: batched fitness, ``(P, D) -> (P,)``, lower is better.
        init_std: spread of the initial population (absolute, scalar or
            ``(D,)``); defaults to ``params.mutation_std``.

    Returns:
        The state at generation 0, with ``evaluations == P``.
    """
    population = initial_population(key, x0, params, init_std)
    return start(population, evaluate(fitness_fn, population))


def initial_population(
    key: jax.Array,
    x0: jax.Array,
    params: GAParams,
    init_std: Any = None,
    second_anchor: jax.Array | None = None,
) -> jax.Array:
    """The unevaluated first population of :func:`init`, shape ``(P, D)``.

    Row 0 is ``x0`` clipped to the bounds; the others ``x0 + init_std *
    N(0, 1)``, clipped. With ``second_anchor`` (shape ``(D,)``), rows
    ``P // 2 ..`` are drawn around it instead (row ``P // 2`` is the anchor
    itself, clipped; the same noise), so the population covers two basins,
    e.g. a gradient's best and the defaults it started from. Validates
    ``params`` against ``x0``'s dimension.
    """
    x0 = jnp.asarray(x0)
    if x0.ndim != 1:
        raise ValueError(f"x0 must have shape (D,), got shape {x0.shape}")
    params.check(num_params=x0.shape[0])
    x0 = x0.astype(jnp.result_type(x0.dtype, jnp.float32))
    std = params.mutation_std if init_std is None else init_std
    shape = (params.population_size, x0.shape[0])
    noise = jnp.asarray(std, x0.dtype) * jax.random.normal(key, shape, x0.dtype)
    population = (x0 + noise).at[0].set(x0)
    if second_anchor is not None:
        anchor = jnp.asarray(second_anchor)
        if anchor.shape != x0.shape:
            raise ValueError(
                f"second_anchor must have shape {x0.shape} like x0, "
                f"got shape {anchor.shape}"
            )
        anchor = anchor.astype(x0.dtype)
        half = params.population_size // 2
        population = population.at[half:].set((anchor + noise[half:]).at[0].set(anchor))
    return _clip(population, params.lower, params.upper)


def start(population: jax.Array, fitness: jax.Array) -> GAState:
    """The generation-0 state of an evaluated first population (NaN -> inf)."""
    fitness = _nan_to_inf(fitness)
    best = jnp.argmin(fitness)
    return GAState(
        population=population,
        fitness=fitness,
        best_params=population[best],
        best_fitness=fitness[best],
        generation=jnp.asarray(0, jnp.int32),
        evaluations=jnp.asarray(population.shape[0], jnp.int32),
    )


def generation(
    key: jax.Array, state: GAState, params: GAParams, fitness_fn: FitnessFn
) -> GAState:
    """Runs one generation (elitism, selection, crossover, mutation, evaluation).

    Jit with ``fitness_fn`` static (or closed over); ``params`` may be a traced
    argument. :func:`run` and :func:`kdiff.optim.run` call this with the key
    ``jax.random.fold_in(run_key, state.generation)``.

    Args:
        key: PRNG key for this generation.
        state: current state.
        params: GA hyper-parameters; ``population_size`` must match the state.
        fitness_fn: batched fitness, called on ``P - E`` children.

    Returns:
        The next state; rows ``0..E-1`` are the previous elites, unchanged.
    """
    check_population(state, params)
    children = offspring(key, state, params, params.population_size - params.num_elites)
    return replace(state, params, children, evaluate(fitness_fn, children))


def check_population(state: GAState, params: GAParams) -> None:
    """ValueError unless ``state`` holds ``params.population_size`` individuals."""
    size = state.population.shape[0]
    if size != params.population_size:
        raise ValueError(
            f"state has {size} individuals but GAParams.population_size is "
            f"{params.population_size}"
        )


def offspring(
    key: jax.Array, state: GAState, params: GAParams, num_children: int
) -> jax.Array:
    """Steps 2-5 of a generation without the evaluation: ``(num_children, D)``.

    Tournament selection of ``2 num_children`` parents, BLX-alpha crossover
    and Gaussian mutation, clipped to the bounds. :func:`generation` calls it
    with ``P - E`` children; a variant that fills some of the generation's
    slots otherwise (:mod:`kdiff.optim.gradient_ga`) asks for fewer.
    """
    key_select, key_cross, key_mutate = jax.random.split(key, 3)
    parents = tournament_select(
        key_select, state.fitness, 2 * num_children, params.tournament_size
    )
    children = blend_crossover(
        key_cross,
        state.population[parents[:num_children]],
        state.population[parents[num_children:]],
        params.blend_alpha,
        params.crossover_rate,
        params.lower,
        params.upper,
    )
    return gaussian_mutation(
        key_mutate,
        children,
        params.mutation_std,
        params.mutation_rate,
        params.lower,
        params.upper,
    )


def replace(
    state: GAState, params: GAParams, children: jax.Array, children_fitness: jax.Array
) -> GAState:
    """Step 1 and the bookkeeping: the ``E`` elites of ``state`` followed by
    the ``P - E`` evaluated ``children`` (NaN fitness -> inf), the best so far
    and the counters."""
    elites = select_elites(state.fitness, params.num_elites)
    population = jnp.concatenate([state.population[elites], children])
    fitness = jnp.concatenate(
        [state.fitness[elites], _nan_to_inf(jnp.asarray(children_fitness))]
    )
    best = jnp.argmin(fitness)
    # Strict: an equally good newcomer does not displace the recorded best.
    improved = fitness[best] < state.best_fitness
    return GAState(
        population=population,
        fitness=fitness,
        best_params=jnp.where(improved, population[best], state.best_params),
        best_fitness=jnp.where(improved, fitness[best], state.best_fitness),
        generation=state.generation + 1,
        evaluations=state.evaluations + children.shape[0],
    )


def _generation_with_history(
    key: jax.Array, state: GAState, params: GAParams, fitness_fn: FitnessFn
) -> tuple[GAState, GAHistory]:
    state = generation(key, state, params, fitness_fn)
    row = GAHistory(state.best_fitness, jnp.median(state.fitness), state.evaluations)
    return state, row


def generation_keys(
    key: jax.Array, start_generation: Any, num_generations: int
) -> jax.Array:
    """The keys of generations ``start, ..., start + num_generations - 1``.

    Key ``i`` is ``jax.random.fold_in(key, start_generation + i)``.
    """
    generations = start_generation + jnp.arange(num_generations, dtype=jnp.int32)
    return jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, generations)


@functools.partial(jax.jit, static_argnames=("fitness_fn", "num_generations"))
def run(
    key: jax.Array,
    state: GAState,
    params: GAParams,
    fitness_fn: FitnessFn,
    num_generations: int,
) -> tuple[GAState, GAHistory]:
    """Runs ``num_generations`` generations with ``lax.scan`` (jitted).

    Example::

        params = GAParams(mutation_std=0.05, lower=0.0, upper=1.0)
        init_key, run_key = jax.random.split(jax.random.key(0))
        fitness_fn = jax.vmap(loss)  # loss: (D,) -> ()
        state = init(init_key, x0, params, fitness_fn)
        state, history = run(run_key, state, params, fitness_fn, 100)

    ``fitness_fn`` and ``num_generations`` are static: pass the same function
    object to avoid recompiling. Vmap over seeds with, e.g.,
    ``jax.vmap(lambda k, s: run(k, s, params, fitness_fn, n))(keys, states)``.

    Args:
        key: the run key; generation ``g`` uses ``fold_in(key, g)``.
        state: start state (from :func:`init` or an earlier run).
        params: GA hyper-parameters.
        fitness_fn: batched fitness, lower is better.
        num_generations: number of generations (static).

    Returns:
        ``(final_state, history)``, history fields of shape
        ``(num_generations,)``.
    """
    keys = generation_keys(key, state.generation, num_generations)

    def step(carry, generation_key):
        return _generation_with_history(generation_key, carry, params, fitness_fn)

    return lax.scan(step, state, keys)
