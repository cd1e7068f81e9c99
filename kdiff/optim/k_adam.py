"""K Adam runs from perturbed starts in one vmapped step, keeping the best.

The GA owes its throughput to one vmapped batch of rollouts per generation;
this optimiser spends the same batch on gradients. Each of ``K`` runs holds
its own conclusions and Adam state; at every step each run takes one gradient
estimate of :mod:`kdiff.optim.estimators` (N antithetic rollouts; N = 1 for the
exact gradient), all ``K x N`` rollouts in one batched call, and one Adam
update (optax: global-norm clipping, then Adam with a cosine-decayed rate).
Run 0 starts at ``x0`` itself, the others at ``x0 + start_std * N(0, I)``.
The optimiser keeps the best conclusions it has *evaluated* with the
configuration's own gate: the batch's points when the batch's rollouts are
that configuration's (the same gate, or ``"straight_through"`` for
``"hard"``, which is the same forward), and with ``evaluate_center`` each
run's current iterate (one more rollout per run, forward only).

Gradient gate and continuation: ``gradient_gate`` takes the gradients
through another gate (:mod:`kdiff.model.controllers`: ``"straight_through"`` or
``"smooth"``), and ``sharpness`` = ``(start, end)`` sharpens that gate over
the iterations (:func:`kdiff.model.controllers.continuation_sharpness`).

The step runs as three jitted programs called from Python
(``jit_step=False``; :mod:`kdiff.optim.stages`): the points, their rollouts
alone in one program (with the iterates' evaluation on a worker thread beside
them), then the estimates and the update. As one program the rollouts lost
the second core to the draws (:mod:`kdiff.optim.genetic`; measurements:
docs/performance_modules.md). Staged, the vmap path's results are the one program's
bit for bit where checked (the Table 2 candidates, the hard and
straight-through gates); the smooth gate's and the fast kernel's move by
float rounding (the flat batch sums each gradient in another order).

Budget (the repo's rule, :func:`kdiff.optim.objective.robot_steps_per_evaluation`
and :mod:`kdiff.optim.full_horizon`): a rollout whose gradient is taken counts its
forward steps once (the backward pass is paid in wall time); so a step costs
``K (N + evaluate_center) max_steps`` robot-steps per scenario.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from jax.flatten_util import ravel_pytree

from kdiff.config import Config, with_gradient_gate
from kdiff.model import controllers
from kdiff.model.controllers import Conclusions
from kdiff.optim import estimators, stages
from kdiff.optim.base import Optimizer, StepInfo
from kdiff.optim.objective import (
    ObjectiveWeights,
    conclusion_cost,
    population_cost,
    robot_steps_per_evaluation,
)
from kdiff.world.scenario import Scenario


class MultistartState(NamedTuple):
    """State of :func:`k_adam` (K = number of runs)."""

    params: Conclusions  # leaves with a leading axis K
    opt_state: Any  # an optax.OptState, batched over K
    best_params: Conclusions
    best_cost: jax.Array  # shape=(), evaluated with the config's own gate
    iteration: jax.Array  # shape=(), int32
    robot_steps: jax.Array  # shape=(), float


_ADAM_FIELDS = ("learning_rate", "clip_norm", "final_fraction")


def adam(learning_rate: float, num_steps: int, clip_norm: float, final_fraction: float):
    """Clipped Adam with a cosine decay from ``learning_rate`` (mm/s per step)."""
    schedule = optax.cosine_decay_schedule(
        learning_rate, max(num_steps, 1), alpha=final_fraction
    )
    return optax.chain(optax.clip_by_global_norm(clip_norm), optax.adam(schedule))


def _check_positive(name: str, value, allow_zero: bool = False) -> None:
    v = float(value)
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be a finite number {bound}, got {value!r}")


def same_forward(evaluated: str, gradient: str) -> bool:
    """Whether a rollout with ``gradient`` gate is one with ``evaluated``'s."""
    return gradient == evaluated or (evaluated, gradient) == (
        "hard",
        "straight_through",
    )


