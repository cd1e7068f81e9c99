"""Tests for kdiff.model.gradients: hand, automatic and printed (eq. 12/14) grads."""

import functools
import math

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import jax.test_util
import numpy as np
import pytest
from hypothesis import given, settings

from kdiff.model import gradients as g
from kdiff.model.robot import Pose, RobotParams, step_paper

ROBOT = RobotParams()


pytestmark = pytest.mark.usefixtures("x64_module")


@functools.cache
def _jitted(method):
    return jax.jit(functools.partial(g.conclusion_gradients, method=method))


def grads(method, *args):
    return tuple(np.asarray(a) for a in _jitted(method)(*args))


def gradient_scale(pose, target, firing, c_left, c_right, robot):
    """An upper bound of |dJ/dc_i|, for scale-relative tolerances."""
    nxt = step_paper(
        Pose(*map(jnp.asarray, pose)),
        jnp.dot(firing, c_left),
        jnp.dot(firing, c_right),
        robot,
    )
    err = abs(float(nxt.x_mm) - target[0]) + abs(float(nxt.y_mm) - target[1])
    v = 0.5 * abs(float(jnp.dot(firing, c_left) + jnp.dot(firing, c_right)))
    dt = robot.dt_s
    return err * (0.5 * dt + dt**2 * v / robot.wheel_base_mm) + 1e-300


def assert_analytic_matches_autodiff(args, rel):
    scale = gradient_scale(*args)
    analytic = grads("analytic", *args)
    autodiff = grads("autodiff", *args)
    for a, b in zip(analytic, autodiff, strict=True):
        assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
        np.testing.assert_allclose(a, b, rtol=rel, atol=rel * scale)


@st.composite
def states(draw):
    n_rules = draw(st.integers(1, 9))
    raw = draw(st.lists(st.floats(0.0, 1.0), min_size=n_rules, max_size=n_rules))
    raw = np.asarray(raw) + 1e-3  # keep the sum positive
    firing = raw / raw.sum()
    conclusion = st.floats(-200.0, 200.0)
    c_left = np.asarray(draw(st.lists(conclusion, min_size=n_rules, max_size=n_rules)))
    c_right = np.asarray(draw(st.lists(conclusion, min_size=n_rules, max_size=n_rules)))
    coord = st.floats(-1000.0, 1000.0)
    pose = (draw(coord), draw(coord), draw(st.floats(-2 * math.pi, 2 * math.pi)))
    target = (draw(coord), draw(coord))
    robot = RobotParams(
        wheel_base_mm=draw(st.floats(20.0, 100.0)), dt_s=draw(st.floats(0.01, 0.2))
    )
    return pose, target, firing, c_left, c_right, robot


@settings(max_examples=60, deadline=None)
@given(states())
def test_analytic_gradient_equals_autodiff_on_random_states(state):
    assert_analytic_matches_autodiff(state, rel=1e-10)


def _literal_next_pose(pose, v_g, v_d, T, L):  # noqa: N803
    x, y, a = pose
    a_next = a + T * (v_d - v_g) / L
    return (
        x + T * (v_g + v_d) / 2 * math.cos(a_next),
        y + T * (v_g + v_d) / 2 * math.sin(a_next),
        a_next,
    )


def _edge_states():
    firing = np.array([0.2, 0.5, 0.3])
    c_left = np.array([120.0, -40.0, 75.0])
    c_right = np.array([-60.0, 150.0, 10.0])
    pose = (10.0, -20.0, 0.3)
    # In numpy float64: the module is imported before the x64 fixture runs.
    x_next, y_next, _ = _literal_next_pose(
        pose, firing @ c_left, firing @ c_right, ROBOT.dt_s, ROBOT.wheel_base_mm
    )
    at_target = (x_next, y_next)
    zeros = np.zeros(3)
    one_hot = np.array([0.0, 1.0, 0.0])
    return {
        "at_target_after_step": (pose, at_target, firing, c_left, c_right, ROBOT),
        "zero_speed": (pose, (300.0, 400.0), firing, zeros, zeros, ROBOT),
        "one_hot_firing": (pose, (300.0, 400.0), one_hot, c_left, c_right, ROBOT),
        "heading_plus_half_pi": (
            (0.0, 0.0, math.pi / 2),
            (100.0, 50.0),
            firing,
            c_left,
            c_right,
            ROBOT,
        ),
        "heading_minus_half_pi": (
            (0.0, 0.0, -math.pi / 2),
            (-100.0, 50.0),
            firing,
            c_left,
            c_right,
            ROBOT,
        ),
        "heading_pi": ((0.0, 0.0, math.pi), (0.0, 0.0), firing, c_left, c_right, ROBOT),
        "straight_line": (
            (0.0, 0.0, 0.0),
            (500.0, 0.0),
            firing,
            np.full(3, 100.0),
            np.full(3, 100.0),
            ROBOT,
        ),
    }


