"""Two optimisers in sequence: a gradient descent, then a search from its best.

The full-horizon gradient (:func:`kdiff.optim.full_horizon.full_horizon`: Adam on the
exact gradient of one rollout, eq. (8)-(14) chained over the horizon) falls
fast from the defaults and then stalls on a plateau of the hard-switched cost
(results/table2_convergence.png); the GA keeps improving but starts from the
defaults' neighbourhood. :func:`warm_start` runs the first for
``first_steps`` steps and then starts the second at the first's best
conclusions, so the gradient spends a small part of the budget where it is
strong (the descent from the start) and the population the rest::

    opt = warm_start(trajopt.full_horizon(cfg, sc), gradient_ga(cfg, sc, x0), 124)
    res = optim.run(opt, key, x0, 124 + 20)

Measured (results/table2.md, 5 seeds, the GA's budget; the tuning on random
tasks chose 124 Adam steps then 4 line-search slots at 0.25-4 mm/s on
paper, 248 steps then 4 slots both ways at 2-16 mm/s on khepera, both with
two anchors, ``fair_comparison.WarmStartSpec.two_anchors``: half the GA's
first population around the defaults; on khepera that first population is
spread 128 mm/s around its anchors, ``GradientGASpec.init_std_mm_s``): at
or below the GA's median cost on 9 of 10 Table 2 rows, 7 of them with the
whole paired 95% interval below zero (paper rows 1-3, -0.3 to -3.6 mm;
khepera rows 1-3 and 5, -1.9 to -30.7 mm), and the khepera excess at or
below the GA's on every row. Paper row 5 is a tie (+0.01 mm, interval
[-0.03, +0.05]; the GA is 0.12% above the lower bound there). With the
first population at the GA's mutation std (8 mm/s, the run before) it lost
khepera row 3 by 22 mm: the gradient ends on a plateau, passing the
obstacle 14-27 mm away where the GA's runs pass at 4-15 mm, and a GA drawn
that tightly around the plateau barely leaves it; spread 128 mm/s, its
runs pass at 1.3-5.8 mm. With one anchor (the population drawn around the
gradient's best only) it was 6 of 10 and lost khepera row 5 by 39 mm. On
development tasks (seed 4242, 6 tasks x 5 seeds, 100 Adam steps, one
anchor; mean over tasks of the median best / unoptimised cost) the plain GA
started at the gradient's best already did most of the gain: paper 0.9498,
with the line search 0.9488-0.9492, against the GA's 0.9543; khepera 0.8811
and 0.8776-0.8795 against 0.8931 (the gradient GA from the defaults, both
ways at 2-16 mm/s: 0.8588, carried by one task).

Both phases are one :class:`kdiff.optim.Optimizer` (init / step / best):
step ``i < first_steps`` is the first's step ``i``; step ``first_steps``
calls ``then.init`` at the first's best (with ``fold_in(key, 1)``) and takes
the second's first step; later steps are the second's. The state holds both
states (the second's is zeros until it starts), so :func:`kdiff.optim.run`
checkpoints and resumes it bit for bit. ``best`` traces (it selects with
``jnp.where``), so a warm start can itself be the first phase of another:
``warm_start(warm_start(a, b, n), c, n + m)`` runs ``a`` for ``n`` steps,
``b`` for ``m``, then ``c`` from the best so far.

Budget: the sum, exactly. ``robot_steps`` is the first phase's total plus the
second's own count (its initial population included, e.g. the GA's ``P``
rollouts), so a GA started this way after ``k (P - E)`` first steps of one
rollout each spends exactly the GA's robot-steps in ``k`` fewer generations.
``best_cost`` is the lower of the two phases' (the GA's first population
holds its seed, row 0, so the second never ends above the first).

When the three callables (``first.step``, ``then.init``, ``then.step``) are
:class:`jax.tree_util.Partial` of cached kernels and ``first.best`` is a
module-level function (as for :func:`kdiff.optim.full_horizon.full_horizon` and
:func:`kdiff.optim.gradient_ga.gradient_ga`), the step is one too, and every
problem of the same shapes shares one compilation.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from kdiff.optim.base import Optimizer, StepInfo


class WarmStartState(NamedTuple):
    """Both phases' states and the step count."""

    first: Any  # the first optimiser's state
    then: Any  # the second's: zeros until step ``first_steps`` starts it
    taken: jax.Array  # shape=(), int32: steps taken
    first_best_cost: jax.Array  # shape=(): the first phase's best so far
    first_robot_steps: jax.Array  # shape=(), float: the first phase's total