def k_adam(
    config: Config,
    scenario: Scenario,
    *,
    num_steps: int,
    num_starts: int = 8,
    start_std_mm_s: float = 20.0,
    estimator: str = "smoothed_first_order",
    num_samples: int = 8,
    sigma_mm_s: float = 40.0,
    sigma_final_mm_s: float | None = None,
    alpha_settings: dict | None = None,
    learning_rate: float = 4.0,
    clip_norm: float = 50.0,
    final_fraction: float = 0.05,
    gradient_gate: str | None = None,
    sharpness: tuple[float, float] | None = None,
    evaluate_center: bool | None = None,
    weights: ObjectiveWeights = ObjectiveWeights(),
    value_and_grad_fn=None,
    fast: bool = True,
    name: str = "k_adam",
) -> Optimizer:
    """K vmapped Adam runs on the gradient estimates of ``estimator``.

    Args:
        config: evaluated configuration (its gate judges the candidates).
        scenario: one scenario or a batch (mean cost).
        num_steps: the horizon of the cosine decay (the driver's num_steps).
        num_starts: K, runs in the vmapped step (K = 1: one Adam run).
        start_std_mm_s: spread of the starts of runs 1..K-1 around x0.
        estimator: a name of :data:`kdiff.optim.estimators.ESTIMATORS`.
        num_samples, sigma_mm_s: the estimator's N and sigma (unused by
            ``"first_order"``).
        sigma_final_mm_s: anneal the smoothing: sigma decays geometrically
            from ``sigma_mm_s`` at step 0 to this at the last step
            (``optax.exponential_decay``), a Gaussian homotopy: wide
            smoothing first (few, broad basins), then the cost itself.
            None: a constant sigma.
        alpha_settings: extra keyword settings of ``"alpha_order"`` (gamma,
            confidence_z, max_first_order_variance, cross_fit).
        learning_rate, clip_norm, final_fraction: the Adam of :func:`adam`.
        gradient_gate: gate the gradients are taken through, or None.
        sharpness: ``(start, end)`` continuation of the gate sharpness.
        evaluate_center: also evaluate each run's iterate every step
            (default: unless the estimator is ``"first_order"`` through the
            evaluated gate, whose one rollout is the iterate's).
        weights: episode cost weights.
        value_and_grad_fn: ``(config, batch of Conclusions) -> (costs,
            grads)``, a batched replacement of the vmapped rollout (e.g. a
            fast kernel), or None.
        fast: run each batch of perturbed rollouts through
            :func:`kdiff.sim.rollout_batch` (the batch-minor kernel, the
            batch as a :class:`Conclusions` population; see
            :func:`population_cost`) rather than ``vmap(rollout)``; ignored
            when ``value_and_grad_fn`` is given.
        name: the optimiser's name in histories and checkpoints.
    """
    s = _settings(
        config,
        num_steps=num_steps,
        num_starts=num_starts,
        estimator=estimator,
        num_samples=num_samples,
        sigma_mm_s=sigma_mm_s,
        sigma_final_mm_s=sigma_final_mm_s,
        alpha_settings=alpha_settings,
        adam_settings=(learning_rate, clip_norm, final_fraction),
        gradient_gate=gradient_gate,
        sharpness=sharpness,
        evaluate_center=evaluate_center,
        value_and_grad_fn=value_and_grad_fn,
        fast=bool(fast),
    )
    _check_positive("start_std_mm_s", start_std_mm_s, allow_zero=True)
    n = dict(s.estimator_settings).get("num_samples", 1)
    per_rollout = robot_steps_per_evaluation(config, scenario)
    per_step = float(num_starts * (n + int(s.evaluate_center)) * per_rollout)

    init = jax.tree_util.Partial(_init_kernel(s), start_std_mm_s)
    per_step = jnp.asarray(per_step, jnp.result_type(float))
    step = jax.tree_util.Partial(_step_kernel(s), config, scenario, weights, per_step)
    described = {
        "num_steps": num_steps,
        "num_starts": num_starts,
        "start_std_mm_s": start_std_mm_s,
        "estimator": estimator,
        "num_samples": n,
        "sigma_mm_s": 0.0 if estimator == "first_order" else sigma_mm_s,
        "sigma_final_mm_s": sigma_final_mm_s,
        "alpha_settings": dict(alpha_settings or {}),
        **dict(zip(_ADAM_FIELDS, s.adam_settings, strict=True)),
        "gradient_gate": gradient_gate,
        "sharpness": list(sharpness) if sharpness is not None else None,
        "evaluate_center": s.evaluate_center,
        "custom_batch": value_and_grad_fn is not None,
        "fast": bool(fast),
    }
    best = lambda st: (st.best_params, st.best_cost)  # noqa: E731
    return Optimizer(init, step, best, name, described, jit_step=False)


