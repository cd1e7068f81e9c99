"""Geometry every floor shares: signed distances to boxes and the collision rule.

:func:`box_clearance` is the signed distance from a point to a square or
rectangle (negative inside, ``inf`` for an empty slot of side <= 0), with
NaN-free gradients everywhere (:func:`safe_norm`: a zero gradient at the
origin). :func:`in_contact` is the one collision rule of scenario checks and
rollouts. Units: mm.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def safe_norm(v: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm with a zero (not NaN) gradient at the origin."""
    sq = jnp.sum(v * v, axis=axis)
    zero = sq == 0
    return jnp.where(zero, 0.0, jnp.sqrt(jnp.where(zero, 1.0, sq)))


def box_clearance(
    point: jax.Array,
    center: jax.Array,
    side: jax.Array,
    height: jax.Array | None = None,
) -> jax.Array:
    """Signed distance from a point to a square (negative inside), shape ().

    With ``height`` the box is a rectangle of half-extents
    ``(side / 2, height / 2)``; a ``side <= 0`` is an empty slot (``inf``).
    """
    half = 0.5 * side if height is None else 0.5 * jnp.stack([side, height])
    q = jnp.abs(point - center) - half
    outside = safe_norm(jnp.maximum(q, 0.0))
    inside = jnp.minimum(jnp.max(q), 0.0)
    return jnp.where(side > 0, outside + inside, jnp.inf)


def in_contact(clearance_mm):
    """The collision rule: the body touches an obstacle when its clearance
    (:func:`kdiff.sim.reference.clearance`, body radius included) is ``<= 0``.

    The one rule of both :func:`kdiff.world.scenario.make_scenario` (a start or target
    in contact
    is rejected) and the rollout's termination test (:mod:`kdiff.sim`), so
    that every scenario accepted starts clear: a body exactly touching a face
    is in contact. Works on floats and (traced) arrays.
    """
    return clearance_mm <= 0.0
