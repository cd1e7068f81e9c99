"""The estimators against closed forms: a step and a kink smoothed by a Gaussian.

With ``w ~ N(0, 1)`` and ``a = |x| / sigma``:
- step ``H(x)``: ``F'(x) = phi(x / sigma) / sigma``; its exact gradient is 0
  almost surely; the antithetic ZoBG pair has second moment
  ``E[w^2 1{|w| > a}] / (4 sigma^2) = (a phi(a) + 1 - Phi(a)) / (2 sigma^2)``.
- kink ``|x|``: ``F'(x) = erf(x / (sigma sqrt 2))``; the pair-averaged FoBG is
  ``sign(x)`` when ``|w| < a`` and 0 otherwise, so its second moment is
  ``P(|w| < a) = erf(a / sqrt 2)``.
Each check runs R independent estimates (vmapped over keys) in float64 and
compares means within 4 standard errors and variances within their sampling
error.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.scipy.special import erf
from jax.scipy.stats import norm

from kdiff.optim import estimators as est

pytestmark = pytest.mark.usefixtures("x64_module")

R = 3000  # independent estimates per check
X = 0.3
SIGMA = 0.5


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["x", "unused"], meta_fields=[]
)
@dataclasses.dataclass(frozen=True)
class Pair:
    """A Conclusions-like pytree: one adapted field, one None."""

    x: jax.Array
    unused: jax.Array | None = None


def step(p: Pair) -> jax.Array:
    return jnp.where(p.x[0] > 0, 1.0, 0.0) + 0.0 * p.x[0]


def kink(p: Pair) -> jax.Array:
    return jnp.abs(p.x[0])


def step_slope(x, s):
    return norm.pdf(x / s) / s


def kink_slope(x, s):
    return erf(x / (s * math.sqrt(2.0)))


def params(x=X):
    return Pair(x=jnp.array([x], jnp.float64))


@functools.cache
def _repeated(name, fn, num_samples, sigma, x, settings):
    settings = dict(settings)
    if name != "first_order":
        settings = dict(num_samples=num_samples, sigma=sigma, **settings)
    estimate = est.make(name, fn, **settings)
    keys = jax.random.split(jax.random.key(7), R)
    out = jax.jit(jax.vmap(estimate, in_axes=(0, None)))(keys, params(x))
    return np.asarray(out.grad.x[:, 0]), out.diagnostics


def repeated(name, fn, num_samples, sigma=SIGMA, x=X, **settings):
    """R estimates' gradient (R,) and diagnostics, one vmapped call (cached)."""
    return _repeated(name, fn, num_samples, sigma, x, tuple(sorted(settings.items())))


def assert_unbiased(g, truth):
    se = g.std(ddof=1) / math.sqrt(len(g))
    assert abs(g.mean() - float(truth)) <= 4 * se + 1e-12, (g.mean(), truth, se)


def test_zeroth_order_is_unbiased_on_a_step():
    g, _ = repeated("zeroth_order", step, 8)
    assert_unbiased(g, step_slope(X, SIGMA))


def test_first_order_of_a_step_is_zero_so_biased():
    g, diag = repeated("smoothed_first_order", step, 64)
    truth = float(step_slope(X, SIGMA))
    assert np.all(g == 0.0)
    assert np.all(np.asarray(diag.first_order_variance) == 0.0)
    # The bias is the whole slope: far outside the ZoBG's error at equal N.
    gz, _ = repeated("zeroth_order", step, 64)
    assert truth > 20 * gz.std(ddof=1) / math.sqrt(R)


