"""Gradients of whole rollouts w.r.t. the rule conclusions (float64).

The objective is ``final distance to the target + 0.01 * path length`` of one
:func:`kdiff.rollout`, differentiated through every step of the ``lax.scan``
with respect to the avoidance (27 x 2) and goal (9 x 2) conclusions.

Where the simulation is smooth (no controller switch, no reading crossing a
range or a face, no termination inside the horizon) the gradient must match
central finite differences and ``jax.test_util.check_grads``. Where it is not,
the tests pin down what the gradient does: it is finite on both sides of (and
at) every event, and it is the gradient of the branch the rollout took: with
the hard gate the switching step is an integer with no derivative, so the
objective jumps across the event while each side has its own, finite gradient;
with the smooth gate a reading that enters its range continuously gives a
continuous objective with a kink.
"""

import functools

import jax
import jax.numpy as jnp
import jax.test_util
import numpy as np
import pytest

import kdiff
from kdiff.config import with_conclusions
from kdiff.model import sensors
from kdiff.model.controllers import Conclusions
from kdiff.model.robot import Pose
from kdiff.world.sampler import random_scenarios

pytestmark = pytest.mark.usefixtures("x64_module")


def objective(avoid, goal, config, scenario):
    _, metrics = kdiff.rollout(
        with_conclusions(config, Conclusions(avoid, goal)), scenario
    )
    return metrics.final_distance_mm + 0.01 * metrics.path_length_mm


value_and_grad = jax.jit(jax.value_and_grad(objective, argnums=(0, 1)))
rollout = jax.jit(kdiff.rollout)


def conclusions(config):
    return config.controller.avoid.conclusions, config.controller.goal.conclusions


def flat(avoid, goal):
    return jnp.concatenate([jnp.ravel(avoid), jnp.ravel(goal)])


def finite_differences(config, scenario, h):
    """Central differences of the objective along every conclusion, (72,)."""
    avoid, goal = conclusions(config)
    x0 = flat(avoid, goal)
    n_avoid = avoid.size

    def f(x):
        return objective(
            x[:n_avoid].reshape(avoid.shape),
            x[n_avoid:].reshape(goal.shape),
            config,
            scenario,
        )

    batch = jax.jit(jax.vmap(f))
    steps = h * jnp.eye(x0.size)
    return np.asarray((batch(x0 + steps) - batch(x0 - steps)) / (2 * h))


# --- smooth cases: finite differences and check_grads -----------------------


def free_space_case(max_steps=150):
    """Smooth gate, no obstacle, target out of reach: smooth in the conclusions.

    Every reading stays at its range, so the smooth gate's avoidance weight is
    a constant (about 0.053) and both rule bases act at every step.
    """
    config = kdiff.preset(
        "paper", gate="smooth", max_steps=max_steps, goal_tolerance_mm=1e-6
    )
    scenario = kdiff.make_scenario((0.0, 0.0), (900.0, 500.0), (), heading_rad=0.3)
    return config, scenario


def wall_case(gate="hard", max_steps=20):
    """Long front sensor on a wide box: avoidance acts at every step.

    The front ray stays on the box's near face for the whole horizon (it
    slips off the corner at step 24) and the side rays see nothing.
    """
    config = kdiff.preset(
        "paper", "long", gate=gate, max_steps=max_steps, goal_tolerance_mm=1e-6
    )
    scenario = kdiff.make_scenario(
        (0.0, 0.0), (700.0, 100.0), [(425.0, 0.0, 400.0)], heading_rad=0.0
    )
    return config, scenario


def assert_premise_free_space(config, scenario):
    traj, metrics = rollout(config, scenario)
    assert not bool(metrics.reached) and not bool(metrics.collided)
    ranges = np.asarray(sensors.input_ranges(config.sensors))
    np.testing.assert_array_equal(
        np.asarray(traj.readings), np.broadcast_to(ranges, traj.readings.shape)
    )
    assert (
        np.max(np.abs(np.asarray(traj.wheel_speeds)))
        < config.robot.max_wheel_speed_mm_s
    )


def assert_premise_wall(config, scenario):
    traj, metrics = rollout(config, scenario)
    readings = np.asarray(traj.readings)
    assert not bool(metrics.collided) and not bool(metrics.reached)
    assert np.all(readings[:, 1] < 300.0)  # the front ray always on the face
    np.testing.assert_array_equal(readings[:, [0, 2]], 50.0)  # sides see nothing
    if config.controller.gate == "hard":
        np.testing.assert_array_equal(np.asarray(traj.avoid_weight), 1.0)


