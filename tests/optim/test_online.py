"""The paper's online rule, eq. (9)-(10), inside the rollout (kdiff.optim.online)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from kdiff import optim, sim
from kdiff.model import gradients, sensors
from kdiff.model.controllers import Conclusions
from kdiff.optim.online import (
    ADAPTABLE,
    Adapt,
    adapted_conclusions,
    online,
    online_rollout,
)

HEAD_ON = dict(start=(0.0, 0.0), target=(0.0, 150.0), obstacles=[(0.0, 75.0)])


def _scenario(cfg):
    return kdiff.make_scenario(**HEAD_ON, robot_radius_mm=float(cfg.robot.radius_mm))


@pytest.mark.parametrize(
    "name,gate", [("paper", "hard"), ("khepera", "hard"), ("paper", "smooth")]
)
def test_eps_zero_is_the_plain_rollout_bit_for_bit(name, gate):
    cfg = kdiff.preset(name, gate=gate, max_steps=140)
    sc = _scenario(cfg)
    plain = jax.jit(sim.rollout)(cfg, sc)
    traj, metrics, ctrl = jax.jit(lambda c, s: online_rollout(c, s, 0.0))(cfg, sc)
    for a, b in zip(
        jax.tree.leaves(plain), jax.tree.leaves((traj, metrics)), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(
        ctrl.avoid.conclusions, cfg.controller.avoid.conclusions
    )


def test_hard_gate_in_free_space_never_touches_the_avoidance_rules():
    cfg = kdiff.preset("paper", max_steps=80)
    sc = kdiff.make_scenario((0.0, 0.0), (150.0, 100.0), [])
    _, m, ctrl = online_rollout(cfg, sc, 0.05)
    assert bool(m.reached)
    np.testing.assert_array_equal(
        ctrl.avoid.conclusions, cfg.controller.avoid.conclusions
    )
    assert not np.array_equal(ctrl.goal.conclusions, cfg.controller.goal.conclusions)


def test_adapt_restricts_which_rule_base_changes():
    cfg = kdiff.preset("paper", max_steps=140)
    sc = _scenario(cfg)
    only = Adapt(avoid=True, goal=False)
    _, _, only_avoid = online_rollout(cfg, sc, 0.05, adapt=only)
    np.testing.assert_array_equal(
        only_avoid.goal.conclusions, cfg.controller.goal.conclusions
    )
    assert not np.array_equal(
        only_avoid.avoid.conclusions, cfg.controller.avoid.conclusions
    )


def test_autodiff_and_analytic_updates_give_the_same_run():
    cfg = kdiff.preset("paper", max_steps=140)
    sc = _scenario(cfg)
    _, a, ca = online_rollout(cfg, sc, 0.02, method="autodiff")
    _, b, cb = online_rollout(cfg, sc, 0.02, method="analytic")
    np.testing.assert_allclose(a.path_length_mm, b.path_length_mm, rtol=1e-5)
    np.testing.assert_allclose(ca.avoid.conclusions, cb.avoid.conclusions, atol=1e-3)


def test_one_update_lowers_the_next_step_cost_for_a_small_step(x64):
    cfg = kdiff.preset("paper")
    sc = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 60.0)])
    pose = kdiff.model.robot.Pose(*jnp.asarray(sc.start, jnp.float64))
    ctrl = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), cfg.controller)
    readings = sensors.read_inputs(pose, cfg.sensors, sc.centers, sc.sides)
    ranges = sensors.input_ranges(cfg.sensors)
    robot = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), cfg.robot)
    new_avoid, _ = adapted_conclusions(
        pose, sc.target, readings, ranges, ctrl, robot, 1e-3
    )
    f = kdiff.model.fuzzy.firing_strengths(ctrl.avoid, readings)

    def cost(c):
        return gradients.next_step_cost(pose, sc.target, f, c[:, 0], c[:, 1], robot)

    assert float(cost(new_avoid)) < float(cost(ctrl.avoid.conclusions))


def test_adapt_is_a_static_selection_read_from_names_or_conclusions():
    cfg = kdiff.preset("paper")
    avoid_only = Adapt(avoid=True, goal=False)
    assert Adapt.from_names("avoid") == avoid_only
    assert Adapt.from_names(("goal", "avoid")) == ADAPTABLE
    assert Adapt.of(Conclusions.of(cfg.controller, goal=False)) == avoid_only
    assert ADAPTABLE.names == ("avoid", "goal") and avoid_only.names == ("avoid",)
    assert len({Adapt(), ADAPTABLE, avoid_only}) == 2  # hashable


@pytest.mark.parametrize(
    "build,match",
    [
        (lambda: Adapt(avoid=1), "Adapt.avoid must be a bool"),
        (lambda: Adapt(goal="yes"), "Adapt.goal must be a bool"),
        (lambda: Adapt.from_names(("avoid", "brakes")), "adapt must be"),
    ],
)
def test_a_bad_adapt_selection_is_rejected_by_name(build, match):
    with pytest.raises(ValueError, match=match):
        build()


def test_vmaps_over_eps():
    cfg = kdiff.preset("paper", max_steps=140)
    sc = _scenario(cfg)
    eps = jnp.array([0.0, 0.01, 0.1])
    _, m, _ = jax.jit(jax.vmap(lambda e: online_rollout(cfg, sc, e)))(eps)
    assert m.path_length_mm.shape == (3,)
    assert np.all(np.isfinite(m.path_length_mm))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(eps=-0.1), "eps"),
        (dict(eps=float("nan")), "eps"),
        (dict(eps=0.1, method="newton"), "method"),
        (dict(eps=0.1, adapt=("brakes",)), "adapt"),
        (dict(eps=0.1, adapt="avoid"), "Adapt"),
    ],
)
def test_bad_arguments_are_rejected_by_name(kwargs, match):
    cfg = kdiff.preset("paper", max_steps=10)
    with pytest.raises(ValueError, match=match):
        online_rollout(cfg, _scenario(cfg), **kwargs)


def test_the_online_optimizer_carries_conclusions_within_a_step_size_only():
    cfg = kdiff.preset("paper", max_steps=120)
    sc = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])
    x0 = Conclusions.of(cfg.controller)
    opt = online(cfg, sc, eps_grid=(0.0, 0.02), episodes=2)
    res = optim.run(opt, jax.random.key(0), x0, 4)
    assert res.robot_steps == 4 * cfg.sim.max_steps
    plain = kdiff.sim.metrics_only(cfg, sc)
    # eps = 0: both runs are the plain rollout.
    np.testing.assert_array_equal(res.history["cost"][:2], float(plain.path_length_mm))
    # eps = 0.02: the second run starts where the first ended.
    _, m1, ctrl = online_rollout(cfg, sc, 0.02)
    _, m2, _ = online_rollout(dataclasses.replace(cfg, controller=ctrl), sc, 0.02)
    for m, cost in zip((m1, m2), res.history["cost"][2:], strict=True):
        ok = bool(m.reached) and not bool(m.collided)
        expected = float(m.path_length_mm) if ok else np.inf
        np.testing.assert_allclose(cost, expected, rtol=1e-5)  # eager vs jit
    assert res.best_cost == np.min(res.history["cost"])


def test_the_online_optimizer_rejects_a_bad_grid_by_name():
    cfg = kdiff.preset("paper", max_steps=20)
    sc = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])
    with pytest.raises(ValueError, match="eps_grid"):
        online(cfg, sc, eps_grid=(-0.1,))
    with pytest.raises(ValueError, match="episodes"):
        online(cfg, sc, eps_grid=(0.1,), episodes=0)
