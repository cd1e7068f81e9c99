"""The real-coded genetic algorithm: operators and one generation.

:mod:`~kdiff.optim.ga.operators` (tournament selection, blend crossover,
Gaussian mutation, elitism) and :mod:`~kdiff.optim.ga.core` (the state, one
generation, a run). The optimiser over rule conclusions built on it is
:func:`genetic`.
"""

from kdiff.optim.ga.core import (
    FitnessFn,
    GAHistory,
    GAParams,
    GAState,
    check_population,
    evaluate,
    generation,
    generation_keys,
    init,
    initial_population,
    offspring,
    replace,
    run,
    start,
)
from kdiff.optim.ga.operators import (
    blend_crossover,
    gaussian_mutation,
    select_elites,
    tournament_select,
)

__all__ = [
    "FitnessFn",
    "GAHistory",
    "GAParams",
    "GAState",
    "blend_crossover",
    "check_population",
    "evaluate",
    "gaussian_mutation",
    "generation",
    "generation_keys",
    "init",
    "initial_population",
    "offspring",
    "replace",
    "run",
    "select_elites",
    "start",
    "tournament_select",
]
