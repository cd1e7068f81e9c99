"""The rollout's result types, built by the reference rollout and the fast kernel.

:class:`SimState` is the reference rollout's scan carry; :class:`Trajectory`
holds the per-step rows and :class:`Metrics` the episode summary. Units: mm,
s, rad; shapes in each class's docstring (a batch adds leading axes).
"""

from __future__ import annotations

from typing import NamedTuple

import jax

from kdiff.model import robot


class SimState(NamedTuple):
    """Scan carry of a rollout."""

    pose: robot.Pose
    done: jax.Array  # shape=(), bool
    reached: jax.Array  # shape=(), bool
    collided: jax.Array  # shape=(), bool
    steps: jax.Array  # shape=(), int32: moves taken so far
    path_length_mm: jax.Array  # shape=()
    min_clearance_mm: jax.Array  # shape=()


class Trajectory(NamedTuple):
    """Per-step records; row k is pose k, rows ``0..steps`` are meaningful.

    Shapes (S = max_steps): poses (S+1, 3) as (x_mm, y_mm, heading_rad);
    wheel_speeds (S+1, 2) as (vL, vR) mm/s commanded at that pose;
    readings (S+1, 3) as (d_g, d_a, d_d) mm; avoid_weight (S+1,) in [0, 1]
    (1: the avoidance controller acted); clearance_mm (S+1,);
    valid (S+1,) bool, True for rows ``0..steps``.
    """

    poses: jax.Array
    wheel_speeds: jax.Array
    readings: jax.Array
    avoid_weight: jax.Array
    clearance_mm: jax.Array
    valid: jax.Array


class Metrics(NamedTuple):
    """Episode summary; every field has shape () (or a batch shape)."""

    path_length_mm: jax.Array
    reached: jax.Array
    collided: jax.Array
    steps: jax.Array
    time_s: jax.Array
    time_to_target_s: jax.Array  # inf when not reached
    min_clearance_mm: jax.Array
    mean_speed_mm_s: jax.Array
    final_distance_mm: jax.Array