def warm_start(
    first: Optimizer, then: Optimizer, first_steps: int, name: str | None = None
) -> Optimizer:
    """``first`` for ``first_steps`` steps, then ``then`` from its best.

    Args:
        first: the optimiser of the first phase (e.g. the full-horizon
            gradient).
        then: the optimiser started at the first's best conclusions (e.g.
            the GA or the gradient GA); its ``init`` must accept them (same
            structure as the run's ``x0``).
        first_steps: steps of the first phase, an int >= 1; run the result
            for more steps than this to reach the second phase.
        name: the optimiser's name (default ``"<first>+<then>"``).

    Raises:
        ValueError: ``first_steps`` not an int >= 1.
    """
    if (
        isinstance(first_steps, bool)
        or not isinstance(first_steps, int)
        or first_steps < 1
    ):
        raise ValueError(f"first_steps must be an int >= 1, got {first_steps!r}")
    kernel = _kernel(first_steps, first.best)
    parts = (first.step, then.init, then.step)
    if all(isinstance(p, jax.tree_util.Partial) for p in parts):
        step = jax.tree_util.Partial(kernel, *parts)
    else:
        step = functools.partial(kernel, *parts)

    def init(key: jax.Array, x0) -> WarmStartState:
        key_first, key_then = jax.random.split(key)
        state = first.init(key_first, x0)
        shapes = jax.eval_shape(then.init, key_then, x0)
        placeholder = jax.tree_util.tree_map(
            lambda s: jnp.zeros(s.shape, s.dtype), shapes
        )
        inf = jnp.asarray(jnp.inf, jnp.result_type(float))
        zero = jnp.zeros((), jnp.result_type(float))
        return WarmStartState(state, placeholder, jnp.int32(0), inf, zero)

    def best(state: WarmStartState):
        # Traceable (a jnp.where, not a Python branch), so a warm start can
        # be the first phase of another.
        x_first, c_first = first.best(state.first)
        x_then, c_then = then.best(state.then)
        # Until the second has stepped, its state is the zeros placeholder.
        use_then = (state.taken > first_steps) & (c_then <= c_first)
        x = jax.tree_util.tree_map(
            lambda a, b: jnp.where(use_then, a, b), x_then, x_first
        )
        return x, jnp.where(use_then, c_then, c_first)

    return Optimizer(
        init=init,
        step=step,
        best=best,
        name=name or f"{first.name}+{then.name}",
        settings={
            "first": {"name": first.name, **first.settings},
            "then": {"name": then.name, **then.settings},
            "first_steps": first_steps,
        },
    )


def _info(cost, best_cost, robot_steps, nan_gradient) -> StepInfo:
    """A StepInfo with the same dtypes from either phase (lax.cond's branches)."""
    real = jnp.result_type(float)
    return StepInfo(
        jnp.asarray(cost, real),
        jnp.asarray(best_cost, real),
        jnp.asarray(robot_steps, real),
        jnp.asarray(nan_gradient, bool),
    )


@functools.cache
def _kernel(first_steps: int, first_best):
    """The step of :func:`warm_start` (cached, so the compilation is shared)."""

    def step(first_step, then_init, then_step, key, state: WarmStartState):
        def run_first():
            a, info = first_step(key, state.first)
            new = state._replace(
                first=a,
                taken=state.taken + 1,
                first_best_cost=jnp.asarray(info.best_cost, jnp.result_type(float)),
                first_robot_steps=jnp.asarray(info.robot_steps, jnp.result_type(float)),
            )
            return new, _info(*info)

        def run_then():
            b = jax.lax.cond(
                state.taken == first_steps,
                lambda: then_init(
                    jax.random.fold_in(key, 1), first_best(state.first)[0]
                ),
                lambda: state.then,
            )
            b, info = then_step(key, b)
            new = state._replace(then=b, taken=state.taken + 1)
            return new, _info(
                info.cost,
                jnp.minimum(info.best_cost, state.first_best_cost),
                state.first_robot_steps + info.robot_steps,
                info.nan_gradient,
            )

        return jax.lax.cond(state.taken < first_steps, run_first, run_then)

    return step