class KAdamSettings(NamedTuple):
    """The static settings of :func:`k_adam`, validated (the kernel's cache key)."""

    num_steps: int
    num_starts: int
    estimator: str
    estimator_settings: tuple  # sorted (name, value): num_samples, sigma, alpha's
    adam_settings: tuple  # (learning_rate, clip_norm, final_fraction)
    gradient_gate: str | None
    sharpness: tuple | None  # (start, end) of the gate's continuation
    sigma_schedule: tuple | None  # (start, end) sigma, mm/s
    batch_evaluates: bool  # the batch's rollouts are the evaluated config's
    evaluate_center: bool
    value_and_grad_fn: Any
    fast: bool


def _settings(
    config,
    *,
    num_steps,
    num_starts,
    estimator,
    num_samples,
    sigma_mm_s,
    sigma_final_mm_s,
    alpha_settings,
    adam_settings,
    gradient_gate,
    sharpness,
    evaluate_center,
    value_and_grad_fn,
    fast,
) -> KAdamSettings:
    """:class:`KAdamSettings` from :func:`k_adam`'s arguments, or ValueError
    naming the field."""
    for field, val in (("num_starts", num_starts), ("num_steps", num_steps)):
        if not (isinstance(val, int) and val >= 1):
            raise ValueError(f"{field} must be an int >= 1, got {val!r}")
    if estimator not in estimators.ESTIMATORS:
        raise ValueError(
            f"estimator must be one of {estimators.ESTIMATORS}, got {estimator!r}"
        )
    for field, val in zip(_ADAM_FIELDS, adam_settings, strict=True):
        _check_positive(field, val, allow_zero=field == "final_fraction")
    estimator_settings = {}
    if estimator != "first_order":
        estimators.check_settings(num_samples, sigma_mm_s)
        estimator_settings = {"num_samples": num_samples, "sigma": sigma_mm_s}
    if estimator == "alpha_order":
        estimator_settings.update(alpha_settings or {})
    elif alpha_settings:
        raise ValueError("alpha_settings is only for estimator='alpha_order'")
    if sigma_final_mm_s is not None:
        if estimator == "first_order":
            raise ValueError("sigma_final_mm_s needs an estimator with a sigma")
        _check_positive("sigma_final_mm_s", sigma_final_mm_s)
    if gradient_gate is not None and gradient_gate not in controllers.GATES:
        raise ValueError(
            f"gradient_gate must be one of {controllers.GATES}, got {gradient_gate!r}"
        )
    grad_gate = gradient_gate or config.controller.gate
    if sharpness is not None and grad_gate == "hard":
        raise ValueError("sharpness needs a gradient_gate other than 'hard'")
    batch_evaluates = same_forward(config.controller.gate, grad_gate)
    if evaluate_center is None:
        evaluate_center = estimator != "first_order" or not batch_evaluates
    if not (batch_evaluates or evaluate_center):
        raise ValueError(
            "evaluate_center must be True when gradient_gate's rollouts are not "
            "the evaluated configuration's"
        )
    return KAdamSettings(
        num_steps=num_steps,
        num_starts=num_starts,
        estimator=estimator,
        estimator_settings=tuple(sorted(estimator_settings.items())),
        adam_settings=tuple(adam_settings),
        gradient_gate=gradient_gate,
        sharpness=None if sharpness is None else tuple(map(float, sharpness)),
        sigma_schedule=None
        if sigma_final_mm_s is None
        else (float(sigma_mm_s), float(sigma_final_mm_s)),
        batch_evaluates=batch_evaluates,
        evaluate_center=bool(evaluate_center),
        value_and_grad_fn=value_and_grad_fn,
        fast=fast,
    )