EDGE = _edge_states()


@pytest.mark.parametrize("name", sorted(EDGE))
def test_analytic_gradient_equals_autodiff_at_edge_states(name):
    assert_analytic_matches_autodiff(EDGE[name], rel=1e-10)


@pytest.mark.parametrize("method", g.GRADIENT_METHODS)
@pytest.mark.parametrize("name", sorted(EDGE))
def test_gradients_are_finite_at_edge_states(name, method):
    for grad in grads(method, *EDGE[name]):
        assert np.all(np.isfinite(grad))


@pytest.mark.parametrize("method", g.GRADIENT_METHODS)
def test_gradient_is_exactly_zero_when_the_step_ends_on_the_target(method):
    for grad in grads(method, *EDGE["at_target_after_step"]):
        np.testing.assert_allclose(grad, 0.0, atol=1e-12)


def test_one_hot_firing_gives_gradient_only_to_the_dominant_rule():
    for grad in grads("analytic", *EDGE["one_hot_firing"]):
        assert grad[0] == 0.0 and grad[2] == 0.0 and grad[1] != 0.0


def test_zero_speed_leaves_only_the_speed_term_equal_on_both_wheels():
    d_left, d_right = grads("analytic", *EDGE["zero_speed"])
    np.testing.assert_allclose(d_left, d_right, rtol=1e-14)
    # And the printed eq. (12)/(14), which keep only the heading term, vanish.
    for grad in grads("paper", *EDGE["zero_speed"]):
        np.testing.assert_array_equal(grad, 0.0)


def test_gradient_matches_central_finite_differences():
    pose, target, firing, c_left, c_right, robot = EDGE["heading_plus_half_pi"]
    cost = functools.partial(g.next_step_cost, pose, target, firing, robot=robot)
    d_left, d_right = grads("analytic", pose, target, firing, c_left, c_right, robot)
    h = 1e-4
    for i in range(3):
        e = np.eye(3)[i] * h
        fd_left = (cost(c_left + e, c_right) - cost(c_left - e, c_right)) / (2 * h)
        fd_right = (cost(c_left, c_right + e) - cost(c_left, c_right - e)) / (2 * h)
        np.testing.assert_allclose(d_left[i], fd_left, rtol=1e-7)
        np.testing.assert_allclose(d_right[i], fd_right, rtol=1e-7)


def test_cost_passes_check_grads_in_both_modes():
    pose, target, firing, c_left, c_right, robot = EDGE["one_hot_firing"]
    fn = functools.partial(g.next_step_cost, pose, target, firing, robot=robot)
    jax.test_util.check_grads(
        fn, (jnp.asarray(c_left), jnp.asarray(c_right)), order=2, modes=("fwd", "rev")
    )


def test_gradients_compose_with_vmap_over_poses():
    _, target, firing, c_left, c_right, robot = EDGE["one_hot_firing"]
    poses = jnp.stack(
        [jnp.linspace(-100.0, 100.0, 5), jnp.zeros(5), jnp.linspace(-3.0, 3.0, 5)], 1
    )

    def batch(method):
        fn = functools.partial(
            g.conclusion_gradients,
            target=target,
            firing=firing,
            c_left=c_left,
            c_right=c_right,
            robot=robot,
            method=method,
        )
        return jax.jit(jax.vmap(fn))(poses)

    for a, b in zip(batch("analytic"), batch("autodiff"), strict=True):
        assert a.shape == (5, 3)
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)


def test_pose_namedtuple_and_sequence_give_the_same_gradient():
    pose, *rest = EDGE["one_hot_firing"]
    a = g.conclusion_gradients(Pose(*pose), *rest)
    b = g.conclusion_gradients(np.asarray(pose), *rest)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


# --- the printed eq. (12)/(14) ---------------------------------------------


