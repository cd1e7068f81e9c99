"""Full-horizon gradient optimisation of the rule conclusions (optax).

Where the paper adapts the conclusions step by step with the one-step cost of
eq. (8) (:mod:`kdiff.optim.online`), this module differentiates the whole episode:
the gradient of :func:`kdiff.optim.objective.conclusion_cost` (path length, terminal
distance, clearance penalty) is taken through every step of the closed-loop
rollout by reverse-mode autodiff and fed to any optax transformation (by
default Adam whose rate decays by a cosine from 5 to 0.5 mm/s per step over
the run, :func:`cosine_adam`).

By default the gradient is that of the evaluated rollout itself, with the
configuration's own gate (the paper's hard switch): piecewise smooth, it
follows the branch taken (:mod:`kdiff.sim`). It can instead be taken through a
*surrogate* rollout with the smooth gate (``gradient_gate="smooth"``), whose
cost is differentiable across the controller switch, while candidates are
still *evaluated* with the configuration's own gate. Either way the optimiser
keeps the best evaluated conclusions, so what it returns is judged by the same
rollout as every other method. Measured on Table 2 rows 1, 3 and 5 (200
iterations, Adam with a cosine decay from 5 to 0.5 mm/s per step, against the
smooth surrogate at 2 mm/s for 100): the own-gate gradient reached 506.4,
361.5, 222.3 mm (paper preset) and 533.4, 431.5, 296.2 mm (khepera), the
surrogate 504.0, 362.2, 222.6 mm and 638.3, 534.8, 305.6 mm: with the 35 mm
body the smooth gate's paths differ too much from the hard switch's for its
gradient to help, so the own gate is the default.

Budget: each iteration simulates one rollout for the gradient (its backward
pass is counted in wall time, not in robot-steps) plus one for the evaluation
when the surrogate differs from the evaluated configuration; both are counted
in ``robot_steps``.

:func:`full_horizon` is the method as an :class:`kdiff.optim.Optimizer` (one
step = one gradient step); :func:`kdiff.optim.run` drives it with progress
and checkpoints, and a resumed run reproduces the uninterrupted one exactly.
:func:`optimize` is that call in one line.

NaN gradients are a bug to report, not to hide: a step whose gradient has a
NaN (or an infinity) makes no update (parameters and optimiser state are
kept), is flagged in the history (``history["nan_gradient"]``) and, in debug mode
(``KDIFF_DEBUG_NANS=1`` or ``debug_nans=True``), stops the run with
FloatingPointError.
"""

from __future__ import annotations

import functools
import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from kdiff.config import Config, with_gradient_gate
from kdiff.model.controllers import Conclusions
from kdiff.optim import base, driver
from kdiff.optim.objective import (
    ObjectiveWeights,
    conclusion_cost,
    robot_steps_per_evaluation,
)
from kdiff.world.scenario import Scenario


class TrajoptState(NamedTuple):
    """State of the full-horizon method (checkpointed as a whole)."""

    params: Conclusions  # current conclusions
    opt_state: Any  # an optax.OptState
    best_params: Conclusions
    best_cost: jax.Array  # shape=(), evaluated with the config's gate
    robot_steps: jax.Array  # shape=(), float32: simulated steps so far


@functools.cache
def cosine_adam(
    learning_rate: float = 5.0, decay_steps: int = 200
) -> optax.GradientTransformation:
    """Adam whose rate decays by a cosine from ``learning_rate`` (mm/s per step)
    to a tenth of it over ``decay_steps``: the default of :func:`full_horizon`.

    Cached, so runs with the same setting share one object (and compilation).
    """
    schedule = optax.cosine_decay_schedule(learning_rate, decay_steps, alpha=0.1)
    return optax.adam(schedule)


def _keep_if(bad: jax.Array, old, new):
    return jax.tree_util.tree_map(lambda o, n: jnp.where(bad, o, n), old, new)


