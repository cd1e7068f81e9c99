"""Rollouts of whole learnable controllers: kernel against reference, gradients."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import kdiff
from kdiff import config as config_mod
from kdiff import sim
from kdiff.model.learnable import Learnable
from kdiff.optim import objective


def _moved(p: Learnable, offsets) -> Learnable:
    """A population: candidate i's raw memberships all shifted by offsets[i]."""
    off = jnp.asarray(offsets)
    stack = jax.tree_util.tree_map(lambda a: jnp.stack([a] * len(off)), p)
    raw = jax.tree_util.tree_map(
        lambda a: a + off.reshape((-1,) + (1,) * (a.ndim - 1)), stack.memberships
    )
    return Learnable(stack.conclusions, raw)


@pytest.fixture(scope="module")
def problem():
    cfg = kdiff.preset("paper", max_steps=60)
    scenarios = kdiff.random_scenarios(jax.random.key(3), 6)
    return cfg, scenarios


def test_the_kernel_runs_per_candidate_memberships_as_the_reference_does(problem):
    cfg, scenarios = problem
    pop = _moved(config_mod.learnable_of(cfg), [0.0, 30.0, -45.0])
    assert sim.supports(cfg)
    _, fast = sim.rollout_learnable(cfg, scenarios, pop, record=False)
    _, ref = sim.rollout_learnable(cfg, scenarios, pop, record=False, fast=False)
    assert fast.path_length_mm.shape == (3, 6)
    np.testing.assert_allclose(fast.path_length_mm, ref.path_length_mm, atol=1e-3)
    np.testing.assert_array_equal(fast.reached, ref.reached)
    # The moved memberships change the paths: the kernel does not ignore them.
    assert np.abs(np.asarray(fast.path_length_mm[1] - fast.path_length_mm[0])).max() > 1


def test_a_population_of_one_equals_the_conclusions_batch_bit_for_bit(problem):
    cfg, scenarios = problem
    one = _moved(config_mod.learnable_of(cfg), [0.0])
    _, got = sim.rollout_learnable(cfg, scenarios, one, record=False)
    _, want = sim.rollout_batch(cfg, scenarios)
    np.testing.assert_array_equal(got.path_length_mm[0], want.path_length_mm)


def test_a_learnable_without_memberships_costs_what_its_conclusions_cost(problem):
    cfg, scenarios = problem
    c = kdiff.Conclusions.of(cfg.controller)
    pop = jax.tree_util.tree_map(lambda a: jnp.stack([a, a + 5.0]), c)
    got = objective.population_cost(Learnable(pop), cfg, scenarios)
    np.testing.assert_array_equal(got, objective.population_cost(pop, cfg, scenarios))


def test_pairs_run_candidate_i_on_scenario_i(problem):
    cfg, scenarios = problem
    pop = _moved(config_mod.learnable_of(cfg), [0.0, 20.0, -20.0, 40.0, 10.0, -5.0])
    _, pairs = sim.rollout_learnable_pairs(cfg, scenarios, pop)
    _, full = sim.rollout_learnable(cfg, scenarios, pop, record=False)
    np.testing.assert_allclose(
        pairs.path_length_mm, np.diagonal(np.asarray(full.path_length_mm)), atol=1e-3
    )


@pytest.mark.parametrize("offsets", [[0.0], [0.0, 25.0]])
def test_the_kernel_gradient_in_the_memberships_matches_the_reference(problem, offsets):
    cfg, scenarios = problem
    p = _moved(config_mod.learnable_of(cfg), offsets)  # shared, or per robot

    def cost(q, fast):
        _, m = sim.rollout_learnable(cfg, scenarios, q, record=False, fast=fast)
        return jnp.mean(m.path_length_mm)

    g_fast = jax.grad(cost)(p, True)
    g_ref = jax.grad(cost)(p, False)
    for a, b in zip(
        jax.tree_util.tree_leaves(g_fast), jax.tree_util.tree_leaves(g_ref), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-4 * np.abs(b).max() + 1e-6)
    assert np.abs(np.asarray(g_ref.memberships.avoid.log_widths)).max() > 0


def test_the_rollout_has_the_finite_difference_gradient_in_the_memberships(x64):
    cfg = jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, jnp.float64) if hasattr(a, "dtype") else a,
        kdiff.preset("paper", max_steps=50, gate="smooth"),
    )
    sc = kdiff.make_scenario((0.0, 0.0), (60.0, 90.0), [(30.0, 40.0)])
    sc = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), sc)
    p = jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, jnp.float64), config_mod.learnable_of(cfg)
    )
    raw = jax.tree_util.tree_map(lambda a: a + 7.0, p.memberships)
    p = Learnable(p.conclusions, raw)

    def final_pose(q):
        traj, _ = sim.rollout(config_mod.with_parameters(cfg, q), sc)
        return traj.poses[30]

    check_grads(final_pose, (p,), order=1, modes=("rev",), eps=1e-5, atol=1e-5)


@pytest.mark.slow
def test_a_five_set_controller_runs_on_the_kernel_as_on_the_reference():
    cfg = kdiff.preset("paper", max_steps=40, sets_per_input=5)
    assert cfg.controller.avoid.conclusions.shape == (125, 2)
    assert sim.supports(cfg)
    scenarios = kdiff.random_scenarios(jax.random.key(0), 4)
    _, fast = sim.rollout_batch(cfg, scenarios)
    _, ref = sim.rollout_batch(cfg, scenarios, fast=False)
    np.testing.assert_allclose(fast.path_length_mm, ref.path_length_mm, atol=1e-3)


@pytest.mark.slow
def test_a_five_set_controllers_kernel_gradient_matches_the_reference():
    cfg = kdiff.preset("paper", max_steps=40, sets_per_input=5)
    scenarios = kdiff.random_scenarios(jax.random.key(1), 4)
    p = _moved(config_mod.learnable_of(cfg), [0.0, 15.0])

    def cost(q, fast):
        _, m = sim.rollout_learnable(cfg, scenarios, q, record=False, fast=fast)
        return jnp.mean(m.path_length_mm)

    v_fast, g_fast = jax.value_and_grad(cost)(p, True)
    v_ref, g_ref = jax.value_and_grad(cost)(p, False)
    np.testing.assert_allclose(v_fast, v_ref, rtol=1e-5)
    for a, b in zip(
        jax.tree_util.tree_leaves(g_fast), jax.tree_util.tree_leaves(g_ref), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-4 * np.abs(b).max() + 1e-6)
