"""Tests of closed-loop rollouts (kdiff.sim): navigation, metrics, gradients, batching.

Rollouts are compiled once per configuration structure: every navigation case
runs in one vmapped batch per preset and sensor (same obstacle slot count, a
step budget of ``MAX_STEPS``), and the tests read the shared results.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from kdiff import config as config_mod
from kdiff.model import sensors
from kdiff.model.controllers import Conclusions
from kdiff.world import scenario as scenario_mod

MAX_STEPS = 300
SLOTS = 2
PRESETS = [(p, s) for p in ("paper", "khepera") for s in ("short", "long")]

# name: (start (x, y[, heading_deg]), target, obstacles)
CASES = {
    "head-on": ((0, 0), (400, 0), [(200, 0)]),
    "symmetric pair": ((0, 0), (400, 0), [(200, 40), (200, -40)]),
    "back to the target": ((0, 0, 180), (300, 0), [(150, 5)]),
    "obstacle close to the target": ((0, 0), (300, 0), [(370, 0)]),
    "two obstacles": ((0, 0), (500, 100), [(150, 30), (350, 80)]),
    "table 2: (300,400) / (100,100)": ((0, 0), (300, 400), [(100, 100)]),
    "table 2: (300,300) / (100,100)": ((0, 0), (300, 300), [(100, 100)]),
    "table 2: (200,300) / (100,100)": ((0, 0), (200, 300), [(100, 100)]),
    "table 2: (200,400) / (150,200)": ((0, 0), (200, 400), [(150, 200)]),
    "table 2: (100,200) / (100,100)": ((0, 0), (100, 200), [(100, 100)]),
}
NAMES = list(CASES)


def make_case(name, radius_mm=0.0, num_slots=SLOTS):
    start, target, obstacles = CASES[name]
    heading = math.radians(start[2]) if len(start) == 3 else None
    return kdiff.make_scenario(
        start[:2],
        target,
        obstacles,
        heading_rad=heading,
        num_slots=num_slots,
        robot_radius_mm=radius_mm,
    )


@functools.cache
def preset(name, sensor, max_steps=MAX_STEPS):
    return kdiff.preset(name, sensor, max_steps=max_steps)


@functools.cache
def batch(name):
    radius = float(preset(name, "short").robot.radius_mm)
    return scenario_mod.stack([make_case(n, radius) for n in NAMES])


batched_rollout = jax.jit(jax.vmap(kdiff.rollout, in_axes=(None, 0)))
single_rollout = jax.jit(kdiff.rollout)
config_batched_rollout = jax.jit(jax.vmap(kdiff.rollout, in_axes=(0, None)))


@functools.cache
def navigate(name, sensor):
    """(trajectory, metrics) of every case, as NumPy arrays with a case axis.

    Always float32, the presets' dtype: cached, so the first caller decides,
    and that may be a test inside the float64 fixture.
    """
    with jax.enable_x64(False):
        return jax.device_get(batched_rollout(preset(name, sensor), batch(name)))


def case_view(results, i):
    return jax.tree_util.tree_map(lambda x: x[i], results)


replace_conclusions = kdiff.config.with_conclusions


def straight_driver(cfg):
    """The config with avoidance replaced by driving straight at 120 mm/s."""
    return replace_conclusions(
        cfg, Conclusions(avoid=jnp.full_like(cfg.controller.avoid.conclusions, 120.0))
    )


@pytest.fixture(scope="module", params=PRESETS, ids=["-".join(p) for p in PRESETS])
def navigation(request):
    return request.param, navigate(*request.param)


# --- navigation --------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_robot_reaches_the_target_without_collision(navigation, name):
    (preset_name, sensor), (_, metrics) = navigation
    m = case_view(metrics, NAMES.index(name))
    assert bool(m.reached) and not bool(m.collided), (preset_name, sensor, name)
    assert 0 < int(m.steps) < MAX_STEPS
    assert float(m.min_clearance_mm) > 0.0
    assert float(m.final_distance_mm) <= 2.0


def test_avoidance_acts_on_the_head_on_approach(navigation):
    _, (traj, _) = navigation
    t = case_view(traj, NAMES.index("head-on"))
    assert np.any(t.avoid_weight[t.valid] == 1.0)
    assert np.any(t.avoid_weight[t.valid] == 0.0)


def test_the_point_robot_passes_between_a_symmetric_pair():
    # 30 mm between the squares: the particle goes through, the 70 mm body around.
    traj, _ = navigate("paper", "short")
    t = case_view(traj, NAMES.index("symmetric pair"))
    ys = t.poses[t.valid, 1]
    assert np.abs(ys).max() < 15.0
    traj, _ = navigate("khepera", "short")
    t = case_view(traj, NAMES.index("symmetric pair"))
    assert np.abs(t.poses[t.valid, 1]).max() > 65.0 + 35.0


# --- metrics -------------------------------------------------------------------


def paper_step(pose, v, dt, wheel_base):
    heading = pose[2] + dt * (v[1] - v[0]) / wheel_base
    forward = dt * 0.5 * (v[0] + v[1])
    return np.array(
        [
            pose[0] + forward * np.cos(heading),
            pose[1] + forward * np.sin(heading),
            heading,
        ]
    )


def exterior_distance(point, centers, sides):
    gaps = [np.inf]
    for c, s in zip(centers, sides, strict=True):
        if s > 0:
            q = np.abs(point - c) - s / 2
            gaps.append(np.linalg.norm(np.maximum(q, 0)) + min(q.max(), 0))
    return min(gaps)


@pytest.mark.parametrize("name", NAMES)
def test_metrics_are_consistent_with_the_trajectory(navigation, name):
    (preset_name, sensor), (traj, metrics) = navigation
    cfg = preset(preset_name, sensor)
    i = NAMES.index(name)
    t, m, sc = (
        case_view(traj, i),
        case_view(metrics, i),
        case_view(batch(preset_name), i),
    )
    steps = int(m.steps)
    # Rows 0..steps are valid, the rest are not.
    np.testing.assert_array_equal(t.valid, np.arange(MAX_STEPS + 1) <= steps)
    assert steps == t.valid.sum() - 1
    np.testing.assert_allclose(t.poses[0], sc.start, atol=1e-6)
    poses = t.poses[: steps + 1]
    step_lengths = np.linalg.norm(np.diff(poses[:, :2].astype(float), axis=0), axis=1)
    assert float(m.path_length_mm) == pytest.approx(step_lengths.sum(), rel=1e-5)
    assert float(m.time_s) == pytest.approx(steps * cfg.robot.dt_s, rel=1e-6)
    assert float(m.time_to_target_s) == pytest.approx(float(m.time_s))
    assert float(m.mean_speed_mm_s) == pytest.approx(
        step_lengths.sum() / (steps * cfg.robot.dt_s), rel=1e-5
    )
    assert float(m.min_clearance_mm) == pytest.approx(
        float(t.clearance_mm[: steps + 1].min()), abs=1e-6
    )
    final = np.linalg.norm(poses[-1, :2] - np.asarray(sc.target))
    assert float(m.final_distance_mm) == pytest.approx(final, abs=1e-3)
    # Done freezes the pose.
    np.testing.assert_array_equal(
        t.poses[steps:], np.broadcast_to(poses[-1], t.poses[steps:].shape)
    )
    # Each row is the previous row moved by the speeds commanded there.
    for k in range(steps):
        want = paper_step(
            poses[k].astype(float), t.wheel_speeds[k], cfg.robot.dt_s, 53.0
        )
        np.testing.assert_allclose(poses[k + 1], want, atol=2e-3)
    # Clearance is the body's gap to the nearest square.
    radius = float(cfg.robot.radius_mm)
    for k in range(0, steps + 1, 7):
        want = exterior_distance(
            poses[k, :2], np.asarray(sc.centers), np.asarray(sc.sides)
        )
        assert float(t.clearance_mm[k]) == pytest.approx(want - radius, abs=1e-3)
    ranges = np.asarray(sensors.input_ranges(cfg.sensors))
    assert np.all((t.readings[: steps + 1] >= 0) & (t.readings[: steps + 1] <= ranges))
    assert np.all(np.abs(t.wheel_speeds) <= cfg.robot.max_wheel_speed_mm_s)


@pytest.mark.parametrize("preset_name", ["paper", "khepera"])
def test_a_robot_that_cannot_avoid_collides_and_stops(preset_name):
    cfg = straight_driver(preset(preset_name, "short"))
    traj, metrics = jax.device_get(batched_rollout(cfg, batch(preset_name)))
    i = NAMES.index("head-on")
    t, m = case_view(traj, i), case_view(metrics, i)
    assert bool(m.collided) and not bool(m.reached)
    steps = int(m.steps)
    assert steps < MAX_STEPS
    assert float(t.clearance_mm[steps]) <= 0.0 < float(t.clearance_mm[steps - 1])
    assert float(m.min_clearance_mm) == pytest.approx(float(t.clearance_mm[steps]))
    assert math.isinf(float(m.time_to_target_s))
    # It drove straight along y = 0 and stopped at the first sampled pose
    # whose body overlaps the left face (x = 175), one step of <= 6 mm past it.
    np.testing.assert_allclose(t.poses[: steps + 1, 1], 0.0, atol=1e-3)
    contact_x = 175.0 - float(cfg.robot.radius_mm)
    assert contact_x <= t.poses[steps, 0] < contact_x + 6.0 + 1e-3


def test_a_tiny_step_budget_times_out():
    cfg = preset("paper", "short", max_steps=5)
    sc = kdiff.make_scenario((0, 0), (300, 400), [(100, 100)])
    traj, m = single_rollout(cfg, sc)
    assert not bool(m.reached) and not bool(m.collided)
    assert int(m.steps) == 5 and float(m.time_s) == pytest.approx(0.25)
    assert math.isinf(float(m.time_to_target_s))
    assert traj.poses.shape == (6, 3) and bool(np.all(traj.valid))
    assert float(m.final_distance_mm) > 400.0


# --- batching --------------------------------------------------------------------


def test_vmap_over_scenarios_equals_a_loop_of_single_rollouts():
    cfg = preset("paper", "short")
    traj, metrics = navigate("paper", "short")
    for i, name in enumerate(NAMES):
        t, m = single_rollout(cfg, make_case(name))
        assert int(m.steps) == int(metrics.steps[i]), name
        assert bool(m.reached) == bool(metrics.reached[i])
        np.testing.assert_allclose(t.poses, traj.poses[i], atol=1e-3, err_msg=name)
        assert float(m.path_length_mm) == pytest.approx(
            float(metrics.path_length_mm[i]), rel=1e-5
        )


def test_vmap_over_configs_with_different_conclusions_equals_separate_runs():
    cfg = preset("paper", "short")
    configs = jax.tree_util.tree_map(
        lambda *xs: jnp.stack(xs), cfg, straight_driver(cfg)
    )
    sc = make_case("head-on")
    traj, metrics = jax.device_get(config_batched_rollout(configs, sc))
    assert metrics.reached.tolist() == [True, False]
    assert metrics.collided.tolist() == [False, True]
    i = NAMES.index("head-on")
    default_traj, default_metrics = navigate("paper", "short")
    np.testing.assert_allclose(traj.poses[0], default_traj.poses[i], atol=1e-3)
    straight_traj, straight_metrics = jax.device_get(
        batched_rollout(straight_driver(cfg), batch("paper"))
    )
    np.testing.assert_allclose(traj.poses[1], straight_traj.poses[i], atol=1e-3)
    assert metrics.steps.tolist() == [
        int(default_metrics.steps[i]),
        int(straight_metrics.steps[i]),
    ]


# --- gradients (float64) ---------------------------------------------------------

GRAD_STEPS = 150


def _objective(theta, weights, cfg, centers, sides):
    """weights @ (path length, final distance) as a function of theta."""
    cfg = replace_conclusions(cfg, Conclusions(theta["avoid"], theta["goal"]))
    sc = kdiff.Scenario(theta["start"], theta["target"], centers, sides)
    traj, m = kdiff.rollout(cfg, sc)
    value = weights @ jnp.stack([m.path_length_mm, m.final_distance_mm])
    return value, (m, traj.avoid_weight)


objective_and_grad = jax.jit(jax.value_and_grad(_objective, has_aux=True))


@pytest.fixture(scope="module")
def grad_setup(x64_module):
    cfg = kdiff.preset("paper", "short", max_steps=GRAD_STEPS)

    def theta_of(sc):
        return {
            "avoid": cfg.controller.avoid.conclusions,
            "goal": cfg.controller.goal.conclusions,
            "start": sc.start,
            "target": sc.target,
        }

    return cfg, theta_of


def evaluate(grad_setup, sc, weights, theta=None):
    cfg, theta_of = grad_setup
    theta = theta_of(sc) if theta is None else theta
    (value, aux), grads = objective_and_grad(
        theta, jnp.asarray(weights, jnp.float64), cfg, sc.centers, sc.sides
    )
    return float(value), aux, grads


@pytest.mark.parametrize("which", ["path length", "final distance"])
def test_rollout_gradients_are_finite_and_nonzero_in_float64(grad_setup, which):
    sc = kdiff.make_scenario((0, 0), (100, 200), [(100, 100)])
    weights = [1.0, 0.0] if which == "path length" else [0.0, 1.0]
    value, (m, avoid_weight), grads = evaluate(grad_setup, sc, weights)
    assert bool(m.reached) and not bool(m.collided) and math.isfinite(value)
    assert m.path_length_mm.dtype == jnp.float64
    assert float(jnp.max(avoid_weight)) == 1.0  # avoidance acted
    for name, g in grads.items():
        g = np.asarray(g)
        assert g.dtype == np.float64
        assert np.all(np.isfinite(g)), (which, name)
        assert np.abs(g).sum() > 1e-6, (which, name)


def test_rollout_gradients_are_finite_through_a_collision_and_a_timeout(grad_setup):
    cfg, theta_of = grad_setup
    sc = kdiff.make_scenario((0, 0), (400, 0), [(200, 0)])
    theta = theta_of(sc)
    theta["avoid"] = jnp.full_like(theta["avoid"], 120.0)
    _, (m, _), grads = evaluate(grad_setup, sc, [1.0, 1.0], theta)
    assert bool(m.collided)
    far = kdiff.make_scenario((0, 0), (2000, 0), [(1000, 300)])
    _, (m_far, _), grads_far = evaluate(grad_setup, far, [1.0, 1.0])
    assert not bool(m_far.reached) and int(m_far.steps) == GRAD_STEPS
    for g in jax.tree_util.tree_leaves((grads, grads_far)):
        assert np.all(np.isfinite(np.asarray(g)))


@pytest.mark.parametrize(
    "leaf, index",
    [("start", (0,)), ("start", (2,)), ("target", (1,)), ("goal", (5, 0))],
    ids=["start x", "start heading", "target y", "goal conclusion"],
)
def test_final_distance_gradient_matches_central_differences(grad_setup, leaf, index):
    # Obstacle-free and out of reach within the budget: a smooth function.
    cfg, theta_of = grad_setup
    sc = kdiff.make_scenario((0, 0), (1000, 300), [], heading_rad=0.4)
    theta = theta_of(sc)
    _, (m, _), grads = evaluate(grad_setup, sc, [0.0, 1.0], theta)
    assert not bool(m.reached) and int(m.steps) == GRAD_STEPS
    h = 1e-4
    values = []
    for sign in (1.0, -1.0):
        moved = dict(theta, **{leaf: theta[leaf].at[index].add(sign * h)})
        values.append(evaluate(grad_setup, sc, [0.0, 1.0], moved)[0])
    fd = (values[0] - values[1]) / (2 * h)
    analytic = float(grads[leaf][index])
    assert abs(analytic) > 1e-3
    assert analytic == pytest.approx(fd, rel=1e-6, abs=1e-9)


def test_float32_and_float64_rollouts_agree(grad_setup):
    name = "table 2: (100,200) / (100,100)"
    sc64 = make_case(name, num_slots=1)
    _, (m64, _), _ = evaluate(grad_setup, sc64, [1.0, 0.0])
    _, metrics32 = navigate("paper", "short")
    i = NAMES.index(name)
    assert metrics32.path_length_mm.dtype == np.float32
    assert m64.path_length_mm.dtype == jnp.float64
    assert int(m64.steps) == int(metrics32.steps[i])
    assert float(m64.path_length_mm) == pytest.approx(
        float(metrics32.path_length_mm[i]), rel=1e-4
    )


# --- presets -------------------------------------------------------------------------


@pytest.mark.parametrize("preset_name, sensor", PRESETS)
def test_presets_resolve_the_documented_robot_and_sensors(preset_name, sensor):
    cfg = kdiff.preset(preset_name, sensor)
    d = config_mod.to_dict(cfg)
    long_range = 300.0 if sensor == "long" else 50.0
    assert d["sensor_ranges_mm"] == [50.0, long_range, 50.0]
    assert d["robot_radius_mm"] == (35.0 if preset_name == "khepera" else 0.0)
    assert d["wheel_base_mm"] == 53.0 and d["dt_s"] == 0.05
    assert d["preset"] == preset_name and d["sensor"] == sensor
    n_rays = cfg.sensors.ranges_mm.shape[0]
    if preset_name == "paper":
        assert n_rays == 3 and cfg.sensors.mount_radius_mm == 0.0
    else:
        assert n_rays == 24 + (sensor == "long")
        assert cfg.sensors.mount_radius_mm == 35.0
    np.testing.assert_allclose(
        cfg.controller.avoid.centers[1], [0.0, long_range / 2, long_range]
    )


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"name": "turtle"}, "preset"),
        ({"sensor": "laser"}, "sensor"),
        ({"layout": "ring"}, "layout"),
        ({"dt_s": 0.0}, "dt_s"),
        ({"dt_s": math.nan}, "dt_s"),
        ({"goal_tolerance_mm": -1.0}, "goal_tolerance_mm"),
        ({"max_steps": 0}, "max_steps"),
        ({"gate": "soft"}, "gate"),
        ({"integrator": "euler"}, "integrator"),
    ],
)
def test_bad_preset_arguments_raise_errors_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        kdiff.preset(**kwargs)


def test_config_validation_names_a_bad_leaf():
    cfg = kdiff.preset("paper")
    bad = dataclasses.replace(
        cfg, robot=dataclasses.replace(cfg.robot, wheel_base_mm=0.0)
    )
    with pytest.raises(ValueError, match=r"robot\.wheel_base_mm"):
        config_mod.check(bad)
    widths = cfg.controller.avoid.widths.at[0, 0].set(-1.0)
    bad = dataclasses.replace(
        cfg,
        controller=dataclasses.replace(
            cfg.controller,
            avoid=dataclasses.replace(cfg.controller.avoid, widths=widths),
        ),
    )
    with pytest.raises(ValueError, match=r"controller\.avoid\.widths"):
        config_mod.check(bad)