@functools.cache
def _init_kernel(optimizer: optax.GradientTransformation):
    """The init for one optimiser object: module-level and cached, so the
    optimisers of several problems stack (:mod:`kdiff.optim.batch`)."""

    def init(key: jax.Array, x0: Conclusions) -> TrajoptState:
        del key  # deterministic
        dtype = jax.tree_util.tree_leaves(x0)[0].dtype
        return TrajoptState(
            params=x0,
            opt_state=optimizer.init(x0),
            best_params=x0,
            best_cost=jnp.asarray(jnp.inf, dtype=dtype),
            robot_steps=jnp.asarray(0.0, jnp.float32),
        )

    return init


@functools.cache
def _kernel(optimizer: optax.GradientTransformation, separate_eval: bool):
    """The step for one optimiser object: module-level and cached, so every
    problem of the same shapes shares its compilation in the driver."""

    def step(config, surrogate, scenario, weights, steps_per_iter, key, state):
        def cost_of(params, cfg):
            return conclusion_cost(params, cfg, scenario, weights)

        value, grads = jax.value_and_grad(cost_of)(state.params, surrogate)
        # Evaluate the current params with the real gate before updating.
        cost = cost_of(state.params, config) if separate_eval else value
        better = cost < state.best_cost
        best_params = _keep_if(~better, state.best_params, state.params)
        leaves = jax.tree_util.tree_leaves(grads)
        nan = ~jnp.all(jnp.stack([jnp.all(jnp.isfinite(g)) for g in leaves]))
        # A step with a non-finite gradient is skipped whole (below), so
        # nan_to_num never changes a gradient that is used; it stays because
        # without it XLA fuses the update differently and rounds the last bit
        # of the conclusions differently, which would move Table 2's numbers.
        grads = jax.tree_util.tree_map(jnp.nan_to_num, grads)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        new = TrajoptState(
            params=_keep_if(
                nan, state.params, optax.apply_updates(state.params, updates)
            ),
            opt_state=_keep_if(nan, state.opt_state, opt_state),
            best_params=best_params,
            best_cost=jnp.minimum(cost, state.best_cost),
            robot_steps=state.robot_steps + steps_per_iter,
        )
        # One rollout of each step is under value_and_grad (the other, with
        # separate_eval, is the evaluation's forward).
        share = 0.5 if separate_eval else 1.0
        return new, base.StepInfo(
            cost,
            new.best_cost,
            new.robot_steps,
            nan,
            gradient_robot_steps=new.robot_steps * share,
        )

    return step


def full_horizon(
    config: Config,
    scenario: Scenario,
    *,
    optimizer: optax.GradientTransformation | None = None,
    weights: ObjectiveWeights = ObjectiveWeights(),
    gradient_gate: str | None = None,
) -> base.Optimizer:
    """The full-horizon gradient method as an :class:`kdiff.optim.Optimizer`.

    Args:
        config: evaluated configuration (its gate judges the candidates).
        scenario: one scenario, or a batch (the mean cost is minimised).
        optimizer: an optax transformation (default :func:`cosine_adam` with
            its defaults: 5 mm/s per step decayed to 0.5 over 200 steps).
        weights: episode cost weights.
        gradient_gate: gate of a surrogate rollout to take the gradient
            through (``"smooth"``), or None (default) for the config's own.

    Returns:
        The optimiser; ``init(key, x0)`` starts from the conclusions ``x0``
        (its None fields are not adapted; the key is unused).
    """
    optimizer = optimizer or cosine_adam()
    surrogate = with_gradient_gate(config, gradient_gate)
    separate_eval = surrogate is not config
    rollouts = 2 if separate_eval else 1
    steps_per_iter = rollouts * robot_steps_per_evaluation(config, scenario)

    init = jax.tree_util.Partial(_init_kernel(optimizer))
    step = jax.tree_util.Partial(
        _kernel(optimizer, separate_eval),
        config,
        surrogate,
        scenario,
        weights,
        jnp.asarray(steps_per_iter, jnp.float32),
    )
    settings = {
        "optimizer": base.describe(optimizer),
        "gradient_gate": gradient_gate,
        "weights": base.describe(weights),
    }
    return base.Optimizer(init, step, best_of, "full_horizon", settings)


