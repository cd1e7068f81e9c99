"""Adam on a smoothed gradient estimate, fitted to the task distribution.

Each step estimates the gradient of the Gaussian-smoothed mean cost over the
step's fresh batch of tasks (:mod:`kdiff.optim.distribution`) from ``N``
antithetic perturbations (:mod:`kdiff.optim.estimators`, Suh et al. 2022):
zeroth-order by default (no gradient through the rollout), or the first- or
alpha-order estimate through the straight-through gate, optionally
stabilised (``gradient``: truncated or decayed backpropagation through the
rollout; ``max_sample_norm``: per-sample clipping); then one Adam step with a
cosine-decayed learning rate. ``best`` is the validated candidate.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from kdiff.config import Config
from kdiff.optim import base, driver, estimators

# The task distribution of the Monte-Carlo study: scenarios drawn clear of the
# largest body (Khepera's), so every preset runs the very same tasks; 400 steps
# (20 s at T = 0.05 s) per task.
from kdiff.optim.distribution import (
    best_of,
    check_batches,
    draw,
    start_state,
    validated,
)
from kdiff.optim.objective import ObjectiveWeights, population_cost
from kdiff.sim import GradientOptions
from kdiff.sim.backprop import check as check_gradient
from kdiff.world.scenario import Scenario

ESTIMATORS = (
    "zeroth_order",
    "ranked_zeroth_order",
    "alpha_order",
    "smoothed_first_order",
)


def _estimator(
    config,
    weights,
    estimator,
    gradient_gate,
    num_samples,
    sigma,
    gradient=None,
    max_sample_norm=None,
):
    """``(key, params, batch) -> Estimate``: the batch-mean cost's gradient.

    ``estimator`` names one of :data:`ESTIMATORS` of :mod:`kdiff.optim.estimators`;
    the ``num_samples`` perturbed points run as ONE population on the batch
    (``num_samples * B`` rollouts). First-order estimators differentiate
    rollouts whose gate is ``gradient_gate``, with the backward options
    ``gradient`` (:class:`kdiff.sim.GradientOptions`) and each point's
    gradient clipped to ``max_sample_norm``; the zeroth-order ones run
    ``config``'s own gate and need no backward pass.
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    estimators.check_settings(num_samples, sigma)
    estimators.check_clip(max_sample_norm)
    extra = {}
    if estimator not in estimators.COST_ONLY:
        ctrl = dataclasses.replace(config.controller, gate=gradient_gate)
        config = dataclasses.replace(config, controller=ctrl)
        if max_sample_norm is not None:
            extra["max_sample_norm"] = max_sample_norm
    else:
        gradient = None  # no backward pass
    fn = getattr(estimators, estimator)

    def estimate(key, params, batch):
        def mean_costs(pop):
            return population_cost(pop, config, batch, weights, gradient)

        def total(pop):
            costs = mean_costs(pop)
            return jnp.sum(costs), costs

        def value_and_grad(pop):
            grads, costs = jax.grad(total, has_aux=True)(pop)
            return costs, grads

        batched = mean_costs if estimator in estimators.COST_ONLY else value_and_grad
        return fn(key, params, batched, num_samples=num_samples, sigma=sigma, **extra)

    return estimate


def _adam_update(adam, grad, opt_state, params):
    """Adam's update, skipped (params and state kept) if ``grad`` is not finite."""
    bad = ~jnp.all(jnp.isfinite(ravel_pytree(grad)[0]))
    updates, new_opt = adam.update(grad, opt_state, params)
    new_params = optax.apply_updates(params, updates)
    keep = jax.tree_util.tree_map
    new_params = keep(lambda o, n: jnp.where(bad, o, n), params, new_params)
    new_opt = keep(lambda o, n: jnp.where(bad, o, n), opt_state, new_opt)
    return new_params, new_opt, bad


