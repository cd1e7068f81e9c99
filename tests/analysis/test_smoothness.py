"""Speed-profile smoothness (kdiff.analysis.smoothness) against hand-computed closed
forms.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from kdiff.analysis import smoothness
from kdiff.sim import Trajectory

DT = 0.05


def _trajectory(speeds, steps):
    """A Trajectory with the given (S + 1, 2) speeds and rows 0..steps valid."""
    speeds = jnp.asarray(speeds, jnp.float32)
    n = speeds.shape[0]
    return Trajectory(
        poses=jnp.zeros((n, 3)),
        wheel_speeds=speeds,
        readings=jnp.zeros((n, 3)),
        avoid_weight=jnp.zeros((n,)),
        clearance_mm=jnp.zeros((n,)),
        valid=jnp.arange(n) <= steps,
    )


def test_constant_speed_has_zero_acceleration_jerk_and_variation():
    s = smoothness.speed_smoothness(_trajectory(np.full((11, 2), 120.0), 10), DT)
    assert float(s.peak_accel_mm_s2) == 0.0
    assert float(s.rms_accel_mm_s2) == 0.0
    assert float(s.peak_jerk_mm_s3) == 0.0
    assert float(s.total_variation_mm_s) == 0.0
    # 10 applied commands (rows 0..9) give 9 differences.
    assert int(s.num_accel_samples) == 9


def test_single_step_change_of_one_wheel_matches_closed_form():
    # Rows 0..10 valid, commands 0..9 applied; the left wheel jumps by 40 mm/s
    # between commands 4 and 5, the right wheel stays constant.
    speeds = np.full((11, 2), 100.0)
    speeds[5:, 0] = 140.0
    s = smoothness.speed_smoothness(_trajectory(speeds, 10), DT)
    jump = 40.0 / DT  # one a_k of 800 mm/s^2
    samples = 9 * 2  # nine differences, two wheels
    np.testing.assert_allclose(s.peak_accel_mm_s2, jump, rtol=1e-6)
    np.testing.assert_allclose(s.rms_accel_mm_s2, jump / np.sqrt(samples), rtol=1e-6)
    # a goes 0 -> jump -> 0: the jerk is jump / T on both sides.
    np.testing.assert_allclose(s.peak_jerk_mm_s3, jump / DT, rtol=1e-6)
    np.testing.assert_allclose(s.total_variation_mm_s, 40.0, rtol=1e-6)


def test_opposite_steps_on_both_wheels_add_to_rms_and_variation():
    speeds = np.full((11, 2), 100.0)
    speeds[3:, 0] = 70.0  # left -30
    speeds[3:, 1] = 160.0  # right +60
    s = smoothness.speed_smoothness(_trajectory(speeds, 10), DT)
    np.testing.assert_allclose(s.peak_accel_mm_s2, 60.0 / DT, rtol=1e-6)
    rms = np.sqrt(((30.0 / DT) ** 2 + (60.0 / DT) ** 2) / 18)
    np.testing.assert_allclose(s.rms_accel_mm_s2, rms, rtol=1e-6)
    np.testing.assert_allclose(s.total_variation_mm_s, 90.0, rtol=1e-6)


def test_invalid_rows_and_the_unapplied_final_command_are_masked_out():
    clean = np.full((21, 2), 100.0)
    clean[4:, 1] = 150.0
    dirty = clean.copy()
    # Row 10 is the final pose (steps = 10): its command is never executed.
    dirty[10] = (-900.0, 900.0)
    dirty[11:] = 1e6  # frozen padding past the end of the episode
    a = smoothness.speed_smoothness(_trajectory(clean[:11], 10), DT)
    b = smoothness.speed_smoothness(_trajectory(dirty, 10), DT)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-6)
    np.testing.assert_allclose(b.peak_accel_mm_s2, 50.0 / DT, rtol=1e-6)


def test_fewer_than_two_applied_commands_give_zeros():
    s = smoothness.speed_smoothness(_trajectory(np.arange(8.0).reshape(4, 2), 1), DT)
    assert int(s.num_accel_samples) == 0
    assert all(float(v) == 0.0 for v in s)


def test_applied_mask_drops_the_last_valid_row():
    valid = jnp.array([True, True, True, False, False])
    np.testing.assert_array_equal(
        smoothness.applied_mask(valid), [True, True, False, False, False]
    )


def test_controller_switches_count_flips_between_applied_steps_only():
    traj = _trajectory(np.zeros((9, 2)), 6)
    # Applied rows 0..5: goal, avoid, avoid, goal, avoid, goal -> 4 switches;
    # the final row 6 and the padding (7, 8) flip too but were never applied.
    weights = jnp.array([0, 1, 1, 0, 1, 0, 1, 0, 1], jnp.float32)
    traj = traj._replace(avoid_weight=weights)
    assert int(smoothness.controller_switches(traj)) == 4
    assert (
        int(smoothness.controller_switches(traj._replace(valid=traj.valid & False)))
        == 0
    )


def test_vmap_and_jit_match_single_trajectories():
    a = np.full((11, 2), 100.0)
    b = a.copy()
    b[6:, 0] = 80.0
    trajs = [_trajectory(a, 10), _trajectory(b, 7)]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *trajs)
    out = jax.jit(jax.vmap(smoothness.speed_smoothness, in_axes=(0, None)))(batch, DT)
    for i, t in enumerate(trajs):
        single = smoothness.speed_smoothness(t, DT)
        for x, y in zip(single, out, strict=True):
            np.testing.assert_allclose(x, y[i], rtol=1e-6)


def test_rms_gradient_is_finite_at_a_constant_profile():
    def rms(speeds):
        return smoothness.speed_smoothness(_trajectory(speeds, 10), DT).rms_accel_mm_s2

    g = jax.grad(rms)(jnp.full((11, 2), 100.0))
    assert np.all(np.isfinite(g))


def test_non_positive_period_is_rejected():
    with pytest.raises(ValueError, match="dt_s"):
        smoothness.speed_smoothness(_trajectory(np.zeros((3, 2)), 2), 0.0)


def test_rollout_without_obstacles_in_the_way_is_smooth_after_the_start():
    cfg = kdiff.preset("paper", max_steps=200)
    sc = kdiff.make_scenario((0, 0), (300, 0), [(150, 200)])
    traj, metrics = jax.jit(kdiff.rollout)(cfg, sc)
    s = jax.jit(smoothness.speed_smoothness)(traj, cfg.robot.dt_s)
    assert bool(metrics.reached)
    assert int(s.num_accel_samples) == int(metrics.steps) - 1
    # Facing the target and never avoiding: only the goal controller's gentle
    # slow-down near the target changes the speed (well under a 1 g jump).
    assert float(s.peak_accel_mm_s2) < 9810.0
