"""Optimisers of the rule conclusions, in one shape, and their one driver.

- :mod:`kdiff.optim.base`: :class:`~kdiff.optim.base.Optimizer` (init / step /
  best, name, settings), :class:`~kdiff.optim.base.StepInfo` (one history
  row) and :func:`~kdiff.optim.base.fingerprint`.
- :mod:`kdiff.optim.driver`: :func:`~kdiff.optim.driver.run`, the checkpointed,
  progress-reporting loop every optimiser runs in.

The optimisers themselves are factories next to their algorithms:
:func:`kdiff.trajopt.full_horizon`, :func:`kdiff.evolve.genetic` and
:func:`kdiff.online.online`.
"""

from kdiff.optim.base import Optimizer, StepInfo, fingerprint
from kdiff.optim.driver import RunResult, run

__all__ = ["Optimizer", "RunResult", "StepInfo", "fingerprint", "run"]
