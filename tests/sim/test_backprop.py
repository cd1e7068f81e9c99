"""The backward-pass options (kdiff.sim.backprop): windows and decay.

Forward values never change (float32, bit for bit); the gradients (float64)
are checked against independent computations: truncation against the
rollout split by hand at the window boundaries, decay against a hand-written
rollout with one copy of the conclusions per step, each copy's gradient
weighted by ``gamma`` to the steps it lies back; and both on the fast kernel
against the reference.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from kdiff import sim
from kdiff.config import with_conclusions
from kdiff.model import robot
from kdiff.model.controllers import Conclusions
from kdiff.sim import GradientOptions

STEPS = 40  # the robot turns round the obstacle and is still travelling


def problem(max_steps=STEPS, dtype=jnp.float64):
    """Paper preset; the target far beyond an obstacle, so no episode ends."""
    cfg = kdiff.preset("paper", max_steps=max_steps)
    sc = kdiff.make_scenario((0.0, 0.0), (20.0, 400.0), [(8.0, 50.0)])
    sc = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), sc)
    x0 = jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, dtype), Conclusions.of(cfg.controller)
    )
    return cfg, sc, x0


def cost(theta, cfg, sc, gradient=None):
    _, m = sim.rollout(with_conclusions(cfg, theta), sc, gradient)
    return m.path_length_mm + m.final_distance_mm


def rows(tree, n):
    """A pytree whose leaves have a leading axis n, as (n, D)."""
    leaves = jax.tree_util.tree_leaves(tree)
    return jnp.concatenate([jnp.reshape(x, (n, -1)) for x in leaves], axis=1)


def flat(tree):
    return jnp.concatenate([jnp.ravel(x) for x in jax.tree_util.tree_leaves(tree)])


@pytest.mark.parametrize(
    "options", [GradientOptions(window=7), GradientOptions(decay=0.9)], ids=str
)
def test_forward_values_are_unchanged_bit_for_bit_in_float32(options):
    cfg, sc, _ = problem(dtype=jnp.float32)
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a + 0 * a]), sc)
    for fast in (False, True):
        plain = sim.rollout_batch(cfg, batch, fast=fast)
        opted = sim.rollout_batch(cfg, batch, fast=fast, gradient=options)
        for a, b in zip(
            jax.tree_util.tree_leaves(plain),
            jax.tree_util.tree_leaves(opted),
            strict=True,
        ):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.usefixtures("x64")
def test_a_window_beyond_the_horizon_and_a_decay_of_one_give_the_plain_gradient():
    cfg, sc, x0 = problem()
    plain = flat(jax.grad(cost)(x0, cfg, sc))
    assert float(jnp.linalg.norm(plain)) > 0
    for options in (
        GradientOptions(),
        GradientOptions(window=STEPS),
        GradientOptions(window=10 * STEPS),
        GradientOptions(decay=1.0),
        GradientOptions(window=STEPS, decay=1.0),
    ):
        got = flat(jax.grad(cost)(x0, cfg, sc, options))
        np.testing.assert_allclose(got, plain, rtol=1e-12, atol=1e-14)


def _split_cost(theta, cfg, sc, window):
    """The cost of the rollout run in pieces of ``window`` steps, each piece
    starting from the previous one's final pose with its gradient stopped."""
    total, start, left = 0.0, sc.start, cfg.sim.max_steps
    while left:
        n = min(window, left)
        piece = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, max_steps=n))
        part = dataclasses.replace(sc, start=jax.lax.stop_gradient(start))
        traj, m = sim.rollout(with_conclusions(piece, theta), part)
        total, start, left = total + m.path_length_mm, traj.poses[-1], left - n
    return total + m.final_distance_mm, m.steps


@pytest.mark.usefixtures("x64")
@pytest.mark.parametrize("window", [6, 13])
def test_truncated_gradient_is_the_gradient_of_the_rollout_split_by_hand(window):
    cfg, sc, x0 = problem()
    value, got = jax.value_and_grad(cost)(x0, cfg, sc, GradientOptions(window=window))
    split = jax.jit(jax.value_and_grad(_split_cost, has_aux=True), static_argnums=3)
    (want_value, last_steps), want = split(x0, cfg, sc, window)
    # No episode ends, so the pieces are the rollout.
    assert int(last_steps) == STEPS - (STEPS - 1) // window * window
    np.testing.assert_allclose(float(value), float(want_value), rtol=1e-12)
    np.testing.assert_allclose(flat(got), flat(want), rtol=1e-9, atol=1e-12)
    plain = flat(jax.grad(cost)(x0, cfg, sc))
    assert float(jnp.linalg.norm(flat(got) - plain)) > 1e-6 * float(
        jnp.linalg.norm(plain)
    )


def _hand_rollout(thetas, cfg, sc):
    """Path increments (S,) and final distance of the rollout, by hand, with
    the conclusions ``thetas[k]`` commanding the move of step ``k``."""
    pose = robot.Pose(*sc.start)
    increments = []
    for theta in thetas:
        _, v, _ = sim.observe(pose, sc, with_conclusions(cfg, theta))
        moved = robot.step(pose, v[0], v[1], cfg.robot)
        increments.append(jnp.hypot(moved.x_mm - pose.x_mm, moved.y_mm - pose.y_mm))
        pose = moved
    dist = jnp.hypot(pose.x_mm - sc.target[0], pose.y_mm - sc.target[1])
    return jnp.stack(increments), dist


