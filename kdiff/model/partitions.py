"""Finer partitions: N Gaussian memberships per input, started on the paper's surface.

The paper's controllers (section 4.1) have 3 memberships per input: 27
avoidance rules over ``(d_g, d_a, d_d)`` and 9 goal-seeking rules. A partition
of ``n`` sets per input (:data:`SETS_PER_INPUT`: 3, 5, 7) has ``n**3``
avoidance rules (27, 125, 343) and ``n**2`` goal rules (9, 25, 49):

- avoidance sets (:func:`avoid_sets`): centres evenly over ``[0, R]``, width
  half a spacing (``R / 4`` at n = 3, the paper's);
- goal sets (:func:`goal_sets`): heading centres evenly over
  ``[-pi/2, pi/2]``, width half a spacing; distance centres and widths
  interpolated piecewise-linearly from the default's ``(0, 100, 300)`` mm and
  ``(40, 60, 120)`` mm, the widths divided by ``(n - 1) / 2``. At n = 3 both
  are :mod:`kdiff.model.controllers`' defaults exactly.

A finer controller starts where the paper's is: its conclusions are the least
squares fit (:func:`fit_conclusions`) of the 3-set controller's outputs on a
grid of inputs (:func:`input_grid`) over the universes
(:func:`kdiff.model.learnable.universes`; goal distance to 600 mm);
:func:`surface_error` says how close (RMS and max, mm/s). NumPy, float64;
shapes in each docstring; units mm, rad, mm/s.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax.numpy as jnp
import numpy as np

from kdiff.model import fuzzy
from kdiff.model.controllers import (
    ControllerParams,
    default_avoid_params,
    default_goal_params,
)

SETS_PER_INPUT = (3, 5, 7)
"""Partitions offered by :func:`finer_controller` (3 is the paper's)."""

GOAL_FIT_UNIVERSES = ((-math.pi, math.pi), (0.0, 600.0))
"""Where the goal controller's surface is fitted: heading rad, distance mm."""


def _check_n(n_sets: int) -> int:
    if not (isinstance(n_sets, int) and not isinstance(n_sets, bool) and n_sets >= 2):
        raise ValueError(f"sets per input must be an int >= 2, got {n_sets!r}")
    return n_sets


def avoid_sets(ranges_mm, n_sets: int) -> tuple[np.ndarray, np.ndarray]:
    """``(centers, widths)`` (3, n) of the avoidance inputs over ``[0, R_k]``."""
    n = _check_n(n_sets)
    r = np.asarray(ranges_mm, float)
    centers = np.stack([np.linspace(0.0, v, n) for v in r])
    widths = np.repeat(r[:, None] / (2.0 * (n - 1)), n, axis=1)
    return centers, widths


def goal_sets(n_sets: int) -> tuple[np.ndarray, np.ndarray]:
    """``(centers, widths)`` (2, n): heading error rad, distance mm."""
    n = _check_n(n_sets)
    at = np.linspace(0.0, 2.0, n)
    heading = np.linspace(-math.pi / 2, math.pi / 2, n)
    dist = np.interp(at, [0.0, 1.0, 2.0], [0.0, 100.0, 300.0])
    dist_w = np.interp(at, [0.0, 1.0, 2.0], [40.0, 60.0, 120.0]) * 2.0 / (n - 1)
    widths = np.stack([np.full(n, math.pi / (2.0 * (n - 1))), dist_w])
    return np.stack([heading, dist]), widths


def firing(centers, widths, x) -> np.ndarray:
    """Normalised firing strengths (G, n_sets**n_inputs) at inputs ``x`` (G, n_inputs)
    (:func:`kdiff.model.fuzzy.firing_strengths`, vectorised, float64)."""
    c, w, x = (np.asarray(a, float) for a in (centers, widths, x))
    log_mu = -0.5 * ((x[:, :, None] - c[None]) / w[None]) ** 2
    mu = np.exp(log_mu - log_mu.max(axis=2, keepdims=True))
    alpha = mu[:, 0]
    for k in range(1, c.shape[0]):
        alpha = (alpha[:, :, None] * mu[:, k, None, :]).reshape(x.shape[0], -1)
    return alpha / alpha.sum(axis=1, keepdims=True)


def outputs(params: fuzzy.FuzzyParams, x) -> np.ndarray:
    """The rule base's crisp outputs (G, n_outputs) at inputs ``x`` (G, n_inputs)."""
    f = firing(params.centers, params.widths, x)
    return f @ np.asarray(params.conclusions, float)


def input_grid(universe, points: int) -> np.ndarray:
    """Every combination of ``points`` evenly spaced values per input over its
    ``[lo, hi]`` (``universe`` (n_inputs, 2)): shape (points**n_inputs, n_inputs)."""
    u = np.asarray(universe, float)
    axes = [np.linspace(lo, hi, points) for lo, hi in u]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(u))


