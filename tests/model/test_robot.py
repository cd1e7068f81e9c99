"""Tests of the differential-drive kinematics (kdiff.model.robot) vs closed forms."""

from __future__ import annotations

import math

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import jax.test_util
import numpy as np
import pytest
from hypothesis import given, settings

from kdiff.model import robot
from kdiff.model.robot import Pose, RobotParams

pytestmark = pytest.mark.usefixtures("x64_module")

INTEGRATORS = robot.INTEGRATORS
speeds = st.floats(-900.0, 900.0)
headings = st.floats(-math.pi, math.pi)


def pose(x=0.0, y=0.0, a=0.0) -> Pose:
    return Pose(jnp.asarray(x), jnp.asarray(y), jnp.asarray(a))


def as_np(p: Pose) -> np.ndarray:
    return np.array([float(p.x_mm), float(p.y_mm), float(p.heading_rad)])


@pytest.mark.parametrize("integrator", INTEGRATORS)
@given(v=speeds, a=headings, x=st.floats(-500, 500), y=st.floats(-500, 500))
@settings(max_examples=30, deadline=None)
def test_equal_wheel_speeds_drive_a_straight_line_along_the_heading(
    integrator, v, a, x, y
):
    params = RobotParams(integrator=integrator)
    out = as_np(robot.step(pose(x, y, a), jnp.asarray(v), jnp.asarray(v), params))
    t = params.dt_s
    np.testing.assert_allclose(
        out, [x + t * v * math.cos(a), y + t * v * math.sin(a), a], atol=1e-10
    )


@pytest.mark.parametrize("integrator", INTEGRATORS)
@given(v=speeds, a=headings)
@settings(max_examples=30, deadline=None)
def test_opposite_wheel_speeds_turn_in_place_by_two_t_v_over_l(integrator, v, a):
    params = RobotParams(integrator=integrator)
    out = as_np(robot.step(pose(3.0, -7.0, a), jnp.asarray(-v), jnp.asarray(v), params))
    turn = 2.0 * params.dt_s * v / params.wheel_base_mm
    np.testing.assert_allclose(out, [3.0, -7.0, a + turn], atol=1e-12)


def circle_point(p0, v_left, v_right, params, t):
    """Exact pose after time t at constant wheel speeds (instantaneous centre)."""
    x0, y0, a0 = p0
    omega = (v_right - v_left) / params.wheel_base_mm
    radius = 0.5 * params.wheel_base_mm * (v_right + v_left) / (v_right - v_left)
    cx, cy = x0 - radius * math.sin(a0), y0 + radius * math.cos(a0)
    a = a0 + omega * t
    return np.array([cx + radius * math.sin(a), cy - radius * math.cos(a), a]), (
        cx,
        cy,
        radius,
    )


@pytest.mark.parametrize(
    "v_left, v_right", [(80.0, 120.0), (150.0, 40.0), (-30.0, 90.0), (200.0, 199.0)]
)
def test_arc_integrator_stays_on_the_exact_circle_over_many_steps(v_left, v_right):
    params = RobotParams(integrator="arc", dt_s=0.05)
    p0 = (10.0, -20.0, 0.3)
    step = jax.jit(lambda p: robot.step(p, v_left, v_right, params))
    p = pose(*p0)
    for k in range(1, 201):
        p = step(p)
        want, (cx, cy, radius) = circle_point(p0, v_left, v_right, params, k * 0.05)
        got = as_np(p)
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * max(1, abs(radius)))
        assert math.hypot(got[0] - cx, got[1] - cy) == pytest.approx(
            abs(radius), rel=1e-12
        )


def test_paper_integrator_turns_first_then_moves_along_the_new_heading():
    params = RobotParams()
    t, wheel_base = params.dt_s, params.wheel_base_mm
    out = as_np(
        robot.step(pose(0.0, 0.0, 0.2), jnp.asarray(0.0), jnp.asarray(100.0), params)
    )
    new_heading = 0.2 + t * 100.0 / wheel_base
    forward = t * 50.0
    np.testing.assert_allclose(
        out,
        [forward * math.cos(new_heading), forward * math.sin(new_heading), new_heading],
        atol=1e-12,
    )
    # Neither the old heading (Euler) nor the mid-heading (arc) is used.
    assert abs(out[1] - forward * math.sin(0.2)) > 0.1
    arc = as_np(
        robot.step(
            pose(0.0, 0.0, 0.2),
            jnp.asarray(0.0),
            jnp.asarray(100.0),
            RobotParams(integrator="arc"),
        )
    )
    assert abs(out[1] - arc[1]) > 0.05


@jax.jit
def paper_xy_jacobian(v_left, v_right, a):
    def xy(vl, vr):
        p = robot.step_paper(pose(1.0, 2.0, a), vl, vr, RobotParams())
        return jnp.stack([p.x_mm, p.y_mm])

    return jnp.stack(jax.jacobian(xy, argnums=(0, 1))(v_left, v_right))


@given(v_left=speeds, v_right=speeds, a=headings)
@settings(max_examples=30, deadline=None)
def test_paper_integrator_derivatives_are_those_differentiated_by_eq_12(
    v_left, v_right, a
):
    params = RobotParams()
    t, wheel_base = params.dt_s, params.wheel_base_mm
    jac = np.asarray(paper_xy_jacobian(v_left, v_right, a))
    v = 0.5 * (v_left + v_right)
    new = a + t * (v_right - v_left) / wheel_base
    heading = t * t * v / wheel_base  # the T^2 (V_G + V_D) / 2L factor of eq. (12)
    straight = np.array([math.cos(new), math.sin(new)]) * t / 2
    turning = np.array([math.sin(new), -math.cos(new)]) * heading
    np.testing.assert_allclose(jac[0], straight + turning, atol=1e-12)  # d/d vL
    np.testing.assert_allclose(jac[1], straight - turning, atol=1e-12)  # d/d vR


