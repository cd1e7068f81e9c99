"""The fair comparison protocol: equal budgets, seeds, tuning, three budgets.

Every optimiser of :mod:`kdiff.optim` records, step by step, its best cost
and what it has simulated (:class:`kdiff.optim.StepInfo`). This module
compares methods on those histories:

- every stochastic method runs for several seeds (:func:`run_seeds`, after a
  warm-up run that pays the compilation), each to the largest budget; its
  best-so-far at any smaller budget is read off that one history;
- per row: the median over seeds and a percentile-bootstrap interval of the
  mean paired difference (seed ``s`` of one method minus seed ``s`` of the
  other, :func:`paired_difference`);
- every method but the paper's GA chooses its settings on tasks that are not
  the compared rows (:func:`tune`), among candidate specs: gradient methods
  (:class:`GradientSpec`, K Adam; :class:`MemeticSpec`; :class:`GradientGASpec`;
  :class:`WarmStartSpec`, a full-horizon descent then a GA or CMA-ES from its
  best) and the strongest derivative-free baselines (:class:`ESSpec`:
  evosax's CMA-ES, separable CMA-ES, OpenAI-ES; with a gradient algorithm,
  Guided ES or a refined CMA-ES, a gradient method), the same tasks and
  budget for all;
- :func:`matching_generations` picks the GA's generation count so that the
  GA and a spec spend the same robot-steps exactly.

Three budgets (every comparison table reports all three):

- forward robot-steps (:func:`best_at_budget`; the repo's rule,
  :func:`kdiff.optim.objective.robot_steps_per_evaluation`): a rollout counts
  its forward steps once, whether or not its gradient is taken;
- robot-step equivalents (:func:`equivalents`, :func:`best_at_equivalents`):
  each value-and-gradient rollout charged its measured time in forward
  rollouts (:func:`kdiff.studies.bench.gradient_cost_ratio`), and the
  rollouts a method leaves out of its count (the gradient GA's re-runs) in
  full;
- wall time per seed, compilation excluded (:func:`best_at_time`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import numpy as np

from kdiff import optim
from kdiff.analysis import stats
from kdiff.config import Config
from kdiff.model.controllers import Conclusions
from kdiff.optim.evolution import (
    GRADIENT_ALGORITHMS,
    evolution_strategy,
    gradients_per_generation,
)
from kdiff.optim.full_horizon import cosine_adam, full_horizon, recent_direction
from kdiff.optim.ga import core as ga
from kdiff.optim.genetic import default_ga_params
from kdiff.optim.gradient_ga import gradient_ga
from kdiff.optim.k_adam import k_adam
from kdiff.optim.memetic import memetic
from kdiff.optim.objective import (
    ObjectiveWeights,
    conclusion_cost,
    robot_steps_per_evaluation,
)
from kdiff.optim.warm_start import warm_start
from kdiff.world.scenario import Scenario

_cost = jax.jit(conclusion_cost)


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
    return _best_within(history, np.asarray(history["wall_s"]), seconds)


def _best_within(history: dict, spent: np.ndarray, limit: float) -> np.ndarray:
    """Per seed, the best cost at the last step whose ``spent`` (seeds, n:
    seconds, or robot-step equivalents) is within ``limit``; NaN for a seed
    whose first step spent more."""
    spent = np.atleast_2d(spent)
    best = np.atleast_2d(np.asarray(history["best_cost"]))
    out = np.full(spent.shape[0], np.nan)
    for s in range(spent.shape[0]):
        idx = np.searchsorted(spent[s], limit, side="right") - 1
        if idx >= 0:
            out[s] = best[s, idx]
    return out


def equivalents(history: dict, ratio: float) -> np.ndarray:
    """Robot-step equivalents spent by the end of each step, (seeds, n).

    ``robot_steps + uncounted_robot_steps + (ratio - 1) *
    gradient_robot_steps`` (:class:`kdiff.optim.StepInfo`): a
    value-and-gradient rollout costs ``ratio`` forward rollouts (``ratio``:
    its value-and-gradient time over its forward time, measured), its
    forward already counted once. A history without the gradient columns
    (a derivative-free method) spends its robot-steps.
    """
    if not (np.isfinite(ratio) and ratio >= 1.0):
        raise ValueError(f"ratio must be a finite number >= 1, got {ratio!r}")
    best = np.atleast_2d(np.asarray(history["best_cost"]))
    steps = np.broadcast_to(np.asarray(history["robot_steps"], float), best.shape)
    graded = np.asarray(history.get("gradient_robot_steps", 0.0), float)
    uncounted = np.asarray(history.get("uncounted_robot_steps", 0.0), float)
    return np.broadcast_to(steps + uncounted + (ratio - 1.0) * graded, best.shape)


def best_at_equivalents(history: dict, budget: float, ratio: float) -> np.ndarray:
    """Best cost reached within ``budget`` robot-step equivalents, one per
    seed (:func:`equivalents`); NaN for a seed whose first step cost more."""
    return _best_within(history, equivalents(history, ratio), budget)


class BatchWork(NamedTuple):
    """What one timed batch of runs simulated, and its seconds
    (:func:`run_batched`, shared by every group of the batch; for
    :func:`run_seeds` one after another, the runs' seconds summed)."""

    runs: int  # R, the runs of the batch
    num_steps: int  # steps of every run
    robot_steps: float  # simulated by all runs: counted and uncounted
    gradient_robot_steps: float  # of those, under value_and_grad
    seconds: float  # the timed batch, from before init, compilation excluded
    # the two-step warm-up batch (compilation) less two steps' share of
    # ``seconds``, at least 0
    compile_s: float
    batched: bool = True  # False: the runs ran one after another

    def record(self, max_steps: int, **labels) -> dict:
        """A JSON-able record (``labels`` first) for a stage's provenance
        ``work`` (results/README.md's "Where the time goes"), with the robots
        simulated a step of one rollout batch: over all runs when batched."""
        per_step = self.robot_steps / (self.num_steps * max_steps)
        return {
            **labels,
            **self._asdict(),
            "robots_per_step": per_step if self.batched else per_step / self.runs,
        }


class SeedRuns(NamedTuple):
    """Several seeds of one optimiser on one problem (:func:`run_seeds`)."""

    best: list  # one Conclusions (NumPy leaves) per seed
    # robot_steps (n,); best_cost, wall_s, gradient_robot_steps and
    # uncounted_robot_steps (seeds, n)
    history: dict
    robot_steps: int  # spent by each seed
    work: BatchWork | None = None  # the batch's (:func:`run_batched`), or None


# Steps of the warm-up run that compiles a method before it is timed: two,
# since an evosax state after init and after a step differ in weak types, so
# the second step compiles again (measured: CMA-ES's first timed seed took
# 13 s against 1.5 s for the next, the first seed of every evosax-based
# method in results/baselines.md's wall column before this).
_WARM_UP_STEPS = 2


def run_seeds(
    opt: optim.Optimizer,
    keys: Sequence[jax.Array],
    x0: Conclusions,
    num_steps: int,
    *,
    problem=None,
    clock: Callable[[], float] = time.perf_counter,
    batched: bool = False,
) -> SeedRuns:
    """``opt`` from ``x0`` for ``num_steps`` steps, once per key.

    A two-step warm-up run compiles the step first (one kernel, both phases
    of a warm start included; a Partial step of the same shapes compiles
    once for every row, :mod:`kdiff.optim.driver`), so
    the wall times are those of the optimisation, not of XLA. The wall time
    of step ``i`` is measured when it ends (the driver's ``on_step``; each
    step's row is fetched to the host, so the step has finished), counted
    from just before ``init``: steps that do different work (the gradient
    GA's step that takes a gradient, the warm start's Adam steps before its
    GA generations) are timed as they ran.

    With ``batched=True`` the seeds run as one batch instead
    (:func:`run_batched_seeds`), each seed's wall time the batch's over the
    seeds; the default runs them one after another, as Table 2 was measured.
    """
    if batched:
        return run_batched_seeds(opt, keys, x0, num_steps, problem=problem, clock=clock)
    t0 = clock()
    optim.run(opt, keys[0], x0, _WARM_UP_STEPS, problem=problem)
    warm_up = clock() - t0
    best, walls, histories = [], [], []
    for key in keys:
        ends = np.zeros(num_steps)
        t0 = clock()

        def on_step(i, _info, ends=ends, t0=t0):
            ends[i] = clock() - t0

        res = optim.run(opt, key, x0, num_steps, problem=problem, on_step=on_step)
        best.append(res.best)
        walls.append(ends)
        histories.append(res.history)
    history = _seeds_history(histories, np.stack(walls))
    work = work_of(histories, num_steps, float(np.sum(history["wall_s"][:, -1])))
    # The warm-up ran one seed's two steps: their share of one seed's time.
    seconds = work.seconds / len(histories)
    work = work._replace(
        compile_s=max(0.0, warm_up - seconds * _WARM_UP_STEPS / num_steps),
        batched=False,
    )
    return SeedRuns(best, history, int(history["robot_steps"][-1]), work)


def work_of(histories: Sequence[dict], num_steps: int, seconds: float) -> BatchWork:
    """The :class:`BatchWork` of runs with these driver histories that took
    ``seconds`` in all (their compilation not known here: 0)."""
    return BatchWork(
        runs=len(histories),
        num_steps=num_steps,
        robot_steps=float(
            sum(
                h["robot_steps"][-1] + h["uncounted_robot_steps"][-1] for h in histories
            )
        ),
        gradient_robot_steps=float(
            sum(h["gradient_robot_steps"][-1] for h in histories)
        ),
        seconds=seconds,
        compile_s=0.0,
    )


def _seeds_history(histories: Sequence[dict], wall_s: np.ndarray) -> dict:
    """The seeds' driver histories as one :class:`SeedRuns` history: the
    robot-steps (shared by the seeds), and per seed the best cost, the wall
    time ``wall_s`` (seeds, n) and the gradient and uncounted robot-steps."""
    return {
        "robot_steps": np.asarray(histories[0]["robot_steps"], float),
        "best_cost": np.stack([h["best_cost"] for h in histories]),
        "wall_s": wall_s,
        **{
            field: np.stack([h[field] for h in histories]).astype(float)
            for field in ("gradient_robot_steps", "uncounted_robot_steps")
        },
    }


def run_batched_seeds(
    opt: optim.Optimizer,
    keys: Sequence[jax.Array],
    x0: Conclusions,
    num_steps: int,
    *,
    problem=None,
    clock: Callable[[], float] = time.perf_counter,
) -> SeedRuns:
    """:func:`run_seeds` with the seeds as one batch (:func:`kdiff.optim.run_batch`).

    The same :class:`SeedRuns` (each seed's history is its run alone, to the
    batch's stated tolerance): :func:`run_batched` of one problem.
    """
    return run_batched([opt], [keys], x0, num_steps, problems=[problem], clock=clock)[0]


def run_batched(
    opts: Sequence[optim.Optimizer],
    keys: Sequence[Sequence[jax.Array]],
    x0: Conclusions,
    num_steps: int,
    *,
    problems: Sequence | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> list[SeedRuns]:
    """Several problems' seeds as one batch: one :class:`SeedRuns` per problem.

    ``opts[g]`` (one factory, the same settings, problems of the same
    shapes) runs from each key of ``keys[g]`` on ``problems[g]``; all
    ``R = sum(len(k) for k in keys)`` runs are one
    :func:`kdiff.optim.run_batch`, so a GA generation of 5 seeds x 5 rows is
    one rollout batch. A two-step warm-up batch of the same runs compiles
    first. The runs share each step's time, so each run's wall time at the
    end of step ``i`` is the batch's, counted from just before ``init``,
    divided by R: the wall time per run when every method is batched the
    same way. Each :class:`SeedRuns` carries the batch's :class:`BatchWork`.
    """
    problems = [None] * len(opts) if problems is None else list(problems)
    groups = [list(k) for k in keys]
    if not (len(opts) == len(groups) == len(problems)):
        raise ValueError(
            f"opts, keys and problems must hold one per problem, got "
            f"{len(opts)}, {len(groups)} and {len(problems)}"
        )
    flat_opts = [o for o, k in zip(opts, groups, strict=True) for _ in k]
    flat_keys = [key for k in groups for key in k]
    flat_problems = [p for p, k in zip(problems, groups, strict=True) for _ in k]
    count = len(flat_keys)
    t0 = clock()
    optim.run_batch(flat_opts, flat_keys, x0, _WARM_UP_STEPS, problems=flat_problems)
    warm_up = clock() - t0
    ends = np.zeros(num_steps)
    t0 = clock()

    def on_step(i, _info):
        ends[i] = (clock() - t0) / count

    results = optim.run_batch(
        flat_opts, flat_keys, x0, num_steps, problems=flat_problems, on_step=on_step
    )
    seconds = float(ends[-1] * count)
    work = work_of([r.history for r in results], num_steps, seconds)._replace(
        compile_s=max(0.0, warm_up - seconds * _WARM_UP_STEPS / num_steps)
    )
    out, start = [], 0
    for k in groups:
        mine = results[start : start + len(k)]
        start += len(k)
        history = _seeds_history([r.history for r in mine], np.tile(ends, (len(k), 1)))
        out.append(SeedRuns([r.best for r in mine], history, mine[0].robot_steps, work))
    return out


def paired_difference(
    key: jax.Array, costs, ga_costs, confidence: float = 0.95
) -> stats.Interval:
    """Bootstrap interval of the mean paired difference ``costs - ga_costs``.

    Seed ``s`` of a method is paired with seed ``s`` of the GA (same seed
    index, so the same row and budget); negative: the method is cheaper.
    :func:`kdiff.analysis.stats.bootstrap_mean_interval` on the differences.
    """
    a, b = np.asarray(costs, float), np.asarray(ga_costs, float)
    if a.shape != b.shape:
        raise ValueError(
            f"costs and ga_costs must pair seed for seed, got shapes "
            f"{a.shape} and {b.shape}"
        )
    return stats.bootstrap_mean_interval(key, a - b, confidence)


class _Spec:
    """The budget of a tuning candidate: robot-steps before its first step
    (none by default) and per step, and the steps that fit a budget."""

    def initial_robot_steps(self, config: Config, scenario: Scenario) -> int:
        """Robot-steps spent before the first step (none: it starts at x0)."""
        return 0

    def num_steps(self, config: Config, scenario: Scenario, budget: float) -> int:
        """Steps that fit ``budget`` robot-steps (at least 1)."""
        left = budget - self.initial_robot_steps(config, scenario)
        return max(1, int(left // self.robot_steps_per_step(config, scenario)))


@dataclasses.dataclass(frozen=True)
class GradientSpec(_Spec):
    """A batched gradient method: :func:`kdiff.optim.k_adam.k_adam` settings.

    Attributes:
        name: the method's name in tables (``method`` column).
        estimator: a name of :data:`kdiff.optim.estimators.ESTIMATORS`.
        num_starts: K, Adam runs in one vmapped step.
        num_samples: N, perturbed rollouts per gradient estimate.
        sigma_mm_s: the smoothing std (mm/s).
        sigma_final_mm_s: anneal sigma geometrically to this over the run
            (None: constant; :func:`kdiff.optim.k_adam.k_adam`).
        start_std_mm_s: spread of the starts of runs 1..K-1 around x0.
        learning_rate: Adam's initial rate (mm/s per step), cosine-decayed.
        gradient_gate: gate the gradients are taken through.
        fast: the perturbed batch through :func:`kdiff.sim.rollout_batch`
            (True) or ``vmap(rollout)`` (False). Off by default, as Table 2
            was tuned and run: at K (N + 1) = 17 rollouts a step vmap(rollout)
            measured 2.5x faster on 2 CPU cores before the fast kernel's
            custom derivative rules, 1.25x after; at K = 4 (68 rollouts) the
            fast kernel is now 1.5x faster (experiments/bench_optim.py has
            both). It also compiles slower.
    """

    name: str
    estimator: str = "smoothed_first_order"
    num_starts: int = 1
    num_samples: int = 16
    sigma_mm_s: float = 40.0
    sigma_final_mm_s: float | None = None
    start_std_mm_s: float = 20.0
    learning_rate: float = 4.0
    gradient_gate: str | None = "straight_through"
    fast: bool = False

    def robot_steps_per_step(self, config: Config, scenario: Scenario) -> int:
        """Robot-steps of one step (N rollouts and the iterate, K times)."""
        n = 1 if self.estimator == "first_order" else self.num_samples
        return self.num_starts * (n + 1) * robot_steps_per_evaluation(config, scenario)

    def optimizer(
        self,
        config: Config,
        scenario: Scenario,
        num_steps: int,
        weights: ObjectiveWeights = ObjectiveWeights(),
        x0: Conclusions | None = None,
    ) -> optim.Optimizer:
        """The optimiser for ``num_steps`` steps (``x0``: unused, K Adam
        takes its structure from the driver's ``x0``)."""
        del x0
        return k_adam(
            config,
            scenario,
            num_steps=num_steps,
            num_starts=self.num_starts,
            estimator=self.estimator,
            num_samples=self.num_samples,
            sigma_mm_s=self.sigma_mm_s,
            sigma_final_mm_s=self.sigma_final_mm_s,
            start_std_mm_s=self.start_std_mm_s,
            learning_rate=self.learning_rate,
            gradient_gate=self.gradient_gate,
            evaluate_center=True,
            weights=weights,
            fast=self.fast,
            name=self.name,
        )


class _GASpec(_Spec):
    """The budget of a method built on the GA of ``self.ga_params`` (None:
    :func:`kdiff.optim.genetic.default_ga_params`): its first population, then
    :meth:`_rollouts_per_generation` rollouts a step."""

    def _ga(self) -> ga.GAParams:
        return self.ga_params or default_ga_params()

    def _rollouts_per_generation(self) -> int:
        raise NotImplementedError

    def robot_steps_per_step(self, config: Config, scenario: Scenario) -> int:
        """Robot-steps of one generation."""
        per_rollout = robot_steps_per_evaluation(config, scenario)
        return self._rollouts_per_generation() * per_rollout

    def initial_robot_steps(self, config: Config, scenario: Scenario) -> int:
        """Robot-steps of the first population's evaluation."""
        p = self._ga()
        return p.population_size * robot_steps_per_evaluation(config, scenario)

    def _settings(self) -> dict:
        """The factory's keyword settings from this spec's fields."""
        raise NotImplementedError

    def optimizer(
        self,
        config: Config,
        scenario: Scenario,
        num_steps: int,
        weights: ObjectiveWeights = ObjectiveWeights(),
        x0: Conclusions | None = None,
        **options,
    ) -> optim.Optimizer:
        """The optimiser (``num_steps``: unused, the GA has no schedule;
        ``x0``: the structure searched, default both rule bases;
        ``options``: more keyword arguments of the factory, e.g.
        :func:`kdiff.optim.gradient_ga.gradient_ga`'s ``second_anchor``)."""
        del num_steps
        return self._factory(
            config,
            scenario,
            Conclusions.of(config.controller) if x0 is None else x0,
            ga_params=self._ga(),
            weights=weights,
            name=self.name,
            **self._settings(),
            **options,
        )


@dataclasses.dataclass(frozen=True)
class MemeticSpec(_GASpec):
    """A memetic method: :func:`kdiff.optim.memetic.memetic` settings.

    The GA of ``ga_params`` (default :func:`kdiff.optim.genetic.default_ga_params`,
    the baseline's own settings: never weakened) whose ``num_refined`` best
    individuals take ``refine_steps`` Adam steps on a gradient estimate every
    generation.

    Attributes:
        name: the method's name in tables (``method`` column).
        num_refined: individuals refined per generation.
        refine_steps: Adam steps per refined individual.
        estimator: a name of :data:`kdiff.optim.estimators.ESTIMATORS`.
        num_samples: N, perturbed rollouts per gradient estimate.
        sigma_mm_s: the smoothing std (mm/s).
        learning_rate: the refinement Adam's rate (mm/s per step).
        gradient_gate: gate the refinement's gradients are taken through.
        ga_params: the GA's settings (None: the default).
    """

    name: str
    num_refined: int = 1
    refine_steps: int = 5
    estimator: str = "smoothed_first_order"
    num_samples: int = 6
    sigma_mm_s: float = 40.0
    learning_rate: float = 8.0
    gradient_gate: str | None = "straight_through"
    ga_params: ga.GAParams | None = None

    def _rollouts_per_generation(self) -> int:
        """The generation's children and the refinements' rollouts."""
        p = self._ga()
        n = 1 if self.estimator == "first_order" else self.num_samples
        return (p.population_size - p.num_elites) + self.num_refined * (
            self.refine_steps * n + 1
        )

    _factory = staticmethod(memetic)

    def _settings(self) -> dict:
        return {
            "num_refined": self.num_refined,
            "refine_steps": self.refine_steps,
            "estimator": self.estimator,
            "num_samples": self.num_samples,
            "sigma_mm_s": self.sigma_mm_s,
            "learning_rate": self.learning_rate,
            "gradient_gate": self.gradient_gate,
        }


@dataclasses.dataclass(frozen=True)
class GradientGASpec(_GASpec):
    """The GA with a gradient line search: :func:`kdiff.optim.gradient_ga.gradient_ga`.

    The GA of ``ga_params`` (default :func:`kdiff.optim.genetic.default_ga_params`,
    the baseline's own settings); ``num_line_search`` of each generation's
    child slots are steps along the best individual's gradient. It spends
    exactly the GA's robot-steps.

    Attributes:
        name: the method's name in tables (``method`` column).
        num_line_search: child slots per generation on the line search.
        step_range_mm_s: smallest and largest step (RMS mm/s per conclusion).
        gradient_gate: gate the gradients are taken through.
        direction: ``"gradient"``, or ``"random"`` (the control).
        both_signs: search the direction's line both ways.
        gradient_sharpness: that gate's sharpness (None: the config's).
        init_std_mm_s: the first population's spread (None: the GA's
            mutation std).
        ga_params: the GA's settings (None: the default).
    """

    name: str
    num_line_search: int = 2
    step_range_mm_s: tuple[float, float] = (2.0, 16.0)
    gradient_gate: str = "straight_through"
    direction: str = "gradient"
    both_signs: bool = False
    gradient_sharpness: float | None = None
    init_std_mm_s: float | None = None
    ga_params: ga.GAParams | None = None

    def _rollouts_per_generation(self) -> int:
        """The GA's ``P - E`` children (the line search fills some of them)."""
        p = self._ga()
        return p.population_size - p.num_elites

    _factory = staticmethod(gradient_ga)

    def _settings(self) -> dict:
        return {
            "num_line_search": self.num_line_search,
            "step_range_mm_s": self.step_range_mm_s,
            "gradient_gate": self.gradient_gate,
            "direction": self.direction,
            "both_signs": self.both_signs,
            "gradient_sharpness": self.gradient_sharpness,
            "init_std_mm_s": self.init_std_mm_s,
        }


@dataclasses.dataclass(frozen=True)
class ESSpec(_Spec):
    """An evolution strategy: :func:`kdiff.optim.evolution.evolution_strategy`.

    A derivative-free baseline (``cma_es``, ``sep_cma_es``, ``open_es``) or,
    for an algorithm of :data:`kdiff.optim.evolution.GRADIENT_ALGORITHMS`, a
    gradient method. ``x0`` is evaluated first (one rollout), then
    ``population_size`` rollouts a generation, and for the gradient
    algorithms their value-and-gradient rollouts (:attr:`gradients_per_step`).

    Attributes:
        name: the method's name in tables (``method`` column).
        algorithm: one of :data:`kdiff.optim.evolution.ALGORITHMS`.
        population_size, sigma_mm_s, learning_rate, subspace_dims, alpha,
        gradient_gate, refine_steps, refine_rate_mm_s, shape_alpha: the
            factory's settings (``shape_alpha``: the share of CMA-ES's initial
            variance along the direction a :class:`WarmStartSpec` hands over).
    """

    name: str
    algorithm: str = "cma_es"
    population_size: int = 16
    sigma_mm_s: float = 8.0
    learning_rate: float = 2.0
    subspace_dims: int = 1
    alpha: float = 0.5
    gradient_gate: str | None = "straight_through"
    refine_steps: int = 1
    refine_rate_mm_s: float = 2.0
    shape_alpha: float = 0.0

    @property
    def uses_gradient(self) -> bool:
        """Whether the strategy takes the simulator's gradient."""
        return self.algorithm in GRADIENT_ALGORITHMS

    @property
    def gradients_per_step(self) -> int:
        """Value-and-gradient rollouts a generation."""
        return gradients_per_generation(self.algorithm, self.refine_steps)

    def initial_robot_steps(self, config: Config, scenario: Scenario) -> int:
        """The evaluation of ``x0``."""
        return robot_steps_per_evaluation(config, scenario)

    def robot_steps_per_step(self, config: Config, scenario: Scenario) -> int:
        """One generation: its population and its gradients."""
        per_rollout = robot_steps_per_evaluation(config, scenario)
        return (self.population_size + self.gradients_per_step) * per_rollout

    def optimizer(
        self,
        config: Config,
        scenario: Scenario,
        num_steps: int,
        weights: ObjectiveWeights = ObjectiveWeights(),
        x0: Conclusions | None = None,
    ) -> optim.Optimizer:
        """The optimiser (``num_steps``: unused, no schedule; ``x0``: the
        structure searched, default both rule bases)."""
        del num_steps
        return evolution_strategy(
            config,
            scenario,
            Conclusions.of(config.controller) if x0 is None else x0,
            self.algorithm,
            population_size=self.population_size,
            sigma_mm_s=self.sigma_mm_s,
            learning_rate=self.learning_rate,
            subspace_dims=self.subspace_dims,
            alpha=self.alpha,
            gradient_gate=self.gradient_gate,
            refine_steps=self.refine_steps,
            refine_rate_mm_s=self.refine_rate_mm_s,
            shape_alpha=self.shape_alpha,
            weights=weights,
            name=self.name,
        )


@dataclasses.dataclass(frozen=True)
class WarmStartSpec(_Spec):
    """The full-horizon gradient, then the gradient GA from its best.

    :func:`kdiff.optim.warm_start.warm_start` of
    :func:`kdiff.optim.full_horizon.full_horizon` (``first_steps`` Adam steps on the
    exact gradient of one rollout, the rate cosine-decayed from
    ``learning_rate`` to a tenth over those steps) and of ``then`` (its GA's
    first population around the gradient's best, or with ``two_anchors``
    half of it around the run's start; the GA's settings are the
    baseline's). With ``first_steps`` a multiple of the GA's ``P - E``
    children, it spends exactly the GA's robot-steps in
    ``first_steps / (P - E)`` fewer generations.

    ``then`` may also be an :class:`ESSpec`: the warm-started CMA-ES, its
    mean at the gradient's best (``two_anchors`` does not apply to it); with
    its ``shape_alpha`` above 0 the gradient's recent steps also shape its
    initial covariance (:func:`kdiff.optim.full_horizon.recent_direction`
    handed over, :func:`kdiff.optim.evolution.shaped_covariance`).

    Attributes:
        name: the method's name in tables (``method`` column).
        then: the gradient GA (or an :class:`ESSpec`) started at the
            gradient's best.
        first_steps: Adam steps (one rollout each) before the GA starts.
        learning_rate: Adam's initial rate (mm/s per step).
        gradient_gate: gate of the gradient's rollout (None: the config's).
        two_anchors: draw rows ``P // 2 ..`` of the GA's first population
            around the run's start (``x0``, default the config's
            conclusions) instead of the gradient's best
            (:func:`kdiff.optim.gradient_ga.gradient_ga`'s
            ``second_anchor``), so the GA keeps the start's basin where the
            gradient's plateau lies in a worse one.
    """

    name: str
    then: GradientGASpec | ESSpec = GradientGASpec("gradient_ga")
    first_steps: int = 124
    learning_rate: float = 5.0
    gradient_gate: str | None = None
    two_anchors: bool = False

    def _first_rollouts(self, config: Config) -> int:
        """Adam's rollouts: two a step when the gradient's gate differs from
        the evaluated one (:func:`kdiff.optim.full_horizon.full_horizon`), else one."""
        own = self.gradient_gate in (None, config.controller.gate)
        return self.first_steps * (1 if own else 2)

    def robot_steps_per_step(self, config: Config, scenario: Scenario) -> int:
        """Robot-steps of one generation of the second phase."""
        return self.then.robot_steps_per_step(config, scenario)

    def initial_robot_steps(self, config: Config, scenario: Scenario) -> int:
        """The Adam steps' rollouts and the GA's first population."""
        per_rollout = robot_steps_per_evaluation(config, scenario)
        first = self._first_rollouts(config) * per_rollout
        return first + self.then.initial_robot_steps(config, scenario)

    def num_steps(self, config: Config, scenario: Scenario, budget: float) -> int:
        """The Adam steps and the generations that fit ``budget`` after them."""
        return self.first_steps + super().num_steps(config, scenario, budget)

    def optimizer(
        self,
        config: Config,
        scenario: Scenario,
        num_steps: int,
        weights: ObjectiveWeights = ObjectiveWeights(),
        x0: Conclusions | None = None,
    ) -> optim.Optimizer:
        """The optimiser for ``num_steps`` driver steps (Adam's, then the GA's)."""
        first = full_horizon(
            config,
            scenario,
            optimizer=cosine_adam(self.learning_rate, self.first_steps),
            weights=weights,
            gradient_gate=self.gradient_gate,
        )
        if not isinstance(self.two_anchors, bool):
            raise ValueError(
                f"WarmStartSpec.two_anchors must be a bool, got {self.two_anchors!r}"
            )
        options = {}
        if self.two_anchors:
            if isinstance(self.then, ESSpec):
                raise ValueError(
                    "WarmStartSpec.two_anchors applies to a GA's first "
                    f"population, not to {self.then.algorithm}"
                )
            start = Conclusions.of(config.controller) if x0 is None else x0
            options["second_anchor"] = start
        then = self.then.optimizer(
            config, scenario, num_steps - self.first_steps, weights, x0=x0, **options
        )
        shaped = isinstance(self.then, ESSpec) and self.then.shape_alpha > 0
        return warm_start(
            first,
            then,
            self.first_steps,
            name=self.name,
            handover=recent_direction if shaped else None,
        )


def tune(
    key: jax.Array,
    candidates: Sequence[GradientSpec | MemeticSpec | GradientGASpec | WarmStartSpec],
    config: Config,
    scenarios: Sequence[Scenario],
    budget: float,
    x0: Conclusions | None = None,
    weights: ObjectiveWeights = ObjectiveWeights(),
    *,
    batched: bool = False,
    works: list | None = None,
) -> tuple[GradientSpec | MemeticSpec | GradientGASpec | WarmStartSpec, list[dict]]:
    """The candidate with the lowest mean relative cost on tuning tasks.

    Each candidate runs once per scenario to ``budget`` robot-steps; its score
    on a task is its best cost over the unoptimised cost there (so every task
    weighs the same), averaged over the tasks. Returns the winner (ties: the
    first) and one record per candidate and task. With ``batched=True`` a
    candidate's tasks run as one :func:`kdiff.optim.run_batch` (the same
    runs, to its stated tolerance), and ``works`` (a list) collects one
    ``(candidate name, BatchWork)`` per candidate.
    """
    if not candidates:
        raise ValueError("candidates must hold at least one GradientSpec")
    x0 = Conclusions.of(config.controller) if x0 is None else x0
    records, scores = [], []
    for spec in candidates:
        rel = []
        steps = [spec.num_steps(config, sc, budget) for sc in scenarios]
        keys = [jax.random.fold_in(key, t) for t in range(len(scenarios))]
        opts = [
            spec.optimizer(config, sc, n, weights, x0=x0)
            for sc, n in zip(scenarios, steps, strict=True)
        ]
        if batched and len(set(steps)) == 1:
            problems = [(config, sc, weights) for sc in scenarios]
            runs = run_batched(
                opts, [[k] for k in keys], x0, steps[0], problems=problems
            )
            costs = [float(r.history["best_cost"][0, -1]) for r in runs]
            spent = [r.robot_steps for r in runs]
            if works is not None:
                works.append((spec.name, runs[0].work))
        else:
            alone = [
                optim.run(o, k, x0, n)
                for o, k, n in zip(opts, keys, steps, strict=True)
            ]
            costs = [r.best_cost for r in alone]
            spent = [r.robot_steps for r in alone]
        for t, sc in enumerate(scenarios):
            start = float(_cost(x0, config, sc, weights))
            res = _Tuned(costs[t], spent[t])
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


class _Tuned(NamedTuple):
    best_cost: float
    robot_steps: int


def matching_generations(
    ga_params: ga.GAParams,
    min_generations: int,
    rollouts_per_step: int,
    initial_rollouts: int = 0,
) -> int:
    """The fewest GA generations >= ``min_generations`` spending a whole number
    of another method's steps.

    The GA evaluates ``P + (P - E) G`` candidates in ``G`` generations
    (population P, E elites); the other method ``initial_rollouts`` before
    its first step (a memetic method's first population) and then
    ``rollouts_per_step`` a step. With such a ``G`` both methods spend exactly
    the same robot-steps. ValueError when no ``G`` works.
    """
    return common_generations(
        ga_params, min_generations, [(rollouts_per_step, initial_rollouts)]
    )


def common_generations(
    ga_params: ga.GAParams,
    min_generations: int,
    methods: Sequence[tuple[int, int]],
) -> int:
    """:func:`matching_generations` for several methods at once.

    ``methods``: ``(rollouts_per_step, initial_rollouts)`` per method; the
    returned ``G`` lets every one of them spend exactly the GA's robot-steps.
    The search stops at ``min_generations`` plus the product of the step
    sizes (the pattern of remainders repeats within it).
    """
    p, e = int(ga_params.population_size), int(ga_params.num_elites)
    span = int(np.prod([int(r) for r, _ in methods])) if methods else 0
    for g in range(min_generations, min_generations + span + 1):
        lefts = [p + (p - e) * g - int(i) for _, i in methods]
        if all(
            left > 0 and left % int(r) == 0
            for left, (r, _) in zip(lefts, methods, strict=True)
        ):
            return g
    wanted = ", ".join(f"{i} + a multiple of {r}" for r, i in methods)
    raise ValueError(
        f"no GA generation count from {min_generations} spends {wanted} "
        f"rollouts with population {p} and {e} elites"
    )
