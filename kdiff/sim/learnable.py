"""Batched rollouts of a population of whole controllers (conclusions + memberships).

:func:`kdiff.sim.rollout_batch` takes a population of
:class:`kdiff.model.controllers.Conclusions`; this module takes one of
:class:`kdiff.model.learnable.Learnable` (leading axis P), each candidate
written into the configuration by :func:`kdiff.config.with_parameters` (its
raw memberships decoded against the config's own sets, section 4.1's
Gaussians moved and reshaped):

- :func:`rollout_learnable`: every candidate on every scenario, outputs
  (P, B), as ``rollout_batch`` with a population;
- :func:`rollout_learnable_pairs`: candidate ``i`` on scenario ``i``, (N,),
  as :func:`kdiff.sim.rollout_pairs`.

Where :func:`kdiff.sim.kernel.supports` the config, the fast kernel runs
them with per-robot conclusion tables AND per-robot memberships (batch last,
:func:`kdiff.sim.kernel.rollout`'s ``avoid_sets``/``goal_sets``); a
population of one runs as one shared controller. Elsewhere
``vmap(vmap(rollout))`` of the reference over the candidates' configs. Both
paths are differentiable in every leaf (grad/vmap/jit), equal to the
reference up to float rounding (tests/sim/test_learnable.py), and take the
backward options of :mod:`kdiff.sim.backprop`. A candidate without
memberships gives the Conclusions' own rollouts.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from kdiff.config import Config, with_parameters
from kdiff.model.learnable import Learnable
from kdiff.sim import backprop, kernel
from kdiff.sim.reference import clearance_deficit, rollout
from kdiff.sim.types import Metrics, Trajectory
from kdiff.world.scenario import Scenario


def _controllers(config: Config, population: Learnable):
    """Per candidate ``(avoid, goal)`` FuzzyParams, leaves with leading P."""

    def one(p):
        ctrl = with_parameters(config, p).controller
        return ctrl.avoid, ctrl.goal

    return jax.vmap(one)(population)


def _kernel_run(config, scenarios, avoid, goal, record, gradient, margin=None):
    return kernel.rollout(
        config,
        scenarios,
        avoid.conclusions,
        goal=goal.conclusions,
        avoid_sets=(avoid.centers, avoid.widths),
        goal_sets=(goal.centers, goal.widths),
        record=record,
        gradient=gradient,
        clearance_margin_mm=margin,
    )


@functools.partial(jax.jit, static_argnames=("record", "fast"))
def _population(
    config, scenarios, population, record, fast, gradient=None, margin=None
):
    pop = jax.tree_util.tree_leaves(population)[0].shape[0]
    batch = scenarios.start.shape[0]
    if not fast:

        def per_set(p):
            cfg = with_parameters(config, p)
            return jax.vmap(lambda sc: rollout(cfg, sc, gradient))(scenarios)

        traj, metrics = jax.vmap(per_set)(population)
        out = (traj if record else None), metrics
        return out if margin is None else (*out, clearance_deficit(traj, margin))
    if pop == 1:  # one controller for the whole batch: the kernel's shared path
        cfg = with_parameters(
            config, jax.tree_util.tree_map(lambda v: v[0], population)
        )
        out = kernel.rollout(
            cfg,
            scenarios,
            record=record,
            gradient=gradient,
            clearance_margin_mm=margin,
        )
        return jax.tree_util.tree_map(lambda a: a[None], out)
    avoid, goal = _controllers(config, population)

    def tile(v):  # candidate p's copy for each of the B robots of its row
        return jnp.repeat(v, batch, axis=0)

    tiled = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (pop,) + a.shape).reshape((-1,) + a.shape[1:]),
        scenarios,
    )
    avoid, goal = jax.tree_util.tree_map(tile, (avoid, goal))
    out = _kernel_run(config, tiled, avoid, goal, record, gradient, margin)
    return jax.tree_util.tree_map(lambda a: a.reshape((pop, batch) + a.shape[1:]), out)


def rollout_learnable(
    config: Config,
    scenarios: Scenario,
    population: Learnable,
    *,
    record: bool = True,
    fast: bool | None = None,
    gradient: backprop.GradientOptions | None = None,
    clearance_margin_mm=None,
) -> tuple[Trajectory | None, Metrics]:
    """Every candidate of ``population`` (leading axis P) on every scenario.

    Args:
        config: the configuration the candidates are written into.
        scenarios: a Scenario batch, start (B, 3).
        population: a :class:`Learnable` whose leaves have a leading axis P.
        record: also return the per-step rows (else None in their place).
        fast: force (True) or forbid (False) the fast kernel; None picks it
            where :func:`kdiff.sim.kernel.supports` the config.
        gradient: backward-pass options (:mod:`kdiff.sim.backprop`).
        clearance_margin_mm: also return the clearance deficit, as
            :func:`kdiff.sim.rollout_batch`'s.

    Returns:
        ``(trajectory or None, metrics)`` with leading axes (P, B); with
        ``clearance_margin_mm``, ``(trajectory or None, metrics, deficit)``.
    """
    if scenarios.start.ndim != 2 or scenarios.start.shape[-1] != 3:
        raise ValueError(
            "scenarios.start must have shape (batch, 3), got "
            f"{tuple(scenarios.start.shape)}"
        )
    if not isinstance(population, Learnable):
        raise ValueError(
            f"population must be a kdiff.model.Learnable, got {type(population)}"
        )
    supported = kernel.supports(config)
    if fast and not supported:
        raise ValueError("fast=True but kdiff.sim.kernel.supports(config) is False")
    gradient = backprop.check(gradient)
    if gradient is not None and gradient.off:
        gradient = None
    use_fast = supported if fast is None else fast
    return _population(
        config,
        scenarios,
        population,
        record,
        use_fast,
        gradient,
        clearance_margin_mm,
    )


@functools.partial(jax.jit, static_argnames=("fast",))
def _pairs(config, scenarios, population, fast):
    if not fast:
        return jax.vmap(lambda p, sc: rollout(with_parameters(config, p), sc))(
            population, scenarios
        )
    avoid, goal = _controllers(config, population)
    return _kernel_run(config, scenarios, avoid, goal, True, None)


def rollout_learnable_pairs(
    config: Config, scenarios: Scenario, population: Learnable
) -> tuple[Trajectory, Metrics]:
    """Candidate ``i`` on scenario ``i``: (N,) outputs (the GA's flat batch of
    independent runs, :func:`kdiff.optim.batch.run_batch`); the fast kernel
    where it supports the config, the reference otherwise."""
    n = scenarios.start.shape[0]
    pop = jax.tree_util.tree_leaves(population)[0].shape[0]
    if pop != n:
        raise ValueError(
            f"rollout_learnable_pairs pairs scenario i with candidate i: got {n} "
            f"scenarios and {pop} candidates"
        )
    return _pairs(config, scenarios, population, kernel.supports(config))
