"""Reading results: lower bounds, outcomes, smoothness, statistics.

:mod:`~kdiff.analysis.lower_bound` (the shortest collision-free path, the
lower bound of every path length) over :mod:`~kdiff.analysis.visibility`
(its visibility graph), :mod:`~kdiff.analysis.outcomes` (success rates and
failure classes), :mod:`~kdiff.analysis.smoothness` (speed smoothness,
controller switches), :mod:`~kdiff.analysis.partitions` (how close a finer
partition starts to the paper's controller) and :mod:`~kdiff.analysis.stats`
(bootstrap intervals, paired differences).
"""

from kdiff.analysis.lower_bound import (
    ShortestPath,
    lower_bound_to_goal,
    shortest_path,
    shortest_path_length,
)
from kdiff.analysis.outcomes import (
    EXCESS_COLUMNS,
    FAILURE_CLASSES,
    LB_ARC_SEGMENTS,
    NEAR_TARGET_MM,
    RATE_COLUMNS,
    agreement,
    classify,
    diagnose,
    lower_bounds,
    min_obstacle_gap,
    outcome_cells,
    summarise,
)
from kdiff.analysis.partitions import start_report
from kdiff.analysis.smoothness import (
    Smoothness,
    applied_mask,
    controller_switches,
    speed_smoothness,
    wheel_accelerations,
)
from kdiff.analysis.stats import (
    Interval,
    bootstrap_mean_interval,
    mean_difference_interval,
    mean_interval,
    rate_difference_interval,
    rate_interval,
    wilson_interval,
    z_value,
)
from kdiff.analysis.visibility import REL_TOL, grown_polygons, solve

__all__ = [
    "EXCESS_COLUMNS",
    "FAILURE_CLASSES",
    "Interval",
    "LB_ARC_SEGMENTS",
    "NEAR_TARGET_MM",
    "RATE_COLUMNS",
    "REL_TOL",
    "ShortestPath",
    "Smoothness",
    "agreement",
    "applied_mask",
    "bootstrap_mean_interval",
    "classify",
    "controller_switches",
    "diagnose",
    "grown_polygons",
    "lower_bound_to_goal",
    "lower_bounds",
    "mean_difference_interval",
    "mean_interval",
    "min_obstacle_gap",
    "outcome_cells",
    "rate_difference_interval",
    "rate_interval",
    "shortest_path",
    "start_report",
    "shortest_path_length",
    "solve",
    "speed_smoothness",
    "summarise",
    "wheel_accelerations",
    "wilson_interval",
    "z_value",
]
