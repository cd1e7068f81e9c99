"""Figures and animations of scenarios and trajectories (matplotlib).

:mod:`~kdiff.viz.plotting` (scenes, trajectories, compact PNGs),
:mod:`~kdiff.viz.animation` (a rollout as an animated GIF),
:mod:`~kdiff.viz.memberships` (a controller's Gaussian sets, learned beside
the paper's) and
:mod:`~kdiff.viz.runs` (the command line's figures: one run with its sensor
hits, one optimisation with its convergence).
"""

from kdiff.viz.animation import (
    MIN_DRAWN_RADIUS_MM,
    RAY_HIT_COLOR,
    RAY_MISS_COLOR,
    animate,
    frame_indices,
    ray_segments,
    save_gif,
)
from kdiff.viz.memberships import membership_figure, plot_memberships
from kdiff.viz.plotting import (
    AVOID_COLOR,
    GOAL_COLOR,
    plot_path_comparison,
    plot_trajectory,
    plot_wheel_speeds,
    save_figure,
    trajectory_figure,
    trajectory_grid,
)
from kdiff.viz.runs import (
    optimisation_figure,
    plot_sensor_hits,
    run_figure,
    sensed_ranges_mm,
)

__all__ = [
    "AVOID_COLOR",
    "GOAL_COLOR",
    "MIN_DRAWN_RADIUS_MM",
    "RAY_HIT_COLOR",
    "RAY_MISS_COLOR",
    "animate",
    "frame_indices",
    "membership_figure",
    "optimisation_figure",
    "plot_memberships",
    "plot_path_comparison",
    "plot_sensor_hits",
    "plot_trajectory",
    "plot_wheel_speeds",
    "ray_segments",
    "run_figure",
    "save_figure",
    "save_gif",
    "sensed_ranges_mm",
    "trajectory_figure",
    "trajectory_grid",
]
