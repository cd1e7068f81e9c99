"""kdiff.sim.fastmath's polynomials against float64 NumPy, edges and gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from kdiff.sim import fastmath


def test_sincos_is_within_its_stated_error_over_the_heading_range():
    x = np.concatenate(
        [
            np.linspace(-1024.0, 1024.0, 200_001),
            np.pi / 4 * np.arange(-8, 9),  # octant edges
            [0.0, -0.0, 1e-30, -1e-30, np.pi, -np.pi],
        ]
    ).astype(np.float32)
    s, c = jax.jit(fastmath.sincos)(jnp.asarray(x))
    exact = x.astype(np.float64)
    assert (
        np.max(np.abs(np.asarray(s) - np.sin(exact))) <= fastmath.SINCOS_MAX_ABS_ERROR
    )
    assert (
        np.max(np.abs(np.asarray(c) - np.cos(exact))) <= fastmath.SINCOS_MAX_ABS_ERROR
    )


def test_atan2_is_within_its_stated_error_in_every_quadrant():
    rng = np.random.default_rng(0)
    y = rng.standard_normal(200_000) * 10.0 ** rng.integers(-6, 6, 200_000)
    x = rng.standard_normal(200_000) * 10.0 ** rng.integers(-6, 6, 200_000)
    axes = np.array([1.0, -1.0, 0.0, -0.0, 1e-30, -1e-30, 3.0, -3.0])
    y = np.concatenate([y, np.repeat(axes, axes.size)]).astype(np.float32)
    x = np.concatenate([x, np.tile(axes, axes.size)]).astype(np.float32)
    got = np.asarray(jax.jit(fastmath.atan2)(jnp.asarray(y), jnp.asarray(x)))
    exact = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    assert np.max(np.abs(got - exact)) <= fastmath.ATAN2_MAX_ABS_ERROR


@pytest.mark.parametrize(
    "y,x,expected",
    [(0.0, -0.0, np.pi), (-0.0, -0.0, -np.pi), (0.0, 0.0, 0.0), (-0.0, 1.0, -0.0)],
)
def test_atan2_keeps_the_signs_of_zero(y, x, expected):
    got = np.asarray(fastmath.atan2(jnp.float32(y), jnp.float32(x)))
    assert got == np.float32(expected)
    assert np.signbit(got) == np.signbit(expected)


def test_gradients_are_finite_and_close_to_the_exact_ones(x64):
    x = jnp.linspace(-20.0, 20.0, 401)
    ds = jax.vmap(jax.grad(fastmath.sin))(x)
    dc = jax.vmap(jax.grad(fastmath.cos))(x)
    np.testing.assert_allclose(ds, np.cos(x), atol=2e-6)
    np.testing.assert_allclose(dc, -np.sin(x), atol=2e-6)
    y = jnp.concatenate([jnp.sin(x), jnp.zeros(1)])
    xx = jnp.concatenate([jnp.cos(x) * 2.0, jnp.zeros(1)])
    gy, gx = jax.vmap(jax.grad(fastmath.atan2, argnums=(0, 1)))(y, xx)
    assert np.all(np.isfinite(gy)) and np.all(np.isfinite(gx))
    r2 = y[:-1] ** 2 + xx[:-1] ** 2
    np.testing.assert_allclose(gy[:-1], xx[:-1] / r2, atol=2e-6)
    np.testing.assert_allclose(gx[:-1], -y[:-1] / r2, atol=2e-6)
