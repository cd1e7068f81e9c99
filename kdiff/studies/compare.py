"""The three optimisers of section 4.2 / Table 2 on one scenario, side by side.

For one scenario and configuration, :func:`compare_methods` runs the
:data:`METHODS`, every one but the first through the one driver
(:func:`kdiff.optim.run`):

- ``unoptimised``: the hand-designed conclusions, one rollout;
- ``online_gradient``: the paper's online rule, eq. (9)-(10)
  (:func:`kdiff.optim.online.online`), over a grid of step sizes ``eps``
  and ``episodes`` repeated runs that carry the adapted conclusions over; the
  result is the best adapting run that reaches the target without collision
  (its distance is that of the run *during* which the rule adapted, as in the
  paper);
- ``full_horizon_gradient``: :func:`kdiff.optim.full_horizon.full_horizon` (Adam with a
  cosine-decayed rate through the whole rollout);
- ``ga``: :func:`kdiff.optim.genetic.genetic` over several seeds (mean and spread),
  plus optionally evosax's SimpleGA as an outside check;

and reports, for each, the distance travelled when the optimised conclusions
are re-simulated with the configuration's own (hard) gate, whether that run
reached the target without collision, and the robot-steps the method spent.
All methods minimise the same :mod:`kdiff.optim.objective` cost.

:func:`compare_rows` runs the same on several scenarios of the same shapes
(Table 2's rows) with every optimiser's runs batched
(:func:`kdiff.studies.protocol.run_batched`): the full-horizon gradient of
every row as one vmapped batch, each stochastic method's rows x seeds as
another (a wall time per run is then the batch's over its runs).

The equal-budget protocol that compares them (seeds, budgets, wall time,
paired intervals, the tuned gradient method) is :mod:`kdiff.studies.protocol`.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import NamedTuple

import jax
import numpy as np

from kdiff import optim, sim
from kdiff.config import Config, with_conclusions
from kdiff.model.controllers import Conclusions
from kdiff.optim.full_horizon import cosine_adam, full_horizon
from kdiff.optim.ga import core as ga
from kdiff.optim.genetic import default_ga_params, genetic, optimize_evosax
from kdiff.optim.objective import ObjectiveWeights, conclusion_cost
from kdiff.optim.online import Adapt, online, online_rollout
from kdiff.studies.protocol import (
    GradientGASpec,
    GradientSpec,
    MemeticSpec,
    run_batched,
    run_seeds,
)
from kdiff.world.scenario import Scenario

METHODS = ("unoptimised", "online_gradient", "full_horizon_gradient", "ga")


@dataclasses.dataclass(frozen=True)
class Budgets:
    """Per-method effort (the robot-steps follow from these and max_steps).

    Attributes:
        online_eps: step sizes of the online rule tried.
        online_episodes: repeated adapting runs per step size.
        online_method: gradient used by the online rule.
        full_horizon_iterations: Adam steps of the full-horizon method.
        full_horizon_lr: Adam's initial learning rate, mm/s per step, decayed
            by a cosine schedule to a tenth of it over the iterations
            (:func:`kdiff.optim.full_horizon.cosine_adam`).
        full_horizon_gate: gate of the rollout the gradient is taken through
            (None: the evaluated config's own; see :mod:`kdiff.optim.full_horizon`).
        ga_generations: GA generations.
        ga_params: GA settings (default :func:`kdiff.optim.genetic.default_ga_params`
            with a population of 32); evosax's SimpleGA uses the same
            population size and mutation std.
        ga_seeds: independent GA runs.
        evosax: also run evosax's SimpleGA (if installed).
    """

    online_eps: tuple[float, ...] = (0.001, 0.003, 0.01, 0.03, 0.1)
    online_episodes: int = 3
    online_method: str = "autodiff"
    full_horizon_iterations: int = 200
    full_horizon_lr: float = 5.0
    full_horizon_gate: str | None = None
    ga_generations: int = 40
    ga_params: ga.GAParams = default_ga_params(population_size=32)
    ga_seeds: int = 3
    evosax: bool = True


class MethodResult(NamedTuple):
    distance_mm: float
    reached: bool
    collided: bool
    cost: float
    robot_steps: int
    conclusions: Conclusions  # NumPy leaves
    history: dict | None  # {"robot_steps": (n,), "best_cost": (n,) or (seeds, n)}


_metrics = jax.jit(sim.metrics_only)
_cost = jax.jit(conclusion_cost)


def resimulate(
    config: Config, scenario: Scenario, conclusions: Conclusions
) -> sim.Metrics:
    """Metrics of a plain rollout with the given conclusions."""
    return _metrics(with_conclusions(config, conclusions), scenario)


def _result(config, scenario, conclusions, robot_steps, history, weights):
    m = resimulate(config, scenario, conclusions)
    cost = float(_cost(conclusions, config, scenario, weights))
    return MethodResult(
        distance_mm=float(m.path_length_mm),
        reached=bool(m.reached),
        collided=bool(m.collided),
        cost=cost,
        robot_steps=int(robot_steps),
        conclusions=jax.tree_util.tree_map(np.asarray, conclusions),
        history=history,
    )


@functools.partial(jax.jit, static_argnames=("method", "adapt"))
def _online_episode(config, scenario, eps, method, adapt):
    _, metrics, _ = online_rollout(config, scenario, eps, method, adapt)
    return metrics


def online_search(
    config: Config,
    scenario: Scenario,
    budgets: Budgets,
    x0: Conclusions | None = None,
) -> MethodResult:
    """The online rule over the eps grid and repeated episodes (see module doc).

    ``x0``: the adapted rule bases and where they start (default: the
    config's own, both).
    """
    x0 = Conclusions.of(config.controller) if x0 is None else x0
    opt = online(
        config,
        scenario,
        eps_grid=budgets.online_eps,
        episodes=budgets.online_episodes,
        method=budgets.online_method,
    )
    num_runs = len(budgets.online_eps) * budgets.online_episodes
    res = optim.run(opt, jax.random.key(0), x0, num_runs)
    if np.isfinite(res.best_cost):
        best = int(np.argmin(res.history["cost"]))
        return MethodResult(
            res.best_cost,
            True,
            False,
            float("nan"),
            res.robot_steps,
            res.best,
            {"eps": budgets.online_eps[best // budgets.online_episodes]},
        )
    # No adapting run succeeded: report the first one honestly.
    eps = budgets.online_eps[0]
    m = _online_episode(
        with_conclusions(config, x0),
        scenario,
        eps,
        budgets.online_method,
        Adapt.of(x0),
    )
    return MethodResult(
        float(m.path_length_mm),
        bool(m.reached),
        bool(m.collided),
        float("nan"),
        res.robot_steps,
        jax.tree_util.tree_map(np.asarray, x0),
        {"eps": eps},
    )


def seed_keys(key: jax.Array, budgets: Budgets) -> list[jax.Array]:
    """The keys of the ``budgets.ga_seeds`` seeds every stochastic method runs
    from (seed ``s`` of the GA and of a gradient method share key ``s``, so
    their difference is paired)."""
    return list(jax.random.split(key, budgets.ga_seeds))


def compare_methods(
    key: jax.Array,
    config: Config,
    scenario: Scenario,
    budgets: Budgets = Budgets(),
    weights: ObjectiveWeights = ObjectiveWeights(),
    x0: Conclusions | None = None,
    progress=print,
    gradients: Sequence[GradientSpec | MemeticSpec | GradientGASpec] = (),
) -> dict[str, MethodResult]:
    """Run every method on one scenario; see the module docstring.

    ``x0``: the adapted rule bases and their starting conclusions (default:
    the config's own, both). ``progress``: called with one line per method.
    ``gradients``: also run these gradient methods (specs of
    :mod:`kdiff.studies.protocol`), each with the GA's seeds (paired by index)
    and as many steps as fit the GA's robot-steps (``results[spec.name]``,
    one per seed; its history ``results[spec.name + "_history"]``). The
    GA's (``results["ga_history"]``) and their histories carry ``wall_s``
    (:func:`kdiff.studies.protocol.run_seeds`).
    """
    x0 = Conclusions.of(config.controller) if x0 is None else x0
    problem = (config, scenario, weights)
    results: dict[str, MethodResult] = {
        "unoptimised": _result(
            config, scenario, x0, config.sim.max_steps, None, weights
        )
    }
    progress("    online gradient rule")
    results["online_gradient"] = online_search(config, scenario, budgets, x0)
    progress("    full-horizon gradient")
    results["full_horizon_gradient"] = _full_horizon(key, problem, budgets, x0)
    progress("    genetic algorithm")
    ga_optimizer = genetic(config, scenario, budgets.ga_params, weights=weights)
    keys = seed_keys(key, budgets)
    runs = run_seeds(ga_optimizer, keys, x0, budgets.ga_generations, problem=problem)
    results["ga"] = _per_seed(problem, runs)
    results["ga_history"] = runs.history
    for spec in gradients:
        progress(f"    {spec.name} (gradient method, the GA's budget)")
        n = spec.num_steps(config, scenario, runs.robot_steps)
        opt = spec.optimizer(config, scenario, n, weights, x0=x0)
        grad = run_seeds(opt, keys, x0, n, problem=problem)
        results[spec.name] = _per_seed(problem, grad)
        results[f"{spec.name}_history"] = grad.history
    if budgets.evosax:
        evx = _evosax(key, problem, budgets, x0)
        if evx is not None:
            results["evosax_ga"] = evx
    return results


def compare_rows(
    keys: Sequence[jax.Array],
    config: Config,
    scenarios: Sequence[Scenario],
    budgets: Budgets = Budgets(),
    weights: ObjectiveWeights = ObjectiveWeights(),
    x0: Conclusions | None = None,
    progress=print,
    gradients: Sequence[GradientSpec | MemeticSpec | GradientGASpec] = (),
    works: list | None = None,
) -> list[dict[str, MethodResult]]:
    """:func:`compare_methods` of each scenario (its key ``keys[i]``), the
    optimisers' runs of every row batched (the module doc).

    The results per row are :func:`compare_methods`' (to
    :func:`kdiff.optim.run_batch`'s tolerance), but for the wall times: each
    a batch's over its runs. ``works`` (a list) collects one ``(method,
    BatchWork)`` per batch.
    """
    x0 = Conclusions.of(config.controller) if x0 is None else x0
    problems = [(config, sc, weights) for sc in scenarios]
    rows: list[dict] = []
    for problem in problems:
        sc = problem[1]
        progress(f"    unoptimised and online gradient rule, row {len(rows) + 1}")
        rows.append(
            {
                "unoptimised": _result(
                    config, sc, x0, config.sim.max_steps, None, weights
                ),
                "online_gradient": online_search(config, sc, budgets, x0),
            }
        )
    progress(f"    full-horizon gradient, {len(rows)} rows as one batch")
    for row, fh in zip(
        rows, _full_horizons(keys, problems, budgets, x0, works), strict=True
    ):
        row["full_horizon_gradient"] = fh
    progress("    genetic algorithm, rows x seeds as one batch")
    seeds = [seed_keys(k, budgets) for k in keys]
    opts = [genetic(config, sc, budgets.ga_params, weights=weights) for sc in scenarios]
    runs = run_batched(opts, seeds, x0, budgets.ga_generations, problems=problems)
    _collect(works, "ga", runs)
    for row, problem, r in zip(rows, problems, runs, strict=True):
        row["ga"] = _per_seed(problem, r)
        row["ga_history"] = r.history
    for spec in gradients:
        progress(f"    {spec.name} (gradient method, the GA's budget), one batch")
        steps = {
            spec.num_steps(config, sc, r.robot_steps)
            for sc, r in zip(scenarios, runs, strict=True)
        }
        (n,) = steps  # the rows' shapes agree, so do their budgets
        opts = [spec.optimizer(config, sc, n, weights, x0=x0) for sc in scenarios]
        grads = run_batched(opts, seeds, x0, n, problems=problems)
        _collect(works, spec.name, grads)
        for row, problem, g in zip(rows, problems, grads, strict=True):
            row[spec.name] = _per_seed(problem, g)
            row[f"{spec.name}_history"] = g.history
    if budgets.evosax:
        for row, key, problem in zip(rows, keys, problems, strict=True):
            evx = _evosax(key, problem, budgets, x0)
            if evx is not None:
                row["evosax_ga"] = evx
    return rows


def _collect(works, name: str, runs) -> None:
    if works is not None:
        works.append((name, runs[0].work))


def _full_horizon_of(problem, budgets: Budgets):
    """The full-horizon gradient on ``problem`` with the budgets' cosine Adam
    (one optimiser, run alone or batched)."""
    config, scenario, weights = problem
    return full_horizon(
        config,
        scenario,
        optimizer=cosine_adam(budgets.full_horizon_lr, budgets.full_horizon_iterations),
        weights=weights,
        gradient_gate=budgets.full_horizon_gate,
    )


def _full_horizons(keys, problems, budgets: Budgets, x0, works) -> list[MethodResult]:
    """:func:`_full_horizon` of every problem (its key) as one batch."""
    opts = [_full_horizon_of(problem, budgets) for problem in problems]
    runs = run_batched(
        opts,
        [[k] for k in keys],
        x0,
        budgets.full_horizon_iterations,
        problems=problems,
    )
    _collect(works, "full_horizon_gradient", runs)
    out = []
    for (config, scenario, weights), r in zip(problems, runs, strict=True):
        history = {
            "robot_steps": r.history["robot_steps"],
            "best_cost": r.history["best_cost"][0],
        }
        out.append(
            _result(config, scenario, r.best[0], r.robot_steps, history, weights)
        )
    return out


def _per_seed(problem, runs) -> list[MethodResult]:
    """One re-simulated :class:`MethodResult` per seed of ``runs``."""
    config, scenario, weights = problem
    return [
        _result(config, scenario, b, runs.robot_steps, None, weights) for b in runs.best
    ]


def _full_horizon(key, problem, budgets: Budgets, x0) -> MethodResult:
    """:func:`kdiff.optim.full_horizon.full_horizon` with the budgets' cosine Adam."""
    config, scenario, weights = problem
    fh = optim.run(
        _full_horizon_of(problem, budgets),
        key,
        x0,
        budgets.full_horizon_iterations,
        problem=problem,
    )
    history = {k: fh.history[k] for k in ("robot_steps", "best_cost")}
    return _result(config, scenario, fh.best, fh.robot_steps, history, weights)


def _evosax(key, problem, budgets: Budgets, x0) -> MethodResult | None:
    """evosax's SimpleGA as an outside check, or None when not installed."""
    config, scenario, weights = problem
    try:
        evx = optimize_evosax(
            key,
            config,
            scenario,
            num_generations=budgets.ga_generations,
            population_size=budgets.ga_params.population_size,
            mutation_std_mm_s=float(budgets.ga_params.mutation_std),
            x0=x0,
            weights=weights,
        )
    except ImportError:
        return None
    history = {k: evx.history[k] for k in ("robot_steps", "best_cost")}
    return _result(config, scenario, evx.best, evx.robot_steps, history, weights)
