"""Figures and animations of scenarios and trajectories (matplotlib).

:mod:`~kdiff.viz.plotting` (scenes, trajectories, compact PNGs) and
:mod:`~kdiff.viz.animation` (a rollout as an animated GIF).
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

__all__ = [
    "AVOID_COLOR",
    "GOAL_COLOR",
    "MIN_DRAWN_RADIUS_MM",
    "RAY_HIT_COLOR",
    "RAY_MISS_COLOR",
    "animate",
    "frame_indices",
    "plot_path_comparison",
    "plot_trajectory",
    "plot_wheel_speeds",
    "ray_segments",
    "save_figure",
    "save_gif",
    "trajectory_figure",
    "trajectory_grid",
]