def test_zeroth_order_variance_on_a_step_matches_the_closed_form():
    a = X / SIGMA
    second = (a * norm.pdf(a) + 1.0 - norm.cdf(a)) / (2 * SIGMA**2)
    pair_var = float(second - step_slope(X, SIGMA) ** 2)
    for n in (4, 16):
        g, diag = repeated("zeroth_order", step, n)
        expected = pair_var / (n // 2)
        # Sampling error of a variance from R draws (heavy tails: 15%).
        assert g.var(ddof=1) == pytest.approx(expected, rel=0.15)
        assert np.mean(diag.zeroth_order_variance) == pytest.approx(expected, rel=0.1)


def test_zeroth_order_variance_falls_as_one_over_n():
    v4 = repeated("zeroth_order", kink, 4)[0].var(ddof=1)
    v32 = repeated("zeroth_order", kink, 32)[0].var(ddof=1)
    assert v4 / v32 == pytest.approx(8.0, rel=0.15)


@pytest.mark.parametrize(
    "name", ["smoothed_first_order", "zeroth_order", "alpha_order"]
)
def test_every_smoothed_estimator_is_unbiased_on_a_kink(name):
    g, _ = repeated(name, kink, 8)
    assert_unbiased(g, kink_slope(X, SIGMA))


def test_first_order_variance_on_a_kink_matches_the_closed_form():
    e = float(erf(X / SIGMA / math.sqrt(2.0)))
    g, diag = repeated("smoothed_first_order", kink, 8)
    expected = (e - e * e) / 4
    assert g.var(ddof=1) == pytest.approx(expected, rel=0.1)
    assert np.mean(diag.first_order_variance) == pytest.approx(expected, rel=0.1)


def test_plug_in_alpha_is_biased_at_few_pairs_and_cross_fitting_removes_it():
    truth = float(kink_slope(X, SIGMA))
    plug_in, _ = repeated("alpha_order", kink, 8, cross_fit=False)
    se = plug_in.std(ddof=1) / math.sqrt(R)
    assert abs(plug_in.mean() - truth) > 6 * se
    assert_unbiased(repeated("alpha_order", kink, 8)[0], truth)


def test_alpha_order_mixes_with_the_inverse_variance_weight():
    _, diag = repeated("alpha_order", kink, 8, cross_fit=False)
    vf, vz = (
        np.asarray(diag.first_order_variance),
        np.asarray(diag.zeroth_order_variance),
    )
    np.testing.assert_allclose(diag.alpha, vz / (vf + vz), rtol=1e-12)
    assert 0.0 < float(np.mean(diag.alpha)) < 1.0


def test_inverse_variance_alpha_trusts_the_step_s_zero_gradient():
    g, diag = repeated("alpha_order", step, 8, cross_fit=False)
    seen = np.asarray(diag.zeroth_order_variance) > 0  # a pair straddled the step
    assert seen.mean() > 0.5
    assert np.all(np.asarray(diag.alpha)[seen] == 1.0)
    assert np.all(g == 0.0)


def test_bias_constrained_alpha_order_is_unbiased_on_a_step_at_gamma_zero():
    g, diag = repeated("alpha_order", step, 8, gamma=0.0)
    assert np.all(np.asarray(diag.alpha) == 0.0)
    assert_unbiased(g, step_slope(X, SIGMA))


@pytest.mark.parametrize("fn", [step, kink])
def test_bias_constrained_alpha_keeps_its_deviation_within_gamma(fn):
    gamma, z = 0.3, 1.0
    g, diag = repeated(
        "alpha_order", fn, 8, gamma=gamma, confidence_z=z, cross_fit=False
    )
    alpha, gap = np.asarray(diag.alpha), np.asarray(diag.gap)
    room = np.maximum(gamma - z * np.sqrt(np.asarray(diag.zeroth_order_variance)), 0)
    assert np.all(alpha * gap <= room + 1e-12)
    assert np.all((alpha >= 0) & (alpha <= 1))


def stiff(p: Pair) -> jax.Array:
    return 1e3 * p.x[0] ** 3  # its exact gradients vary by ~1e3 over sigma


def test_alpha_falls_back_to_zeroth_order_when_first_order_variance_explodes():
    g, diag = repeated("alpha_order", stiff, 8, max_first_order_variance=1e-6)
    assert np.all(np.asarray(diag.first_order_variance) > 1e-6)
    assert np.all(np.asarray(diag.alpha) == 0.0)
    gz, _ = repeated("zeroth_order", stiff, 8)
    np.testing.assert_allclose(g, gz, rtol=1e-9)


def test_alpha_falls_back_to_zeroth_order_on_a_non_finite_gradient(key):
    def nan_grad(p):
        return jnp.abs(p.x[0]) + jnp.sqrt(0.0 * p.x[0])

    out = est.make("alpha_order", nan_grad, num_samples=8, sigma=SIGMA)(key, params())
    assert float(out.diagnostics.alpha) == 0.0
    assert np.isfinite(float(out.grad.x[0]))


def test_first_order_is_the_exact_gradient_of_one_rollout(key):
    def smooth(p):
        return jnp.sum(jnp.sin(p.x) * p.x**2)

    p = Pair(x=jnp.array([0.4, -1.3]))
    out = est.make("first_order", smooth)(key, p)
    np.testing.assert_array_equal(out.grad.x, jax.grad(smooth)(p).x)
    assert out.grad.unused is None
    assert float(out.cost) == float(smooth(p))
    assert int(out.diagnostics.num_rollouts) == 1


def test_estimates_feed_an_optax_transformation(key):
    p = Pair(x=jnp.array([2.0]))
    opt = optax.adam(0.1)
    state = opt.init(p)
    estimate = jax.jit(est.make("alpha_order", kink, num_samples=8, sigma=0.2))
    for i in range(60):
        out = estimate(jax.random.fold_in(key, i), p)
        updates, state = opt.update(out.grad, state, p)
        p = optax.apply_updates(p, updates)
    assert abs(float(p.x[0])) < 0.5
    assert int(out.diagnostics.num_rollouts) == 8


def test_best_point_is_the_cheapest_evaluated_sample(key):
    out = est.make("zeroth_order", kink, num_samples=6, sigma=1.0)(key, params())
    assert float(out.best_cost) == float(np.min(out.costs))
    assert float(kink(out.best_params)) == float(out.best_cost)


@pytest.mark.parametrize(
    "settings, field",
    [
        ({"num_samples": 3, "sigma": 1.0}, "num_samples"),
        ({"num_samples": 0, "sigma": 1.0}, "num_samples"),
        ({"num_samples": 4, "sigma": 0.0}, "sigma"),
        ({"num_samples": 4, "sigma": float("nan")}, "sigma"),
    ],
)
def test_bad_settings_raise_a_value_error_naming_the_field(settings, field):
    with pytest.raises(ValueError, match=field):
        est.make("zeroth_order", kink, **settings)


def test_unknown_estimator_and_bad_gamma_raise(key):
    with pytest.raises(ValueError, match="estimator"):
        est.make("second_order", kink)
    with pytest.raises(ValueError, match="gamma"):
        est.alpha_order(
            key,
            params(),
            est.vmapped_value_and_grad(kink),
            num_samples=8,
            sigma=1.0,
            gamma=-1.0,
        )
    with pytest.raises(ValueError, match="multiple of 4"):
        est.make("alpha_order", kink, num_samples=6, sigma=1.0)(key, params())


@pytest.mark.slow
def test_estimator_probe_writes_the_cosine_table_at_toy_size(tmp_path):
    from experiments import estimator_probe

    estimator_probe.main(["--quick", "--presets", "paper", "--out", str(tmp_path)])
    text = (tmp_path / "estimator_probe.md").read_text()
    assert "| paper | 5 | smoothed_first_order |" in text
    assert "Table 2's fair comparison" in text  # the budget runs are opt-in
    rows = (tmp_path / "estimator_probe_cosine.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 * 5  # header, 3 gates x 5 estimators


def test_centered_ranks_span_minus_a_half_to_a_half():
    ranks = est.centered_ranks(jnp.array([3.0, 1.0, 2.0, jnp.inf]))
    np.testing.assert_allclose(np.asarray(ranks), [1 / 6, -0.5, -1 / 6, 0.5])


def smooth3(p: Pair) -> jax.Array:
    return jnp.sum(jnp.sin(p.x) + 0.1 * p.x**2)


def test_ranked_zeroth_order_ignores_an_increasing_transform_of_the_cost(key):
    p = Pair(x=jnp.array([0.4, -1.3, 2.0]))
    kw = dict(num_samples=16, sigma=0.3)
    plain = est.make("ranked_zeroth_order", smooth3, **kw)(key, p)
    squashed = est.make(
        "ranked_zeroth_order", lambda q: jnp.exp(3.0 * smooth3(q)) + 1000.0, **kw
    )(key, p)
    np.testing.assert_array_equal(plain.grad.x, squashed.grad.x)
    # The raw ZoBG moves with the transform; the ranked one did not.
    raw = est.make("zeroth_order", smooth3, **kw)(key, p)
    assert not np.allclose(raw.grad.x, plain.grad.x)
    # The costs reported are the real ones, not the ranks.
    assert float(plain.cost) == pytest.approx(float(jnp.mean(plain.costs)))
    assert float(plain.best_cost) == float(smooth3(plain.best_params))


def test_ranked_zeroth_order_on_a_linear_cost_is_parallel_to_the_gradient():
    c = jnp.array([1.0, -2.0, 0.5])

    def linear(p: Pair) -> jax.Array:
        return jnp.dot(c, p.x)

    estimate = est.make("ranked_zeroth_order", linear, num_samples=8, sigma=0.5)
    keys = jax.random.split(jax.random.key(3), R)
    x = Pair(x=jnp.zeros(3, jnp.float64))
    g = np.asarray(jax.jit(jax.vmap(estimate, in_axes=(0, None)))(keys, x).grad.x)
    mean = g.mean(axis=0)
    cosine = mean @ np.asarray(c) / (np.linalg.norm(mean) * np.linalg.norm(c))
    assert cosine > 0.995, cosine


def test_ranked_zeroth_order_ranks_a_nan_cost_last(key):
    def nan_above(p: Pair) -> jax.Array:
        return jnp.where(p.x[0] > 0.5, jnp.nan, kink(p))

    out = est.make("ranked_zeroth_order", nan_above, num_samples=8, sigma=1.0)(
        key, params()
    )
    assert np.isnan(np.asarray(out.costs)).any()
    assert np.all(np.isfinite(np.asarray(out.grad.x)))
    assert float(out.best_cost) == float(np.nanmin(np.asarray(out.costs)))


@pytest.mark.parametrize("name", est.ESTIMATORS)
def test_batch_points_are_the_estimators_batch_and_replay_gives_its_estimate(name, key):
    """An estimate from results computed elsewhere (batch_points, evaluated,
    then replay) is the estimate itself, bit for bit."""
    settings = {} if name == "first_order" else {"num_samples": 8, "sigma": 0.3}
    p = Pair(x=jnp.array([0.4, -1.3]))

    def cost(q):
        return jnp.sum(jnp.sin(q.x) * q.x**2) + jnp.abs(q.x[0])

    seen = []
    if name in est.COST_ONLY:
        batch = jax.vmap(cost)
        fn = functools.partial(
            getattr(est, name), cost_fn=lambda b: batch(seen.append(b) or b)
        )
    else:
        batch = est.vmapped_value_and_grad(cost)
        fn = functools.partial(
            getattr(est, name), value_and_grad_fn=lambda b: batch(seen.append(b) or b)
        )
    direct = fn(key, p, **settings)
    points = est.batch_points(name, key, p, **settings)
    np.testing.assert_array_equal(points.x, seen[0].x)
    kwarg = "cost_fn" if name in est.COST_ONLY else "value_and_grad_fn"
    replayed = getattr(est, name)(
        key, p, **{kwarg: est.replay(batch(points))}, **settings
    )
    for a, b in zip(jax.tree.leaves(direct), jax.tree.leaves(replayed), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
