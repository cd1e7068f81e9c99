"""Polynomial sin, cos and atan2 that XLA:CPU vectorises (an opt-in speed-up).

XLA:CPU lowers ``jnp.sin``, ``jnp.cos`` and ``jnp.arctan2`` to scalar libm
calls: measured here 7 ns (sin, cos) and 20 ns (atan2) an element against
0.7 ns for ``exp``, and a fused loop that contains one is not vectorised at
all. The functions below are the Cephes single-precision algorithms (Moshier,
*Methods and Programs for Mathematical Functions*, 1989) written as ``jnp``
arithmetic, so they fuse and vectorise with the rest of a rollout step. They
serve :func:`kdiff.sim.kernel.rollout`'s ``approx_math`` option: the heading's
cos/sin in the kinematics, eq. (12)-(14), and the goal controller's heading
error, eq. (8).

Accuracy (float32 arithmetic, measured in tests/sim/test_fastmath.py against
float64 NumPy): sin/cos within :data:`SINCOS_MAX_ABS_ERROR` absolute for
``|x| <= 1024`` rad (the heading range of :mod:`kdiff.validate`); atan2
within :data:`ATAN2_MAX_ABS_ERROR` absolute (a few ulps of pi) for finite
inputs. Signs of zero follow IEEE: ``atan2(+-0, -0) = +-pi``,
``atan2(+-0, +0) = +-0``. Infinite inputs are not supported (no rollout
produces them). Gradients are those of the polynomials (smooth, NaN-free,
within about 1e-6 of the exact derivatives); the range reduction's ``floor``
has zero derivative, as it should.

In float64 the same polynomials are used, so the error stays at float32's
level: the option is a float32 speed-up, not a float64 one.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

# Bounds the tests check (and the error the module docstring promises).
SINCOS_MAX_ABS_ERROR = 2.5e-7
ATAN2_MAX_ABS_ERROR = 5e-7

# pi/4 split in three parts exact in float32 (Cephes DP1..DP3), so that
# x - j pi/4 loses no bits for |x| up to a few thousand.
_PIO4_PARTS = (0.78515625, 2.4187564849853515625e-4, 3.77489497744594108e-8)
_FOUR_OVER_PI = 1.27323954473516268615
_TAN_PI_8 = 0.414213562373095048802
_PI = 3.14159265358979323846
_PI_2 = 1.57079632679489661923
_PI_4 = 0.785398163397448309616


def sincos(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(sin(x), cos(x))`` by octant reduction and two minimax polynomials.

    Args:
        x: angles in radians, ``|x| <= 1024`` for the stated accuracy.

    Returns:
        ``(sin, cos)``, each shaped like ``x``.
    """
    j = jnp.floor(x * _FOUR_OVER_PI)
    j = j + jnp.mod(j, 2.0)  # the even octant: y lands in [-pi/4, pi/4]
    j = jax.lax.stop_gradient(j)
    y = x
    for part in _PIO4_PARTS:
        y = y - j * part
    z = y * y
    sin_y = ((-1.9515295891e-4 * z + 8.3321608736e-3) * z - 1.6666654611e-1) * z
    sin_y = sin_y * y + y
    cos_y = (2.443315711809948e-5 * z - 1.388731625493765e-3) * z
    cos_y = (cos_y + 4.166664568298827e-2) * z * z - 0.5 * z + 1.0
    quadrant = jnp.mod(0.5 * j, 4.0)  # 0, 1, 2, 3: which quarter turn
    swap = (quadrant == 1.0) | (quadrant == 3.0)
    s = jnp.where(swap, cos_y, sin_y)
    c = jnp.where(swap, sin_y, cos_y)
    s = jnp.where(quadrant >= 2.0, -s, s)
    c = jnp.where((quadrant == 1.0) | (quadrant == 2.0), -c, c)
    return s, c


def sin(x: jax.Array) -> jax.Array:
    """:func:`sincos`'s sine."""
    return sincos(x)[0]


def cos(x: jax.Array) -> jax.Array:
    """:func:`sincos`'s cosine."""
    return sincos(x)[1]


def atan2(y: jax.Array, x: jax.Array) -> jax.Array:
    """``atan2(y, x)`` in ``[-pi, pi]`` from one polynomial on ``[0, tan(pi/8)]``.

    The ratio of the smaller to the larger magnitude is in ``[0, 1]``; above
    ``tan(pi/8)`` it is mapped by ``(t - 1) / (t + 1)`` (and ``pi/4`` added),
    then the octant and quadrant are restored from the signs and the swap.
    NaN-free gradients: the divisions never see a zero denominator.
    """
    ax, ay = jnp.abs(x), jnp.abs(y)
    hi, lo = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    t = lo / jnp.where(hi == 0, 1.0, hi)
    upper = t > _TAN_PI_8
    u = jnp.where(upper, (t - 1.0) / (t + 1.0), t)
    z = u * u
    p = (8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1
    p = ((p * z - 3.33329491539e-1) * z) * u + u
    a = jnp.where(upper, p + _PI_4, p)
    a = jnp.where(ay > ax, _PI_2 - a, a)
    a = jnp.where(jnp.signbit(x), _PI - a, a)
    return jnp.where(jnp.signbit(y), -a, a)