def distribution_adam(
    config: Config,
    pool: Scenario,
    validation: Scenario,
    *,
    batch_size: int,
    num_samples: int = 8,
    sigma_mm_s: float = 5.0,
    learning_rate: float = 1.0,
    decay_steps: int = 100,
    estimator: str = "zeroth_order",
    gradient_gate: str = "straight_through",
    weights: ObjectiveWeights = ObjectiveWeights(),
    bound_failures: bool = True,
    gradient: GradientOptions | None = None,
    max_sample_norm: float | None = None,
) -> base.Optimizer:
    """Adam on a gradient estimate of the Gaussian-smoothed mean batch cost.

    Each step draws a batch of ``batch_size`` tasks and ``num_samples``
    antithetic perturbations ``theta +- sigma w``, run as ONE population; the
    gradient is the ``estimator`` of :mod:`kdiff.optim.estimators` (see
    :func:`_estimator`), fed to Adam whose rate decays by a cosine from
    ``learning_rate`` to a tenth over ``decay_steps`` (mm/s per step). A step
    whose gradient is not finite is skipped (``nan_gradient``).

    Why zeroth-order by default: over 400-step rollouts the exact gradient
    explodes (the smoothed first-order mean at the defaults, 8 x 128 paper
    tasks, had a norm of 2e13, one antithetic pair carrying it), so Adam
    followed the sign of one rollout's explosion; the alpha-order mix then
    weighs the first-order part at about 0.

    Budget: every step spends ``num_samples * batch_size`` training rollouts
    and the validation batch; a first-order or alpha-order estimator runs the
    training rollouts under ``value_and_grad``, counted in
    ``StepInfo.gradient_robot_steps`` (what robot-step equivalents charge).

    Args:
        config: evaluated configuration (validation runs its gate).
        pool, validation, batch_size, weights, bound_failures: as for
            :func:`distribution_ga`.
        num_samples: perturbed points per step (even, >= 2; a multiple of 4
            and >= 8 for ``alpha_order``).
        sigma_mm_s: smoothing std in mm/s.
        learning_rate, decay_steps: Adam's schedule.
        estimator, gradient_gate: see :func:`_estimator`.
        gradient, max_sample_norm: the first-order estimators' stabilised
            gradients (truncation windows or temporal decay of the rollout's
            backward pass, :mod:`kdiff.sim.backprop`; each point's gradient
            clipped to this norm); None (default) for neither.
    """
    check_batches(batch_size, pool, validation)
    driver.check_count("decay_steps", decay_steps)
    gradient = check_gradient(gradient)
    estimate = _estimator(
        config,
        weights,
        estimator,
        gradient_gate,
        num_samples,
        sigma_mm_s,
        gradient,
        max_sample_norm,
    )
    schedule = optax.cosine_decay_schedule(learning_rate, decay_steps, alpha=0.1)
    adam = optax.adam(schedule)
    per_step = num_samples * batch_size * config.sim.max_steps
    validation_steps = validation.start.shape[0] * config.sim.max_steps
    first_order = estimator not in estimators.COST_ONLY

    def init(key, x0):
        del key
        return start_state((x0, adam.init(x0)), x0, 0.0)

    def step(key, state):
        params, opt_state = state.inner
        k_batch, k_est = jax.random.split(key)
        est = estimate(k_est, params, draw(k_batch, pool, batch_size))
        new_params, new_opt, bad = _adam_update(adam, est.grad, opt_state, params)
        state, cost = validated(
            state._replace(inner=(new_params, new_opt)),
            params,
            *(config, validation, weights, state.robot_steps + per_step),
            bound_failures,
        )
        # The k-th step has spent k * (per_step + validation) robot-steps;
        # a first-order estimate ran its per_step under value_and_grad.
        done = jnp.round(state.robot_steps / (per_step + validation_steps))
        graded = done * per_step if first_order else 0.0
        info = base.StepInfo(cost, state.best_cost, state.robot_steps, bad, graded)
        return state, info

    settings = dict(
        batch_size=batch_size,
        num_samples=num_samples,
        sigma_mm_s=sigma_mm_s,
        learning_rate=learning_rate,
        decay_steps=decay_steps,
        estimator=estimator,
        gradient_gate=gradient_gate,
        weights=base.describe(weights),
        bound_failures=bound_failures,
    )
    # Only when set, so a run without them keeps its checkpoints' fingerprint.
    if gradient is not None and not gradient.off:
        settings["gradient"] = {"window": gradient.window, "decay": gradient.decay}
    if max_sample_norm is not None:
        settings["max_sample_norm"] = max_sample_norm
    return base.Optimizer(init, step, best_of, "distribution_smoothed_adam", settings)
