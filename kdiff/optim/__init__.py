"""Optimisers of the rule conclusions, in one shape, and their one driver.

- :mod:`kdiff.optim.base`: :class:`~kdiff.optim.base.Optimizer` (init / step /
  best, name, settings), :class:`~kdiff.optim.base.StepInfo` (one history
  row), :func:`~kdiff.optim.base.fingerprint` and
  :func:`~kdiff.optim.base.describe` (what a checkpoint must match).
- :mod:`kdiff.optim.driver`: :func:`~kdiff.optim.driver.run`, the checkpointed,
  progress-reporting loop every optimiser runs in;
  :func:`~kdiff.optim.batch.run_batch`, that loop over R runs at once
  (seeds, rows: vmapped, sharded over the devices).
- :mod:`kdiff.optim.stages`: how a step runs as jitted programs called from
  Python (``Optimizer.jit_step=False``), a latency-bound stage on a worker
  thread beside a wide one.

The optimisers themselves are factories next to their algorithms:
:func:`kdiff.optim.full_horizon.full_horizon`, :func:`kdiff.optim.genetic.genetic` and
:func:`kdiff.optim.online.online`; beside them in this package,
:func:`kdiff.optim.k_adam.k_adam` (K vmapped Adam runs on a gradient
estimate), :func:`kdiff.optim.memetic.memetic` (GA elites refined by gradient
steps) and :func:`kdiff.optim.gradient_ga.gradient_ga` (the GA with a line
search along its best individual's gradient), the evolution strategies of
:mod:`kdiff.optim.evolution` (evosax's CMA-ES, separable CMA-ES, OpenAI-ES,
and Guided ES and a gradient-refined CMA-ES: the strongest baselines and the
gradient methods built to beat them), and
:func:`kdiff.optim.warm_start.warm_start` (two optimisers in sequence, the
second from the first's best); :mod:`kdiff.optim.distribution` (with its two
optimisers, :func:`~kdiff.optim.distribution_ga.distribution_ga` and
:func:`~kdiff.optim.distribution_adam.distribution_adam`) fits the
conclusions to the task distribution (a fresh batch of random tasks
per step, the best kept by a fixed validation batch).
"""

from kdiff.optim.base import Optimizer, StepInfo, describe, fingerprint
from kdiff.optim.batch import run_batch
from kdiff.optim.distribution import (
    DistributionState,
    population_outcomes,
    random_tasks,
    select,
    selection_scores,
)
from kdiff.optim.distribution_adam import distribution_adam
from kdiff.optim.distribution_es import DISTRIBUTION_ALGORITHMS, distribution_es
from kdiff.optim.distribution_ga import distribution_ga
from kdiff.optim.driver import RunResult, check_count, jitted_step, run, run_fingerprint
from kdiff.optim.estimators import (
    COST_ONLY,
    ESTIMATORS,
    Diagnostics,
    Estimate,
    alpha_order,
    batch_points,
    centered_ranks,
    check_settings,
    first_order,
    make,
    ranked_zeroth_order,
    replay,
    smoothed_first_order,
    vmapped_cost,
    vmapped_value_and_grad,
    zeroth_order,
)
from kdiff.optim.evolution import (
    ALGORITHMS,
    GRADIENT_ALGORITHMS,
    ESSettings,
    ESState,
    cma_es,
    cma_refine,
    evolution_strategy,
    guided_es,
    open_es,
    sep_cma_es,
)
from kdiff.optim.full_horizon import (
    TrajoptState,
    best_of,
    cosine_adam,
    full_horizon,
    optimize,
)
from kdiff.optim.genetic import (
    GeneticState,
    conclusion_fitness,
    default_ga_params,
    genetic,
    optimize_evosax,
    optimize_ga,
    population_fitness,
)
from kdiff.optim.gradient_ga import (
    DIRECTIONS,
    GradientGAState,
    LineSearchSettings,
    gradient_ga,
    line_search_points,
    step_lengths,
)
from kdiff.optim.k_adam import (
    KAdamSettings,
    MultistartState,
    adam,
    k_adam,
    population_value_and_grad,
    same_forward,
)
from kdiff.optim.memetic import MemeticState, RefineSettings, memetic
from kdiff.optim.objective import (
    ObjectiveWeights,
    conclusion_cost,
    episode_cost,
    metrics_cost,
    population_cost,
    population_metrics,
    population_rollouts,
    robot_steps_per_evaluation,
)
from kdiff.optim.online import (
    ADAPTABLE,
    Adapt,
    OnlineState,
    adapted_conclusions,
    online,
    online_rollout,
)
from kdiff.optim.registry import OPTIMIZERS
from kdiff.optim.stages import side_by_side, traced
from kdiff.optim.warm_start import WarmStartState, warm_start

__all__ = [
    "ADAPTABLE",
    "ALGORITHMS",
    "ESSettings",
    "ESState",
    "GRADIENT_ALGORITHMS",
    "Adapt",
    "COST_ONLY",
    "DIRECTIONS",
    "DISTRIBUTION_ALGORITHMS",
    "Diagnostics",
    "DistributionState",
    "ESTIMATORS",
    "Estimate",
    "GeneticState",
    "GradientGAState",
    "KAdamSettings",
    "LineSearchSettings",
    "MemeticState",
    "MultistartState",
    "OPTIMIZERS",
    "ObjectiveWeights",
    "OnlineState",
    "Optimizer",
    "RefineSettings",
    "RunResult",
    "StepInfo",
    "TrajoptState",
    "WarmStartState",
    "adam",
    "adapted_conclusions",
    "alpha_order",
    "batch_points",
    "best_of",
    "centered_ranks",
    "check_count",
    "check_settings",
    "cma_es",
    "cma_refine",
    "conclusion_cost",
    "conclusion_fitness",
    "cosine_adam",
    "default_ga_params",
    "describe",
    "distribution_adam",
    "distribution_es",
    "distribution_ga",
    "episode_cost",
    "evolution_strategy",
    "fingerprint",
    "first_order",
    "full_horizon",
    "genetic",
    "gradient_ga",
    "guided_es",
    "jitted_step",
    "k_adam",
    "line_search_points",
    "make",
    "memetic",
    "metrics_cost",
    "online",
    "online_rollout",
    "open_es",
    "optimize",
    "optimize_evosax",
    "optimize_ga",
    "population_cost",
    "population_fitness",
    "population_metrics",
    "population_outcomes",
    "population_rollouts",
    "population_value_and_grad",
    "random_tasks",
    "ranked_zeroth_order",
    "replay",
    "robot_steps_per_evaluation",
    "run",
    "run_batch",
    "run_fingerprint",
    "same_forward",
    "select",
    "selection_scores",
    "sep_cma_es",
    "side_by_side",
    "smoothed_first_order",
    "step_lengths",
    "traced",
    "vmapped_cost",
    "vmapped_value_and_grad",
    "warm_start",
    "zeroth_order",
]
