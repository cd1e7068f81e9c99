"""Matplotlib views of scenarios and trajectories (Fig. 7-11 analogues).

:func:`plot_trajectory` draws the arena: each obstacle (a square or a
rectangle) and each wall of an arena (:func:`kdiff.world.scenario.arena_walls`),
the region in which it is sensed (the box grown by the sensor range, dashed),
the start, the target, and the path, coloured where the avoidance controller acted;
:func:`plot_wheel_speeds` draws the left and right wheel speeds against time
beneath it, as in the paper's (b) panels. :func:`plot_path_comparison` overlays
several runs of one scenario (short versus long sensor, Table 1), and
:func:`trajectory_grid` puts several arena-over-speeds columns side by side
(Fig. 10, 11 and 13 analogues); :func:`save_figure` writes a PNG atomically.
Pure presentation: no simulation.
"""

from __future__ import annotations

import matplotlib.patches as mpatches
import matplotlib.pyplot as plt
import numpy as np

from kdiff.io import provenance
from kdiff.sim import Trajectory
from kdiff.world.scenario import heights_of

GOAL_COLOR = "tab:blue"
AVOID_COLOR = "tab:red"


def _rounded_box(ax, center, width, height, grow, **kw):
    patch = mpatches.FancyBboxPatch(
        (center[0] - 0.5 * width, center[1] - 0.5 * height),
        width,
        height,
        boxstyle=mpatches.BoxStyle("Round", pad=grow, rounding_size=grow),
        fill=False,
        **kw,
    )
    ax.add_patch(patch)


def _draw_obstacles(ax, scenario, sensed_range_mm, long_range_mm=None):
    """Obstacles (and walls) and the outlines of where each is sensed (unbatched)."""
    centers, sides = np.asarray(scenario.centers), np.asarray(scenario.sides)
    heights = np.asarray(heights_of(scenario))
    for c, w, h in zip(centers, sides, heights, strict=True):
        if w <= 0:
            continue
        corner = c - 0.5 * np.array([w, h])
        ax.add_patch(mpatches.Rectangle(corner, w, h, color="0.35", zorder=2))
        _rounded_box(ax, c, w, h, sensed_range_mm, ls="--", lw=0.8, color="0.6")
        if long_range_mm is not None:
            _rounded_box(ax, c, w, h, long_range_mm, ls=":", lw=0.8, color="0.7")


def _draw_endpoints(ax, scenario, marker_scale=1.0):
    """Start and target markers, equal aspect and grid."""
    start, target = np.asarray(scenario.start), np.asarray(scenario.target)
    ax.plot(*start[:2], "o", color="k", ms=6 * marker_scale, zorder=5)
    ax.plot(*target, "*", color="gold", mec="k", ms=14 * marker_scale, zorder=5)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)


def plot_trajectory(
    ax,
    trajectory: Trajectory,
    scenario,
    sensed_range_mm=50.0,
    label=None,
    long_range_mm=None,
):
    """Draw one scenario and its trajectory on ``ax`` (unbatched arrays).

    ``long_range_mm``, if given, also outlines (dotted) where the long front
    sensor sees each obstacle.
    """
    valid = np.asarray(trajectory.valid)
    poses = np.asarray(trajectory.poses)[valid]
    avoid = np.asarray(trajectory.avoid_weight)[valid] > 0.5
    _draw_obstacles(ax, scenario, sensed_range_mm, long_range_mm)
    ax.plot(poses[:, 0], poses[:, 1], color=GOAL_COLOR, lw=1.5, label=label, zorder=3)
    if avoid.any():
        pts = np.where(avoid[:, None], poses[:, :2], np.nan)
        ax.plot(pts[:, 0], pts[:, 1], color=AVOID_COLOR, lw=2.2, zorder=4)
    _draw_endpoints(ax, scenario)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    return ax


def plot_path_comparison(ax, runs, scenario, sensed_range_mm=50.0, long_range_mm=None):
    """Overlay several runs of one scenario (e.g. short versus long sensor).

    Args:
        ax: matplotlib axes.
        runs: sequence of ``(trajectory, label, color)``, unbatched; each path
            is drawn in its colour, thicker and translucent where the avoidance
            controller acted.
        scenario: the (unbatched) scenario all runs share.
        sensed_range_mm: outline (dashed) of the short sensors' reach.
        long_range_mm: optional dotted outline of the long front sensor's reach.
    """
    _draw_obstacles(ax, scenario, sensed_range_mm, long_range_mm)
    for trajectory, label, color in runs:
        valid = np.asarray(trajectory.valid)
        poses = np.asarray(trajectory.poses)[valid]
        avoid = np.asarray(trajectory.avoid_weight)[valid] > 0.5
        ax.plot(poses[:, 0], poses[:, 1], color=color, lw=1.2, label=label, zorder=3)
        if avoid.any():
            pts = np.where(avoid[:, None], poses[:, :2], np.nan)
            ax.plot(pts[:, 0], pts[:, 1], color=color, lw=3.5, alpha=0.45, zorder=3)
    _draw_endpoints(ax, scenario, marker_scale=0.7)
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


def save_figure(fig, path: str, dpi: int = 80, close: bool = True) -> str:
    """Save ``fig`` as PNG atomically (temp file + rename), then close it.

    A run killed mid-save leaves the previous file or none, never a truncated
    one. Returns ``path``.
    """
    try:
        with provenance.atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    finally:
        if close:
            plt.close(fig)
    return path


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


def trajectory_grid(panels, dt_s: float, sensed_range_mm=50.0, suptitle=None):
    """Columns of arena-over-wheel-speeds panels (Fig. 10, 11, 13 analogues).

    Args:
        panels: sequence of ``(trajectory, scenario, title)``, optionally
            followed by ``long_range_mm`` and ``sensed_range_mm`` (unbatched);
            one column each. ``long_range_mm`` (or None) adds the long sensor's
            dotted outline; ``sensed_range_mm`` overrides the default below
            (e.g. range plus body radius for rim-mounted sensors).
        dt_s: sample period of the runs, for the time axis.
        sensed_range_mm: the short sensors' reach (dashed outline).
        suptitle: optional figure title.
    """
    fig, axes = plt.subplots(
        2,
        len(panels),
        figsize=(4.4 * len(panels), 6.4),
        gridspec_kw={"height_ratios": [2.2, 1]},
        squeeze=False,
    )
    for col, panel in enumerate(panels):
        trajectory, scenario, title = panel[:3]
        long_range = panel[3] if len(panel) > 3 else None
        sensed = panel[4] if len(panel) > 4 else sensed_range_mm
        plot_trajectory(axes[0, col], trajectory, scenario, sensed, None, long_range)
        plot_wheel_speeds(axes[1, col], trajectory, dt_s)
        axes[0, col].set_title(title, fontsize=9)
    if suptitle:
        fig.suptitle(suptitle, fontsize=10)
    fig.tight_layout()
    return fig
