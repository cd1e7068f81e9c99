"""Pieces more than one experiment uses; no experiment imports another.

- :func:`rollout_batch`: the unoptimised rollouts of a stacked batch of
  scenarios with their speed smoothness (Table 1 and the figures);
- :func:`lower_bound_mm`: the geometric lower bound of one paper scenario
  (one 50 mm square obstacle), via :func:`kdiff.shortest_path.lower_bound_to_goal`;
- :data:`SAME_MM`: how close two distances must be to count as unchanged;
- :func:`display_path`: a path as the Markdown shows it (repository-relative).
"""

from __future__ import annotations

import os

import jax
import numpy as np

import kdiff
from kdiff import shortest_path, smoothness
from kdiff.scenario import DEFAULT_SIDE_MM

# Distances closer than this (mm) count as "unchanged" in the summaries.
SAME_MM = 0.01
# Below this batch the batch-minor kernel's longer compile (with per-step
# rows, 1200 steps: 29 s against 10 s for the paper preset, 52 s against 10 s
# for khepera, on a loaded machine) outweighs its faster steps, so a one-shot
# small batch (Table 1's rows, the figures) runs the vmapped reference; both
# agree to float rounding (tests/test_batched.py).
FAST_MIN_BATCH = 256
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def rollout_batch(cfg, scenarios):
    """Rollouts of a stacked batch of scenarios under one config, on the host.

    The rollouts run through :func:`kdiff.sim.rollout_batch` (on the
    reference below :data:`FAST_MIN_BATCH` scenarios).

    Returns:
        ``(trajectory, metrics, smoothness, switches)`` with a leading batch
        axis: :func:`kdiff.rollout`'s outputs,
        :func:`kdiff.smoothness.speed_smoothness` and
        :func:`kdiff.smoothness.controller_switches` of each run.
    """

    small = scenarios.start.shape[0] < FAST_MIN_BATCH
    trajectory, metrics = kdiff.sim.rollout_batch(
        cfg, scenarios, fast=False if small else None
    )
    return jax.device_get((trajectory, metrics) + _smoothness(trajectory, cfg))


@jax.jit
def _smoothness(trajectory, cfg):
    def one(traj):
        smooth = smoothness.speed_smoothness(traj, cfg.robot.dt_s)
        return smooth, smoothness.controller_switches(traj)

    return jax.vmap(one)(trajectory)


def lower_bound_mm(start, target, obstacle, radius_mm, tolerance_mm) -> float:
    """Shortest collision-free path from ``start`` to within the goal tolerance.

    One :data:`kdiff.scenario.DEFAULT_SIDE_MM` square centred at ``obstacle``
    (mm), for a body of ``radius_mm`` (0: a point robot).
    """
    return shortest_path.lower_bound_to_goal(
        start,
        target,
        np.array([obstacle], float),
        np.array([DEFAULT_SIDE_MM]),
        radius_mm,
        tolerance_mm,
    )


def display_path(path: str) -> str:
    """``path`` relative to the repository when inside it, else as given."""
    full = os.path.abspath(path)
    return os.path.relpath(full, REPO) if full.startswith(REPO + os.sep) else path
