"""The command line's figures: one run, and one optimisation.

:func:`run_figure` is ``simulate --plot``'s figure, the example figure's two
panels (:func:`kdiff.viz.plotting.trajectory_figure`: the arena with the
obstacles, walls and where each is sensed, the path red where the avoidance
controller was in charge, the wheel speeds beneath, shaded where it was) with
the sensor hits on the arena: where a ray met an obstacle or a wall, at every
pose of the run (:func:`kdiff.viz.animation.ray_segments`, the functions the
simulation reads, so what is drawn is what the robot saw).
:func:`optimisation_figure` is ``optimize --plot``'s: the default and the
optimised runs of one scenario side by side, each drawn as :func:`run_figure`
draws its arena, and the convergence curve, the best cost against the
robot-steps spent, one line per seed. Pure presentation: the rollouts are the
caller's; write the figure with :func:`kdiff.viz.plotting.save_figure`.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np

from kdiff.config import Config
from kdiff.sim import Trajectory
from kdiff.viz import plotting
from kdiff.viz.animation import RAY_HIT_COLOR, ray_segments


def sensed_ranges_mm(config: Config) -> tuple[float, float | None]:
    """``(short, long or None)``: how far from the robot's centre its short
    and (if any) long rays reach, for the dashed and dotted outlines."""
    ranges = np.asarray(config.sensors.ranges_mm, float)
    mount = float(config.sensors.mount_radius_mm)
    short, far = float(ranges.min()) + mount, float(ranges.max()) + mount
    return short, (far if far > short else None)


def plot_sensor_hits(ax, config: Config, scenario, trajectory: Trajectory):
    """Mark where each ray met an obstacle or a wall, at every pose of the run
    (unbatched ``scenario`` and ``trajectory``); returns the number of hits."""
    poses = np.asarray(trajectory.poses)[np.asarray(trajectory.valid)]
    _, ends, hit = ray_segments(config, scenario, poses)
    points = ends[hit]  # shape=(hits, 2)
    if len(points):
        ax.scatter(
            points[:, 0],
            points[:, 1],
            s=6,
            color=RAY_HIT_COLOR,
            zorder=4,
            label=f"sensor hits ({len(points)})",
            linewidths=0,
        )
    return len(points)


def _arena(ax, config, scenario, trajectory, title):
    short, far = sensed_ranges_mm(config)
    plotting.plot_trajectory(ax, trajectory, scenario, short, long_range_mm=far)
    if plot_sensor_hits(ax, config, scenario, trajectory):
        ax.legend(fontsize=7, loc="best")
    if title:
        ax.set_title(title, fontsize=9)


def run_figure(config: Config, scenario, trajectory: Trajectory, title=None):
    """The arena (path, controller in charge, sensor hits) over the wheel
    speeds, of one unbatched run; returns the figure."""
    fig, (ax0, ax1) = plt.subplots(
        2, 1, figsize=(5.2, 7.0), gridspec_kw={"height_ratios": [2.2, 1]}
    )
    _arena(ax0, config, scenario, trajectory, title)
    plotting.plot_wheel_speeds(ax1, trajectory, float(config.robot.dt_s))
    fig.tight_layout()
    return fig


def optimisation_figure(config: Config, scenario, runs, histories, title=None):
    """The default and the optimised runs side by side, and the convergence.

    Args:
        config: the configuration the runs share (its sensors are drawn).
        scenario: the unbatched scenario of the runs.
        runs: ``((trajectory, title), ...)``, one arena panel each (e.g. the
            default run and the optimised one).
        histories: ``(robot_steps (n,), best_cost (seeds, n))``: the
            convergence panel, one line per seed.
        title: the figure's title.
    """
    fig, axes = plt.subplots(1, len(runs) + 1, figsize=(4.2 * (len(runs) + 1), 4.4))
    for ax, (trajectory, panel_title) in zip(axes, runs, strict=False):
        _arena(ax, config, scenario, trajectory, panel_title)
    ax = axes[-1]
    robot_steps, best = histories
    best = np.atleast_2d(np.asarray(best, float))
    for s, row in enumerate(best):
        ax.plot(np.asarray(robot_steps, float), row, lw=1.2, label=f"seed {s}")
    ax.set_xlabel("robot-steps")
    ax.set_ylabel("best cost (mm)")
    ax.set_title("convergence", fontsize=9)
    ax.grid(alpha=0.3)
    if len(best) <= 10:
        ax.legend(fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig
