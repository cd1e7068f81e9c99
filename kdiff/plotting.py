"""Matplotlib views of scenarios and trajectories (Fig. 7-11 analogues).

:func:`plot_trajectory` draws the arena: each obstacle square, the region in
which it is sensed (the square grown by the longest sensor range, dashed), the
start, the target, and the path, coloured where the avoidance controller acted;
:func:`plot_wheel_speeds` draws the left and right wheel speeds against time
beneath it, as in the paper's (b) panels. Pure presentation: no simulation.
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.patches as mpatches  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from kdiff.sim import Trajectory  # noqa: E402

GOAL_COLOR = "tab:blue"
AVOID_COLOR = "tab:red"


def _rounded_square(ax, center, side, grow, **kw):
    h = 0.5 * side
    patch = mpatches.FancyBboxPatch(
        (center[0] - h, center[1] - h),
        side,
        side,
        boxstyle=mpatches.BoxStyle("Round", pad=grow, rounding_size=grow),
        fill=False,
        **kw,
    )
    ax.add_patch(patch)


def plot_trajectory(
    ax, trajectory: Trajectory, scenario, sensed_range_mm=50.0, label=None
):
    """Draw one scenario and its trajectory on ``ax`` (unbatched arrays)."""
    valid = np.asarray(trajectory.valid)
    poses = np.asarray(trajectory.poses)[valid]
    avoid = np.asarray(trajectory.avoid_weight)[valid] > 0.5
    centers, sides = np.asarray(scenario.centers), np.asarray(scenario.sides)
    for c, s in zip(centers, sides, strict=True):
        if s <= 0:
            continue
        ax.add_patch(mpatches.Rectangle(c - s / 2, s, s, color="0.35", zorder=2))
        _rounded_square(ax, c, s, sensed_range_mm, ls="--", lw=0.8, color="0.6")
    ax.plot(poses[:, 0], poses[:, 1], color=GOAL_COLOR, lw=1.5, label=label, zorder=3)
    if avoid.any():
        pts = np.where(avoid[:, None], poses[:, :2], np.nan)
        ax.plot(pts[:, 0], pts[:, 1], color=AVOID_COLOR, lw=2.2, zorder=4)
    start, target = np.asarray(scenario.start), np.asarray(scenario.target)
    ax.plot(*start[:2], "o", color="k", ms=6, zorder=5)
    ax.plot(*target, "*", color="gold", mec="k", ms=14, zorder=5)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.grid(alpha=0.3)
    return ax


def plot_wheel_speeds(ax, trajectory: Trajectory, dt_s: float):
    """Left and right commanded wheel speeds against time."""
    valid = np.asarray(trajectory.valid)
    v = np.asarray(trajectory.wheel_speeds)[valid]
    t = np.arange(len(v)) * dt_s
    ax.plot(t, v[:, 0], label="left $V_G$")
    ax.plot(t, v[:, 1], label="right $V_D$")
    avoid = np.asarray(trajectory.avoid_weight)[valid] > 0.5
    if avoid.any():
        ax.fill_between(
            t,
            0,
            1,
            where=avoid,
            transform=ax.get_xaxis_transform(),
            color=AVOID_COLOR,
            alpha=0.12,
            label="avoidance active",
        )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("wheel speed (mm/s)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return ax


def trajectory_figure(
    trajectory: Trajectory, scenario, dt_s: float, title=None, sensed_range_mm=50.0
):
    """A two-panel figure: arena on top, wheel speeds beneath."""
    fig, (ax0, ax1) = plt.subplots(
        2, 1, figsize=(5.2, 7.0), gridspec_kw={"height_ratios": [2.2, 1]}
    )
    plot_trajectory(ax0, trajectory, scenario, sensed_range_mm)
    plot_wheel_speeds(ax1, trajectory, dt_s)
    if title:
        ax0.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig
