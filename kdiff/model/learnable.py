"""The whole fuzzy controller as one trainable pytree: conclusions and memberships.

The paper adapts the rule conclusions only (section 4.1: its Gaussian
memberships, near/medium/far at ``(0, R/2, R)`` of width ``R/4``, stay
fixed). :class:`Learnable` adds, beside the :class:`Conclusions`, the centre
and width of every Gaussian membership of every input of both rule bases as
unconstrained raw values (:class:`RawSets`); :func:`apply` writes them into
a :class:`ControllerParams`. The constraints live in the parameterisation:

- widths positive: ``w = w_ref exp(r_w / RAW_SCALE)``;
- centres strictly ordered inside ``(a, b)``, the input's universe of
  discourse (:func:`universes`) widened by half its span on each side (the
  paper's outer centres lie on the universe's ends, which an open map into
  the universe itself cannot reach): the ``n + 1`` gaps ``a -> c_0 -> ... ->
  c_{n-1} -> b`` are ``g_i = G_i exp(r_g_i / RAW_SCALE)`` (the last gap's
  raw value fixed at 0: rescaling every gap moves no centre), renormalised
  to fill ``(a, b)``: ``c_j = a + (b - a) sum_{i<=j} g_i / sum_i g_i``.

``w_ref`` and ``G`` are the sets of the controller the raw values are
written into (the reference), so raw 0 is that controller, bit for bit:
``exp(0) = 1`` and ``expm1(0) = 0`` exactly, and :func:`apply` writes the
centres as ``c_ref + displacement`` (the algebra in :func:`decode_sets`). A
raw unit is 1/RAW_SCALE of a log-ratio (about 1% of a width or a gap), so
the optimisers' step sizes in mm/s (GA mutation 8, Adam 5 a step) move the
memberships by a few percent. Smooth and NaN-free for every finite raw
value; gradient contract: :func:`apply` is C-infinity in the raw values.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from kdiff.model import fuzzy
from kdiff.model.controllers import Conclusions, ControllerParams, with_conclusions
from kdiff.pytree import pytree_dataclass

RAW_SCALE = 100.0
"""Raw units per natural log-ratio of a width or a gap."""

GOAL_UNIVERSES = ((-math.pi / 2, math.pi / 2), (0.0, 300.0))
"""Universes of the goal controller's inputs: heading error rad, distance mm
(the outer centres of :func:`kdiff.model.controllers.default_goal_params`)."""


@pytree_dataclass
class RawSets:
    """Raw membership parameters of one rule base, relative to its reference.

    Attributes:
        log_gaps: ``RAW_SCALE log(g / G)`` of the gap before each centre,
            shape=(n_inputs, n_sets).
        log_widths: ``RAW_SCALE log(w / w_ref)``, shape=(n_inputs, n_sets).
    """

    log_gaps: jax.Array
    log_widths: jax.Array

    @classmethod
    def zeros(cls, sets: fuzzy.FuzzyParams) -> RawSets:
        """Raw values reproducing ``sets`` (zeros of its centres' shape/dtype)."""
        z = jnp.zeros_like(jnp.asarray(sets.centers, float))
        return cls(z, z)


@pytree_dataclass
class Memberships:
    """Raw membership parameters of both rule bases; None = kept fixed."""

    avoid: RawSets | None = None
    goal: RawSets | None = None


@pytree_dataclass
class Learnable:
    """The larger parameter pytree every optimiser takes.

    Attributes:
        conclusions: the rule conclusions, mm/s (absolute values).
        memberships: raw membership values (relative to the controller they
            are written into), or None: the memberships stay fixed and the
            pytree is the conclusions' (same leaves, same rollouts).
    """

    conclusions: Conclusions
    memberships: Memberships | None = None

    @classmethod
    def of(
        cls,
        params: ControllerParams,
        avoid: bool = True,
        goal: bool = True,
        memberships: bool = True,
    ) -> Learnable:
        """The controller itself: its conclusions and zero raw memberships of
        the rule bases to adapt (``memberships`` False: conclusions only)."""
        c = Conclusions.of(params, avoid, goal)
        if not memberships:
            return cls(c)
        raw = Memberships(
            RawSets.zeros(params.avoid) if avoid else None,
            RawSets.zeros(params.goal) if goal else None,
        )
        return cls(c, raw)


def universes(avoid_ranges_mm) -> tuple[jax.Array, jax.Array]:
    """``(avoid, goal)`` universes ``[lo, hi]`` per input, shapes (3, 2), (2, 2).

    Avoidance: ``[0, R_k]`` of each input's range (section 4.1, traceable);
    goal seeking: :data:`GOAL_UNIVERSES`.
    """
    r = jnp.asarray(avoid_ranges_mm, float)
    avoid = jnp.stack([jnp.zeros_like(r), r], axis=-1)
    return avoid, jnp.asarray(GOAL_UNIVERSES, r.dtype)


def centre_bounds(universe: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(a, b)`` per input: ``universe`` (n_inputs, 2) widened by half its span."""
    lo, hi = universe[:, 0], universe[:, 1]
    half = 0.5 * (hi - lo)
    return lo - half, hi + half


def decode_sets(
    reference: fuzzy.FuzzyParams, raw: RawSets, universe: jax.Array
) -> fuzzy.FuzzyParams:
    """The rule base ``reference`` with the memberships ``raw`` (conclusions kept).

    With ``d_i = G_i expm1(r_i / RAW_SCALE)``, ``D_j = sum_{i<=j} d_i``,
    ``D = D_{n-1}`` and ``S = b - a``, the centres are written

        c_j = c_ref_j + (S D_j - D (c_ref_j - a)) / (S + D),

    which equals ``a + S sum_{i<=j} g_i / sum_i g_i`` (module doc) and is
    ``c_ref_j`` exactly where the raw gaps are 0. The reference must have
    strictly increasing centres inside :func:`centre_bounds` (not checked
    here: traced; :func:`check_reference` checks concrete values).

    Args:
        reference: sets of shape (n_inputs, n_sets).
        raw: raw values of the same shape.
        universe: (n_inputs, 2) universes ``[lo, hi]``.
    """
    c_ref = jnp.asarray(reference.centers)
    dtype = jnp.result_type(c_ref.dtype, raw.log_gaps.dtype)
    c_ref = c_ref.astype(dtype)
    a, b = (v.astype(dtype)[:, None] for v in centre_bounds(jnp.asarray(universe)))
    gaps = jnp.concatenate([c_ref[:, :1] - a, jnp.diff(c_ref, axis=1)], axis=1)
    d = gaps * jnp.expm1(raw.log_gaps.astype(dtype) / RAW_SCALE)
    cum = jnp.cumsum(d, axis=1)
    total = cum[:, -1:]
    span = b - a
    centers = c_ref + (span * cum - total * (c_ref - a)) / (span + total)
    widths = jnp.asarray(reference.widths, dtype) * jnp.exp(
        raw.log_widths.astype(dtype) / RAW_SCALE
    )
    return dataclasses.replace(reference, centers=centers, widths=widths)


def encode_sets(
    reference: fuzzy.FuzzyParams, target: fuzzy.FuzzyParams, universe
) -> RawSets:
    """The raw values that :func:`decode_sets` maps ``reference`` to ``target``
    (NumPy, float64; both must pass :func:`check_reference`)."""
    a, b = centre_bounds(np.asarray(universe, float))

    def gaps(c):
        c = np.asarray(c, float)
        return np.concatenate(
            [c[:, :1] - a[:, None], np.diff(c, axis=1), b[:, None] - c[:, -1:]], 1
        )

    g_ref, g = gaps(reference.centers), gaps(target.centers)
    # Fix the last gap's ratio at 1: scale the target's gaps to make it so.
    g = g * (g_ref[:, -1:] / g[:, -1:])
    log_gaps = RAW_SCALE * np.log(g[:, :-1] / g_ref[:, :-1])
    log_widths = RAW_SCALE * np.log(
        np.asarray(target.widths, float) / np.asarray(reference.widths, float)
    )
    return RawSets(jnp.asarray(log_gaps), jnp.asarray(log_widths))


def check_reference(sets: fuzzy.FuzzyParams, universe, name: str = "sets") -> None:
    """ValueError unless every input's centres increase strictly inside
    :func:`centre_bounds` and the widths are positive (concrete values)."""
    c = np.asarray(sets.centers, float)
    a, b = (np.asarray(v) for v in centre_bounds(np.asarray(universe, float)))
    inside = (c > a[:, None]) & (c < b[:, None])
    if not (np.all(np.diff(c, axis=1) > 0) and np.all(inside)):
        raise ValueError(
            f"{name}.centers must increase strictly inside ({a.tolist()}, "
            f"{b.tolist()}) per input, got {c.tolist()}"
        )
    if np.any(np.asarray(sets.widths) <= 0):
        raise ValueError(f"{name}.widths must be > 0, got {sets.widths}")


def apply(
    params: ControllerParams, p: Learnable | Conclusions, avoid_ranges_mm
) -> ControllerParams:
    """``params`` with the conclusions and memberships of ``p`` (traceable).

    A None field keeps ``params``' own; raw memberships are relative to
    ``params``' sets (raw 0 returns them bit for bit). ``avoid_ranges_mm``:
    the avoidance inputs' ranges (their universes, :func:`universes`).
    A :class:`Conclusions` is written as :func:`with_conclusions` does.
    """
    if isinstance(p, Conclusions):
        return with_conclusions(params, p)
    params = with_conclusions(params, p.conclusions)
    if p.memberships is None:
        return params
    u_avoid, u_goal = universes(avoid_ranges_mm)
    m = p.memberships
    if m.avoid is not None:
        params = dataclasses.replace(
            params, avoid=decode_sets(params.avoid, m.avoid, u_avoid)
        )
    if m.goal is not None:
        params = dataclasses.replace(
            params, goal=decode_sets(params.goal, m.goal, u_goal)
        )
    return params


def conclusions_of(p: Learnable | Conclusions) -> Conclusions:
    """The conclusions part of a parameter pytree (``p`` itself for Conclusions)."""
    return p if isinstance(p, Conclusions) else p.conclusions


def has_memberships(p) -> bool:
    """Whether ``p`` is a :class:`Learnable` that adapts some memberships."""
    return (
        isinstance(p, Learnable)
        and p.memberships is not None
        and (p.memberships.avoid is not None or p.memberships.goal is not None)
    )
