"""Options for the rollout's backward pass: truncated windows, temporal decay.

Over hundreds of steps the closed loop's Jacobians multiply, and the exact
gradient of an episode cost has a heavy tail: a few rollouts carry norms far
above the median (results/gradient_horizon.md). :class:`GradientOptions`
changes only the backward signal through the rollout's *pose* (the state
that drives the dynamics); every forward value is the same bit for bit:

- ``window`` (truncated backpropagation): at the poses ``k = W, 2W, ...``
  (``0 < k < max_steps``) the pose is ``stop_gradient``-ed, so a cost term of
  step ``k`` is differentiated back to the start of its window only;
- ``decay`` (temporal gradient decay, as DiffPhysDrone: Zhang et al., Nature
  Machine Intelligence 2025): the tangent of every pose after the start,
  ``k = 1 .. max_steps``, is multiplied by ``gamma``, so the influence of
  the conclusions' use at step ``j`` on a term read at pose ``k`` (a path
  increment: at the pose it starts from) is weighted ``gamma^(k - j)``. A
  ``custom_jvp`` identity scales the tangent (forward and reverse mode):
  ``gamma x + (1 - gamma) stop_gradient(x)`` is not ``x`` bit for bit in
  float32 (4% of uniform values in +-500 mm differ, gamma 0.9).

The accumulated path length and clearance are sums and minima of per-step
terms: their cotangent reaches each step unscaled. The clock is the robot's
own step count: once an episode is over its frozen pose is neither cut nor
decayed, so a terminal term's gradient does not depend on how long the robot
waited. Both the reference rollout and the fast kernel implement the options
(tests/sim/test_backprop.py); a window at least ``max_steps`` and a decay of 1
give the plain gradient.
"""

from __future__ import annotations

import dataclasses
import numbers

import jax
import jax.numpy as jnp
import numpy as np

from kdiff import validate


@dataclasses.dataclass(frozen=True)
class GradientOptions:
    """How the backward signal crosses the rollout's steps (module docstring).

    Attributes:
        window: truncated-backpropagation window W in steps, an int >= 1, or
            None (no truncation).
        decay: per-step gradient decay gamma in (0, 1], or None (no decay).

    Concrete values are checked when the options are built (ValueError
    naming the field and the value); traced values (a sweep of gamma inside
    one jitted program) are taken as they are.
    """

    window: int | None = None
    decay: float | None = None

    def __post_init__(self):
        if _concrete(self.window):
            validate.integer("GradientOptions.window", self.window, 1)
        if _concrete(self.decay):
            validate.number(
                "GradientOptions.decay", self.decay, 0.0, 1.0, low_open=True
            )

    @property
    def off(self) -> bool:
        return self.window is None and self.decay is None


def _concrete(value) -> bool:
    return value is not None and not isinstance(value, jax.core.Tracer)


# Registered by hand, not with register_dataclass: a rebuild (jit, vmap,
# cotangents) must not re-run the checks on tracers or zeros.
def _unflatten(present, children):
    obj = object.__new__(GradientOptions)
    values = iter(children)
    for name, here in zip(("window", "decay"), present, strict=True):
        object.__setattr__(obj, name, next(values) if here else None)
    return obj


def _flatten(opts):
    values = (opts.window, opts.decay)
    present = tuple(v is not None for v in values)
    return tuple(v for v in values if v is not None), present


jax.tree_util.register_pytree_node(GradientOptions, _flatten, _unflatten)


def check(options) -> GradientOptions | None:
    """``options`` if None or a :class:`GradientOptions`, else ValueError."""
    if options is None or isinstance(options, GradientOptions):
        return options
    if isinstance(options, numbers.Number | str | np.ndarray):
        raise ValueError(
            f"gradient must be a kdiff.sim.GradientOptions or None, got {options!r}"
        )
    raise ValueError(
        "gradient must be a kdiff.sim.GradientOptions or None, got "
        f"{type(options).__name__}"
    )


@jax.custom_jvp
def _scaled(x, scale):
    """``x``, with its tangent multiplied by ``scale``."""
    del scale
    return x


@_scaled.defjvp
def _scaled_jvp(primals, tangents):
    x, scale = primals
    return x, scale * tangents[0]


def through_step(tree, steps, done, options: GradientOptions | None, final=False):
    """The pose ``tree`` as step ``steps`` sees it: the same values, with its
    tangent cut at a window boundary and scaled by the decay.

    ``steps`` (int32) and ``done`` (bool) have the shape of every leaf (one
    robot: (), a batch: (B,)): the moves made so far and whether the episode
    was over before this pose. ``final``: the last pose, after the scan (it
    is decayed, never cut: a window ends there anyway).
    """
    if options is None or options.off:
        return tree
    live = ~done
    if options.window is not None and not final:
        cut = live & (steps > 0) & (steps % options.window == 0)
        tree = jax.tree_util.tree_map(
            lambda x: jnp.where(cut, jax.lax.stop_gradient(x), x), tree
        )
    if options.decay is not None:
        moved = live & (steps > 0)
        tree = jax.tree_util.tree_map(
            lambda x: _scaled(x, jnp.where(moved, options.decay, 1.0).astype(x.dtype)),
            tree,
        )
    return tree
