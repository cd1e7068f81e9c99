"""Gradient estimators of a Gaussian-smoothed cost, from one batch of rollouts.

The rollout cost ``f(theta)`` is piecewise smooth in the rule conclusions
(:mod:`kdiff.sim`: the controller switch, ray hit/miss, the range clip and the
arrival event are jumps or kinks). Its exact gradient sees only the branch
taken. Following Suh, Simchowitz, Zhang and Tedrake, "Do Differentiable
Simulators Give Better Policy Gradients?" (ICML 2022), the functions here
estimate instead the gradient of the smoothed cost

    F(theta) = E_w[f(theta + sigma w)],   w ~ N(0, I),

from ONE vmapped batch of ``N`` evaluations at antithetic perturbations
``theta +- sigma w_i`` (``i = 1..M``, ``M = N / 2`` pairs):

- first-order (FoBG, Suh et al. eq. 4): ``mean_i grad f(theta + sigma w_i)``
  over the 2M points (:func:`smoothed_first_order`); with ``N = 1`` and
  ``sigma = 0`` it is the exact gradient of today's optimisers
  (:func:`first_order`);
- zeroth-order (ZoBG, eq. 5, antithetic form):
  ``mean_i (f(theta + sigma w_i) - f(theta - sigma w_i)) w_i / (2 sigma)``
  (:func:`zeroth_order`);
- ranked zeroth-order: the ZoBG of the batch's centered cost ranks (the
  fitness shaping of OpenAI-ES), biased but robust to a rare constant
  penalty (:func:`ranked_zeroth_order`);
- alpha-order (AoBG, section 4): ``alpha FoBG + (1 - alpha) ZoBG`` from the
  same rollouts, alpha by inverse variance, cross-fitted (:func:`alpha_order`).

Gradient contract: the ZoBG is unbiased for ``grad F`` whatever the
discontinuities of ``f``; the FoBG is unbiased only where ``f`` is continuous
and misses a jump entirely; the bias constraint and the fallbacks that guard
the AoBG against that are explained in :func:`alpha_order`; ``max_sample_norm``
clips each point's gradient before the average (:func:`clip_per_sample`).

Every estimator returns an :class:`Estimate` whose gradient is
a pytree like ``params`` (any pytree: a dict, :class:`Conclusions`...),
ready for any optax transformation. The batched function is the caller's:
``value_and_grad_fn(batch) -> (costs (N,), grads)`` where ``batch`` and
``grads`` carry a leading axis of ``N``; :func:`vmapped_value_and_grad`
builds it from a single-instance cost, and a faster batched rollout can be
plugged in instead.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from kdiff import validate

# (params batch with a leading axis N) -> (costs (N,), grads with the same axis)
BatchValueAndGrad = Callable[[Any], tuple[jax.Array, Any]]
# (params batch with a leading axis N) -> costs (N,)
BatchCost = Callable[[Any], jax.Array]


class Diagnostics(NamedTuple):
    """What an estimate is made of (every field has shape ())."""

    first_order_variance: jax.Array  # trace of the FoBG mean's covariance
    zeroth_order_variance: jax.Array  # trace of the ZoBG mean's covariance
    alpha: jax.Array  # weight of the FoBG in the returned gradient
    gap: jax.Array  # ||FoBG - ZoBG||, in cost units per parameter unit
    num_rollouts: jax.Array  # int32: evaluations in the batch (N)


class Estimate(NamedTuple):
    """An estimator's output.

    ``cost`` is the mean cost of the batch (an estimate of ``F(theta)``;
    ``f(theta)`` itself when ``N = 1, sigma = 0``). ``best_params`` and
    ``best_cost`` are the batch's best evaluated point, so an optimiser can
    keep the best candidate it actually simulated.
    """

    cost: jax.Array  # shape=()
    grad: Any  # pytree like params
    diagnostics: Diagnostics
    costs: jax.Array  # shape=(N,): the batch's costs, + pairs first then -
    best_params: Any  # pytree like params
    best_cost: jax.Array  # shape=()


def vmapped_value_and_grad(cost_fn: Callable[[Any], jax.Array]) -> BatchValueAndGrad:
    """``jax.vmap(jax.value_and_grad(cost_fn))``: the reference batched call."""
    return jax.vmap(jax.value_and_grad(cost_fn))


def vmapped_cost(cost_fn: Callable[[Any], jax.Array]) -> BatchCost:
    """``jax.vmap(cost_fn)``: the reference batched cost."""
    return jax.vmap(cost_fn)


def check_settings(num_samples: int, sigma: float) -> None:
    """ValueError naming the field unless ``num_samples`` is an even int >= 2
    and ``sigma`` a positive finite number (concrete values, before tracing)."""
    if not isinstance(num_samples, int) or num_samples < 2 or num_samples % 2:
        raise ValueError(
            f"num_samples must be an even int >= 2 (antithetic pairs), "
            f"got {num_samples!r}"
        )
    if isinstance(sigma, jax.core.Tracer):
        return
    s = float(sigma)
    if not (s > 0 and s < float("inf")):
        raise ValueError(f"sigma must be a positive finite number, got {sigma!r}")


def check_clip(max_sample_norm) -> None:
    """ValueError naming ``max_sample_norm`` unless it is None or a positive
    finite number (a traced value is taken as it is)."""
    if max_sample_norm is None or isinstance(max_sample_norm, jax.core.Tracer):
        return
    validate.number("max_sample_norm", max_sample_norm, 0.0, low_open=True)


def sample_norms(grads: jax.Array) -> jax.Array:
    """The Euclidean norm of each row of ``grads`` (N, D), shape (N,).

    Scaled by each row's largest magnitude first, so a norm beyond the
    dtype's square root (1.8e19 in float32) does not overflow; 0 for a zero
    row (double ``where``, NaN-free).
    """
    top = jnp.max(jnp.abs(grads), axis=1, keepdims=True)
    safe = jnp.where(top > 0, top, 1.0)
    scaled = jnp.sqrt(jnp.sum(jnp.square(grads / safe), axis=1))
    return jnp.where(top[:, 0] > 0, top[:, 0] * scaled, 0.0)


def clip_per_sample(grads: jax.Array, max_sample_norm) -> jax.Array:
    """Each row of ``grads`` (N, D) scaled down to norm ``max_sample_norm``.

    Rows within the norm are returned bit for bit; None returns ``grads``.
    A row with a NaN stays NaN (a bug to see, not to hide).
    """
    if max_sample_norm is None:
        return grads
    norms = sample_norms(grads)[:, None]
    over = norms > max_sample_norm
    factor = max_sample_norm / jnp.where(over, norms, 1.0)
    return jnp.where(over, grads * factor.astype(grads.dtype), grads)


def _perturbations(key, flat: jax.Array, num_samples: int, sigma):
    """Antithetic points (N, D): ``theta + sigma w`` then ``theta - sigma w``."""
    w = jax.random.normal(key, (num_samples // 2, flat.shape[0]), flat.dtype)
    points = jnp.concatenate([flat + sigma * w, flat - sigma * w], axis=0)
    return w, points


def batch_points(name: str, key, params, *, num_samples=None, sigma=None, **_):
    """The batch (leading axis N) estimator ``name`` evaluates at ``(key, params)``.

    The same points the estimator passes to its batched function: ``params``
    itself for :func:`first_order` (N = 1), the antithetic pairs for the
    others (other settings, e.g. alpha's, are ignored). A caller can evaluate
    them elsewhere (another jitted program, :mod:`kdiff.optim.stages`) and
    hand the estimator a batched function that returns those results
    (:func:`replay`): the estimate is the same.
    """
    flat, unravel = ravel_pytree(params)
    if name == "first_order":
        return jax.vmap(unravel)(flat[None])
    _, points = _perturbations(key, flat, num_samples, sigma)
    return jax.vmap(unravel)(points)


def replay(results) -> Callable[[Any], Any]:
    """A batched function that returns ``results``, whatever batch it is given:
    the costs (``cost_fn``) or ``(costs, grads)`` (``value_and_grad_fn``) of
    :func:`batch_points`, computed before."""
    return lambda batch: results


def _best(points, costs, unravel):
    finite = jnp.where(jnp.isnan(costs), jnp.inf, costs)
    i = jnp.argmin(finite)
    return unravel(points[i]), finite[i]


def _pair_stats(per_pair: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean (D,) and the trace of the mean's covariance () over M pairs."""
    m = per_pair.shape[0]
    mean = jnp.mean(per_pair, axis=0)
    if m < 2:
        return mean, jnp.full((), jnp.nan, per_pair.dtype)
    var = jnp.sum(jnp.var(per_pair, axis=0, ddof=1))
    return mean, var / m


def _batch(key, params, value_and_grad_fn, num_samples, sigma, max_sample_norm=None):
    """Evaluate the antithetic batch once; return everything the estimators use."""
    check_settings(num_samples, sigma)
    check_clip(max_sample_norm)
    flat, unravel = ravel_pytree(params)
    w, points = _perturbations(key, flat, num_samples, sigma)
    costs, grads = value_and_grad_fn(jax.vmap(unravel)(points))
    grads = jax.vmap(lambda g: ravel_pytree(g)[0])(grads)
    grads = clip_per_sample(grads, max_sample_norm)
    m = num_samples // 2
    first = 0.5 * (grads[:m] + grads[m:])  # (M, D) pair-averaged FoBG
    zeroth = ((costs[:m] - costs[m:]) / (2.0 * sigma))[:, None] * w  # (M, D)
    return flat, unravel, points, costs, first, zeroth


def _estimate(grad_flat, unravel, points, costs, diagnostics) -> Estimate:
    best_params, best_cost = _best(points, costs, unravel)
    return Estimate(
        cost=jnp.mean(costs),
        grad=unravel(grad_flat),
        diagnostics=diagnostics,
        costs=costs,
        best_params=best_params,
        best_cost=best_cost,
    )


def _diagnostics(var_f, var_z, alpha, gap, n) -> Diagnostics:
    return Diagnostics(var_f, var_z, alpha, gap, jnp.asarray(n, jnp.int32))


def first_order(
    key, params, value_and_grad_fn: BatchValueAndGrad, *, max_sample_norm=None
) -> Estimate:
    """The exact gradient at ``params`` (N = 1, sigma = 0): today's gradient.

    ``key`` is unused (kept so every estimator has one signature). The
    variances are NaN: one sample says nothing about them.
    ``max_sample_norm``: clip the gradient to this norm (None: no clipping).
    """
    del key
    check_clip(max_sample_norm)
    flat, unravel = ravel_pytree(params)
    costs, grads = value_and_grad_fn(jax.vmap(unravel)(flat[None]))
    grad = ravel_pytree(jax.tree_util.tree_map(lambda g: g[0], grads))[0]
    if max_sample_norm is not None:
        grad = clip_per_sample(grad[None], max_sample_norm)[0]
    nan = jnp.full((), jnp.nan, flat.dtype)
    diag = _diagnostics(nan, nan, jnp.ones((), flat.dtype), nan, 1)
    return _estimate(grad, unravel, flat[None], costs, diag)


def smoothed_first_order(
    key,
    params,
    value_and_grad_fn: BatchValueAndGrad,
    *,
    num_samples: int,
    sigma: float,
    max_sample_norm: float | None = None,
) -> Estimate:
    """Randomized-smoothing FoBG: the mean exact gradient at the N points,
    each clipped to ``max_sample_norm`` first (None: not clipped)."""
    flat, unravel, points, costs, first, zeroth = _batch(
        key, params, value_and_grad_fn, num_samples, sigma, max_sample_norm
    )
    g_f, var_f = _pair_stats(first)
    g_z, var_z = _pair_stats(zeroth)
    diag = _diagnostics(
        var_f, var_z, jnp.ones((), flat.dtype), jnp.linalg.norm(g_f - g_z), num_samples
    )
    return _estimate(g_f, unravel, points, costs, diag)


def _zeroth(key, params, cost_fn, num_samples, sigma, shape) -> Estimate:
    """The antithetic ZoBG of ``shape(costs)``; the Estimate keeps the costs."""
    check_settings(num_samples, sigma)
    flat, unravel = ravel_pytree(params)
    w, points = _perturbations(key, flat, num_samples, sigma)
    costs = cost_fn(jax.vmap(unravel)(points))
    shaped = shape(costs)
    m = num_samples // 2
    g_z, var_z = _pair_stats(((shaped[:m] - shaped[m:]) / (2.0 * sigma))[:, None] * w)
    nan = jnp.full((), jnp.nan, flat.dtype)
    diag = _diagnostics(nan, var_z, jnp.zeros((), flat.dtype), nan, num_samples)
    return _estimate(g_z, unravel, points, costs, diag)


def zeroth_order(
    key, params, cost_fn: BatchCost, *, num_samples: int, sigma: float
) -> Estimate:
    """Antithetic ZoBG from the costs alone (no backward pass).

    ``cost_fn`` is batched like ``value_and_grad_fn`` but returns the costs
    only; the first-order diagnostics are NaN.
    """
    return _zeroth(key, params, cost_fn, num_samples, sigma, shape=lambda c: c)


def centered_ranks(costs: jax.Array) -> jax.Array:
    """The ranks of ``costs`` (N,) scaled to [-0.5, 0.5]: lowest -0.5.

    Ties are ranked by position (``argsort``'s stable order); NaN ranks last.
    """
    n = costs.shape[0]
    costs = jnp.where(jnp.isnan(costs), jnp.inf, costs)
    ranks = jnp.argsort(jnp.argsort(costs)).astype(costs.dtype)
    return ranks / max(n - 1, 1) - 0.5


def ranked_zeroth_order(
    key, params, cost_fn: BatchCost, *, num_samples: int, sigma: float
) -> Estimate:
    """The antithetic ZoBG of the batch's centered ranks (ES fitness shaping).

    :func:`zeroth_order` with each cost replaced by its rank among the ``N``
    costs of the batch, scaled to [-0.5, 0.5] (:func:`centered_ranks`), as in
    OpenAI-ES (Salimans et al. 2017) and the natural evolution strategies
    (Wierstra et al. 2014). It is NOT an unbiased estimate of ``grad F``: it
    follows the smoothed ranks, so it is invariant to any increasing
    transform of the cost, and one outlier (a collision's or a timeout's
    constant penalty) moves it by at most one rank instead of dominating the
    mean. Its expectation is still a descent direction of ``F`` where ``f``
    is locally linear (for a linear ``f`` it is parallel to the gradient,
    tested). Units: rank / parameter unit (scale-free; meant for a
    scale-free optimiser such as Adam).
    ``Estimate.cost``, ``costs`` and the best point are the real costs; the
    diagnostics' ZoBG variance is that of the ranked estimate.
    """
    return _zeroth(key, params, cost_fn, num_samples, sigma, shape=centered_ranks)


def _alpha(g_f, var_f, g_z, var_z, gamma, confidence_z, max_first_order_variance):
    """Suh et al.'s alpha from one set of statistics (see :func:`alpha_order`)."""
    total = var_f + var_z
    alpha = jnp.where(total > 0, var_z / jnp.where(total > 0, total, 1.0), 0.5)
    gap = jnp.linalg.norm(g_f - g_z)
    if gamma is not None:
        room = jnp.maximum(gamma - confidence_z * jnp.sqrt(var_z), 0.0)
        capped = room / jnp.where(gap > 0, gap, 1.0)
        # No room (gamma within the ZoBG's own error): never trust the FoBG.
        alpha = jnp.where((alpha * gap <= room) & (room > 0), alpha, capped)
    reliable = jnp.all(jnp.isfinite(g_f)) & jnp.isfinite(var_f)
    if max_first_order_variance is not None:
        reliable = reliable & (var_f <= max_first_order_variance)
    return jnp.where(reliable, alpha, 0.0), reliable, gap


def alpha_order(
    key,
    params,
    value_and_grad_fn: BatchValueAndGrad,
    *,
    num_samples: int,
    sigma: float,
    gamma: float | None = None,
    confidence_z: float = 2.0,
    max_first_order_variance: float | None = None,
    cross_fit: bool = True,
    max_sample_norm: float | None = None,
) -> Estimate:
    """AoBG: ``alpha FoBG + (1 - alpha) ZoBG`` from the same rollouts.

    The weight is the inverse-variance ``alpha = s_Z / (s_F + s_Z)`` (``s_F``,
    ``s_Z``: the empirical variances of the two means, summed over coordinates),
    optionally under Suh et al.'s bias constraint (section 4); by default alpha
    is cross-fitted (each half of the pairs weighed with the other half's
    alpha), which removes the O(1/N) bias of a weight computed from the samples
    it weighs.

    Pairs are the independent units: the empirical variances are those of the
    pair averages, divided by ``M``, so they estimate the variance of the
    returned mean.

    Bias and variance (what tests/optim/test_estimators.py checks on a step and
    a kink convolved with a Gaussian): the ZoBG is unbiased for ``grad F`` whatever the
    discontinuities of ``f``, with a variance ``O(1 / N)`` that grows like
    ``1 / sigma^2``; the FoBG is unbiased only where ``f`` is continuous (a kink
    is fine); across a jump it misses the jump's contribution entirely (the
    gradient of a step is 0 almost surely), however large ``N``. Its empirical
    variance is then small, so the inverse-variance alpha trusts it: that is why
    the bias constraint exists. It keeps ``alpha ||FoBG - ZoBG|| <= gamma - eps``,
    ``eps`` being the half-width of a confidence interval of the ZoBG
    (``confidence_z`` standard errors), and falls back to the ZoBG (alpha = 0)
    when the first-order gradient is unreliable: non-finite, or its empirical
    variance above ``max_first_order_variance`` (an exploding gradient).

    Args:
        key, params, value_and_grad_fn, num_samples, sigma: as
            :func:`smoothed_first_order`.
        gamma: bias tolerance of Suh et al.'s constrained alpha, in cost units
            per parameter unit (the gradient's norm units), or None for the
            plain inverse-variance alpha. With it,
            ``alpha_gamma = alpha`` if ``alpha ||FoBG - ZoBG|| <= gamma - eps``
            else ``max(gamma - eps, 0) / ||FoBG - ZoBG||``.
        confidence_z: ``eps = confidence_z * sqrt(s_Z)``, the half-width of
            the ZoBG's confidence interval (2: about 95%).
        max_first_order_variance: if given, alpha = 0 whenever ``s_F``
            exceeds it (the first-order gradient is exploding).
        cross_fit: the pairs are split in two halves and each half is mixed
            with the alpha computed from the OTHER half's statistics, then the
            two mixes are averaged (needs ``num_samples`` a multiple of 4,
            >= 8). Suh et al.'s plug-in alpha (``cross_fit=False``) is computed
            from the very samples it weighs; it is correlated with them, which
            biases the mix by O(1/M) (measured on the kink at N = 8: 0.413
            against 0.451). Given alpha, the mix of two unbiased estimates is
            unbiased, so the cross-fitted one is unbiased wherever both are.
        max_sample_norm: each point's gradient clipped to this norm before
            the FoBG is formed (None: not clipped); the ZoBG is unchanged.

    A non-finite first-order gradient or variance always gives alpha = 0. The
    diagnostics report the full batch's variances and gap, and the mean alpha
    applied.
    """
    _check_alpha_settings(
        num_samples, gamma, confidence_z, max_first_order_variance, cross_fit
    )
    flat, unravel, points, costs, first, zeroth = _batch(
        key, params, value_and_grad_fn, num_samples, sigma, max_sample_norm
    )
    settings = (gamma, confidence_z, max_first_order_variance)
    g_f, var_f = _pair_stats(first)
    g_z, var_z = _pair_stats(zeroth)
    if cross_fit:
        grad, alpha = _cross_fitted(first, zeroth, settings)
        gap = jnp.linalg.norm(g_f - g_z)
    else:
        alpha, reliable, gap = _alpha(g_f, var_f, g_z, var_z, *settings)
        grad = alpha * jnp.where(reliable, g_f, 0.0) + (1.0 - alpha) * g_z
    diag = _diagnostics(var_f, var_z, alpha, gap, num_samples)
    return _estimate(grad, unravel, points, costs, diag)


def _check_alpha_settings(
    num_samples, gamma, confidence_z, max_first_order_variance, cross_fit
) -> None:
    """ValueError naming the field for a bad :func:`alpha_order` setting."""
    for name, val in (
        ("gamma", gamma),
        ("confidence_z", confidence_z),
        ("max_first_order_variance", max_first_order_variance),
    ):
        if val is None or isinstance(val, jax.core.Tracer):
            continue  # a traced setting is checked by its caller
        if not (float(val) >= 0 and float(val) < float("inf")):
            raise ValueError(f"{name} must be a finite number >= 0, got {val!r}")
    if cross_fit and (
        not isinstance(num_samples, int) or num_samples % 4 or num_samples < 8
    ):
        raise ValueError(
            f"num_samples must be a multiple of 4 and >= 8 with cross_fit, "
            f"got {num_samples!r}"
        )


def _cross_fitted(first, zeroth, settings):
    """Each half of the pairs mixed with the alpha of the OTHER half; the two
    mixes and alphas averaged (see :func:`alpha_order`'s ``cross_fit``)."""
    h = first.shape[0] // 2
    halves = [
        (_pair_stats(first[s]), _pair_stats(zeroth[s]))
        for s in (slice(0, h), slice(h, None))
    ]
    mixes, alphas = [], []
    for (own_f, own_z), (other_f, other_z) in zip(halves, halves[::-1], strict=True):
        a, _, _ = _alpha(*other_f, *other_z, *settings)
        ok_own = jnp.all(jnp.isfinite(own_f[0]))
        a = jnp.where(ok_own, a, 0.0)
        mixes.append(a * jnp.where(ok_own, own_f[0], 0.0) + (1.0 - a) * own_z[0])
        alphas.append(a)
    return 0.5 * (mixes[0] + mixes[1]), 0.5 * (alphas[0] + alphas[1])


ESTIMATORS = (
    "first_order",
    "smoothed_first_order",
    "zeroth_order",
    "alpha_order",
    "ranked_zeroth_order",
)
# The estimators that need the costs only (no backward pass).
COST_ONLY = ("zeroth_order", "ranked_zeroth_order")


def make(
    name: str,
    cost_fn: Callable[[Any], jax.Array],
    *,
    value_and_grad_fn: BatchValueAndGrad | None = None,
    **settings,
) -> Callable[[jax.Array, Any], Estimate]:
    """A ``(key, params) -> Estimate`` closing over a single-instance cost.

    Args:
        name: one of :data:`ESTIMATORS`.
        cost_fn: ``params -> cost ()`` for one parameter set.
        value_and_grad_fn: a batched replacement for
            ``vmapped_value_and_grad(cost_fn)`` (e.g. a fast batched rollout).
        **settings: the estimator's keyword settings (num_samples, sigma...).
    """
    if name not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {name!r}")
    if name in COST_ONLY:
        batch = vmapped_cost(cost_fn)
    else:
        batch = value_and_grad_fn or vmapped_value_and_grad(cost_fn)
    if name != "first_order":
        check_settings(settings.get("num_samples"), settings.get("sigma", 0.0))
    check_clip(settings.get("max_sample_norm"))
    fn = globals()[name]

    def estimate(key, params) -> Estimate:
        return fn(key, params, batch, **settings)

    return estimate
