"""The virtual environment: an animated view of one rollout.

The abstract of the paper says that "prior to implementing the solution on the
real robot, the simulation has been integrated in an immersive virtual
environment, for a more effective movement analysis and safer testing
purposes". The paper shows no picture of it. This module is our stand-in: a
top-down animation (matplotlib.animation) of a recorded
:class:`kdiff.sim.Trajectory` showing, frame by frame, the obstacles, the
robot's body and heading, each of its sensor rays (drawn to the hit point,
highlighted when it sees a square, else to its full range), the path so far
(red where the avoidance controller acted, as in
:func:`kdiff.viz.plotting.plot_trajectory`), and a readout of time, wheel speeds
and the active controller. It is a 2-D view of exactly the simulated state,
not a 3-D scene.

The rays are recomputed from the recorded poses with
:func:`kdiff.model.sensors.ray_origins` and :func:`kdiff.model.sensors.read_rays`, the
functions the simulation itself reads, so what is drawn is what the robot saw.
Pure presentation: :func:`animate` returns a ``FuncAnimation``;
:func:`save_gif` writes it through a temporary file (PillowWriter).
"""

from __future__ import annotations

import os

import jax
import matplotlib.animation as manimation
import matplotlib.patches as mpatches
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection

from kdiff.config import Config
from kdiff.io import provenance
from kdiff.model import robot, sensors
from kdiff.sim import Trajectory
from kdiff.viz.plotting import AVOID_COLOR, GOAL_COLOR
from kdiff.world.scenario import heights_of

# A particle robot (radius 0) is drawn with this radius so that it is visible.
MIN_DRAWN_RADIUS_MM = 8.0
RAY_HIT_COLOR = "tab:orange"
RAY_MISS_COLOR = "0.7"


def frame_indices(valid, num_frames: int) -> np.ndarray:
    """Rows of the trajectory to draw: evenly spaced, first and last included.

    Args:
        valid: the trajectory's ``valid`` mask, shape (S+1,); rows
            ``0..steps`` are meaningful.
        num_frames: wanted number of frames (>= 1); fewer are returned when
            the run has fewer rows.

    Returns:
        Increasing row indices, shape (F,), int.
    """
    if not isinstance(num_frames, int) or num_frames < 1:
        raise ValueError(f"num_frames must be an int >= 1, got {num_frames!r}")
    valid = np.asarray(valid, dtype=bool)
    if valid.ndim != 1 or not valid.any():
        raise ValueError("valid must be a 1-D mask with at least one True row")
    last = int(np.flatnonzero(valid)[-1])
    return np.unique(np.round(np.linspace(0, last, num_frames)).astype(int))


def ray_segments(config: Config, scenario, poses) -> tuple[np.ndarray, ...]:
    """Every sensor ray at every pose, as drawn segments.

    Args:
        config: the rollout's configuration (its sensor layout is used).
        scenario: an unbatched :class:`kdiff.world.scenario.Scenario`.
        poses: shape (F, 3), ``(x_mm, y_mm, heading_rad)`` rows.

    Returns:
        ``(origins, ends, hit)``: shapes (F, R, 2), (F, R, 2) and (F, R);
        ``ends`` is the hit point, or the ray's end at full range when
        ``hit`` is False.
    """
    poses = np.asarray(poses)
    pose = robot.Pose(poses[:, 0], poses[:, 1], poses[:, 2])
    layout = config.sensors
    origins, directions, reading = (
        np.asarray(a)
        for a in _rays_at_poses(
            pose, layout, scenario.centers, scenario.sides, scenario.heights
        )
    )
    hit = reading < np.asarray(layout.ranges_mm)[None, :]
    return origins, origins + reading[..., None] * directions, hit


def _rays_at_pose(pose, layout, centers, sides, heights):
    origins, directions = sensors.ray_origins(pose, layout)
    return origins, directions, sensors.read_rays(pose, layout, centers, sides, heights)


# The layout is a pytree argument: one compile per layout structure and size.
_rays_at_poses = jax.jit(jax.vmap(_rays_at_pose, in_axes=(0, None, None, None, None)))


def _boxes(scenario):
    """``(centre, half-extents (2,))`` of each real obstacle and wall."""
    centers, sides = np.asarray(scenario.centers), np.asarray(scenario.sides)
    heights = np.asarray(heights_of(scenario))
    return [
        (c, np.array([w, h]) / 2)
        for c, w, h in zip(centers, sides, heights, strict=True)
        if w > 0
    ]


def _limits(poses, scenario, margin_mm):
    pts = [poses[:, :2], np.asarray(scenario.target)[None]]
    for c, half in _boxes(scenario):
        pts.append(np.array([c - half, c + half]))
    pts = np.concatenate(pts)
    lo, hi = pts.min(0) - margin_mm, pts.max(0) + margin_mm
    half = 0.5 * (hi - lo).max()
    mid = 0.5 * (lo + hi)
    return (mid[0] - half, mid[0] + half), (mid[1] - half, mid[1] + half)


