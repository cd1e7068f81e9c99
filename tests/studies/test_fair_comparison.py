"""The fair comparison protocol (kdiff.studies.protocol): histories read at a
budget or a wall time, paired intervals, equal-budget generation counts, the
method specs' budgets, and the tuning that picks the gradient method."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

import kdiff
from kdiff import optim
from kdiff.model.controllers import Conclusions
from kdiff.optim.genetic import default_ga_params
from kdiff.studies import protocol as fair_comparison


def test_best_at_budget_reads_the_history_at_a_simulation_budget():
    history = {
        "robot_steps": np.array([10.0, 20.0, 30.0]),
        "best_cost": np.array([[5.0, 4.0, 3.0], [6.0, 6.0, 2.0]]),
    }
    np.testing.assert_array_equal(
        fair_comparison.best_at_budget(history, 25), [4.0, 6.0]
    )
    np.testing.assert_array_equal(
        fair_comparison.best_at_budget(history, 30), [3.0, 2.0]
    )
    assert np.isnan(fair_comparison.best_at_budget(history, 5)).all()


def test_best_at_time_reads_each_seed_at_a_wall_clock_time():
    history = {
        "wall_s": np.array([[1.0, 2.0, 3.0], [2.0, 4.0, 6.0]]),
        "best_cost": np.array([[5.0, 4.0, 3.0], [6.0, 5.0, 2.0]]),
    }
    np.testing.assert_array_equal(
        fair_comparison.best_at_time(history, 2.5), [4.0, 6.0]
    )
    out = fair_comparison.best_at_time(history, 1.5)
    assert out[0] == 5.0 and np.isnan(out[1])


def test_paired_difference_pairs_seed_by_seed_and_refuses_unequal_shapes():
    ga = np.array([10.0, 20.0, 30.0, 40.0])
    iv = fair_comparison.paired_difference(jax.random.key(0), ga - 1.0, ga)
    assert iv.estimate == iv.lo == iv.hi == -1.0  # zero spread once paired
    with pytest.raises(ValueError, match="pair seed for seed"):
        fair_comparison.paired_difference(jax.random.key(0), ga[:3], ga)


@pytest.mark.parametrize("population, rollouts", [(64, 17), (32, 17), (6, 5)])
def test_matching_generations_spend_a_whole_number_of_gradient_steps(
    population, rollouts
):
    params = default_ga_params(population_size=population)
    g = fair_comparison.matching_generations(params, 3, rollouts)
    assert g >= 3
    assert (population + (population - params.num_elites) * g) % rollouts == 0
    assert all(
        (population + (population - params.num_elites) * h) % rollouts
        for h in range(3, g)
    )


def test_matching_generations_refuses_an_impossible_pairing():
    params = default_ga_params(population_size=32)  # 32 + 30 G, never 0 mod 9
    with pytest.raises(ValueError, match="multiple of 9 rollouts"):
        fair_comparison.matching_generations(params, 3, 9)


def test_gradient_spec_counts_its_rollouts_and_fits_a_budget():
    cfg = kdiff.preset("paper", max_steps=40)
    sc = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])
    spec = fair_comparison.GradientSpec("g", num_starts=2, num_samples=4)
    assert spec.robot_steps_per_step(cfg, sc) == 2 * 5 * 40
    assert spec.num_steps(cfg, sc, 2 * 5 * 40 * 3 + 1) == 3
    assert spec.num_steps(cfg, sc, 1) == 1


@pytest.mark.slow
def test_tune_returns_the_candidate_with_the_lowest_mean_relative_cost():
    cfg = kdiff.preset("paper", max_steps=30)
    sc = kdiff.make_scenario((0.0, 0.0), (0.0, 100.0), [(0.0, 50.0)])
    candidates = (
        fair_comparison.GradientSpec("a", num_samples=2, learning_rate=1e-6),
        fair_comparison.GradientSpec("b", num_samples=2, learning_rate=8.0),
    )
    best, records = fair_comparison.tune(
        jax.random.key(0), candidates, cfg, [sc], 30 * 3 * 3
    )
    score = {r["candidate"]: r["best_cost"] / r["start_cost"] for r in records}
    assert best.name == min(score, key=score.get)
    assert all(r["robot_steps"] == 30 * 3 * 3 for r in records)
    with pytest.raises(ValueError, match="candidates"):
        fair_comparison.tune(jax.random.key(0), (), cfg, [sc], 100)


@pytest.mark.parametrize("initial, per_step", [(64, 124), (64, 93), (0, 17)])
def test_matching_generations_count_a_methods_initial_rollouts(initial, per_step):
    params = default_ga_params()
    g = fair_comparison.matching_generations(params, 22, per_step, initial)
    assert g >= 22
    assert (64 + 62 * g - initial) % per_step == 0


@pytest.mark.slow
def test_memetic_spec_counts_its_first_population_and_refinements():
    cfg = kdiff.preset("paper", max_steps=40)
    sc = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])
    params = default_ga_params(population_size=6)
    spec = fair_comparison.MemeticSpec(
        "m", num_refined=1, refine_steps=2, num_samples=2, ga_params=params
    )
    per_step = (6 - 2) + 1 * (2 * 2 + 1)
    assert spec.initial_robot_steps(cfg, sc) == 6 * 40
    assert spec.robot_steps_per_step(cfg, sc) == per_step * 40
    budget = 6 * 40 + 3 * per_step * 40
    assert spec.num_steps(cfg, sc, budget) == 3
    x0 = Conclusions.of(cfg.controller)
    res = optim.run(spec.optimizer(cfg, sc, 3), jax.random.key(0), x0, 3)
    assert res.robot_steps == budget


def test_gradient_ga_spec_spends_the_ga_s_budget_and_passes_its_settings():
    cfg = kdiff.preset("paper", max_steps=40)
    sc = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])
    params = default_ga_params(population_size=6)
    spec = fair_comparison.GradientGASpec(
        "g", num_line_search=2, step_range_mm_s=(1.0, 4.0), ga_params=params
    )
    assert spec.initial_robot_steps(cfg, sc) == 6 * 40
    assert spec.robot_steps_per_step(cfg, sc) == (6 - 2) * 40
    assert fair_comparison.matching_generations(params, 5, 4, 6) == 5
    opt = spec.optimizer(cfg, sc, 3)
    assert opt.name == "g"
    assert opt.settings["num_line_search"] == 2
    assert opt.settings["step_range_mm_s"] == [1.0, 4.0]
    assert opt.settings["direction"] == "gradient"
    assert opt.settings["init_std_mm_s"] is None
    control = dataclasses.replace(spec, direction="random").optimizer(cfg, sc, 3)
    assert control.settings["direction"] == "random"
    wide = dataclasses.replace(spec, init_std_mm_s=64.0).optimizer(cfg, sc, 3)
    assert wide.settings["init_std_mm_s"] == 64.0


def test_equivalents_charge_each_gradient_rollout_its_measured_ratio():
    history = {
        "robot_steps": np.array([100.0, 200.0, 300.0]),
        "best_cost": np.array([[9.0, 8.0, 7.0], [9.5, 9.0, 6.0]]),
        "gradient_robot_steps": np.array([[50.0, 100.0, 150.0], [0.0, 0.0, 100.0]]),
        "uncounted_robot_steps": np.array([[0.0, 0.0, 0.0], [0.0, 10.0, 10.0]]),
    }
    spent = fair_comparison.equivalents(history, 3.0)
    np.testing.assert_array_equal(spent, [[200.0, 400.0, 600.0], [100.0, 210.0, 510.0]])
    # Within 450 equivalents: seed 0 has done 2 steps, seed 1 all 2 of 3.
    np.testing.assert_array_equal(
        fair_comparison.best_at_equivalents(history, 450.0, 3.0), [8.0, 9.0]
    )
    np.testing.assert_array_equal(
        fair_comparison.best_at_equivalents(history, 150.0, 3.0), [np.nan, 9.5]
    )
    # A derivative-free history spends its robot-steps, whatever the ratio.
    plain = {"robot_steps": history["robot_steps"], "best_cost": history["best_cost"]}
    np.testing.assert_array_equal(
        fair_comparison.equivalents(plain, 5.0), np.tile([100.0, 200.0, 300.0], (2, 1))
    )
    with pytest.raises(ValueError, match="ratio must be a finite number >= 1"):
        fair_comparison.equivalents(history, 0.5)


def test_es_spec_counts_x0_its_generations_and_its_gradients():
    cfg = kdiff.preset("paper", max_steps=40)
    sc = kdiff.make_scenario((0.0, 0.0), (60.0, 90.0), [(30.0, 40.0)])
    cma = fair_comparison.ESSpec("c", population_size=16)
    assert cma.initial_robot_steps(cfg, sc) == 40
    assert cma.robot_steps_per_step(cfg, sc) == 16 * 40
    assert cma.num_steps(cfg, sc, 40 + 16 * 40 * 3 + 39) == 3
    assert not cma.uses_gradient
    refined = fair_comparison.ESSpec("r", "cma_refine", refine_steps=2)
    assert refined.uses_gradient and refined.robot_steps_per_step(cfg, sc) == 18 * 40
    res = optim.run(
        refined.optimizer(cfg, sc, 2),
        jax.random.key(0),
        Conclusions.of(cfg.controller),
        2,
    )
    assert res.robot_steps == 40 + 2 * 18 * 40
    np.testing.assert_array_equal(res.history["gradient_robot_steps"], [80.0, 160.0])
    warm = fair_comparison.WarmStartSpec("w", then=cma, first_steps=3)
    assert warm.initial_robot_steps(cfg, sc) == 3 * 40 + 40
    with pytest.raises(ValueError, match="two_anchors applies to a GA"):
        dataclasses.replace(warm, two_anchors=True).optimizer(cfg, sc, 5)
