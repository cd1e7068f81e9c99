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

Both phases are one :class:`kdiff.optim.Optimizer` (init / step / best):
step ``i < first_steps`` is the first's step ``i``; step ``first_steps``
calls ``then.init`` at the first's best (with ``fold_in(key, 1)``) and takes
the second's first step; later steps are the second's. The state holds both
states (the second's is zeros until it starts), so :func:`kdiff.optim.run`
checkpoints and resumes it bit for bit. ``best`` traces (it selects with
``jnp.where``), so warm starts nest: ``warm_start(warm_start(a, b, n), c, n + m)``.

Budget: the sum, exactly. ``robot_steps`` is the first phase's total plus the
second's own count (its initial population included, e.g. the GA's ``P``
rollouts), so a GA started this way after ``k (P - E)`` first steps of one
rollout each spends exactly the GA's robot-steps in ``k`` fewer generations.
``best_cost`` is the lower of the two phases' (the GA's first population
holds its seed, row 0, so the second never ends above the first).

When ``first.step``, ``then.init`` and ``then.step`` are
:class:`jax.tree_util.Partial` of cached kernels and ``first.best`` is a
module-level function (as for :func:`kdiff.optim.full_horizon.full_horizon` and
:func:`kdiff.optim.gradient_ga.gradient_ga`), the step is one too, and every
problem of the same shapes shares one compilation. Table 2 results and the
variants tried: docs/performance_modules.md.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from kdiff.optim.base import Optimizer, StepInfo, describe


class WarmStartState(NamedTuple):
    """Both phases' states and the step count."""

    first: Any  # the first optimiser's state
    then: Any  # the second's: zeros until step ``first_steps`` starts it
    taken: jax.Array  # shape=(), int32: steps taken
    first_best_cost: jax.Array  # shape=(): the first phase's best so far
    first_robot_steps: jax.Array  # shape=(), float: the first phase's total
    first_gradient_robot_steps: jax.Array  # shape=(), float: of those, graded
    first_uncounted_robot_steps: jax.Array  # shape=(), float: and uncounted


def warm_start(
    first: Optimizer,
    then: Optimizer,
    first_steps: int,
    name: str | None = None,
    handover: Callable[[Any], Any] | None = None,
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
        handover: a module-level function of the first's state whose result
            ``then.init`` also takes (``then.init(key, best, handover(first
            state))``): what the first phase learnt beyond its best, e.g.
            :func:`kdiff.optim.full_horizon.recent_direction` for CMA-ES's
            shaped covariance. None: ``then.init(key, best)``.

    Raises:
        ValueError: ``first_steps`` not an int >= 1.
    """
    if (
        isinstance(first_steps, bool)
        or not isinstance(first_steps, int)
        or first_steps < 1
    ):
        raise ValueError(f"first_steps must be an int >= 1, got {first_steps!r}")
    kernel = _kernel(first_steps, first.best, handover)
    parts = (first.step, then.init, then.step)
    if all(isinstance(p, jax.tree_util.Partial) for p in parts):
        step = jax.tree_util.Partial(kernel, *parts)
    else:
        step = functools.partial(kernel, *parts)

    inits = (first.init, then.init)
    init_fn = _with_handover(handover)
    if all(isinstance(p, jax.tree_util.Partial) for p in inits):
        init = jax.tree_util.Partial(init_fn, *inits)
    else:
        init = functools.partial(init_fn, *inits)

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
            **({} if handover is None else {"handover": describe(handover)}),
        },
    )


@functools.cache
def _with_handover(handover):
    """:func:`_init` for this handover (cached: one function per handover, so
    optimisers of several problems stack, :mod:`kdiff.optim.batch`)."""
    return functools.partial(_init, handover)


def _init(handover, first_init, then_init, key: jax.Array, x0) -> WarmStartState:
    """The first's state and a zeros placeholder of the second's."""
    key_first, key_then = jax.random.split(key)
    state = first_init(key_first, x0)
    extra = () if handover is None else (jax.eval_shape(handover, state),)
    shapes = jax.eval_shape(then_init, key_then, x0, *extra)
    placeholder = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    inf = jnp.asarray(jnp.inf, jnp.result_type(float))
    zero = jnp.zeros((), jnp.result_type(float))
    return WarmStartState(state, placeholder, jnp.int32(0), inf, zero, zero, zero)


def _info(cost, best_cost, robot_steps, nan_gradient, graded, uncounted) -> StepInfo:
    """A StepInfo with the same dtypes from either phase (lax.cond's branches)."""
    real = jnp.result_type(float)
    return StepInfo(
        jnp.asarray(cost, real),
        jnp.asarray(best_cost, real),
        jnp.asarray(robot_steps, real),
        jnp.asarray(nan_gradient, bool),
        jnp.asarray(graded, real),
        jnp.asarray(uncounted, real),
    )


@functools.cache
def _kernel(first_steps: int, first_best, handover=None):
    """The step of :func:`warm_start` (cached, so the compilation is shared)."""

    def step(first_step, then_init, then_step, key, state: WarmStartState):
        def run_first():
            a, info = first_step(key, state.first)
            new = state._replace(
                first=a,
                taken=state.taken + 1,
                first_best_cost=jnp.asarray(info.best_cost, jnp.result_type(float)),
                first_robot_steps=jnp.asarray(info.robot_steps, jnp.result_type(float)),
                first_gradient_robot_steps=jnp.asarray(
                    info.gradient_robot_steps, jnp.result_type(float)
                ),
                first_uncounted_robot_steps=jnp.asarray(
                    info.uncounted_robot_steps, jnp.result_type(float)
                ),
            )
            return new, _info(*info)

        def run_then():
            b = jax.lax.cond(
                state.taken == first_steps,
                lambda: then_init(
                    jax.random.fold_in(key, 1),
                    first_best(state.first)[0],
                    *(() if handover is None else (handover(state.first),)),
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
                state.first_gradient_robot_steps + info.gradient_robot_steps,
                state.first_uncounted_robot_steps + info.uncounted_robot_steps,
            )

        return jax.lax.cond(state.taken < first_steps, run_first, run_then)

    return step
