"""The episode cost shared by every optimiser (kdiff.optim.objective)."""

from __future__ import annotations

import jax
import numpy as np

import kdiff
from kdiff import sim
from kdiff.model.controllers import Conclusions
from kdiff.optim import objective
from kdiff.world import scenario


def test_cost_of_a_clean_arrival_is_the_distance_travelled():
    cfg = kdiff.preset("paper", max_steps=200)
    sc = kdiff.make_scenario((0.0, 0.0), (100.0, 200.0), [(100.0, 100.0)])
    traj, m = sim.rollout(cfg, sc)
    assert bool(m.reached) and float(m.min_clearance_mm) > 1.0
    cost = objective.episode_cost(
        traj, m, objective.ObjectiveWeights(), cfg.sim.goal_tolerance_mm
    )
    np.testing.assert_allclose(cost, m.path_length_mm, rtol=1e-6)


def test_a_timeout_pays_for_the_distance_left():
    cfg = kdiff.preset("paper", max_steps=20)
    sc = kdiff.make_scenario((0.0, 0.0), (100.0, 200.0), [(100.0, 100.0)])
    traj, m = sim.rollout(cfg, sc)
    w = objective.ObjectiveWeights(terminal_weight=3.0, failure_penalty_mm=100.0)
    cost = objective.episode_cost(traj, m, w, cfg.sim.goal_tolerance_mm)
    expected = m.path_length_mm + 3.0 * (m.final_distance_mm - 2.0) + 100.0
    np.testing.assert_allclose(cost, expected, rtol=1e-6)


def test_clearance_penalty_grows_inside_the_margin():
    cfg = kdiff.preset("paper", max_steps=200)
    sc = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])
    traj, m = sim.rollout(cfg, sc)
    margin = float(m.min_clearance_mm) + 5.0
    loose = objective.ObjectiveWeights(clearance_margin_mm=margin)
    tight = objective.ObjectiveWeights(clearance_margin_mm=0.0)
    c_loose = objective.episode_cost(traj, m, loose, 2.0)
    c_tight = objective.episode_cost(traj, m, tight, 2.0)
    assert float(c_loose) > float(c_tight) + 10.0 * 25.0 - 1e-3


def test_batch_cost_is_the_mean_of_the_single_costs():
    cfg = kdiff.preset("paper", max_steps=60)
    batch = kdiff.random_scenarios(jax.random.key(3), 4)
    conc = Conclusions.of(cfg.controller)
    cost = jax.jit(objective.conclusion_cost)
    mean = cost(conc, cfg, batch)
    singles = [
        cost(conc, cfg, jax.tree.map(lambda x, i=i: x[i], batch)) for i in range(4)
    ]
    np.testing.assert_allclose(mean, np.mean(singles), rtol=1e-5)


def test_a_rule_base_left_out_of_the_conclusions_keeps_the_configs_own():
    cfg = kdiff.preset("paper", max_steps=60)
    sc = scenario.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])
    both = objective.conclusion_cost(Conclusions.of(cfg.controller), cfg, sc)
    avoid = Conclusions.of(cfg.controller, goal=False)
    assert float(objective.conclusion_cost(avoid, cfg, sc)) == float(both)
    faster = Conclusions(goal=cfg.controller.goal.conclusions * 1.5)
    assert float(objective.conclusion_cost(faster, cfg, sc)) != float(both)


def test_population_cost_is_each_sets_reference_cost_to_rounding():
    cfg = kdiff.preset("paper", max_steps=60)
    batch = kdiff.random_scenarios(jax.random.key(4), 3)
    base = cfg.controller.avoid.conclusions
    pop = Conclusions(avoid=np.stack([base, 0.8 * base]))
    got = jax.jit(objective.population_cost)(pop, cfg, batch)
    assert got.shape == (2,)
    for p in range(2):
        cfg_p = kdiff.config.with_conclusions(cfg, Conclusions(avoid=pop.avoid[p]))
        singles = [
            objective.conclusion_cost(
                Conclusions(), cfg_p, jax.tree.map(lambda x, i=i: x[i], batch)
            )
            for i in range(3)
        ]
        np.testing.assert_allclose(got[p], np.mean(singles), rtol=1e-5)


def test_population_cost_needs_no_rows_and_its_gradient_is_the_adjoints(x64):
    # The optimisers' cost (K-Adam's population, the GA-gradient's and the
    # full-horizon method's batch of one set) accumulates its collision hinge
    # in the kernel, so its reverse pass is the adjoint; the same value and
    # gradient as the rows-based episode_cost, to float summation order.
    from kdiff.sim import kernel_adjoint

    cfg = kdiff.preset("paper", max_steps=30)
    batch = kdiff.random_scenarios(jax.random.key(5), 3)
    w = objective.ObjectiveWeights(clearance_margin_mm=40.0)
    base = Conclusions.of(cfg.controller).avoid
    pop = Conclusions(avoid=base[None] * jax.numpy.array([1.0, 1.2])[:, None, None])

    def rows(p):
        traj, m = objective.population_rollouts(p, cfg, batch)
        axes = (0, 0, None, None)
        cost = jax.vmap(jax.vmap(objective.episode_cost, axes), axes)
        return cost(traj, m, w, cfg.sim.goal_tolerance_mm).mean(axis=1).sum()

    def carried(p):
        return objective.population_cost(p, cfg, batch, w).sum()

    def one(avoid):
        return objective.conclusion_cost(Conclusions(avoid=avoid), cfg, batch, w)

    assert kernel_adjoint.ran_in(carried, pop)
    assert kernel_adjoint.ran_in(one, base)
    assert not kernel_adjoint.ran_in(rows, pop)
    (v_new, g_new), (v_old, g_old) = (
        jax.jit(jax.value_and_grad(f))(pop) for f in (carried, rows)
    )
    np.testing.assert_allclose(v_new, v_old, rtol=1e-13)
    assert np.any(g_old.avoid != 0)
    np.testing.assert_allclose(
        g_new.avoid, g_old.avoid, rtol=1e-9, atol=1e-11 * np.abs(g_old.avoid).max()
    )
