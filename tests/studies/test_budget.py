"""Tests of kdiff.studies.budget: every registered optimiser at a robot-step budget."""

from __future__ import annotations

import pytest

import kdiff
from kdiff.optim import registry
from kdiff.optim.objective import ObjectiveWeights
from kdiff.studies import budget

TABLE2_BUDGET = 371_280  # 22 generations of Table 2's GA at 260 steps


@pytest.fixture(scope="module")
def problem():
    cfg = kdiff.preset("paper", max_steps=260)
    return cfg, kdiff.make_scenario((0, 0), (300, 400), [(100, 100)])


def test_table2s_budget_is_22_generations_of_its_ga(problem):
    plan = budget.plan(budget.spec_of("ga"), *problem, TABLE2_BUDGET)
    assert plan.num_steps == 22 and plan.robot_steps == TABLE2_BUDGET


@pytest.mark.parametrize("name", budget.available())
def test_every_available_method_stays_within_the_budget(problem, name):
    spec = budget.spec_of(name)
    for b in (TABLE2_BUDGET, TABLE2_BUDGET - 1, 2 * TABLE2_BUDGET + 7):
        plan = budget.plan(spec, *problem, b)
        assert plan.robot_steps <= b
        # One more repeating step would not fit.
        assert plan.robot_steps + plan.robot_steps_per_step > b
    opt = spec.optimizer(*problem, plan.num_steps, ObjectiveWeights())
    assert opt.name == name


def test_a_budget_below_one_step_names_the_least_budget(problem):
    with pytest.raises(ValueError, match="needs at least 32760"):
        budget.plan(budget.spec_of("ga"), *problem, 32759)


def test_a_registered_method_without_a_budget_is_refused_by_name():
    assert "online" in registry.OPTIMIZERS
    with pytest.raises(ValueError, match="'online' is an optimiser without"):
        budget.spec_of("online")
    with pytest.raises(ValueError, match="unknown method 'simplex'"):
        budget.spec_of("simplex")


def test_every_evolution_strategy_is_offered_and_spends_its_plan(problem):
    import jax

    for name in ("cma_es", "sep_cma_es", "open_es", "guided_es", "cma_refine"):
        assert name in budget.available()
        spec = budget.spec_of(name)
        per_step = spec.robot_steps_per_step(*problem)
        plan = budget.plan(spec, *problem, 260 + 3 * per_step + 259)
        assert plan.num_steps == 3 and plan.robot_steps == 260 + 3 * per_step
    spec = budget.spec_of("cma_es")
    opt = spec.optimizer(*problem, 1)
    x0 = kdiff.model.controllers.Conclusions.of(problem[0].controller)
    res = kdiff.optim.run(opt, jax.random.key(0), x0, 1)
    assert res.robot_steps == 260 * 17
