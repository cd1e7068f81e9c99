"""The membership parameterisation: exact at raw 0, constrained, smooth."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import kdiff
from kdiff import config as config_mod
from kdiff.model import fuzzy, learnable
from kdiff.model.learnable import Learnable, Memberships, RawSets


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


def _random_raw(key, p: Learnable, scale=100.0) -> Learnable:
    leaves, tree = jax.tree_util.tree_flatten(p.memberships)
    keys = jax.random.split(key, len(leaves))
    new = [
        scale * jax.random.normal(k, x.shape, x.dtype)
        for k, x in zip(keys, leaves, strict=True)
    ]
    return Learnable(p.conclusions, jax.tree_util.tree_unflatten(tree, new))


@pytest.mark.parametrize("name", ["paper", "khepera"])
@pytest.mark.parametrize("sensor", ["short", "long"])
def test_zero_raw_memberships_reproduce_the_paper_controller_bit_for_bit(name, sensor):
    cfg = kdiff.preset(name, sensor)
    p = config_mod.learnable_of(cfg)
    _leaves_equal(config_mod.with_parameters(cfg, p).controller, cfg.controller)
    jitted = jax.jit(config_mod.with_parameters)(cfg, p).controller
    _leaves_equal(jitted.avoid, cfg.controller.avoid)
    _leaves_equal(jitted.goal, cfg.controller.goal)


def test_zero_raw_memberships_give_the_paper_rollout_bit_for_bit():
    cfg = kdiff.preset("paper", max_steps=200)
    sc = kdiff.make_scenario((0.0, 0.0), (300.0, 400.0), [(100.0, 100.0)])

    def run(c, p):
        return kdiff.rollout(config_mod.with_parameters(c, p), sc)

    got = jax.jit(run)(cfg, config_mod.learnable_of(cfg))
    _leaves_equal(got, jax.jit(kdiff.rollout)(cfg, sc))


def test_a_learnable_without_memberships_has_the_conclusions_leaves():
    cfg = kdiff.preset("paper")
    p = config_mod.learnable_of(cfg, memberships=False)
    assert p.memberships is None and not learnable.has_memberships(p)
    _leaves_equal(p, kdiff.Conclusions.of(cfg.controller))


def test_learnable_of_adapts_only_the_rule_bases_asked_for():
    cfg = kdiff.preset("paper")
    p = config_mod.learnable_of(cfg, goal=False)
    assert p.conclusions.goal is None and p.memberships.goal is None
    assert p.memberships.avoid.log_gaps.shape == (3, 3)
    assert len(jax.tree_util.tree_leaves(p)) == 3


@pytest.mark.parametrize("seed", range(4))
def test_decoded_centres_stay_ordered_inside_the_widened_universe(seed):
    cfg = kdiff.preset("paper", "long")
    p = _random_raw(jax.random.key(seed), config_mod.learnable_of(cfg), 150.0)
    ctrl = config_mod.with_parameters(cfg, p).controller
    u_avoid, u_goal = learnable.universes(np.array([50.0, 300.0, 50.0]))
    for sets, u in ((ctrl.avoid, u_avoid), (ctrl.goal, u_goal)):
        a, b = (np.asarray(v) for v in learnable.centre_bounds(u))
        c = np.asarray(sets.centers)
        assert np.all(np.diff(c, axis=1) > 0)
        assert np.all(c > a[:, None]) and np.all(c < b[:, None])
        assert np.all(np.asarray(sets.widths) > 0)


def test_the_centre_map_is_the_renormalised_gaps(x64):
    cfg = kdiff.preset("paper")
    ref = jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, jnp.float64), cfg.controller.goal
    )
    u = jnp.asarray(learnable.GOAL_UNIVERSES, jnp.float64)
    raw = RawSets(
        jnp.asarray([[40.0, -30.0, 10.0], [5.0, 70.0, -80.0]]), jnp.zeros((2, 3))
    )
    got = np.asarray(learnable.decode_sets(ref, raw, u).centers)
    a, b = (np.asarray(v) for v in learnable.centre_bounds(u))
    c = np.asarray(ref.centers)
    gaps = np.concatenate([c[:, :1] - a[:, None], np.diff(c, axis=1)], axis=1)
    g = gaps * np.exp(np.asarray(raw.log_gaps) / learnable.RAW_SCALE)
    last = b - c[:, -1]
    want = a[:, None] + (b - a)[:, None] * np.cumsum(g, 1) / (g.sum(1) + last)[:, None]
    np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-12)


def test_encode_inverts_decode(x64):
    cfg = kdiff.preset("paper")
    ref = jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, jnp.float64), cfg.controller.avoid
    )
    u, _ = learnable.universes(jnp.asarray([50.0, 50.0, 50.0], jnp.float64))
    raw = RawSets(
        jax.random.normal(jax.random.key(1), (3, 3), jnp.float64) * 60,
        jax.random.normal(jax.random.key(2), (3, 3), jnp.float64) * 60,
    )
    moved = learnable.decode_sets(ref, raw, u)
    back = learnable.encode_sets(ref, moved, u)
    np.testing.assert_allclose(back.log_gaps, raw.log_gaps, atol=1e-9)
    np.testing.assert_allclose(back.log_widths, raw.log_widths, atol=1e-9)


def test_check_reference_refuses_unordered_or_outside_centres():
    u = np.array([[0.0, 50.0]])
    bad = fuzzy.FuzzyParams(
        np.array([[10.0, 5.0, 30.0]]), np.ones((1, 3)), np.zeros((3, 1))
    )
    with pytest.raises(ValueError, match="increase strictly"):
        learnable.check_reference(bad, u)
    out = fuzzy.FuzzyParams(
        np.array([[-30.0, 5.0, 30.0]]), np.ones((1, 3)), np.zeros((3, 1))
    )
    with pytest.raises(ValueError, match="increase strictly"):
        learnable.check_reference(out, u)


@pytest.mark.parametrize("seed", range(3))
def test_controller_outputs_have_the_finite_difference_gradient_in_the_raw_values(
    seed, x64
):
    cfg = jax.tree_util.tree_map(
        lambda a: jnp.asarray(a, jnp.float64) if hasattr(a, "dtype") else a,
        kdiff.preset("paper", "long"),
    )
    k1, k2, k3 = jax.random.split(jax.random.key(seed), 3)
    p0 = config_mod.learnable_of(cfg)
    p = _random_raw(
        k1, jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), p0), 40.0
    )
    readings = jax.random.uniform(k2, (3,), jnp.float64) * jnp.array(
        [50.0, 300.0, 50.0]
    )
    goal_in = jnp.array([1.0, 150.0]) * jax.random.uniform(k3, (2,), jnp.float64)

    def outputs(q):
        ctrl = config_mod.with_parameters(cfg, q).controller
        return jnp.concatenate(
            [fuzzy.infer(ctrl.avoid, readings)[0], fuzzy.infer(ctrl.goal, goal_in)[0]]
        )

    check_grads(outputs, (p,), order=1, modes=("fwd", "rev"), eps=1e-4)


def test_memberships_pytree_flattens_with_none_fields_absent():
    m = Memberships(avoid=RawSets(jnp.zeros((3, 3)), jnp.zeros((3, 3))))
    assert len(jax.tree_util.tree_leaves(m)) == 2
