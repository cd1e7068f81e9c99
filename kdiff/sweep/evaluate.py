"""Evaluation of one row: a configuration on one scenario, by one evaluator.

Evaluators (``SweepSpec.evaluator``): ``"rollout"`` is
:func:`kdiff.sim.rollout`; ``"online"`` is :func:`kdiff.optim.online.online_rollout`
with ``eps`` (adds ``online_max_change_mm_s``, the largest change of a
conclusion); ``"ga"`` runs :mod:`kdiff.optim.ga.core` on the 54 avoidance conclusions of
the row's own scenario and reports the metrics of the best conclusions found
(adds ``ga_initial_cost``, ``ga_best_cost``, ``ga_evaluations``).

:func:`make_row_fn` is the single-row function the runner vmaps; the row's
PRNG key (the GA's) depends on its (point, scenario) ids only, never on the
chunk or the device.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

from kdiff import config as config_mod
from kdiff import sim
from kdiff.model.controllers import Conclusions
from kdiff.optim import objective
from kdiff.optim.ga import core as ga
from kdiff.optim.online import online_rollout
from kdiff.sweep.paths import apply_point
from kdiff.sweep.target import SweepTarget
from kdiff.world.geometry import safe_norm
from kdiff.world.scenario import Scenario

EVALUATORS = ("rollout", "online", "ga")
METRIC_COLUMNS = sim.Metrics._fields
ID_COLUMNS = ("point", "scenario")
DERIVED_COLUMNS = (
    "success",
    "straight_mm",
    "excess_straight",
    "shortest_mm",
    "excess_shortest",
)


def _metrics_dict(metrics: sim.Metrics) -> dict:
    return dict(metrics._asdict())


def _evaluate_rollout(target: SweepTarget, key: jax.Array) -> dict:
    del key
    return _metrics_dict(sim.metrics_only(target.config, target.scenario))


def _evaluate_online(target: SweepTarget, key: jax.Array) -> dict:
    del key
    s = target.online
    _, metrics, ctrl = online_rollout(
        target.config, target.scenario, s.eps, s.method, s.selection
    )
    base = target.config.controller
    change = jnp.maximum(
        jnp.max(jnp.abs(ctrl.avoid.conclusions - base.avoid.conclusions)),
        jnp.max(jnp.abs(ctrl.goal.conclusions - base.goal.conclusions)),
    )
    return _metrics_dict(metrics) | {"online_max_change_mm_s": change}


def _evaluate_ga(target: SweepTarget, key: jax.Array) -> dict:
    cfg, sc, s = target.config, target.scenario, target.ga
    params = s.bounded_params()
    shape = cfg.controller.avoid.conclusions.shape
    x0 = jnp.asarray(cfg.controller.avoid.conclusions).reshape(-1)

    def cost(x):
        return objective.conclusion_cost(Conclusions(avoid=x.reshape(shape)), cfg, sc)

    fitness = jax.vmap(cost)
    init_key, run_key = jax.random.split(key)
    state = ga.init(init_key, x0, params, fitness, init_std=s.init_std)
    initial_cost = state.fitness[0]
    generations = s.generations(cfg.sim.max_steps)
    state, _ = ga.run(run_key, state, params, fitness, generations)
    best = config_mod.with_conclusions(
        cfg, Conclusions(avoid=state.best_params.reshape(shape))
    )
    metrics = sim.metrics_only(best, sc)
    return _metrics_dict(metrics) | {
        "ga_initial_cost": initial_cost,
        "ga_best_cost": state.best_fitness,
        "ga_evaluations": state.evaluations,
    }


_EVALUATE = {
    "rollout": _evaluate_rollout,
    "online": _evaluate_online,
    "ga": _evaluate_ga,
}


def rollouts_in_flight(spec_or_target, evaluator: str) -> int:
    """Rollouts one row runs at once (the GA evaluates a population)."""
    if evaluator == "ga":
        return int(spec_or_target.ga.params.population_size)
    return 1


def robot_steps_per_row(target: SweepTarget, evaluator: str) -> int:
    """Robot-steps one row simulates (every rollout runs its full budget)."""
    steps = target.config.sim.max_steps
    if evaluator == "ga":
        s = target.ga.params
        evaluations = s.population_size + target.ga.generations(steps) * (
            s.population_size - s.num_elites
        )
        return (evaluations + 1) * steps  # + the final rollout of the best
    return steps


def make_row_fn(
    base: SweepTarget,
    axes: Sequence,
    evaluator: str,
    derive: Sequence[str] = ("avoid_universe",),
) -> Callable:
    """The single-row function ``(values, scenario, point, scen_id) -> dict``.

    ``base`` carries the static values of its group; ``values`` holds one
    scalar per traced axis. The row key (GA) is
    ``fold_in(fold_in(key(ga.seed), point), scen_id)``.
    """
    evaluate = _EVALUATE[evaluator]
    axes = tuple(axes)

    def row(values: dict, scenario: Scenario, point, scen_id) -> dict:
        start = dataclasses.replace(base, scenario=scenario)
        target = apply_point(start, axes, values, derive)
        key = jax.random.fold_in(
            jax.random.fold_in(jax.random.key(base.ga.seed), point), scen_id
        )
        out = evaluate(target, key)
        sc = target.scenario
        out["straight_mm"] = safe_norm(sc.target - sc.start[:2])
        return out

    return row
