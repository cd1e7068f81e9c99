"""The GA and evosax's GA on the rule conclusions (kdiff.optim.genetic)."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from helpers import crash_after_saves

import kdiff
from kdiff import optim
from kdiff.model.controllers import Conclusions
from kdiff.optim import objective
from kdiff.optim.ga import core as ga
from kdiff.optim.genetic import (
    conclusion_fitness,
    default_ga_params,
    genetic,
    optimize_evosax,
    optimize_ga,
    population_fitness,
)

CFG = kdiff.preset("paper", max_steps=140)
SC = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])
AVOID = Conclusions.of(CFG.controller, goal=False)
PARAMS = default_ga_params(population_size=8)


@pytest.mark.slow
def test_ga_never_returns_worse_than_the_hand_designed_seed():
    start = float(objective.conclusion_cost(AVOID, CFG, SC))
    res = optimize_ga(
        jax.random.key(0), CFG, SC, num_generations=4, params=PARAMS, x0=AVOID
    )
    assert res.best_cost <= start + 1e-3
    assert np.all(np.diff(res.history["best_cost"]) <= 0)
    again = objective.conclusion_cost(res.best, CFG, SC)
    np.testing.assert_allclose(again, res.best_cost, rtol=1e-5)
    assert res.best.avoid.shape == (27, 2) and res.best.goal is None


def test_robot_steps_count_every_evaluated_rollout():
    res = optimize_ga(
        jax.random.key(1), CFG, SC, num_generations=3, params=PARAMS, x0=AVOID
    )
    evaluations = PARAMS.population_size + 3 * (
        PARAMS.population_size - PARAMS.num_elites
    )
    assert res.robot_steps == evaluations * CFG.sim.max_steps
    assert res.history["robot_steps"][-1] == res.robot_steps


@pytest.mark.slow
def test_the_driven_ga_follows_the_scanned_ga():
    """Same keys, same operators; XLA may round a fitness differently in a
    scan than in one jitted step (last bit), hence the tolerance."""
    key = jax.random.key(2)
    driven = optimize_ga(key, CFG, SC, num_generations=3, params=PARAMS)
    fitness, flat, _ = conclusion_fitness(CFG, SC, Conclusions.of(CFG.controller))
    init_key, run_key = jax.random.split(key)
    state = ga.init(init_key, flat, PARAMS, fitness)
    final, history = ga.run(run_key, state, PARAMS, fitness, 3)
    for a, b in zip(
        jax.tree.leaves(driven.state.ga), jax.tree.leaves(final), strict=True
    ):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5)
    np.testing.assert_allclose(
        driven.history["best_cost"], history.best_fitness, rtol=1e-5
    )


def test_checkpointed_run_resumes_to_the_uninterrupted_result(tmp_path, monkeypatch):
    kw = dict(num_generations=4, params=PARAMS, x0=AVOID)
    plain = optimize_ga(jax.random.key(4), CFG, SC, **kw)
    path = tmp_path / "ga.ckpt"
    with crash_after_saves(monkeypatch):
        optimize_ga(
            jax.random.key(4), CFG, SC, checkpoint_path=path, checkpoint_every=2, **kw
        )
    resumed = optimize_ga(
        jax.random.key(4), CFG, SC, checkpoint_path=path, checkpoint_every=2, **kw
    )
    assert resumed.best_cost == plain.best_cost
    np.testing.assert_array_equal(resumed.best.avoid, plain.best.avoid)
    np.testing.assert_array_equal(resumed.history["cost"], plain.history["cost"])


def test_a_checkpoint_of_other_ga_settings_is_refused(tmp_path):
    path = tmp_path / "ga.ckpt"
    kw = dict(num_generations=1, x0=AVOID, checkpoint_path=path)
    optimize_ga(jax.random.key(0), CFG, SC, params=PARAMS, **kw)
    other = default_ga_params(population_size=8, mutation_std_mm_s=4.0)
    with pytest.raises(ValueError, match="settings differs"):
        optimize_ga(jax.random.key(0), CFG, SC, params=other, **kw)


@pytest.mark.parametrize("bad", [-1, 0, True, 2.5])
def test_num_generations_must_be_a_positive_int(bad):
    with pytest.raises(ValueError, match="num_generations"):
        optimize_ga(jax.random.key(0), CFG, SC, num_generations=bad)


def test_genetic_is_an_optimizer_named_ga():
    opt = genetic(CFG, SC, PARAMS)
    assert isinstance(opt, optim.Optimizer) and opt.name == "ga"
    assert opt.settings["params"]["GAParams"]["population_size"] == 8


def test_evosax_ga_runs_on_the_same_objective():
    """evosax (0.3, in the dev extra) is required: a missing one fails here."""
    res = optimize_evosax(
        jax.random.key(0), CFG, SC, num_generations=3, population_size=8, x0=AVOID
    )
    assert np.isfinite(res.best_cost)
    again = objective.conclusion_cost(res.best, CFG, SC)
    np.testing.assert_allclose(again, res.best_cost, rtol=1e-4)
    assert res.robot_steps == 8 * 4 * CFG.sim.max_steps


@jax.jit
def _one_program_generation(config, scenario, weights, params, key, state):
    """The generation as the GA's step ran until 2026-12-24: one program,
    the problem and the settings traced (the driver's jit of the Partial)."""
    fitness, _, _ = conclusion_fitness(config, scenario, state.x0, weights)
    return ga.generation(key, state.ga, params, fitness)


def test_the_staged_generation_is_the_one_program_generation_bit_for_bit():
    opt = genetic(CFG, SC, PARAMS)
    assert opt.jit_step is False  # optim.run calls its stages from Python
    state = opt.init(jax.random.key(0), AVOID)
    for g in range(3):
        key = jax.random.key(10 + g)
        weights = objective.ObjectiveWeights()
        want = _one_program_generation(CFG, SC, weights, PARAMS, key, state)
        state, info = opt.step(key, state)
        for a, b in zip(jax.tree.leaves(state.ga), jax.tree.leaves(want), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert float(info.best_cost) == float(want.best_fitness)


def test_the_staged_step_still_traces_as_one_function():
    """Under an outer jit (or inside another optimiser's kernel) the stages
    become one program: the same generation, to float rounding."""
    opt = genetic(CFG, SC, PARAMS)
    state = opt.init(jax.random.key(0), AVOID)
    key = jax.random.key(4)
    staged, _ = opt.step(key, state)
    whole, _ = jax.jit(opt.step)(key, state)
    for a, b in zip(jax.tree.leaves(staged), jax.tree.leaves(whole), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5)


@pytest.mark.slow
def test_population_fitness_is_the_ga_s_fitness_with_nan_as_inf():
    fitness, flat, _ = conclusion_fitness(CFG, SC, AVOID)
    genes = flat[None] + jax.random.normal(jax.random.key(1), (4, flat.shape[0]))
    genes = genes.at[3, 0].set(np.nan)
    got = population_fitness(CFG, SC, objective.ObjectiveWeights(), AVOID, genes)
    want = fitness(genes)
    np.testing.assert_allclose(np.asarray(got[:3]), np.asarray(want[:3]), rtol=1e-6)
    assert np.isnan(want[3]) and np.isinf(got[3])
