"""Every optimiser takes the whole learnable controller (small budgets)."""

from __future__ import annotations

import functools

import jax
import numpy as np
import pytest
from helpers import TOY_MAX_STEPS, toy_problem

import kdiff
from kdiff import config as config_mod
from kdiff.model.learnable import Learnable
from kdiff.optim import objective, run
from kdiff.optim.evolution import cma_es, open_es, sep_cma_es
from kdiff.optim.full_horizon import optimize
from kdiff.optim.genetic import default_ga_params, genetic, population_fitness
from kdiff.optim.k_adam import k_adam
from kdiff.optim.online import online


@functools.cache
def _five_set_problem():
    cfg = kdiff.preset("paper", max_steps=TOY_MAX_STEPS, sets_per_input=5)
    return cfg, toy_problem()[1]


def _problem(kind):
    return toy_problem() if kind == "paper" else _five_set_problem()


def _structure(a, b):
    return jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)


def _moved(best: Learnable) -> bool:
    return any(
        np.abs(np.asarray(v)).max() > 0
        for v in jax.tree_util.tree_leaves(best.memberships)
    )


def _check(result, x0, cfg, sc):
    assert _structure(result.best, x0)
    start = float(objective.conclusion_cost(x0, cfg, sc))
    assert result.best_cost <= start + 1e-3
    # The returned best is what it says it costs.
    again = float(objective.conclusion_cost(result.best, cfg, sc))
    np.testing.assert_allclose(again, result.best_cost, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize(
    "kind", ["paper", pytest.param("five", marks=pytest.mark.slow)]
)
def test_the_ga_searches_conclusions_and_memberships(kind, key):
    cfg, sc = _problem(kind)
    x0 = config_mod.learnable_of(cfg)
    opt = genetic(cfg, sc, default_ga_params(population_size=8))
    result = run(opt, key, x0, 2)
    _check(result, x0, cfg, sc)
    population = result.state.ga.population
    assert population.shape[1] == jax.flatten_util.ravel_pytree(x0)[0].shape[0]


@pytest.mark.parametrize(
    "kind", ["paper", pytest.param("five", marks=pytest.mark.slow)]
)
def test_cma_es_searches_conclusions_and_memberships(kind, key):
    cfg, sc = _problem(kind)
    x0 = config_mod.learnable_of(cfg)
    opt = cma_es(cfg, sc, x0, population_size=8)
    result = run(opt, key, x0, 2)
    _check(result, x0, cfg, sc)


def test_sep_cma_es_and_open_es_take_the_learnable_pytree(key):
    cfg, sc = toy_problem()
    x0 = config_mod.learnable_of(cfg)
    for make in (sep_cma_es, open_es):
        result = run(make(cfg, sc, x0, population_size=8), key, x0, 1)
        _check(result, x0, cfg, sc)


@pytest.mark.parametrize(
    "kind", ["paper", pytest.param("five", marks=pytest.mark.slow)]
)
def test_the_full_horizon_gradient_moves_the_memberships(kind):
    cfg, sc = _problem(kind)
    x0 = config_mod.learnable_of(cfg)
    result = optimize(cfg, sc, num_iterations=3, x0=x0)
    _check(result, x0, cfg, sc)
    final = result.state.params
    assert _moved(final)
    assert not np.any(result.history["nan_gradient"])


def test_k_adam_takes_the_learnable_pytree(key):
    cfg, sc = toy_problem()
    x0 = config_mod.learnable_of(cfg)
    opt = k_adam(cfg, sc, num_starts=2, num_steps=2, estimator="first_order")
    result = run(opt, key, x0, 2)
    _check(result, x0, cfg, sc)


def test_the_ga_over_independent_runs_pairs_learnable_candidates(key):
    cfg, sc = toy_problem()
    x0 = config_mod.learnable_of(cfg)
    genes = jax.vmap(lambda k: jax.random.normal(k, (4, 102)) * 5.0)(
        jax.random.split(key, 2)
    )
    flat, _ = jax.flatten_util.ravel_pytree(x0)
    genes = genes + flat
    weights = objective.ObjectiveWeights()
    batched = jax.vmap(lambda g: population_fitness(cfg, sc, weights, x0, g))(genes)
    alone = [population_fitness(cfg, sc, weights, x0, g) for g in genes]
    np.testing.assert_allclose(batched, np.stack(alone), rtol=1e-5)


def test_the_online_rule_refuses_memberships():
    cfg, sc = toy_problem()
    opt = online(cfg, sc, eps_grid=(0.1,))
    with pytest.raises(ValueError, match="Conclusions only"):
        opt.init(jax.random.key(0), config_mod.learnable_of(cfg))
