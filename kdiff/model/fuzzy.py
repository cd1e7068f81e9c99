"""Takagi-Sugeno order-0 fuzzy inference with Gaussian memberships.

The paper's two controllers (section 4.1) are TS order-0 systems: each input
has Gaussian membership functions, the rule base is the full grid of input
sets (3 inputs x 3 sets = 27 rules for obstacle avoidance), the firing strength
of a rule is the product of its memberships (product t-norm), and each output
is the firing-weighted average of the rules' constant conclusions:

    alpha_i = prod_k mu_{k, s_ik}(x_k)
    y_o     = sum_i alpha_i c_io / sum_j alpha_j

The normalised strengths ``alpha_i / sum_j alpha_j`` are the factor in eq. (12)
and (14). Each input's memberships are divided by their largest before the
product; the factor cancels in the normalisation, so the result is exact, but
the best rule's strength is then 1 and the sum never underflows to 0/0 when
every membership is tiny: no epsilon is needed and gradients are NaN-free for
any finite input (the rescaling constant is held out of the gradient, which is
exact because the normalised strengths do not depend on it).

Rules are ordered as ``itertools.product`` over the inputs' sets: rule ``i``
uses set ``(i // 9) % 3`` of input 0, ``(i // 3) % 3`` of input 1 and
``i % 3`` of input 2 for three inputs of three sets. Several outputs share one
rule base (here the wheel speeds ``(vL, vR)`` = the paper's ``(V_G, V_D)``).
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from kdiff.pytree import pytree_dataclass


@pytree_dataclass
@dataclasses.dataclass(frozen=True)
class FuzzyParams:
    """A TS order-0 rule base (a pytree: optimise any subset of its leaves).

    Attributes:
        centers: Gaussian centres, shape (n_inputs, n_sets), input units.
        widths: Gaussian standard deviations, shape (n_inputs, n_sets), > 0.
        conclusions: constant rule outputs, shape (n_sets**n_inputs, n_outputs).
    """

    centers: jax.Array
    widths: jax.Array
    conclusions: jax.Array

    @property
    def num_rules(self) -> int:
        return self.conclusions.shape[0]


def rule_table(n_inputs: int, n_sets: int) -> np.ndarray:
    """Set index of each input in each rule, shape (n_sets**n_inputs, n_inputs)."""
    return np.array(list(itertools.product(range(n_sets), repeat=n_inputs)))


def check_params(params: FuzzyParams, name: str = "fuzzy") -> None:
    """Check shapes and values before tracing; raise ValueError naming the field."""
    c, w, k = (
        np.asarray(a) for a in (params.centers, params.widths, params.conclusions)
    )
    if c.ndim != 2 or w.shape != c.shape:
        raise ValueError(
            f"{name}.centers and {name}.widths must have the same 2-D shape "
            f"(n_inputs, n_sets), got {c.shape} and {w.shape}"
        )
    n_rules = c.shape[1] ** c.shape[0]
    if k.ndim != 2 or k.shape[0] != n_rules:
        raise ValueError(
            f"{name}.conclusions must have shape ({n_rules}, n_outputs), got {k.shape}"
        )
    for field, arr in (("centers", c), ("widths", w), ("conclusions", k)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}.{field} contains NaN or inf: {arr.tolist()}")
    if np.any(w <= 0):
        raise ValueError(f"{name}.widths must be > 0, got {w.tolist()}")


def log_memberships(params: FuzzyParams, x: jax.Array) -> jax.Array:
    """Log of each Gaussian membership, shape (n_inputs, n_sets)."""
    z = (x[:, None] - params.centers) / params.widths
    return -0.5 * z * z


def firing_strengths(params: FuzzyParams, x: jax.Array) -> jax.Array:
    """Normalised firing strengths ``alpha_i / sum_j alpha_j``, shape (n_rules,).

    Args:
        params: the rule base.
        x: crisp inputs, shape (n_inputs,).
    """
    log_mu = log_memberships(params, x)
    # Scale each input's memberships so its largest is exactly 1. The factor
    # cancels in the normalisation, the best rule's strength becomes 1 (so the
    # sum is >= 1: no underflow to 0/0, for any finite input), and only
    # n_inputs * n_sets exponentials are needed instead of one per rule.
    mu = jnp.exp(log_mu - jax.lax.stop_gradient(jnp.max(log_mu, axis=1, keepdims=True)))
    # Outer product in itertools.product order; broadcasting (not a gather with
    # rule_table) keeps this one fused elementwise kernel.
    alpha = mu[0]
    for row in mu[1:]:
        alpha = (alpha[:, None] * row[None, :]).reshape(-1)
    return alpha / jnp.sum(alpha)


def infer(params: FuzzyParams, x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Crisp outputs (n_outputs,) and normalised firing strengths (n_rules,)."""
    firing = firing_strengths(params, x)
    return firing @ params.conclusions, firing


def grid_centers(lo: float, hi: float, n_sets: int = 3) -> np.ndarray:
    """Evenly spaced centres over a universe of discourse ``[lo, hi]``."""
    return np.linspace(lo, hi, n_sets)