@pytest.mark.usefixtures("x64")
def test_decayed_gradient_weighs_each_step_by_gamma_to_its_lag():
    steps, gamma = 12, 0.8
    cfg, sc, x0 = problem(max_steps=steps)
    thetas = [x0] * steps
    # d increment_k / d theta_j (S, S, D) and d distance / d theta_j (S, D).
    jac_inc = jax.jacrev(lambda t: _hand_rollout(t, cfg, sc)[0])(thetas)
    jac_inc = jnp.stack([rows(j, steps) for j in jac_inc], axis=1)
    jac_dist = jax.grad(lambda t: _hand_rollout(t, cfg, sc)[1])(thetas)
    jac_dist = jnp.stack([flat(j) for j in jac_dist])
    k, j = np.meshgrid(np.arange(steps), np.arange(steps), indexing="ij")
    lag = np.where(j <= k, gamma ** (k - j), 0.0)  # increment k, use at step j
    want = jnp.einsum("kj,kjd->d", lag, jac_inc)
    # The final pose is decayed too: a term read there lies S - j back.
    want = want + jnp.einsum("j,jd->d", gamma ** (steps - np.arange(steps)), jac_dist)
    # The hand rollout is the rollout: undecayed, the sums are its gradient.
    plain = jnp.sum(jac_inc, axis=(0, 1)) + jnp.sum(jac_dist, axis=0)
    np.testing.assert_allclose(
        flat(jax.grad(cost)(x0, cfg, sc)), plain, rtol=1e-9, atol=1e-12
    )
    got = flat(jax.grad(cost)(x0, cfg, sc, GradientOptions(decay=gamma)))
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


@pytest.mark.usefixtures("x64")
def test_frozen_steps_after_the_episode_are_neither_cut_nor_decayed():
    cfg = kdiff.preset("paper", max_steps=60)
    sc = kdiff.make_scenario((0.0, 0.0), (30.0, 40.0), [(80.0, 80.0)])
    sc = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), sc)
    x0 = jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, jnp.float64), Conclusions.of(cfg.controller)
    )
    options = GradientOptions(window=10, decay=0.95)
    _, m = sim.rollout(cfg, sc)
    assert bool(m.reached) and 20 < int(m.steps) < 60
    longer = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, max_steps=120))
    np.testing.assert_allclose(
        flat(jax.grad(cost)(x0, cfg, sc, options)),
        flat(jax.grad(cost)(x0, longer, sc, options)),
        rtol=1e-12,
        atol=1e-14,
    )


@pytest.mark.usefixtures("x64")
@pytest.mark.parametrize("shared", [True, False], ids=["shared", "per_robot"])
def test_the_kernel_truncates_and_decays_as_the_reference(shared):
    cfg, sc, x0 = problem()
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), sc)
    batch = dataclasses.replace(batch, start=batch.start.at[1, 2].add(0.3))
    options = GradientOptions(window=9, decay=0.9)
    pop = 1 if shared else 2

    def mean_cost(theta, fast):
        tables = jax.tree_util.tree_map(
            lambda a: jnp.broadcast_to(a, (pop,) + a.shape), theta
        )
        _, m = sim.rollout_batch(cfg, batch, tables, fast=fast, gradient=options)
        return jnp.mean(m.path_length_mm + m.final_distance_mm)

    fast = flat(jax.grad(mean_cost)(x0, True))
    ref = flat(jax.grad(mean_cost)(x0, False))
    np.testing.assert_allclose(fast, ref, rtol=1e-9, atol=1e-12)


def test_one_compiled_rollout_serves_every_decay_and_window():
    cfg, sc, x0 = problem(max_steps=12, dtype=jnp.float32)
    traces = []

    @jax.jit
    def grad_at(window, decay):
        traces.append(None)
        options = GradientOptions(window=window, decay=decay)
        return flat(jax.grad(cost)(x0, cfg, sc, options))

    a = grad_at(jnp.int32(4), jnp.float32(0.9))
    b = grad_at(jnp.int32(100), jnp.float32(1.0))
    assert len(traces) == 1
    assert not np.allclose(np.asarray(a), np.asarray(b))
    np.testing.assert_allclose(
        np.asarray(b), np.asarray(flat(jax.grad(cost)(x0, cfg, sc))), rtol=1e-5
    )


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"window": 0}, "GradientOptions.window must be an int >= 1, got 0"),
        ({"window": 2.5}, "GradientOptions.window must be an integer"),
        ({"window": True}, "GradientOptions.window must be an integer, not a bool"),
        ({"decay": 0.0}, "GradientOptions.decay must be in (0, 1], got 0.0"),
        ({"decay": 1.5}, "GradientOptions.decay must be in (0, 1], got 1.5"),
        ({"decay": float("nan")}, "GradientOptions.decay must be a finite number"),
        ({"decay": "0.9"}, "GradientOptions.decay must be a number"),
    ],
)
def test_bad_options_are_refused_by_name_and_value(kwargs, message):
    with pytest.raises(ValueError) as err:
        GradientOptions(**kwargs)
    assert message in str(err.value)


def test_a_gradient_argument_that_is_not_options_is_refused():
    cfg, sc, _ = problem(dtype=jnp.float32)
    batch = jax.tree_util.tree_map(lambda a: a[None], sc)
    with pytest.raises(
        ValueError, match="gradient must be a kdiff.sim.GradientOptions"
    ):
        sim.rollout_batch(cfg, batch, gradient=0.9)