@pytest.mark.parametrize(
    "case",
    [free_space_case, wall_case, functools.partial(wall_case, "smooth")],
    ids=["free_space_smooth_gate", "wall_hard_gate", "wall_smooth_gate"],
)
def test_rollout_gradient_matches_central_finite_differences(case):
    config, scenario = case()
    if config.sensor == "long":
        assert_premise_wall(config, scenario)
    else:
        assert_premise_free_space(config, scenario)
    _, (g_avoid, g_goal) = value_and_grad(*conclusions(config), config, scenario)
    grad = np.asarray(flat(g_avoid, g_goal))
    fd = finite_differences(config, scenario, h=1e-3)
    scale = np.max(np.abs(grad))
    assert scale > 0.1
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-8 * scale)


def test_hard_gate_gradient_follows_the_acting_controller_only():
    # Avoidance acts at every step, so the goal conclusions have no effect.
    config, scenario = wall_case("hard")
    _, (g_avoid, g_goal) = value_and_grad(*conclusions(config), config, scenario)
    np.testing.assert_array_equal(np.asarray(g_goal), 0.0)
    assert np.max(np.abs(np.asarray(g_avoid))) > 0.1


def test_smooth_gate_gradient_reaches_both_controllers_in_free_space():
    config, scenario = free_space_case()
    _, (g_avoid, g_goal) = value_and_grad(*conclusions(config), config, scenario)
    assert np.max(np.abs(np.asarray(g_avoid))) > 1e-3
    assert np.max(np.abs(np.asarray(g_goal))) > 0.1


def _reduced(case, which, rows):
    """The objective as a function of a few conclusion rows of one rule base."""
    config, scenario = case
    avoid, goal = conclusions(config)
    rows = np.asarray(rows)

    def f(sub):
        if which == "avoid":
            return objective(avoid.at[rows].set(sub), goal, config, scenario)
        return objective(avoid, goal.at[rows].set(sub), config, scenario)

    base = avoid if which == "avoid" else goal
    return f, base[rows]


@pytest.mark.parametrize(
    "case, which, rows",
    [
        (lambda: free_space_case(max_steps=30), "goal", [3, 4, 5]),
        (lambda: wall_case("hard", max_steps=20), "avoid", [5, 8, 17, 26]),
    ],
    ids=["free_space_goal_rules", "wall_avoid_rules"],
)
def test_reduced_rollout_objective_passes_check_grads_in_both_modes(case, which, rows):
    f, x0 = _reduced(case(), which, rows)
    # jit: check_grads differentiates f itself; a jitted f compiles once.
    jax.test_util.check_grads(jax.jit(f), (x0,), order=1, modes=("fwd", "rev"))


def test_forward_and_reverse_mode_give_the_same_rollout_gradient():
    config, scenario = free_space_case(max_steps=40)
    avoid, goal = conclusions(config)
    f = functools.partial(objective, config=config, scenario=scenario)
    rev = jax.jit(jax.grad(f, argnums=1))(avoid, goal)
    fwd = jax.jit(jax.jacfwd(f, argnums=1))(avoid, goal)
    np.testing.assert_allclose(np.asarray(rev), np.asarray(fwd), rtol=1e-10, atol=1e-12)


# --- non-smooth events ------------------------------------------------------


def along(config, scenario, direction_goal, direction_avoid=None):
    """Objective and pattern as functions of a scalar offset ``s``.

    ``s`` is added, times the direction, to the goal (and avoid) conclusions.
    """
    avoid, goal = conclusions(config)
    d_goal = jnp.asarray(direction_goal)
    d_avoid = jnp.zeros_like(avoid) if direction_avoid is None else direction_avoid

    def shifted(s):
        return avoid + s * d_avoid, goal + s * d_goal

    def f(s):
        return objective(*shifted(s), config, scenario)

    @jax.jit
    def trajectory(s):
        return kdiff.rollout(
            with_conclusions(config, Conclusions(*shifted(s))), scenario
        )

    @jax.jit
    def full_grad(s):
        return jax.grad(objective, argnums=(0, 1))(*shifted(s), config, scenario)

    return jax.jit(jax.value_and_grad(f)), trajectory, full_grad


def bisect(signature, lo, hi, tol=1e-9):
    """Shrink ``[lo, hi]`` around a change of ``signature(s)`` (a bytes value)."""
    sig_lo, sig_hi = signature(lo), signature(hi)
    assert sig_lo != sig_hi, "no event in the bracket"
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if signature(mid) == sig_lo:
            lo = mid
        else:
            hi = mid
    return lo, hi


def forward_offset(config):
    """Direction adding 1 mm/s to both wheels of every goal rule."""
    return jnp.ones_like(config.controller.goal.conclusions)