def population_value_and_grad(
    population: Conclusions, config: Config, scenario: Scenario, weights
):
    """``(costs (P,), grads)`` of :func:`population_cost`, one backward pass.

    Each cost depends on its own row only, so the gradient of their sum is
    the stack of the per-row gradients.
    """
    costs, vjp = jax.vjp(
        lambda p: population_cost(p, config, scenario, weights), population
    )
    (grads,) = vjp(jnp.ones_like(costs))
    return costs, grads


@functools.cache
def _init_kernel(s: KAdamSettings):
    """The init of :func:`k_adam` for these static settings, cached, so the
    optimisers of several problems stack (:mod:`kdiff.optim.batch`); the
    starts' spread (mm/s) is its one argument."""
    lr, clip, final = s.adam_settings
    transform = adam(lr, s.num_steps, clip, final)

    def init(start_std_mm_s, key, x0: Conclusions) -> MultistartState:
        flat, unravel = ravel_pytree(x0)
        noise = jax.random.normal(key, (s.num_starts, flat.shape[0]), flat.dtype)
        starts = flat + start_std_mm_s * noise.at[0].set(0.0)
        params = jax.vmap(unravel)(starts)
        return MultistartState(
            params=params,
            opt_state=jax.vmap(transform.init)(params),
            best_params=x0,
            best_cost=jnp.asarray(jnp.inf, flat.dtype),
            iteration=jnp.asarray(0, jnp.int32),
            robot_steps=jnp.zeros((), jnp.result_type(float)),
        )

    return init


@functools.cache
def _step_kernel(s: KAdamSettings):
    """The step of :func:`k_adam` for these static settings, cached.

    The problem (config, scenario, weights, robot-steps per step) comes in as
    the step's first, traced arguments (a :class:`jax.tree_util.Partial` of
    the returned function), so every scenario of the same shape shares one
    compilation in :func:`kdiff.optim.run`.

    Three jitted stages called from Python (:mod:`kdiff.optim.stages`): the
    K batches of perturbed points (:func:`kdiff.optim.estimators.batch_points`);
    their rollouts, alone in their program, with the iterates' evaluation
    (``evaluate_center``) on a worker thread beside them; then the estimates
    from those results (:func:`kdiff.optim.estimators.replay`), the best and the
    Adam update. The same operations as one program; the results are its
    own bit for bit on the vmap path, to float rounding on the fast kernel
    (the module's docstring; tests/optim/test_batched_gradient.py).
    """
    lr, clip, final = s.adam_settings
    transform = adam(lr, s.num_steps, clip, final)
    fn = getattr(estimators, s.estimator)
    sigma_at = None
    if s.sigma_schedule is not None:
        start, end = s.sigma_schedule
        sigma_at = optax.exponential_decay(
            start, max(s.num_steps - 1, 1), end / start, end_value=end
        )
    cost_only = s.estimator in estimators.COST_ONLY
    # The share of a step's rollouts run under value_and_grad: the N points
    # of a first-order estimate (not the iterates' evaluation).
    n = dict(s.estimator_settings).get("num_samples", 1)
    gradient_share = 0.0 if cost_only else n / (n + int(s.evaluate_center))

    def settings_at(iteration):
        """The estimator's keyword settings at ``iteration`` (sigma's schedule)."""
        kwargs = dict(s.estimator_settings)
        if sigma_at is not None:
            kwargs["sigma"] = sigma_at(iteration)
        return kwargs

    @jax.jit
    def prepare(config, key, state: MultistartState):
        """The gradient configuration, the runs' keys and their batches of
        points (stage 1)."""
        k = None
        if s.sharpness is not None:
            k = controllers.continuation_sharpness(
                state.iteration, s.num_steps, *s.sharpness
            )
        kwargs = settings_at(state.iteration)
        keys = jax.random.split(key, s.num_starts)
        points = jax.vmap(
            lambda k, p: estimators.batch_points(s.estimator, k, p, **kwargs)
        )(keys, state.params)
        return with_gradient_gate(config, s.gradient_gate, k), keys, points

    @jax.jit
    def rollouts(grad_cfg, scenario, weights, points):
        """The K batches' costs, or costs and gradients (stage 2). The fast
        kernel takes the K N points as one batch: vmapped over K it ran 1.4x
        slower (16 x 64 value-and-gradient rollouts, a development run)."""
        batch, batch_cost = _batch_functions(s, grad_cfg, scenario, weights)
        batch = batch_cost if cost_only else batch
        if not (s.fast and s.value_and_grad_fn is None):
            return jax.vmap(batch)(points)
        k = s.num_starts
        out = batch(jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), points))
        return jax.tree.map(lambda x: x.reshape((k, -1) + x.shape[1:]), out)

    @jax.jit
    def centre_cost(config, scenario, weights, params):
        """The runs' iterates evaluated with the configuration's own gate."""
        _, batch_cost = _batch_functions(s, config, scenario, weights)
        costs = batch_cost(params)
        return jnp.where(jnp.isnan(costs), jnp.inf, costs)

    @jax.jit
    def finish(per_step, state, keys, results, centre):
        """The estimates, the best and the Adam update (stage 3)."""
        kwarg = "cost_fn" if cost_only else "value_and_grad_fn"
        kwargs = settings_at(state.iteration)

        def one(key, params, result):
            batch = estimators.replay(result)
            return fn(key, params, **{kwarg: batch}, **kwargs)

        out = jax.vmap(one)(keys, state.params, results)
        candidates = [(out.best_params, out.best_cost)] if s.batch_evaluates else []
        if centre is not None:
            candidates.append((state.params, centre))
        step_cost, best_params = _keep_best(candidates, state)
        finite = jax.vmap(lambda g: jnp.all(jnp.isfinite(ravel_pytree(g)[0])))(out.grad)
        grads = jax.tree_util.tree_map(
            lambda g: jnp.where(finite.reshape((-1,) + (1,) * (g.ndim - 1)), g, 0.0),
            out.grad,
        )
        updates, opt_state = jax.vmap(transform.update)(
            grads, state.opt_state, state.params
        )
        new = MultistartState(
            params=jax.vmap(optax.apply_updates)(state.params, updates),
            opt_state=opt_state,
            best_params=best_params,
            best_cost=jnp.minimum(step_cost, state.best_cost),
            iteration=state.iteration + 1,
            robot_steps=state.robot_steps + per_step,
        )
        info = StepInfo(
            step_cost,
            new.best_cost,
            new.robot_steps,
            ~jnp.all(finite),
            gradient_robot_steps=new.robot_steps * gradient_share,
        )
        return new, info

    def step(config, scenario, weights, per_step, key, state: MultistartState):
        grad_cfg, keys, points = prepare(config, key, state)
        batch = lambda: rollouts(grad_cfg, scenario, weights, points)  # noqa: E731
        if s.evaluate_center:
            results, centre = stages.side_by_side(
                batch,
                lambda: centre_cost(config, scenario, weights, state.params),
                inline=stages.traced((config, scenario, weights, state, key)),
            )
        else:
            results, centre = batch(), None
        return finish(per_step, state, keys, results, centre)

    return step


