"""Per-sample gradient-norm clipping in the batched gradient estimators."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from kdiff.optim import estimators
from kdiff.optim.distribution import random_tasks
from kdiff.optim.distribution_adam import distribution_adam


def cost(params):
    """A cost whose gradient is 2 x * exp(|x|^2 / 50): large far from 0."""
    sq = jnp.sum(params["x"] ** 2)
    return 25.0 * jnp.exp(sq / 50.0)


def test_rows_within_the_norm_are_kept_bit_for_bit_and_the_others_scaled_to_it():
    g = jnp.array([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0], [-30.0, 40.0]], jnp.float32)
    out = estimators.clip_per_sample(g, 1.0)
    np.testing.assert_array_equal(np.asarray(out[1:3]), np.asarray(g[1:3]))
    np.testing.assert_allclose(np.asarray(out[0]), [0.6, 0.8], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(out[3]), [-0.6, 0.8], rtol=1e-6)
    assert estimators.clip_per_sample(g, None) is g


def test_a_norm_beyond_float32s_square_root_is_clipped_without_overflow():
    g = jnp.array([[3e30, 4e30]], jnp.float32)
    np.testing.assert_allclose(estimators.sample_norms(g), [5e30], rtol=1e-6)
    np.testing.assert_allclose(estimators.clip_per_sample(g, 2.0), [[1.2, 1.6]])


@pytest.mark.parametrize("name", ["smoothed_first_order", "alpha_order"])
def test_the_estimate_averages_the_clipped_per_sample_gradients(name):
    key, params = jax.random.key(3), {"x": jnp.array([4.0, -3.0, 1.0])}
    kw = {"num_samples": 8, "sigma": 2.0}
    batch = estimators.vmapped_value_and_grad(cost)
    fn = getattr(estimators, name)
    clipped = fn(key, params, batch, max_sample_norm=5.0, **kw)
    points = estimators.batch_points(name, key, params, **kw)
    grads = jax.vmap(jax.grad(cost))(points)["x"]
    assert float(jnp.max(estimators.sample_norms(grads))) > 5.0  # some are clipped
    if name == "smoothed_first_order":
        want = jnp.mean(estimators.clip_per_sample(grads, 5.0), axis=0)
        np.testing.assert_allclose(clipped.grad["x"], want, rtol=1e-5)
    # A bound above every norm changes nothing.
    loose = fn(key, params, batch, max_sample_norm=1e9, **kw)
    plain = fn(key, params, batch, **kw)
    np.testing.assert_array_equal(np.asarray(loose.grad["x"]), plain.grad["x"])
    assert not np.allclose(clipped.grad["x"], plain.grad["x"])


def test_first_order_clips_its_one_gradient():
    params = {"x": jnp.array([4.0, -3.0, 1.0])}
    batch = estimators.vmapped_value_and_grad(cost)
    est = estimators.first_order(None, params, batch, max_sample_norm=1.0)
    np.testing.assert_allclose(float(jnp.linalg.norm(est.grad["x"])), 1.0, rtol=1e-6)


@pytest.mark.parametrize("bad", [0.0, -1.0, float("inf"), float("nan"), True, "5"])
def test_a_bad_bound_is_refused_by_name_and_value(bad):
    with pytest.raises(ValueError, match="max_sample_norm must be"):
        estimators.make(
            "smoothed_first_order", cost, num_samples=4, sigma=1.0, max_sample_norm=bad
        )
    cfg = kdiff.preset("paper", max_steps=4)
    tasks = random_tasks(jax.random.key(0), 4)
    with pytest.raises(ValueError, match="max_sample_norm must be"):
        distribution_adam(
            cfg,
            tasks,
            tasks,
            batch_size=2,
            estimator="smoothed_first_order",
            max_sample_norm=bad,
        )
