"""Optimisers of the rule conclusions, in one shape, and their one driver.

- :mod:`kdiff.optim.base`: :class:`~kdiff.optim.base.Optimizer` (init / step /
  best, name, settings), :class:`~kdiff.optim.base.StepInfo` (one history
  row), :func:`~kdiff.optim.base.fingerprint` and
  :func:`~kdiff.optim.base.describe` (what a checkpoint must match).
- :mod:`kdiff.optim.driver`: :func:`~kdiff.optim.driver.run`, the checkpointed,
  progress-reporting loop every optimiser runs in.
- :mod:`kdiff.optim.stages`: how a step runs as jitted programs called from
  Python (``Optimizer.jit_step=False``), a latency-bound stage on a worker
  thread beside a wide one.

The optimisers themselves are factories next to their algorithms:
:func:`kdiff.trajopt.full_horizon`, :func:`kdiff.evolve.genetic` and
:func:`kdiff.online.online`; beside them in this package,
:func:`kdiff.optim.multistart.k_adam` (K vmapped Adam runs on a gradient
estimate), :func:`kdiff.optim.memetic.memetic` (GA elites refined by gradient
steps) and :func:`kdiff.optim.gradient_ga.gradient_ga` (the GA with a line
search along its best individual's gradient), and
:func:`kdiff.optim.warm_start.warm_start` (two optimisers in sequence, the
second from the first's best); :mod:`kdiff.optim.distribution`
fits the conclusions to the task distribution (a fresh batch of random tasks
per step, the best kept by a fixed validation batch).
"""

from kdiff.optim.base import Optimizer, StepInfo, describe, fingerprint
from kdiff.optim.driver import RunResult, check_count, run

__all__ = [
    "Optimizer",
    "RunResult",
    "StepInfo",
    "check_count",
    "describe",
    "fingerprint",
    "run",
]