def _batch_functions(s: KAdamSettings, config, scenario, weights):
    """``(value_and_grad, cost)`` of a batch of conclusions under ``config``:
    the caller's replacement, the fast kernel or ``vmap(rollout)``."""

    def cost(c: Conclusions) -> jax.Array:
        return conclusion_cost(c, config, scenario, weights)

    if s.value_and_grad_fn is not None:
        return functools.partial(s.value_and_grad_fn, config), jax.vmap(cost)
    if s.fast:
        problem = dict(config=config, scenario=scenario, weights=weights)
        return (
            functools.partial(population_value_and_grad, **problem),
            functools.partial(
                population_cost,
                config=problem["config"],
                scenarios=problem["scenario"],
                weights=problem["weights"],
            ),
        )
    return estimators.vmapped_value_and_grad(cost), jax.vmap(cost)


def _keep_best(candidates, state: MultistartState):
    """The step's lowest evaluated cost and the best conclusions so far."""
    points = jax.tree_util.tree_map(
        lambda *xs: jnp.concatenate(xs), *[c[0] for c in candidates]
    )
    costs = jnp.concatenate([c[1] for c in candidates])
    i = jnp.argmin(costs)
    better = costs[i] < state.best_cost
    best_params = jax.tree_util.tree_map(
        lambda new, old: jnp.where(better, new[i], old), points, state.best_params
    )
    return costs[i], best_params