def recent_direction(state: TrajoptState) -> jax.Array:
    """The direction of the recent gradient steps, flat and unit length.

    Adam's update direction before its rate: the first moment over the
    square root of the second, per conclusion (an exponential average of the
    recent gradients, ``b1 = 0.9``: about the last ten steps, each
    coordinate scaled by its gradients' size), pointing downhill; the
    conclusions' ``ravel_pytree`` order. A warm start hands it to the
    second phase (:func:`kdiff.optim.warm_start.warm_start`'s ``handover``;
    CMA-ES's shaped start, :func:`kdiff.optim.evolution.shaped_covariance`).
    Zeros when the optimiser keeps no Adam moments or they vanish.
    """
    flat, _ = ravel_pytree(state.params)
    try:
        mu = optax.tree_utils.tree_get(state.opt_state, "mu")
        nu = optax.tree_utils.tree_get(state.opt_state, "nu")
    except KeyError:
        mu = nu = None
    if mu is None or nu is None:
        return jnp.zeros_like(flat)
    m, _ = ravel_pytree(mu)
    v, _ = ravel_pytree(nu)
    d = -m / (jnp.sqrt(v) + 1e-8)
    norm = jnp.linalg.norm(d)
    ok = (norm > 0) & jnp.isfinite(norm)
    return jnp.where(ok, d / jnp.where(ok, norm, 1.0), 0.0).astype(flat.dtype)


def best_of(state: TrajoptState):
    """The best evaluated conclusions and their cost (a module-level function,
    so :func:`kdiff.optim.warm_start.warm_start` kernels are shared)."""
    return state.best_params, state.best_cost


def optimize(
    config: Config,
    scenario: Scenario,
    *,
    num_iterations: int = 100,
    optimizer: optax.GradientTransformation | None = None,
    x0: Conclusions | None = None,
    weights: ObjectiveWeights = ObjectiveWeights(),
    gradient_gate: str | None = None,
    checkpoint_path: str | os.PathLike | None = None,
    checkpoint_every: int = 25,
    progress: bool = False,
    debug_nans: bool | None = None,
) -> driver.RunResult:
    """Optimise the conclusions for one scenario: :func:`full_horizon` run by
    :func:`kdiff.optim.run`.

    Args:
        config: evaluated configuration.
        scenario: one scenario, or a batch (the mean cost is minimised).
        num_iterations: gradient steps.
        optimizer: an optax transformation (default
            ``cosine_adam(5.0, num_iterations)``).
        x0: starting conclusions; None fields are not adapted (default: the
            config's own, both rule bases).
        weights, gradient_gate: as for :func:`full_horizon`.
        checkpoint_path, checkpoint_every, progress, debug_nans: as for
            :func:`kdiff.optim.run`; a checkpoint of another run (config,
            scenario, optimiser, hyperparameters, x0, budget) is refused.

    Returns:
        The driver's :class:`kdiff.optim.RunResult`.
    """
    num_iterations = driver.check_count("num_iterations", num_iterations)
    opt = full_horizon(
        config,
        scenario,
        optimizer=optimizer or cosine_adam(5.0, num_iterations),
        weights=weights,
        gradient_gate=gradient_gate,
    )
    x0 = Conclusions.of(config.controller) if x0 is None else x0
    return driver.run(
        opt,
        jax.random.key(0),
        x0,
        num_iterations,
        problem=(config, scenario, weights),
        checkpoint_path=checkpoint_path,
        checkpoint_every=checkpoint_every,
        progress=progress,
        debug_nans=debug_nans,
    )
