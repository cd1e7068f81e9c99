"""The GA and evosax's GA on the rule conclusions (kdiff.evolve)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import kdiff
from kdiff import evolve, objective
from kdiff.controllers import Conclusions

CFG = kdiff.preset("paper", max_steps=140)
SC = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])


def _params(pop=8):
    x0 = objective.default_conclusions(CFG, ("avoid",))["avoid"]
    return evolve.default_ga_params(x0.size, population_size=pop)


def test_ga_never_returns_worse_than_the_hand_designed_seed():
    start = float(
        objective.conclusion_cost(Conclusions.of(CFG.controller, goal=False), CFG, SC)
    )
    res = evolve.optimize_ga(
        jax.random.key(0),
        CFG,
        SC,
        num_generations=4,
        params=_params(),
        adapt=("avoid",),
    )
    assert float(res.best_cost) <= start + 1e-3
    assert np.all(np.diff(res.history["best_cost"]) <= 0)
    again = objective.conclusion_cost(Conclusions(**res.best_params), CFG, SC)
    np.testing.assert_allclose(again, res.best_cost, rtol=1e-5)
    assert res.best_params["avoid"].shape == (27, 2)


def test_robot_steps_count_every_evaluated_rollout():
    p = _params(pop=8)
    res = evolve.optimize_ga(
        jax.random.key(1), CFG, SC, num_generations=3, params=p, adapt=("avoid",)
    )
    evaluations = p.population_size + 3 * (p.population_size - p.num_elites)
    assert int(res.robot_steps) == evaluations * CFG.sim.max_steps
    assert res.history["robot_steps"][-1] == res.robot_steps


def test_seeds_are_vmapped_and_independent():
    res = evolve.optimize_ga(
        jax.random.key(2),
        CFG,
        SC,
        num_generations=2,
        params=_params(),
        adapt=("avoid",),
        num_seeds=3,
    )
    assert res.best_cost.shape == (3,)
    assert res.best_params["avoid"].shape == (3, 27, 2)
    assert res.history["best_cost"].shape[0] == 3
    assert not np.array_equal(res.best_params["avoid"][0], res.best_params["avoid"][1])


def test_checkpointed_run_equals_the_one_shot_run(tmp_path):
    kw = dict(num_generations=3, params=_params(), adapt=("avoid",))
    one_shot = evolve.optimize_ga(jax.random.key(4), CFG, SC, **kw)
    looped = evolve.optimize_ga(
        jax.random.key(4), CFG, SC, checkpoint_path=tmp_path / "ga.ckpt", **kw
    )
    assert float(looped.best_cost) == float(one_shot.best_cost)
    np.testing.assert_array_equal(
        looped.best_params["avoid"], one_shot.best_params["avoid"]
    )


def test_checkpoints_cannot_be_combined_with_vmapped_seeds(tmp_path):
    with pytest.raises(ValueError, match="num_seeds"):
        evolve.optimize_ga(
            jax.random.key(0),
            CFG,
            SC,
            num_generations=1,
            params=_params(),
            num_seeds=2,
            checkpoint_path=tmp_path / "x",
        )


def test_evosax_ga_runs_on_the_same_objective():
    pytest.importorskip("evosax")
    res = evolve.optimize_evosax(
        jax.random.key(0),
        CFG,
        SC,
        num_generations=3,
        population_size=8,
        adapt=("avoid",),
    )
    assert np.isfinite(res.best_cost)
    again = objective.conclusion_cost(Conclusions(**res.best_params), CFG, SC)
    np.testing.assert_allclose(again, res.best_cost, rtol=1e-4)
    assert res.robot_steps == 8 * 4 * CFG.sim.max_steps
