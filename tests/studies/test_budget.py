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


def test_an_evolution_strategy_is_offered_once_registered(problem, monkeypatch):
    calls = []

    def cma_es(config, scenario, *, population_size, sigma_mm_s, weights, name=None):
        calls.append((population_size, sigma_mm_s, weights))
        return "optimizer"

    if "cma_es" not in registry.OPTIMIZERS:
        assert "cma_es" not in budget.available()
    monkeypatch.setitem(registry.OPTIMIZERS, "cma_es", cma_es)
    assert "cma_es" in budget.available()
    spec = budget.spec_of("cma_es")
    plan = budget.plan(spec, *problem, 260 * (1 + 16 * 3) + 259)
    assert plan.num_steps == 3 and plan.robot_steps == 260 * 49
    assert spec.optimizer(*problem, plan.num_steps) == "optimizer"
    assert calls == [(16, 8.0, ObjectiveWeights())]