def literal_eq12(X_R, Y_R, alpha, X_T, Y_T, V_G, V_D, alphas, T, L):  # noqa: N803
    """Eq. (12) typed from the paper, with the un-normalised alpha_j."""
    total = sum(alphas)
    return np.array(
        [
            T**2
            * (V_G + V_D)
            / (2 * L)
            * (a_i / total)
            * ((X_R - X_T) * math.sin(alpha) - (Y_R - Y_T) * math.cos(alpha))
            for a_i in alphas
        ]
    )


RAW_ALPHAS = [0.3, 1.7, 0.05, 0.9]


def test_paper_eq12_and_eq14_equal_the_literal_transcription():
    args = (412.0, -37.5, 2.2, 100.0, 250.0, 130.0, -45.0)
    firing = np.asarray(RAW_ALPHAS) / sum(RAW_ALPHAS)
    expected = literal_eq12(*args, RAW_ALPHAS, 0.05, 53.0)
    for fn in (g.paper_eq12, g.paper_eq14):
        np.testing.assert_allclose(fn(*args, firing, 0.05, 53.0), expected, rtol=1e-13)


def test_paper_method_equals_literal_transcription_at_the_next_pose():
    firing = np.asarray(RAW_ALPHAS) / sum(RAW_ALPHAS)
    c_left = np.array([80.0, -20.0, 150.0, 5.0])
    c_right = np.array([10.0, 90.0, -30.0, 60.0])
    pose, target, robot = (35.0, 80.0, -0.7), (400.0, 300.0), RobotParams(dt_s=0.1)
    v_g, v_d = float(firing @ c_left), float(firing @ c_right)
    x_r, y_r, alpha = _literal_next_pose(pose, v_g, v_d, 0.1, 53.0)
    expected = literal_eq12(x_r, y_r, alpha, *target, v_g, v_d, RAW_ALPHAS, 0.1, 53.0)
    d_left, d_right = grads("paper", pose, target, firing, c_left, c_right, robot)
    np.testing.assert_allclose(d_left, expected, rtol=1e-12)
    np.testing.assert_allclose(d_right, expected, rtol=1e-12)


def _speed_term(pose, target, firing, c_left, c_right, robot):
    """T/2 (ex cos a' + ey sin a') * firing, computed without kdiff.model.gradients."""
    v_g, v_d = float(firing @ c_left), float(firing @ c_right)
    x, y, a = _literal_next_pose(pose, v_g, v_d, robot.dt_s, robot.wheel_base_mm)
    ex, ey = x - target[0], y - target[1]
    return 0.5 * robot.dt_s * (ex * math.cos(a) + ey * math.sin(a)) * firing


@pytest.mark.parametrize("name", ["one_hot_firing", "heading_plus_half_pi"])
def test_paper_gradient_is_the_analytic_heading_term_only(name):
    args = EDGE[name]
    speed = _speed_term(*args)
    a_left, a_right = grads("analytic", *args)
    p_left, p_right = grads("paper", *args)
    assert np.max(np.abs(speed)) > 1e-3  # the dropped term is not negligible here
    scale = gradient_scale(*args)
    # Eq. (12) is analytic minus the speed term; eq. (14) is its negation.
    np.testing.assert_allclose(p_left, a_left - speed, rtol=1e-10, atol=1e-12 * scale)
    np.testing.assert_allclose(
        p_right, -(a_right - speed), rtol=1e-10, atol=1e-12 * scale
    )


def test_paper_and_autodiff_disagree_in_sign_for_a_target_to_the_left():
    # Robot at the origin heading +x, target to its left: speeding up the right
    # wheel turns toward the target, so the true dJ/dc_right is negative, while
    # eq. (14) (the same expression as (12)) is positive.
    args = ((0.0, 0.0, 0.0), (0.0, 100.0), np.array([1.0]), [100.0], [100.0], ROBOT)
    (ad_left,), (ad_right,) = grads("autodiff", *args)
    (p_left,), (p_right,) = grads("paper", *args)
    assert ad_right < 0.0 < p_right
    assert p_left == p_right  # (12) and (14) print the same expression
    assert ad_left > 0.0


def test_paper_gradient_vanishes_when_the_target_is_straight_ahead():
    args = EDGE["straight_line"]
    a_left, a_right = grads("analytic", *args)
    p_left, p_right = grads("paper", *args)
    np.testing.assert_array_equal(p_left, 0.0)
    np.testing.assert_array_equal(p_right, 0.0)
    # The true gradient says: go faster on both wheels; it is far from zero.
    assert np.all(a_left < -0.1) and np.all(a_right < -0.1)


