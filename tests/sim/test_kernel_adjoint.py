"""The kernel's hand-written reverse pass (kdiff.sim.kernel_adjoint), float64.

``backward="adjoint"`` must give the gradients of autodiff: of the kernel's
own checkpointed scan (``backward="autodiff"``, to float rounding) and of the
reference ``jax.vmap(kdiff.sim.rollout)`` (to the kernel's reordered sums),
for every option the kernel supports, at random conclusions and scenarios,
and its forward must be the kernel's bit for bit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import kdiff
from kdiff import sim
from kdiff.model.controllers import Conclusions
from kdiff.sim import kernel, kernel_adjoint
from kdiff.world.sampler import random_scenarios
from kdiff.world.scenario import make_scenario, stack

# (preset, gate, quantize, time_of_impact, ignore_beyond_target, arena): each
# option's values at least once on each preset (every case compiles three
# rollouts' gradients on 2 shared cores).
CASES = [
    ("paper", "hard", False, False, True, False),
    ("paper", "smooth", False, True, False, False),
    ("paper", "straight_through", True, False, True, True),
    ("paper", "hard", False, True, False, True),
    ("khepera", "hard", False, False, True, True),
    ("khepera", "smooth", True, True, True, False),
    ("khepera", "straight_through", False, True, False, False),
    ("khepera", "smooth", False, False, False, True),
]


def _config(name, gate, quantize, toi, ignore, steps=60):
    cfg = kdiff.preset(name, "long" if name == "paper" else "short", gate=gate)
    return dataclasses.replace(
        cfg,
        robot=dataclasses.replace(cfg.robot, quantize=quantize),
        controller=dataclasses.replace(cfg.controller, ignore_beyond_target=ignore),
        sim=dataclasses.replace(cfg.sim, max_steps=steps, time_of_impact=toi),
    )


def _scenarios(name, arena, seed):
    radius = kdiff.config.KHEPERA_RADIUS_MM if name == "khepera" else 0.0
    if arena:  # walls as boxes: a box to avoid, then the arena's walls
        walls = {"num_slots": 5, "robot_radius_mm": radius}
        return stack(
            [
                make_scenario(
                    (50.0, 50.0, 0.3),
                    (250.0, 200.0),
                    [(150.0, 110.0)],
                    arena_mm=(300.0, 250.0),
                    **walls,
                ),
                make_scenario(
                    (50.0, 200.0, -0.5),
                    (250.0, 50.0),
                    [(140.0, 120.0)],
                    arena_mm=(300.0, 250.0),
                    **walls,
                ),
                make_scenario(
                    (50.0, 40.0, 1.2),
                    (60.0, 210.0),
                    [],
                    arena_mm=(110.0, 250.0),
                    **walls,
                ),
            ]
        )
    obstacles = (3, 3) if name == "khepera" else (1, 1)
    rand = random_scenarios(
        jax.random.key(seed), 3, num_obstacles=obstacles, robot_radius_mm=radius
    )
    # A short run past a box: the sensors see it, then the robot arrives.
    near = make_scenario(
        (0.0, 0.0),
        (120.0, 0.0),
        [(60.0, 60.0 if name == "paper" else 75.0)],
        num_slots=obstacles[0],
    )
    return stack(
        [jax.tree_util.tree_map(lambda a, i=i: a[i], rand) for i in range(3)] + [near]
    )


def _tables(cfg, seed):
    ka, kg = jax.random.split(jax.random.key(seed))
    ctrl = cfg.controller
    avoid = ctrl.avoid.conclusions * (1.0 + 0.2 * jax.random.uniform(ka, (27, 2)))
    goal = ctrl.goal.conclusions * (1.0 + 0.2 * jax.random.uniform(kg, (9, 2)))
    return avoid, goal


def _loss(metrics):
    return jnp.mean(
        metrics.path_length_mm
        + metrics.final_distance_mm
        + 0.1 * jnp.minimum(metrics.min_clearance_mm, 100.0)
    )


@pytest.mark.parametrize("name,gate,quantize,toi,ignore,arena", CASES)
def test_adjoint_gradients_equal_autodiff_and_the_reference(
    name, gate, quantize, toi, ignore, arena, x64
):
    cfg = _config(name, gate, quantize, toi, ignore)
    assert kernel.supports(cfg)
    sc = _scenarios(name, arena, seed=len(name) + len(gate))
    tables = _tables(cfg, seed=3)

    def fast(tables, backward):
        avoid, goal = tables
        return _loss(kernel.rollout(cfg, sc, avoid, goal=goal, backward=backward)[1])

    def reference(tables):
        avoid, goal = tables
        both = Conclusions(avoid=avoid[None], goal=goal[None])
        return _loss(sim.metrics_batch(cfg, sc, both, fast=False))

    grad = jax.jit(jax.value_and_grad(fast), static_argnums=1)
    v_adj, g_adj = grad(tables, "adjoint")
    v_auto, g_auto = grad(tables, "autodiff")
    v_ref, g_ref = jax.jit(jax.value_and_grad(reference))(tables)
    assert v_adj == v_auto
    np.testing.assert_allclose(v_adj, v_ref, rtol=1e-9)
    if not quantize:  # (in an arena, the walls may keep the goal seeker off)
        assert any(np.any(ref != 0) for ref in g_ref)
    for adj, auto, ref in zip(g_adj, g_auto, g_ref, strict=True):
        assert np.all(np.isfinite(adj))
        scale = np.max(np.abs(ref)) + 1e-300
        np.testing.assert_allclose(adj, auto, rtol=1e-9, atol=1e-11 * scale)
        np.testing.assert_allclose(adj, ref, rtol=1e-7, atol=1e-9 * scale)


def test_adjoint_forward_is_the_kernels_bit_for_bit(x64):
    cfg = _config("khepera", "smooth", False, True, True)
    sc = _scenarios("khepera", False, seed=5)
    avoid, goal = _tables(cfg, seed=4)
    run = jax.jit(kernel.rollout, static_argnames=("backward",))
    for a, b in zip(
        run(cfg, sc, avoid, goal=goal, backward="adjoint")[1],
        run(cfg, sc, avoid, goal=goal, backward="autodiff")[1],
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)


def test_adjoint_gradients_per_robot_tables_and_starts(x64):
    cfg = _config("paper", "smooth", False, False, True)
    sc = _scenarios("paper", False, seed=7)
    batch = sc.start.shape[0]
    avoid, goal = _tables(cfg, seed=8)
    avoid = avoid * (1.0 + 0.1 * jax.random.uniform(jax.random.key(9), (batch, 1, 1)))

    def loss(avoid, start, backward):
        s = dataclasses.replace(sc, start=start)
        return _loss(kernel.rollout(cfg, s, avoid, goal=goal, backward=backward)[1])

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2)
    adj, auto = grad(avoid, sc.start, "adjoint"), grad(avoid, sc.start, "autodiff")
    for a, b in zip(adj, auto, strict=True):
        assert np.any(b != 0)
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)


def test_adjoint_falls_back_to_autodiff_for_the_scene_and_config(x64):
    cfg = _config("paper", "smooth", False, False, True, steps=30)
    sc = _scenarios("paper", False, seed=1)

    def loss(target, sharpness, backward):
        s = dataclasses.replace(sc, target=target)
        ctrl = dataclasses.replace(cfg.controller, gate_sharpness=sharpness)
        c = dataclasses.replace(cfg, controller=ctrl)
        return _loss(kernel.rollout(c, s, backward=backward)[1])

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2)
    sharpness = cfg.controller.gate_sharpness
    adj = grad(sc.target, sharpness, "adjoint")
    auto = grad(sc.target, sharpness, "autodiff")
    for a, b in zip(adj, auto, strict=True):
        assert np.any(b != 0)
        np.testing.assert_allclose(a, b, rtol=1e-12)


def test_config_conclusions_are_differentiated_by_the_adjoint(x64):
    # kdiff.config.with_conclusions puts the tables in the config; the kernel
    # reads them from there when no table is passed.
    cfg = _config("khepera", "hard", False, False, True, steps=30)
    sc = _scenarios("khepera", False, seed=2)

    def loss(avoid, backward):
        c = kdiff.config.with_conclusions(cfg, Conclusions(avoid=avoid))
        return _loss(kernel.rollout(c, sc, backward=backward)[1])

    grad = jax.jit(jax.grad(loss), static_argnums=1)
    base = cfg.controller.avoid.conclusions
    np.testing.assert_allclose(
        grad(base, "adjoint"), grad(base, "autodiff"), rtol=1e-9, atol=1e-12
    )


@pytest.mark.parametrize("name,gate", [("paper", "hard"), ("khepera", "smooth")])
def test_the_clearance_deficit_through_the_adjoint_equals_autodiff_and_the_rows(
    name, gate, x64
):
    # The collision hinge of the optimisers' cost, accumulated in the carry
    # (no rows, so the adjoint runs), against the same sum over the recorded
    # rows (autodiff's scan) and over the reference's rows.
    cfg = _config(name, gate, False, False, False, steps=40)
    sc = _scenarios(name, False, seed=11)
    tables = _tables(cfg, seed=12)
    margin = 40.0  # wide: every scenario's hinge is active for some steps

    def cost(path, deficit):
        return jnp.mean(path + 10.0 * deficit)

    def carried(tables, backward):
        avoid, goal = tables
        out = kernel.rollout(
            cfg, sc, avoid, goal=goal, backward=backward, clearance_margin_mm=margin
        )
        return cost(out[1].path_length_mm, out[2])

    def rows(tables, fast):
        both = Conclusions(avoid=tables[0][None], goal=tables[1][None])
        traj, m = sim.rollout_batch(cfg, sc, both, fast=fast, backward="autodiff")
        return cost(m.path_length_mm, sim.clearance_deficit(traj, margin))

    grad = jax.jit(jax.value_and_grad(carried), static_argnums=1)
    v_adj, g_adj = grad(tables, "adjoint")
    v_auto, g_auto = grad(tables, "autodiff")
    v_rows, g_rows = jax.jit(jax.value_and_grad(rows), static_argnums=1)(tables, True)
    v_ref, g_ref = jax.jit(jax.value_and_grad(rows), static_argnums=1)(tables, False)
    assert kernel_adjoint.ran_in(lambda t: carried(t, "adjoint"), tables)
    assert not kernel_adjoint.ran_in(lambda t: rows(t, True), tables)
    assert v_adj == v_auto
    np.testing.assert_allclose(v_adj, v_rows, rtol=1e-13)  # summation order
    np.testing.assert_allclose(v_adj, v_ref, rtol=1e-9)
    deficit = kernel.rollout(
        cfg, sc, tables[0], goal=tables[1], clearance_margin_mm=margin
    )[2]
    assert np.sum(deficit > 0) >= 2, deficit
    for adj, auto, row, ref in zip(g_adj, g_auto, g_rows, g_ref, strict=True):
        scale = np.max(np.abs(ref)) + 1e-300
        np.testing.assert_allclose(adj, auto, rtol=1e-9, atol=1e-11 * scale)
        np.testing.assert_allclose(adj, row, rtol=1e-9, atol=1e-11 * scale)
        np.testing.assert_allclose(adj, ref, rtol=1e-7, atol=1e-9 * scale)


def test_a_differentiated_margin_falls_back_to_autodiff(x64):
    cfg = _config("paper", "smooth", False, False, False, steps=20)
    sc = _scenarios("paper", False, seed=13)

    def loss(margin, backward):
        out = kernel.rollout(cfg, sc, backward=backward, clearance_margin_mm=margin)
        return jnp.sum(out[2])

    grad = jax.jit(jax.grad(loss), static_argnums=1)
    adj, auto = grad(40.0, "adjoint"), grad(40.0, "autodiff")
    assert auto > 0
    np.testing.assert_allclose(adj, auto, rtol=1e-12)


def test_without_a_margin_the_forward_program_is_unchanged(x64):
    # The deficit is computed only where asked: the metrics do not move.
    cfg = _config("khepera", "smooth", False, False, False, steps=30)
    sc = _scenarios("khepera", False, seed=14)
    run = jax.jit(kernel.rollout, static_argnames=("record",))
    plain = run(cfg, sc)[1]
    traj, with_margin, deficit = run(cfg, sc, record=True, clearance_margin_mm=5.0)
    for a, b in zip(plain, with_margin, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(
        deficit, sim.clearance_deficit(traj, 5.0), rtol=1e-13, atol=1e-13
    )
