"""The three optimisers of section 4.2 / Table 2 on one scenario, side by side.

For one scenario and configuration, :func:`compare_methods` runs

- ``unoptimised``: the hand-designed conclusions, one rollout;
- ``online_gradient``: the paper's online rule, eq. (9)-(10)
  (:func:`kdiff.online.online_rollout`), over a grid of step sizes ``eps``
  and ``episodes`` repeated runs that carry the adapted conclusions over; the
  result is the best adapting run that reaches the target without collision
  (its distance is that of the run *during* which the rule adapted, as in the
  paper);
- ``full_horizon_gradient``: :func:`kdiff.trajopt.optimize` (Adam through the
  whole rollout);
- ``ga``: :func:`kdiff.evolve.optimize_ga` over several seeds (mean and
  spread), plus optionally evosax's SimpleGA as an outside check;

and reports, for each, the distance travelled when the optimised conclusions
are re-simulated with the configuration's own (hard) gate, whether that run
reached the target without collision, and the robot-steps the method spent.
All methods minimise the same :mod:`kdiff.objective` cost.

Equal budgets: :func:`best_at_budget` reads a method's best cost after a
given number of simulated robot-steps off its history, so the gradient and the
GA can be compared at the same simulation budget, not only at convergence.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import numpy as np
import optax

from kdiff import evolve, online, sim, trajopt
from kdiff.config import Config, with_conclusions
from kdiff.controllers import Conclusions
from kdiff.objective import ObjectiveWeights, conclusion_cost, default_conclusions
from kdiff.scenario import Scenario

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
            by a cosine schedule to a tenth of it over the iterations.
        full_horizon_gate: gate of the rollout the gradient is taken through
            (None: the evaluated config's own; see :mod:`kdiff.trajopt`).
        ga_generations: GA generations.
        ga_population: GA population size.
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
    ga_population: int = 32
    ga_seeds: int = 3
    evosax: bool = True


class MethodResult(NamedTuple):
    distance_mm: float
    reached: bool
    collided: bool
    cost: float
    robot_steps: int
    conclusions: dict
    history: dict | None  # {"robot_steps": (n,), "best_cost": (n,) or (seeds, n)}


_metrics = jax.jit(sim.metrics_only)
_cost = jax.jit(conclusion_cost)


def resimulate(config: Config, scenario: Scenario, conclusions: dict) -> sim.Metrics:
    """Metrics of a plain rollout with the given conclusions."""
    cfg = with_conclusions(config, Conclusions(**conclusions))
    return _metrics(cfg, scenario)


def _result(config, scenario, conclusions, robot_steps, history, weights):
    m = resimulate(config, scenario, conclusions)
    cost = float(_cost(Conclusions(**conclusions), config, scenario, weights))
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
    _, metrics, ctrl = online.online_rollout(config, scenario, eps, method, adapt)
    return metrics, ctrl


def online_search(
    config: Config, scenario: Scenario, budgets: Budgets, adapt=("avoid", "goal")
) -> MethodResult:
    """The online rule over the eps grid and repeated episodes (see module doc)."""

    def episode(cfg, eps):
        return _online_episode(cfg, scenario, eps, budgets.online_method, tuple(adapt))

    best = None
    steps = 0
    for eps in budgets.online_eps:
        cfg = config
        for _ in range(budgets.online_episodes):
            m, ctrl = episode(cfg, eps)
            steps += config.sim.max_steps
            ok = bool(m.reached) and not bool(m.collided)
            start_conclusions = default_conclusions(cfg, adapt)
            if ok and (best is None or float(m.path_length_mm) < best[0].distance_mm):
                best = (
                    MethodResult(
                        float(m.path_length_mm),
                        True,
                        False,
                        float("nan"),
                        0,
                        jax.tree_util.tree_map(np.asarray, start_conclusions),
                        None,
                    ),
                    eps,
                )
            cfg = dataclasses.replace(cfg, controller=ctrl)
    if best is None:  # no adapting run succeeded: report the first one honestly
        m, _ = episode(config, budgets.online_eps[0])
        return MethodResult(
            float(m.path_length_mm),
            bool(m.reached),
            bool(m.collided),
            float("nan"),
            steps,
            default_conclusions(config, adapt),
            {"eps": budgets.online_eps[0]},
        )
    result, eps = best
    return result._replace(robot_steps=steps, history={"eps": eps})


@functools.cache
def _adam(learning_rate: float, iterations: int):
    # One optimizer object per setting, so full-horizon runs share compilations.
    schedule = optax.cosine_decay_schedule(learning_rate, iterations, alpha=0.1)
    return optax.adam(schedule)


def compare_methods(
    key: jax.Array,
    config: Config,
    scenario: Scenario,
    budgets: Budgets = Budgets(),
    weights: ObjectiveWeights = ObjectiveWeights(),
    adapt=("avoid", "goal"),
    progress=print,
) -> dict[str, MethodResult]:
    """Run every method on one scenario; see the module docstring."""
    results: dict[str, MethodResult] = {}
    x0 = default_conclusions(config, adapt)
    results["unoptimised"] = _result(
        config, scenario, x0, config.sim.max_steps, None, weights
    )
    progress("    online gradient rule")
    results["online_gradient"] = online_search(config, scenario, budgets, adapt)
    progress("    full-horizon gradient")
    fh = trajopt.optimize(
        config,
        scenario,
        num_iterations=budgets.full_horizon_iterations,
        optimizer=_adam(budgets.full_horizon_lr, budgets.full_horizon_iterations),
        adapt=adapt,
        weights=weights,
        gradient_gate=budgets.full_horizon_gate,
    )
    results["full_horizon_gradient"] = _result(
        config,
        scenario,
        fh.best_params,
        fh.robot_steps,
        {
            "robot_steps": fh.history["robot_steps"],
            "best_cost": fh.history["best_cost"],
        },
        weights,
    )
    progress("    genetic algorithm")
    ga_res = evolve.optimize_ga(
        key,
        config,
        scenario,
        num_generations=budgets.ga_generations,
        params=evolve.default_ga_params(
            sum(int(np.size(v)) for v in x0.values()),
            population_size=budgets.ga_population,
        ),
        adapt=adapt,
        weights=weights,
        num_seeds=budgets.ga_seeds,
    )
    per_seed = []
    for s in range(budgets.ga_seeds):
        conc = jax.tree_util.tree_map(lambda a, s=s: a[s], ga_res.best_params)
        per_seed.append(
            _result(config, scenario, conc, ga_res.robot_steps[s], None, weights)
        )
    results["ga"] = per_seed  # one MethodResult per seed
    results["ga_history"] = {
        "robot_steps": ga_res.history["robot_steps"][0],
        "best_cost": ga_res.history["best_cost"],
    }
    if budgets.evosax:
        try:
            evx = evolve.optimize_evosax(
                key,
                config,
                scenario,
                num_generations=budgets.ga_generations,
                population_size=budgets.ga_population,
                adapt=adapt,
                weights=weights,
            )
        except ImportError:
            evx = None
        if evx is not None:
            results["evosax_ga"] = _result(
                config,
                scenario,
                evx.best_params,
                evx.robot_steps,
                {
                    "robot_steps": evx.history["robot_steps"],
                    "best_cost": evx.history["best_cost"],
                },
                weights,
            )
    return results


def best_at_budget(history: dict, robot_steps: float) -> np.ndarray:
    """Best cost reached within ``robot_steps`` (per seed for a 2-D history).

    NaN where the method had not finished its first evaluation by then.
    """
    steps = np.asarray(history["robot_steps"])
    best = np.asarray(history["best_cost"])
    idx = np.searchsorted(steps, robot_steps, side="right") - 1
    if idx < 0:
        return np.full(best.shape[:-1], np.nan)
    return best[..., idx]
