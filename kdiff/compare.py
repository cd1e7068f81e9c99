"""The three optimisers of section 4.2 / Table 2 on one scenario, side by side.

For one scenario and configuration, :func:`compare_methods` runs the
:data:`OPTIMIZERS`, every one but the first through the one driver
(:func:`kdiff.optim.run`):

- ``unoptimised``: the hand-designed conclusions, one rollout;
- ``online_gradient``: the paper's online rule, eq. (9)-(10)
  (:func:`kdiff.online.online`), over a grid of step sizes ``eps``
  and ``episodes`` repeated runs that carry the adapted conclusions over; the
  result is the best adapting run that reaches the target without collision
  (its distance is that of the run *during* which the rule adapted, as in the
  paper);
- ``full_horizon_gradient``: :func:`kdiff.trajopt.full_horizon` (Adam with a
  cosine-decayed rate through the whole rollout);
- ``ga``: :func:`kdiff.evolve.genetic` over several seeds (mean and spread),
  plus optionally evosax's SimpleGA as an outside check;

and reports, for each, the distance travelled when the optimised conclusions
are re-simulated with the configuration's own (hard) gate, whether that run
reached the target without collision, and the robot-steps the method spent.
All methods minimise the same :mod:`kdiff.objective` cost.

Equal budgets: :func:`best_at_budget` reads a method's best cost after a
given number of simulated robot-steps off its history, so the gradient and the
GA can be compared at the same simulation budget, not only at convergence.

The fair comparison protocol (issue 11; :mod:`experiments.table2`):

- every stochastic method runs for several seeds (:func:`run_seeds`), each
  to the largest budget; its best-so-far at every smaller robot-step budget
  is read off that one history (:func:`best_at_budget`), and its best at a
  wall-clock time off the same history with the step's wall time
  (:func:`best_at_time`; the compilation is paid by a warm-up run first and
  is not counted);
- per row: the median over seeds and a percentile-bootstrap interval of the
  mean paired difference (seed ``s`` of the method minus seed ``s`` of the
  GA) against the GA (:func:`paired_difference`);
- the gradient method is chosen, and its hyperparameters tuned, on tasks
  that are not the compared rows (:func:`tune`), among
  :class:`GradientSpec` candidates run through
  :func:`kdiff.optim.multistart.k_adam`.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import numpy as np

from kdiff import evolve, ga, online, optim, sim, stats, trajopt
from kdiff.config import Config, with_conclusions
from kdiff.controllers import Conclusions
from kdiff.objective import (
    ObjectiveWeights,
    conclusion_cost,
    robot_steps_per_evaluation,
)
from kdiff.optim.multistart import k_adam
from kdiff.scenario import Scenario

OPTIMIZERS = ("unoptimised", "online_gradient", "full_horizon_gradient", "ga")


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
            (:func:`kdiff.trajopt.cosine_adam`).
        full_horizon_gate: gate of the rollout the gradient is taken through
            (None: the evaluated config's own; see :mod:`kdiff.trajopt`).
        ga_generations: GA generations.
        ga_params: GA settings (default :func:`kdiff.evolve.default_ga_params`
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
    ga_params: ga.GAParams = evolve.default_ga_params(population_size=32)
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
    _, metrics, _ = online.online_rollout(config, scenario, eps, method, adapt)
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
    opt = online.online(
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
        online.Adapt.of(x0),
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


def compare_methods(
    key: jax.Array,
    config: Config,
    scenario: Scenario,
    budgets: Budgets = Budgets(),
    weights: ObjectiveWeights = ObjectiveWeights(),
    x0: Conclusions | None = None,
    progress=print,
    gradient: GradientSpec | None = None,
) -> dict[str, MethodResult]:
    """Run every method on one scenario; see the module docstring.

    ``x0``: the adapted rule bases and their starting conclusions (default:
    the config's own, both). ``progress``: called with one line per method.
    ``gradient``: also run this batched gradient method, with the GA's seeds
    (paired by index) and as many steps as fit the GA's robot-steps
    (``results[gradient.name]``, one per seed; ``results["gradient_history"]``).
    The GA's and its histories carry ``wall_s`` (:func:`run_seeds`).
    """
    results: dict[str, MethodResult] = {}
    x0 = Conclusions.of(config.controller) if x0 is None else x0
    problem = (config, scenario, weights)
    results["unoptimised"] = _result(
        config, scenario, x0, config.sim.max_steps, None, weights
    )
    progress("    online gradient rule")
    results["online_gradient"] = online_search(config, scenario, budgets, x0)
    progress("    full-horizon gradient")
    fh = optim.run(
        trajopt.full_horizon(
            config,
            scenario,
            optimizer=trajopt.cosine_adam(
                budgets.full_horizon_lr, budgets.full_horizon_iterations
            ),
            weights=weights,
            gradient_gate=budgets.full_horizon_gate,
        ),
        key,
        x0,
        budgets.full_horizon_iterations,
        problem=problem,
    )
    results["full_horizon_gradient"] = _result(
        config,
        scenario,
        fh.best,
        fh.robot_steps,
        {
            "robot_steps": fh.history["robot_steps"],
            "best_cost": fh.history["best_cost"],
        },
        weights,
    )
    progress("    genetic algorithm")
    genetic = evolve.genetic(config, scenario, budgets.ga_params, weights=weights)
    seed_keys = list(jax.random.split(key, budgets.ga_seeds))
    runs = run_seeds(genetic, seed_keys, x0, budgets.ga_generations, problem=problem)
    results["ga"] = [  # one MethodResult per seed
        _result(config, scenario, b, runs.robot_steps, None, weights) for b in runs.best
    ]
    results["ga_history"] = runs.history
    if gradient is not None:
        progress(f"    {gradient.name} (batched gradient, the GA's budget)")
        n = gradient.num_steps(config, scenario, runs.robot_steps)
        grad = run_seeds(
            gradient.optimizer(config, scenario, n, weights),
            seed_keys,
            x0,
            n,
            problem=problem,
        )
        results[gradient.name] = [
            _result(config, scenario, b, grad.robot_steps, None, weights)
            for b in grad.best
        ]
        results["gradient_history"] = grad.history
    if budgets.evosax:
        try:
            evx = evolve.optimize_evosax(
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
            evx = None
        if evx is not None:
            results["evosax_ga"] = _result(
                config,
                scenario,
                evx.best,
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


def best_at_time(history: dict, seconds: float) -> np.ndarray:
    """Best cost reached within ``seconds`` of wall time, one per seed.

    ``history["wall_s"]`` (seeds, n): the wall time at the end of each step
    (:func:`run_seeds`); NaN for a seed whose first step ended later.
    """
    wall = np.atleast_2d(np.asarray(history["wall_s"]))
    best = np.atleast_2d(np.asarray(history["best_cost"]))
    out = np.full(wall.shape[0], np.nan)
    for s in range(wall.shape[0]):
        idx = np.searchsorted(wall[s], seconds, side="right") - 1
        if idx >= 0:
            out[s] = best[s, idx]
    return out


class SeedRuns(NamedTuple):
    """Several seeds of one optimiser on one problem (:func:`run_seeds`)."""

    best: list  # one Conclusions (NumPy leaves) per seed
    history: dict  # robot_steps (n,), best_cost (seeds, n), wall_s (seeds, n)
    robot_steps: int  # spent by each seed


def run_seeds(
    opt: optim.Optimizer,
    keys: Sequence[jax.Array],
    x0: Conclusions,
    num_steps: int,
    *,
    problem=None,
    clock: Callable[[], float] = time.perf_counter,
) -> SeedRuns:
    """``opt`` from ``x0`` for ``num_steps`` steps, once per key.

    A one-step warm-up run compiles the step first (a Partial step of the
    same shapes compiles once for every row, :mod:`kdiff.optim.driver`), so
    the wall times are those of the optimisation, not of XLA. Every step of
    these optimisers does the same work (a fixed batch of rollouts), so the
    wall time at the end of step ``i`` is ``(i + 1) / num_steps`` of the run's.
    """
    optim.run(opt, keys[0], x0, 1, problem=problem)
    best, costs, walls = [], [], []
    steps = None
    for key in keys:
        t0 = clock()
        res = optim.run(opt, key, x0, num_steps, problem=problem)
        seconds = clock() - t0
        best.append(res.best)
        costs.append(res.history["best_cost"])
        walls.append(seconds * np.arange(1, num_steps + 1) / num_steps)
        steps = res.history["robot_steps"]
    history = {
        "robot_steps": np.asarray(steps, float),
        "best_cost": np.stack(costs),
        "wall_s": np.stack(walls),
    }
    return SeedRuns(best, history, int(steps[-1]))


def paired_difference(
    key: jax.Array, costs, ga_costs, confidence: float = 0.95
) -> stats.Interval:
    """Bootstrap interval of the mean paired difference ``costs - ga_costs``.

    Seed ``s`` of a method is paired with seed ``s`` of the GA (same seed
    index, so the same row and budget); negative: the method is cheaper.
    :func:`kdiff.stats.bootstrap_mean_interval` on the differences.
    """
    a, b = np.asarray(costs, float), np.asarray(ga_costs, float)
    if a.shape != b.shape:
        raise ValueError(
            f"costs and ga_costs must pair seed for seed, got shapes "
            f"{a.shape} and {b.shape}"
        )
    return stats.bootstrap_mean_interval(key, a - b, confidence)


@dataclasses.dataclass(frozen=True)
class GradientSpec:
    """A batched gradient method: :func:`kdiff.optim.multistart.k_adam` settings.

    Attributes:
        name: the method's name in tables (``method`` column).
        estimator: a name of :data:`kdiff.estimators.ESTIMATORS`.
        num_starts: K, Adam runs in one vmapped step.
        num_samples: N, perturbed rollouts per gradient estimate.
        sigma_mm_s: the smoothing std (mm/s).
        learning_rate: Adam's initial rate (mm/s per step), cosine-decayed.
        gradient_gate: gate the gradients are taken through.
        fast: the perturbed batch through :func:`kdiff.sim.rollout_batch`
            (True) or ``vmap(rollout)`` (False). Off by default: at
            K (N + 1) = 17 rollouts a step vmap(rollout) measured 2.5x faster
            on 2 CPU cores, and compiled faster (experiments/bench_optim.py
            has both; the fast kernel pays off from a few hundred rollouts).
    """

    name: str
    estimator: str = "smoothed_first_order"
    num_starts: int = 1
    num_samples: int = 16
    sigma_mm_s: float = 40.0
    learning_rate: float = 4.0
    gradient_gate: str | None = "straight_through"
    fast: bool = False

    def robot_steps_per_step(self, config: Config, scenario: Scenario) -> int:
        """Robot-steps of one step (N rollouts and the iterate, K times)."""
        n = 1 if self.estimator == "first_order" else self.num_samples
        return self.num_starts * (n + 1) * robot_steps_per_evaluation(config, scenario)

    def num_steps(self, config: Config, scenario: Scenario, budget: float) -> int:
        """Steps that fit ``budget`` robot-steps (at least 1)."""
        return max(1, int(budget // self.robot_steps_per_step(config, scenario)))

    def optimizer(
        self,
        config: Config,
        scenario: Scenario,
        num_steps: int,
        weights: ObjectiveWeights = ObjectiveWeights(),
    ) -> optim.Optimizer:
        return k_adam(
            config,
            scenario,
            num_steps=num_steps,
            num_starts=self.num_starts,
            estimator=self.estimator,
            num_samples=self.num_samples,
            sigma_mm_s=self.sigma_mm_s,
            learning_rate=self.learning_rate,
            gradient_gate=self.gradient_gate,
            evaluate_center=True,
            weights=weights,
            fast=self.fast,
            name=self.name,
        )


def tune(
    key: jax.Array,
    candidates: Sequence[GradientSpec],
    config: Config,
    scenarios: Sequence[Scenario],
    budget: float,
    x0: Conclusions | None = None,
    weights: ObjectiveWeights = ObjectiveWeights(),
) -> tuple[GradientSpec, list[dict]]:
    """The candidate with the lowest mean relative cost on tuning tasks.

    Each candidate runs once per scenario to ``budget`` robot-steps; its score
    on a task is its best cost over the unoptimised cost there (so every task
    weighs the same), averaged over the tasks. Returns the winner (ties: the
    first) and one record per candidate and task.
    """
    if not candidates:
        raise ValueError("candidates must hold at least one GradientSpec")
    x0 = Conclusions.of(config.controller) if x0 is None else x0
    records, scores = [], []
    for spec in candidates:
        rel = []
        for t, sc in enumerate(scenarios):
            start = float(_cost(x0, config, sc, weights))
            n = spec.num_steps(config, sc, budget)
            res = optim.run(
                spec.optimizer(config, sc, n, weights),
                jax.random.fold_in(key, t),
                x0,
                n,
            )
            rel.append(res.best_cost / start)
            records.append(
                {
                    "candidate": spec.name,
                    "task": t,
                    "start_cost": start,
                    "best_cost": res.best_cost,
                    "robot_steps": res.robot_steps,
                }
            )
        scores.append(float(np.mean(rel)))
    return candidates[int(np.argmin(scores))], records


def matching_generations(
    ga_params: ga.GAParams, min_generations: int, rollouts_per_step: int
) -> int:
    """The fewest GA generations >= ``min_generations`` spending a whole number
    of a gradient method's steps.

    The GA evaluates ``P + (P - E) G`` candidates in ``G`` generations
    (population P, E elites); a gradient step, ``rollouts_per_step``. With
    such a ``G`` both methods spend exactly the same robot-steps. ValueError
    when no ``G`` works (``gcd(P - E, rollouts_per_step)`` must divide ``P``).
    """
    p, e = int(ga_params.population_size), int(ga_params.num_elites)
    for g in range(min_generations, min_generations + rollouts_per_step + 1):
        if (p + (p - e) * g) % rollouts_per_step == 0:
            return g
    raise ValueError(
        f"no GA generation count from {min_generations} spends a multiple of "
        f"{rollouts_per_step} rollouts with population {p} and {e} elites"
    )