# --- online update, eq. (9)-(10) -------------------------------------------


def test_online_update_with_zero_step_is_identity():
    c_left, c_right = jnp.array([1.0, -2.0]), jnp.array([3.0, 4.0])
    grads_ = (jnp.array([10.0, 20.0]), jnp.array([-5.0, 7.0]))
    for as_printed in (False, True):
        new_left, new_right = g.online_update(
            c_left, c_right, grads_, 0.0, as_printed=as_printed
        )
        np.testing.assert_array_equal(new_left, c_left)
        np.testing.assert_array_equal(new_right, c_right)


def test_online_update_as_printed_uses_the_right_wheel_gradient_for_the_left():
    c_left, c_right = jnp.array([1.0, -2.0]), jnp.array([3.0, 4.0])
    g_left, g_right = jnp.array([10.0, 20.0]), jnp.array([-5.0, 7.0])
    eps = 0.1
    left, right = g.online_update(c_left, c_right, (g_left, g_right), eps)
    np.testing.assert_allclose(left, c_left - eps * g_left)
    np.testing.assert_allclose(right, c_right - eps * g_right)
    left_p, right_p = g.online_update(
        c_left, c_right, (g_left, g_right), eps, as_printed=True
    )
    np.testing.assert_allclose(left_p, c_left - eps * g_right)
    np.testing.assert_allclose(right_p, right)


def test_a_small_true_gradient_step_reduces_the_cost():
    pose, target, firing, c_left, c_right, robot = EDGE["heading_plus_half_pi"]
    grad = grads("autodiff", pose, target, firing, c_left, c_right, robot)
    before = g.next_step_cost(pose, target, firing, c_left, c_right, robot)
    new_left, new_right = g.online_update(c_left, c_right, grad, 1.0)
    after = g.next_step_cost(pose, target, firing, new_left, new_right, robot)
    assert after < before


# --- validation ---------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"method": "numeric"}, "method"),
        ({"firing": np.ones((2, 2))}, "firing"),
        ({"c_left": np.ones(4)}, "c_left"),
        ({"c_right": np.ones(2)}, "c_right"),
        ({"pose": (0.0, 0.0)}, "pose"),
        ({"target": (0.0, 0.0, 0.0)}, "target"),
        ({"robot": (53.0, 0.05)}, "robot"),
    ],
)
def test_bad_inputs_raise_value_error_naming_the_field(kwargs, match):
    args = {
        "pose": (0.0, 0.0, 0.0),
        "target": (1.0, 1.0),
        "firing": np.full(3, 1 / 3),
        "c_left": np.zeros(3),
        "c_right": np.zeros(3),
        "robot": ROBOT,
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        g.conclusion_gradients(**args)


def test_online_update_rejects_mismatched_gradients_and_negative_step():
    c = jnp.zeros(3)
    with pytest.raises(ValueError, match="grad_right"):
        g.online_update(c, c, (c, jnp.zeros(2)), 0.1)
    with pytest.raises(ValueError, match="eps"):
        g.online_update(c, c, (c, c), -0.1)


def test_errata_records_are_complete_and_cite_equations():
    assert len(g.ERRATA) >= 8
    for erratum in g.ERRATA:
        assert erratum.equation.startswith("(")
        assert all(erratum)
    cited = " ".join(e.equation for e in g.ERRATA)
    for eq in ("(4)", "(8)", "(10)", "(12)", "(14)"):
        assert eq in cited


# --- float32 ------------------------------------------------------------------


def test_analytic_equals_autodiff_in_float32_with_dtype_tolerance():
    with jax.enable_x64(False):
        pose, target, firing, c_left, c_right, robot = EDGE["heading_plus_half_pi"]
        f32 = functools.partial(jnp.asarray, dtype=jnp.float32)
        args = (f32(pose), f32(target), f32(firing), f32(c_left), f32(c_right), robot)
        analytic = g.conclusion_gradients(*args, method="analytic")
        autodiff = g.conclusion_gradients(*args, method="autodiff")
        rel = 100 * float(jnp.finfo(jnp.float32).eps)
        scale = gradient_scale(pose, target, firing, c_left, c_right, robot)
        for a, b in zip(analytic, autodiff, strict=True):
            assert a.dtype == jnp.float32 and b.dtype == jnp.float32
            np.testing.assert_allclose(a, b, rtol=rel, atol=rel * scale)
