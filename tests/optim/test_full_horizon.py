"""Full-horizon gradient optimisation of the conclusions (kdiff.optim.full_horizon)."""

from __future__ import annotations

import importlib

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from helpers import crash_after_saves

import kdiff
from kdiff import optim
from kdiff.io import checkpoint
from kdiff.model.controllers import Conclusions
from kdiff.optim import objective
from kdiff.optim.full_horizon import _kernel, cosine_adam, full_horizon, optimize

CFG = kdiff.preset("paper", max_steps=140)
SC = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])
OPT = optax.adam(2.0)


@pytest.mark.slow
def test_optimisation_reduces_the_episode_cost():
    start = float(objective.conclusion_cost(Conclusions.of(CFG.controller), CFG, SC))
    res = optimize(CFG, SC, num_iterations=8, optimizer=OPT)
    assert res.best_cost < start - 0.1
    np.testing.assert_allclose(res.history["cost"][0], start, rtol=1e-5)
    assert np.all(np.diff(res.history["best_cost"]) <= 0)
    assert not res.history["nan_gradient"].any()
    # The returned conclusions really have the reported cost.
    again = objective.conclusion_cost(res.best, CFG, SC)
    np.testing.assert_allclose(again, res.best_cost, rtol=1e-5)


def test_robot_steps_count_gradient_and_evaluation_rollouts():
    res = optimize(CFG, SC, num_iterations=3, optimizer=OPT, gradient_gate="smooth")
    # smooth surrogate gradient + hard-gate evaluation: 2 rollouts per iteration
    assert res.robot_steps == 3 * 2 * CFG.sim.max_steps
    same_gate = optimize(CFG, SC, num_iterations=3, optimizer=OPT, gradient_gate=None)
    assert same_gate.robot_steps == 3 * CFG.sim.max_steps


def test_any_optax_transformation_is_accepted():
    res = optimize(
        CFG,
        SC,
        num_iterations=3,
        optimizer=optax.sgd(1e-3),
        x0=Conclusions.of(CFG.controller, goal=False),
    )
    assert res.best.adapted == ("avoid",)
    assert np.isfinite(res.best_cost)


def test_the_default_optimiser_is_adam_with_a_cosine_decayed_rate():
    opt = full_horizon(CFG, SC)
    expected = optim.describe(cosine_adam(5.0, 200))
    assert opt.settings["optimizer"] == expected
    assert expected != optim.describe(optax.adam(5.0))
    assert cosine_adam(5.0, 200) is cosine_adam(5.0, 200)


def test_resume_from_a_checkpoint_equals_the_uninterrupted_run(tmp_path, monkeypatch):
    full = optimize(CFG, SC, num_iterations=6, optimizer=OPT)
    path = tmp_path / "fh.ckpt"
    kw = dict(num_iterations=6, optimizer=OPT, checkpoint_path=path)
    with crash_after_saves(monkeypatch, 2):
        optimize(CFG, SC, checkpoint_every=2, **kw)
    assert checkpoint.read_metadata(path)["done"] == 4  # crashed after iteration 4
    resumed = optimize(CFG, SC, checkpoint_every=2, **kw)
    assert resumed.best_cost == full.best_cost
    np.testing.assert_array_equal(resumed.history["cost"], full.history["cost"])
    for a, b in zip(
        jax.tree.leaves(resumed.best), jax.tree.leaves(full.best), strict=True
    ):
        np.testing.assert_array_equal(a, b)
    assert resumed.robot_steps == full.robot_steps


def test_a_checkpoint_of_another_scenario_or_learning_rate_is_refused(tmp_path):
    """Issue 12, defect 1: the second call used to return the first's 519.57 mm."""
    cfg = kdiff.preset("paper", max_steps=40)
    path = tmp_path / "fh.ckpt"
    first = kdiff.make_scenario((0, 0), (300, 400), [(150, 200)])
    optimize(cfg, first, num_iterations=20, checkpoint_path=path)
    other_target = kdiff.make_scenario((0, 0), (350, 400), [(150, 200)])
    with pytest.raises(ValueError, match="another run: its problem differs"):
        optimize(cfg, other_target, num_iterations=20, checkpoint_path=path)
    with pytest.raises(ValueError, match="another run: its settings differs"):
        optimize(
            cfg,
            first,
            num_iterations=20,
            optimizer=cosine_adam(2.0, 20),
            checkpoint_path=path,
        )
    with pytest.raises(ValueError, match="its num_steps differs"):
        optimize(
            cfg,
            first,
            num_iterations=30,
            optimizer=cosine_adam(5.0, 20),
            checkpoint_path=path,
        )


@pytest.mark.slow
def test_a_nan_gradient_is_counted_skipped_and_loud_in_debug_mode(monkeypatch):
    real = objective.conclusion_cost

    def nan_gradient_cost(conclusions, config, scenario, weights):
        # The same value with a NaN derivative: sqrt'(0) * 0 = inf * 0.
        zero = jnp.sum(conclusions.avoid) * 0.0
        return real(conclusions, config, scenario, weights) + jnp.sqrt(zero) * 0.0

    monkeypatch.setattr(
        importlib.import_module("kdiff.optim.full_horizon"),
        "conclusion_cost",
        nan_gradient_cost,
    )
    _kernel.cache_clear()
    try:
        res = optimize(CFG, SC, num_iterations=3, optimizer=optax.adam(1.0))
        assert int(res.history["nan_gradient"].sum()) == 3
        x0 = Conclusions.of(CFG.controller)
        # No update was made: the conclusions are still the start.
        np.testing.assert_array_equal(res.state.params.avoid, x0.avoid)
        with pytest.raises(FloatingPointError, match="NaN gradient at step 0"):
            optimize(CFG, SC, num_iterations=3, optimizer=OPT, debug_nans=True)
    finally:
        _kernel.cache_clear()


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"num_iterations": 0}, "num_iterations"),
        ({"checkpoint_every": 0}, "checkpoint_every"),
    ],
)
def test_bad_counts_are_rejected_naming_the_field(kwargs, field, tmp_path):
    with pytest.raises(ValueError, match=field):
        optimize(CFG, SC, checkpoint_path=tmp_path / "x", **kwargs)
