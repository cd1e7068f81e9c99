"""The GA's variation operators: selection, BLX-alpha crossover, mutation.

Free functions on arrays (evosax's layout: the operators apart from the
state and the step), used by :func:`kdiff.optim.ga.core.generation` and re-exported
by :mod:`kdiff.optim.ga.core`. The GA minimises: lower fitness is better and NaN counts
as ``+inf``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax


def _concrete(value: Any) -> np.ndarray | None:
    """Returns ``value`` as a numpy array, or None if traced or not numeric."""
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, bool | int | float | np.ndarray | np.generic | jax.Array):
        array = np.asarray(value)
        if np.issubdtype(array.dtype, np.number) or array.dtype == bool:
            return array
    # JAX rebuilds params with placeholder leaves (e.g. for vmap's in_axes);
    # those are not ours to check.
    return None


def _nan_to_inf(fitness: jax.Array) -> jax.Array:
    return jnp.where(jnp.isnan(fitness), jnp.inf, fitness)


def _clip(x: jax.Array, lower: Any, upper: Any) -> jax.Array:
    # Bounds are cast to x's dtype so float64 bounds never promote a float32
    # population (which would change the scan carry's type).
    return jnp.clip(x, jnp.asarray(lower, x.dtype), jnp.asarray(upper, x.dtype))


def tournament_select(
    key: jax.Array, fitness: jax.Array, num: int, tournament_size: int
) -> jax.Array:
    """Picks ``num`` winners of tournaments among ``tournament_size`` individuals.

    Contestants are drawn uniformly with replacement; the lowest fitness wins
    (NaN counts as ``+inf``). Ties go to the contestant drawn first, which is a
    uniformly random one.

    Args:
        key: PRNG key.
        fitness: shape ``(P,)``, lower is better.
        num: number of winners (static).
        tournament_size: contestants per tournament (static, >= 1).

    Returns:
        Indices into the population, shape ``(num,)``, int32.
    """
    fitness = _nan_to_inf(jnp.asarray(fitness))
    contestants = jax.random.randint(
        key, (num, tournament_size), 0, fitness.shape[0], dtype=jnp.int32
    )
    winner = jnp.argmin(fitness[contestants], axis=1)
    return jnp.take_along_axis(contestants, winner[:, None], axis=1)[:, 0]


def blend_crossover(
    key: jax.Array,
    parent_a: jax.Array,
    parent_b: jax.Array,
    alpha: Any = 0.5,
    rate: Any = 1.0,
    lower: Any = -jnp.inf,
    upper: Any = jnp.inf,
) -> jax.Array:
    """BLX-alpha crossover of parent pairs into one child each, clipped to bounds.

    With probability ``rate`` each gene ``i`` of the child is drawn uniformly
    from ``[lo_i - alpha d_i, hi_i + alpha d_i]``, where ``lo_i``/``hi_i`` are
    the parents' smaller/larger gene and ``d_i = hi_i - lo_i`` (Eshelman and
    Schaffer, 1993); otherwise the child is a copy of ``parent_a``. Identical
    parents give an identical child.

    The parents are one pair ``(D,)`` or a batch of independent pairs
    ``(..., D)``; the crossover decision is drawn once per pair. (Batched
    rather than vmapped so a generation draws its random numbers in one call.)

    Args:
        key: PRNG key.
        parent_a: shape ``(..., D)``.
        parent_b: shape ``(..., D)``.
        alpha: widening factor >= 0 (0: random per-gene convex combination).
        rate: probability of crossing over at all, in ``[0, 1]``.
        lower: lower bound, scalar or ``(D,)``.
        upper: upper bound, scalar or ``(D,)``.

    Returns:
        The children, shape ``(..., D)``, within ``[lower, upper]``.
    """
    key_cross, key_gene = jax.random.split(key)
    dtype = parent_a.dtype
    lo = jnp.minimum(parent_a, parent_b)
    spread = jnp.maximum(parent_a, parent_b) - lo
    alpha = jnp.asarray(alpha, dtype)
    u = jax.random.uniform(key_gene, parent_a.shape, dtype)
    child = lo + (u * (1 + 2 * alpha) - alpha) * spread
    crosses = jax.random.bernoulli(
        key_cross, jnp.asarray(rate, dtype), parent_a.shape[:-1]
    )
    child = jnp.where(crosses[..., None], child, parent_a)
    return _clip(child, lower, upper)


def gaussian_mutation(
    key: jax.Array,
    x: jax.Array,
    std: Any,
    rate: Any,
    lower: Any = -jnp.inf,
    upper: Any = jnp.inf,
) -> jax.Array:
    """Adds ``N(0, std**2)`` noise to each gene with probability ``rate``.

    Elementwise, so ``x`` may be one individual ``(D,)`` or a batch ``(N, D)``;
    ``std``, ``lower`` and ``upper`` broadcast against it.

    Args:
        key: PRNG key.
        x: genes to mutate.
        std: absolute standard deviation (parameter units), >= 0.
        rate: per-gene mutation probability in ``[0, 1]``.
        lower: lower bound.
        upper: upper bound.

    Returns:
        The mutated genes, same shape and dtype as ``x``, within bounds.
    """
    key_mask, key_noise = jax.random.split(key)
    # At a concrete rate of 1 every gene mutates: the mask is not drawn.
    # bernoulli(p=1) is all True (uniform < 1), so the result is bit-identical
    # either way. (A traced rate draws it: a runtime lax.cond here crashed
    # XLA:CPU's compiler once in the full test suite.)
    concrete = _concrete(rate)
    if concrete is not None and np.all(concrete >= 1):
        mask = jnp.ones(x.shape, bool)
    else:
        mask = jax.random.bernoulli(key_mask, jnp.asarray(rate, x.dtype), x.shape)
    noise = jax.random.normal(key_noise, x.shape, x.dtype) * jnp.asarray(std, x.dtype)
    return _clip(x + jnp.where(mask, noise, 0), lower, upper)


def select_elites(fitness: jax.Array, num_elites: int) -> jax.Array:
    """Indices of the ``num_elites`` (static) lowest fitness values, best first.

    NaN counts as ``+inf``. Returns shape ``(num_elites,)``, int32.
    """
    if num_elites == 0:
        return jnp.zeros((0,), jnp.int32)
    _, indices = lax.top_k(-_nan_to_inf(jnp.asarray(fitness)), num_elites)
    return indices.astype(jnp.int32)