def _draw_scene(ax, scenario, limits, title: str | None) -> None:
    """The still part of every frame: obstacles, start, target, axes."""
    for c, half in _boxes(scenario):
        w, h = 2 * half
        ax.add_patch(mpatches.Rectangle(c - half, w, h, color="0.35", zorder=2))
    start, target = np.asarray(scenario.start), np.asarray(scenario.target)
    ax.plot(*start[:2], "o", color="k", ms=5, zorder=5)
    ax.plot(*target, "*", color="gold", mec="k", ms=13, zorder=5)
    xlim, ylim = limits
    ax.set_xlim(*xlim)
    ax.set_ylim(*ylim)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)", fontsize=8)
    ax.set_ylabel("y (mm)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title, fontsize=8)


def animate(
    trajectory: Trajectory,
    scenario,
    config: Config,
    *,
    num_frames: int = 80,
    title: str | None = None,
    figsize: tuple[float, float] = (4.6, 4.9),
    interval_ms: int = 80,
    margin_mm: float = 60.0,
):
    """A ``FuncAnimation`` of one unbatched rollout (see the module docstring).

    Args:
        trajectory: an unbatched :class:`kdiff.sim.Trajectory`.
        scenario: the unbatched scenario it ran in.
        config: the configuration it ran with (sensors, body radius, dt).
        num_frames: frames, evenly spaced over the run (first and last kept).
        title: figure title; default none.
        figsize: inches.
        interval_ms: delay between frames when shown interactively.
        margin_mm: space around the scene.

    Returns:
        ``(animation, figure)``; close the figure after saving.
    """
    traj = jax.tree_util.tree_map(np.asarray, trajectory)
    if traj.poses.ndim != 2:
        raise ValueError(
            f"animate needs an unbatched trajectory, got poses {traj.poses.shape}"
        )
    rows = frame_indices(traj.valid, num_frames)
    poses = traj.poses
    origins, ends, hit = ray_segments(config, scenario, poses[rows])
    avoid = traj.avoid_weight > 0.5
    dt_s = float(config.robot.dt_s)
    radius = max(float(config.robot.radius_mm), MIN_DRAWN_RADIUS_MM)

    fig, ax = plt.subplots(figsize=figsize)
    _draw_scene(ax, scenario, _limits(poses[traj.valid], scenario, margin_mm), title)

    (path_line,) = ax.plot([], [], color=GOAL_COLOR, lw=1.4, zorder=3)
    (avoid_line,) = ax.plot([], [], color=AVOID_COLOR, lw=2.0, zorder=4)
    rays = LineCollection([], linewidths=0.9, zorder=6)
    ax.add_collection(rays)
    body = mpatches.Circle((0, 0), radius, fc="tab:green", ec="k", alpha=0.6, zorder=7)
    ax.add_patch(body)
    (heading,) = ax.plot([], [], color="k", lw=1.5, zorder=8)
    readout = ax.text(
        0.02, 0.98, "", transform=ax.transAxes, va="top", fontsize=7, family="monospace"
    )

    def draw(f):
        k = rows[f]
        x, y, a = poses[k]
        path_line.set_data(poses[: k + 1, 0], poses[: k + 1, 1])
        masked = np.where(avoid[: k + 1, None], poses[: k + 1, :2], np.nan)
        avoid_line.set_data(masked[:, 0], masked[:, 1])
        rays.set_segments(np.stack([origins[f], ends[f]], axis=1))
        rays.set_colors([RAY_HIT_COLOR if h else RAY_MISS_COLOR for h in hit[f]])
        body.center = (x, y)
        heading.set_data([x, x + radius * np.cos(a)], [y, y + radius * np.sin(a)])
        vl, vr = traj.wheel_speeds[k]
        mode = "avoid" if avoid[k] else "goal"
        readout.set_text(
            f"t = {k * dt_s:5.2f} s  {mode:5s}\nvL = {vl:6.1f}  vR = {vr:6.1f} mm/s"
        )
        return path_line, avoid_line, rays, body, heading, readout

    fig.tight_layout()
    anim = manimation.FuncAnimation(
        fig, draw, frames=len(rows), interval=interval_ms, blit=False
    )
    return anim, fig


def save_gif(anim, path: str, *, fps: int = 12, dpi: int = 60) -> int:
    """Write ``anim`` as a GIF via a temporary file; returns the size in bytes."""
    with provenance.atomic_path(path, suffix=".gif") as tmp:
        anim.save(tmp, writer=manimation.PillowWriter(fps=fps), dpi=dpi)
    return os.path.getsize(path)