def assert_finite_on_both_sides(fg, full_grad, lo, hi):
    for s in (lo, 0.5 * (lo + hi), hi):
        value, grad_s = fg(s)
        assert np.isfinite(float(value)) and np.isfinite(float(grad_s))
        for g in full_grad(s):
            assert np.all(np.isfinite(np.asarray(g)))


def assert_gradient_is_the_branch_gradient(fg, signature, s, h=1e-5):
    """Central differences inside one branch match the autodiff gradient."""
    assert signature(s - h) == signature(s) == signature(s + h)
    fd = (float(fg(s + h)[0]) - float(fg(s - h)[0])) / (2 * h)
    np.testing.assert_allclose(float(fg(s)[1]), fd, rtol=1e-6, atol=1e-8)


def head_on_case(gate):
    """Front ray approaches a box face head on: its reading crosses 50 mm."""
    config = kdiff.preset("paper", gate=gate, max_steps=40, goal_tolerance_mm=1e-6)
    scenario = kdiff.make_scenario(
        (0.0, 0.0), (400.0, 0.0), [(155.0, 0.0, 60.0)], heading_rad=0.0
    )
    return config, scenario


@pytest.mark.slow
def test_hard_gate_switch_jumps_but_each_side_has_a_finite_branch_gradient():
    config, scenario = head_on_case("hard")
    fg, trajectory, full_grad = along(config, scenario, forward_offset(config))

    def signature(s):
        traj, _ = trajectory(s)
        return np.asarray(traj.avoid_weight).tobytes()

    lo, hi = bisect(signature, 0.0, 20.0)
    assert_finite_on_both_sides(fg, full_grad, lo, hi)
    # The switching step moves by one: the objective jumps (no derivative can
    # see that), while each side's gradient is that of its own branch.
    (f_lo, g_lo), (f_hi, g_hi) = fg(lo), fg(hi)
    jump = abs(float(f_hi) - float(f_lo))
    assert jump > 1e3 * (hi - lo) * max(abs(float(g_lo)), abs(float(g_hi)))
    for s in (lo - 1e-3, hi + 1e-3):
        assert_gradient_is_the_branch_gradient(fg, signature, s)


@pytest.mark.slow
def test_smooth_gate_range_crossing_is_continuous_with_finite_gradients():
    config, scenario = head_on_case("smooth")
    fg, trajectory, full_grad = along(config, scenario, forward_offset(config))

    def signature(s):
        traj, _ = trajectory(s)
        return (np.asarray(traj.readings)[:, 1] < 50.0).tobytes()

    lo, hi = bisect(signature, 0.0, 20.0)
    assert_finite_on_both_sides(fg, full_grad, lo, hi)
    (f_lo, g_lo), (f_hi, g_hi) = fg(lo), fg(hi)
    slope = max(abs(float(g_lo)), abs(float(g_hi)))
    assert abs(float(f_hi) - float(f_lo)) <= 10 * slope * (hi - lo) + 1e-9
    for s in (lo - 1e-3, hi + 1e-3):
        assert_gradient_is_the_branch_gradient(fg, signature, s)


def test_ray_slipping_off_a_corner_gives_finite_gradients_on_both_sides():
    # The wall case beyond step 24: the front ray leaves the box at its corner
    # (hit -> miss), and the hard gate hands over to the goal controller.
    config, scenario = wall_case("hard", max_steps=40)
    direction = jnp.zeros_like(config.controller.avoid.conclusions)
    fg, trajectory, full_grad = along(
        config, scenario, jnp.zeros_like(forward_offset(config)), direction + 1.0
    )

    def signature(s):
        traj, _ = trajectory(s)
        return (np.asarray(traj.readings)[:, 1] < 300.0).tobytes()

    lo, hi = bisect(signature, 0.0, 10.0)
    traj_lo, _ = trajectory(lo)
    traj_hi, _ = trajectory(hi)
    changed = np.flatnonzero(
        (np.asarray(traj_lo.readings)[:, 1] < 300.0)
        != (np.asarray(traj_hi.readings)[:, 1] < 300.0)
    )
    # At the event the reading jumps between the range and a hit well inside it.
    k = changed[0]
    gap = abs(float(traj_lo.readings[k, 1]) - float(traj_hi.readings[k, 1]))
    assert gap > 50.0
    assert_finite_on_both_sides(fg, full_grad, lo, hi)


