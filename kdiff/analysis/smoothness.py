"""Smoothness of a run's wheel-speed profile: acceleration, jerk, total variation.

Section 4.1 of the paper motivates the 300 mm front sensor by the speed
profile, not only the distance: with the Khepera II's own 40-50 mm IR range
"the robot must approach the obstacle closely to be able to detect it. Such a
situation is likely to result in sudden changes to occur in the robot's
speed", and the long sensor is meant to avoid "sudden speed changes" (also
section 7). This module turns that claim into numbers for one trajectory of
:func:`kdiff.sim.rollout`.

The wheel speeds a run *applies* are the commands at rows ``0 .. steps - 1``
of :class:`kdiff.sim.Trajectory` (row ``k`` takes pose ``k`` to ``k + 1``).
The command recorded at the final pose (row ``steps``, the last valid row) is
never executed, because the episode is over, and rows past it are frozen
padding, so neither counts. With sample period ``T`` the wheel acceleration
between applied commands ``k`` and ``k + 1`` is the backward difference

    a_k = (v_{k+1} - v_k) / T          (mm/s^2, each wheel)

and the jerk is ``j_k = (a_{k+1} - a_k) / T`` (mm/s^3), defined where three
consecutive commands were applied. The kinematic model (eq. 12-14's unicycle)
has no motor dynamics, so a switch of controller shows up as a single large
``a_k``; the start from rest and the stop at the end are not modelled and not
counted (they are the same with and without the long sensor).

:func:`controller_switches` counts how often the hard switch of section 4.1
(Fig. 4) changes controller between applied steps: each switch is a jump in
the commanded speeds, and a switch that flips back and forth (chattering) is
the "sudden speed change" at its worst.

:func:`speed_smoothness` is a pure function of one trajectory; ``jax.vmap`` it
over a batch of trajectories (and ``dt_s`` if it varies). Not smooth: the peak
values are maxima of absolute values; the RMS is NaN-free (zero gradient) at a
constant speed profile.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from kdiff import validate
from kdiff.sim import Trajectory


class Smoothness(NamedTuple):
    """Speed-profile statistics of one run; each field has shape () (or batch).

    Attributes:
        peak_accel_mm_s2: ``max |a_k|`` over applied steps and both wheels.
        rms_accel_mm_s2: ``sqrt(mean a_k^2)`` over the same (steps x wheels).
        peak_jerk_mm_s3: ``max |j_k|`` over applied steps and both wheels.
        total_variation_mm_s: ``sum_k |v_{k+1} - v_k|``, summed over both wheels.
        num_accel_samples: how many ``a_k`` per wheel entered the statistics
            (int32; 0 when fewer than two commands were applied, and then every
            statistic is 0).
    """

    peak_accel_mm_s2: jax.Array
    rms_accel_mm_s2: jax.Array
    peak_jerk_mm_s3: jax.Array
    total_variation_mm_s: jax.Array
    num_accel_samples: jax.Array


def applied_mask(valid: jax.Array) -> jax.Array:
    """Which rows' commands were executed: row ``k`` iff row ``k + 1`` is valid.

    Args:
        valid: ``Trajectory.valid``, shape (S + 1,), True for rows ``0..steps``.

    Returns:
        Shape (S + 1,) bool: True for rows ``0 .. steps - 1``.
    """
    valid = jnp.asarray(valid, bool)
    return jnp.concatenate([valid[1:], jnp.zeros((1,), bool)]) & valid


def wheel_accelerations(
    wheel_speeds: jax.Array, valid: jax.Array, dt_s: jax.Array | float
) -> tuple[jax.Array, jax.Array]:
    """Backward-difference wheel accelerations between applied commands.

    Args:
        wheel_speeds: shape (S + 1, 2), ``(vL, vR)`` in mm/s per row.
        valid: shape (S + 1,), ``Trajectory.valid``.
        dt_s: sample period ``T`` in s (> 0).

    Returns:
        ``(accel, mask)``: ``accel`` shape (S, 2) in mm/s^2, row ``k`` is
        ``(v_{k+1} - v_k) / T``; ``mask`` shape (S,) bool, True where both
        commands were applied. Masked-out rows of ``accel`` are 0.
    """
    _check_dt(dt_s)
    applied = applied_mask(valid)
    mask = applied[1:] & applied[:-1]
    diff = jnp.diff(jnp.asarray(wheel_speeds), axis=0)
    accel = jnp.where(mask[:, None], diff / dt_s, 0.0)
    return accel, mask


def _check_dt(dt_s) -> None:
    """Reject a concrete non-positive or non-finite period (traced values pass)."""
    if isinstance(dt_s, int | float):
        validate.number("dt_s", dt_s, 0.0, low_open=True, unit="s")


def _masked_peak(values: jax.Array, mask: jax.Array) -> jax.Array:
    return jnp.max(jnp.where(mask[:, None], jnp.abs(values), 0.0), initial=0.0)


def _safe_sqrt(x: jax.Array) -> jax.Array:
    """sqrt with a zero (not inf/NaN) gradient at 0 (the double-where trick)."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def speed_smoothness(trajectory: Trajectory, dt_s: jax.Array | float) -> Smoothness:
    """Peak and RMS wheel acceleration, peak jerk and total variation of one run.

    Quantifies the "sudden speed changes" of section 4.1 (and section 7) that
    the long-range front sensor is meant to remove. Only applied commands count
    (see the module docstring): rows ``0 .. steps - 1`` of an unbatched
    :class:`kdiff.sim.Trajectory`; vmap for a batch.

    Args:
        trajectory: one rollout's trajectory (``wheel_speeds`` shape (S + 1, 2)).
        dt_s: the sample period ``T`` used by the rollout (``config.robot.dt_s``).

    Returns:
        A :class:`Smoothness` of scalars.
    """
    accel, mask = wheel_accelerations(trajectory.wheel_speeds, trajectory.valid, dt_s)
    count = jnp.sum(mask.astype(jnp.int32))
    mean_sq = jnp.sum(accel * accel) / (2.0 * jnp.maximum(count, 1))
    jerk_mask = mask[1:] & mask[:-1]
    jerk = jnp.where(jerk_mask[:, None], jnp.diff(accel, axis=0) / dt_s, 0.0)
    return Smoothness(
        peak_accel_mm_s2=_masked_peak(accel, mask),
        rms_accel_mm_s2=_safe_sqrt(mean_sq),
        peak_jerk_mm_s3=_masked_peak(jerk, jerk_mask),
        total_variation_mm_s=jnp.sum(
            jnp.where(
                mask[:, None], jnp.abs(jnp.diff(trajectory.wheel_speeds, axis=0)), 0.0
            )
        ),
        num_accel_samples=count,
    )


def controller_switches(trajectory: Trajectory) -> jax.Array:
    """How often the acting controller changes between consecutive applied steps.

    A step counts as avoidance when ``avoid_weight > 0.5`` (exactly 0 or 1 with
    the paper's hard switch). Only applied commands count (rows
    ``0 .. steps - 1``, see :func:`applied_mask`).

    Returns:
        int32 scalar (shape ()), the number of goal <-> avoidance switches.
    """
    applied = applied_mask(trajectory.valid)
    avoid = jnp.asarray(trajectory.avoid_weight) > 0.5
    flips = (avoid[1:] != avoid[:-1]) & applied[1:] & applied[:-1]
    return jnp.sum(flips.astype(jnp.int32))