@pytest.mark.parametrize("v", [0.0, 120.0, -75.0])
def test_arc_integrator_value_and_gradient_are_nan_free_at_equal_speeds(v):
    params = RobotParams(integrator="arc")

    def xya(vl, vr):
        p = robot.step_arc(pose(5.0, 6.0, 0.7), vl, vr, params)
        return p.x_mm + 2.0 * p.y_mm + 3.0 * p.heading_rad

    vl = vr = jnp.asarray(v)
    value = xya(vl, vr)
    grad = jax.grad(xya, argnums=(0, 1))(vl, vr)
    assert np.isfinite(value) and all(np.isfinite(g) for g in grad)
    # At equal speeds: d chord = T/2, d mid-heading = -+T/(2L), d heading = -+T/L.
    t, wheel_base, a, chord = params.dt_s, params.wheel_base_mm, 0.7, params.dt_s * v
    d_xy_d_mid = chord * np.array([-math.sin(a), math.cos(a)])
    d_xy_d_speed = 0.5 * t * np.array([math.cos(a), math.sin(a)])
    weights = np.array([1.0, 2.0])
    for g, sign in zip(grad, (-1.0, 1.0), strict=True):
        want = weights @ (d_xy_d_speed + sign * t / (2 * wheel_base) * d_xy_d_mid)
        want += 3.0 * sign * t / wheel_base
        assert float(g) == pytest.approx(want, rel=1e-12, abs=1e-14)
    jax.test_util.check_grads(xya, (vl, vr), order=1, modes=("fwd", "rev"))


def test_arc_integrator_gradient_is_continuous_through_equal_speeds():
    params = RobotParams(integrator="arc")

    def y(dv):
        return robot.step_arc(pose(0.0, 0.0, 0.0), 100.0 - dv, 100.0 + dv, params).y_mm

    g = jax.grad(y)
    at = float(g(jnp.asarray(0.0)))
    near = [float(g(jnp.asarray(s * 1e-6))) for s in (-1.0, 1.0)]
    assert np.allclose(near, at, rtol=1e-6)


@pytest.mark.parametrize(
    "v_in, v_out",
    [(1500.0, 1000.0), (-2500.0, -1000.0), (999.0, 999.0), (-3.5, -3.5)],
)
def test_commanded_speeds_are_clipped_to_the_robot_limit(v_in, v_out):
    vl, vr = robot.command_wheel_speeds(
        jnp.asarray(v_in), jnp.asarray(-v_in), RobotParams()
    )
    assert (float(vl), float(vr)) == (v_out, -v_out)


def test_clipping_has_zero_gradient_beyond_the_limit_and_one_inside():
    def left(v):
        return robot.command_wheel_speeds(v, v, RobotParams())[0]

    assert float(jax.grad(left)(jnp.asarray(1200.0))) == 0.0
    assert float(jax.grad(left)(jnp.asarray(300.0))) == 1.0


@given(v=st.floats(-1200.0, 1200.0))
@settings(max_examples=50, deadline=None)
def test_quantised_speeds_are_the_nearest_multiple_of_8_mm_s_within_the_limit(v):
    params = RobotParams(quantize=True)
    vl, _ = robot.command_wheel_speeds(jnp.asarray(v), jnp.asarray(0.0), params)
    vl = float(vl)
    assert vl % 8.0 == 0.0
    assert abs(vl) <= 1000.0
    clipped = min(max(v, -1000.0), 1000.0)
    assert abs(vl - clipped) <= 4.0 + 1e-9


def test_speeds_are_not_quantised_by_default():
    vl, _ = robot.command_wheel_speeds(
        jnp.asarray(13.0), jnp.asarray(0.0), RobotParams()
    )
    assert float(vl) == 13.0
    q, _ = robot.command_wheel_speeds(
        jnp.asarray(13.0), jnp.asarray(0.0), RobotParams(quantize=True)
    )
    assert float(q) == 16.0


def test_step_dispatches_to_the_configured_integrator():
    p, vl, vr = pose(1.0, 2.0, 0.5), jnp.asarray(40.0), jnp.asarray(90.0)
    for name, fn in (("paper", robot.step_paper), ("arc", robot.step_arc)):
        params = RobotParams(integrator=name)
        np.testing.assert_array_equal(
            as_np(robot.step(p, vl, vr, params)), as_np(fn(p, vl, vr, params))
        )


def test_unknown_integrator_is_rejected_naming_the_field():
    with pytest.raises(ValueError, match=r"RobotParams.integrator.*'euler'"):
        RobotParams(integrator="euler")


@given(a=st.floats(-50.0, 50.0))
@settings(max_examples=50, deadline=None)
def test_wrap_angle_lands_in_minus_pi_to_pi_and_preserves_the_direction(a):
    w = float(robot.wrap_angle(jnp.asarray(a)))
    assert -math.pi <= w <= math.pi
    assert math.cos(w) == pytest.approx(math.cos(a), abs=1e-9)
    assert math.sin(w) == pytest.approx(math.sin(a), abs=1e-9)