def test_ray_reading_gradient_is_finite_at_and_around_a_corner():
    # Box [100, 150] x [50, 100]: the ray from the origin at 45 degrees grazes
    # its corner (100, 100); below that angle it hits the left face, above it
    # misses the box.
    centers, sides = jnp.array([[125.0, 75.0]]), jnp.array([50.0])
    corner = float(np.arctan2(100.0, 100.0))

    def reading(pose):
        return sensors.ray_distance(
            pose[:2], pose[2], centers, sides, jnp.asarray(300.0)
        )

    grad = jax.jit(jax.value_and_grad(reading))
    values = []
    for angle in (corner - 1e-6, corner, corner + 1e-6):
        value, g = grad(jnp.array([0.0, 0.0, angle]))
        assert np.all(np.isfinite(np.asarray(g)))
        values.append(float(value))
    assert values[0] < 300.0 and values[2] == 300.0  # hit, then miss


def test_reading_clipped_at_range_has_zero_pose_gradient():
    layout = sensors.three_ray_layout(50.0, 50.0)
    centers, sides = jnp.array([[200.0, 0.0]]), jnp.array([50.0])

    def front(x):
        return sensors.read_inputs(
            Pose(x, jnp.zeros(()), jnp.zeros(())), layout, centers, sides
        )[1]

    d_front = jax.jit(jax.grad(front))
    assert float(d_front(jnp.asarray(100.0))) == 0.0  # face at 175: out of range
    np.testing.assert_allclose(float(d_front(jnp.asarray(150.0))), -1.0)
    assert np.isfinite(float(d_front(jnp.asarray(125.0))))  # exactly at the range


def reach_case(max_steps=150):
    config = kdiff.preset("paper", max_steps=max_steps)
    scenario = kdiff.make_scenario((0.0, 0.0), (150.0, 100.0), ())
    return config, scenario


def test_frozen_steps_after_termination_contribute_no_gradient():
    config, scenario = reach_case()
    _, metrics = rollout(config, scenario)
    assert bool(metrics.reached)
    steps = int(metrics.steps)
    assert steps < config.sim.max_steps
    short = kdiff.preset("paper", max_steps=steps)
    long_value, long_grad = value_and_grad(*conclusions(config), config, scenario)
    short_value, short_grad = value_and_grad(*conclusions(short), short, scenario)
    np.testing.assert_allclose(float(long_value), float(short_value), rtol=1e-13)
    for a, b in zip(long_grad, short_grad, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-13)


def test_termination_step_change_gives_finite_gradients_on_both_sides():
    config, scenario = reach_case()
    fg, trajectory, full_grad = along(config, scenario, forward_offset(config))

    def signature(s):
        _, metrics = trajectory(s)
        return np.asarray(metrics.steps).tobytes()

    lo, hi = bisect(signature, 0.0, 10.0)
    assert_finite_on_both_sides(fg, full_grad, lo, hi)
    for s in (lo - 1e-3, hi + 1e-3):
        assert_gradient_is_the_branch_gradient(fg, signature, s)


# --- no NaN gradient, anywhere ----------------------------------------------


def batch_grad(config, scenarios):
    g = jax.jit(
        jax.vmap(jax.grad(objective, argnums=(0, 1)), in_axes=(None, None, None, 0))
    )
    return g(*conclusions(config), config, scenarios)


@pytest.mark.slow
def test_no_nan_gradients_in_10000_random_rollouts():
    config = kdiff.preset("paper", max_steps=60)
    scenarios = random_scenarios(jax.random.key(1), 10_000)
    g_avoid, g_goal = batch_grad(config, scenarios)
    assert g_avoid.shape == (10_000, 27, 2) and g_goal.shape == (10_000, 9, 2)
    assert np.all(np.isfinite(np.asarray(g_avoid)))
    assert np.all(np.isfinite(np.asarray(g_goal)))
    # Not vacuous: many rollouts used the avoidance controller.
    assert np.mean(np.any(np.asarray(g_avoid) != 0, axis=(1, 2))) > 0.2


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, sensor, gate",
    [("paper", "long", "smooth"), ("khepera", "short", "hard")],
)
def test_no_nan_gradients_in_1000_random_rollouts_of_other_presets(name, sensor, gate):
    config = kdiff.preset(name, sensor, gate=gate, max_steps=60)
    radius = float(config.robot.radius_mm)
    scenarios = random_scenarios(jax.random.key(2), 1000, robot_radius_mm=radius)
    for g in batch_grad(config, scenarios):
        assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.slow
def test_vmapped_rollout_gradient_equals_the_per_scenario_gradient():
    config = kdiff.preset("paper", max_steps=60)
    scenarios = random_scenarios(jax.random.key(3), 4)
    batched = batch_grad(config, scenarios)
    for i in range(4):
        one = jax.tree_util.tree_map(lambda x, i=i: x[i], scenarios)
        _, single = value_and_grad(*conclusions(config), config, one)
        for a, b in zip(batched, single, strict=True):
            np.testing.assert_allclose(
                np.asarray(a[i]), np.asarray(b), rtol=1e-10, atol=1e-12
            )