def fit_conclusions(centers, widths, target: fuzzy.FuzzyParams, grid) -> np.ndarray:
    """Least-squares conclusions (n_rules, n_outputs) of the sets ``(centers,
    widths)`` so that their outputs match ``target``'s on ``grid`` (G, n_inputs)."""
    f = firing(centers, widths, grid)
    sol, *_ = np.linalg.lstsq(f, outputs(target, grid), rcond=None)
    return sol


def surface_error(params: fuzzy.FuzzyParams, target: fuzzy.FuzzyParams, grid) -> dict:
    """``{"rms_mm_s", "max_mm_s"}``: how far ``params``' outputs are from
    ``target``'s on ``grid`` (both wheels pooled)."""
    e = outputs(params, grid) - outputs(target, grid)
    return {
        "rms_mm_s": float(np.sqrt(np.mean(e * e))),
        "max_mm_s": float(np.abs(e).max()),
    }


def grid_points(n_sets: int) -> int:
    """Grid points per input of the fit: at least 21 and 4 per set spacing."""
    return max(21, 4 * (n_sets - 1) + 1)


def fit_grids(avoid_ranges_mm, n_sets: int) -> tuple[np.ndarray, np.ndarray]:
    """``(avoid grid, goal grid)`` the fit and :func:`surface_error` use."""
    r = np.asarray(avoid_ranges_mm, float)
    avoid_u = np.stack([np.zeros_like(r), r], axis=-1)
    pts = grid_points(n_sets)
    return input_grid(avoid_u, pts), input_grid(GOAL_FIT_UNIVERSES, pts + 20)


def finer_controller(
    params: ControllerParams, avoid_ranges_mm, n_sets: int
) -> ControllerParams:
    """``params`` with ``n_sets`` memberships per input on both rule bases, the
    conclusions fitted to ``params``' own surface (same gate and options).

    ``n_sets`` 3 on the default sets returns conclusions equal to the
    originals to rounding (the fit is then exact); use the original instead.
    """
    n = _check_n(n_sets)
    avoid_grid, goal_grid = fit_grids(avoid_ranges_mm, n)
    dtype = jnp.asarray(params.avoid.conclusions).dtype
    out = {}
    for name, (c, w), grid in (
        ("avoid", avoid_sets(avoid_ranges_mm, n), avoid_grid),
        ("goal", goal_sets(n), goal_grid),
    ):
        target = getattr(params, name)
        k = fit_conclusions(c, w, target, grid)
        out[name] = fuzzy.FuzzyParams(
            jnp.asarray(c, dtype), jnp.asarray(w, dtype), jnp.asarray(k, dtype)
        )
    return dataclasses.replace(params, **out)


@functools.lru_cache(maxsize=16)
def _default_fit(ranges: tuple[float, ...], n_sets: int):
    from_paper = ControllerParams(
        goal=default_goal_params(), avoid=default_avoid_params(ranges)
    )
    fitted = finer_controller(from_paper, ranges, n_sets)
    return tuple(
        tuple(np.asarray(v) for v in dataclasses.astuple(getattr(fitted, name)))
        for name in ("avoid", "goal")
    )


def default_finer(
    params: ControllerParams, avoid_ranges_mm, n_sets: int
) -> ControllerParams:
    """:func:`finer_controller` of the default controllers of these ranges
    (cached: a preset with 7 sets fits 343 rules once), written into
    ``params`` (its gate and options kept)."""
    key = tuple(float(r) for r in np.asarray(avoid_ranges_mm, float))
    avoid, goal = _default_fit(key, _check_n(n_sets))
    return dataclasses.replace(
        params,
        avoid=fuzzy.FuzzyParams(*(jnp.asarray(v) for v in avoid)),
        goal=fuzzy.FuzzyParams(*(jnp.asarray(v) for v in goal)),
    )


def start_error(
    fine: ControllerParams, coarse: ControllerParams, avoid_ranges_mm
) -> dict:
    """Surface errors of ``fine`` against ``coarse`` on the fit's grids:
    ``{"avoid": {...}, "goal": {...}}`` as :func:`surface_error`, mm/s."""
    n = int(np.shape(fine.avoid.centers)[1])
    avoid_grid, goal_grid = fit_grids(avoid_ranges_mm, n)
    return {
        "avoid": surface_error(fine.avoid, coarse.avoid, avoid_grid),
        "goal": surface_error(fine.goal, coarse.goal, goal_grid),
    }
