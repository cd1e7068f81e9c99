"""Full-horizon gradient optimisation of the conclusions (kdiff.trajopt)."""

from __future__ import annotations

import jax
import numpy as np
import optax
import pytest

import kdiff
from kdiff import checkpoint, objective, trajopt
from kdiff.controllers import Conclusions

CFG = kdiff.preset("paper", max_steps=140)
SC = kdiff.make_scenario((0.0, 0.0), (0.0, 150.0), [(0.0, 75.0)])
OPT = optax.adam(2.0)


def test_optimisation_reduces_the_episode_cost():
    start = float(objective.conclusion_cost(Conclusions.of(CFG.controller), CFG, SC))
    res = trajopt.optimize(CFG, SC, num_iterations=8, optimizer=OPT)
    assert res.best_cost < start - 0.1
    np.testing.assert_allclose(res.history["cost"][0], start, rtol=1e-5)
    assert np.all(np.diff(res.history["best_cost"]) <= 0)
    # The returned conclusions really have the reported cost.
    again = objective.conclusion_cost(Conclusions(**res.best_params), CFG, SC)
    np.testing.assert_allclose(again, res.best_cost, rtol=1e-5)


def test_robot_steps_count_gradient_and_evaluation_rollouts():
    res = trajopt.optimize(
        CFG, SC, num_iterations=3, optimizer=OPT, gradient_gate="smooth"
    )
    # smooth surrogate gradient + hard-gate evaluation: 2 rollouts per iteration
    assert res.robot_steps == 3 * 2 * CFG.sim.max_steps
    same_gate = trajopt.optimize(
        CFG, SC, num_iterations=3, optimizer=OPT, gradient_gate=None
    )
    assert same_gate.robot_steps == 3 * CFG.sim.max_steps


def test_any_optax_transformation_is_accepted():
    res = trajopt.optimize(
        CFG, SC, num_iterations=3, optimizer=optax.sgd(1e-3), adapt=("avoid",)
    )
    assert set(res.best_params) == {"avoid"}
    assert np.isfinite(res.best_cost)


def test_resume_from_a_checkpoint_equals_the_uninterrupted_run(tmp_path, monkeypatch):
    full = trajopt.optimize(CFG, SC, num_iterations=6, optimizer=OPT)
    path = tmp_path / "fh.ckpt"
    original = checkpoint.save

    def save_then_crash(p, tree, metadata=None):
        original(p, tree, metadata)
        if metadata["iteration"] == 4:
            raise KeyboardInterrupt("simulated crash after iteration 4")

    monkeypatch.setattr(checkpoint, "save", save_then_crash)
    with pytest.raises(KeyboardInterrupt):
        trajopt.optimize(
            CFG,
            SC,
            num_iterations=6,
            optimizer=OPT,
            checkpoint_path=path,
            checkpoint_every=2,
        )
    monkeypatch.setattr(checkpoint, "save", original)
    resumed = trajopt.optimize(
        CFG,
        SC,
        num_iterations=6,
        optimizer=OPT,
        checkpoint_path=path,
        checkpoint_every=2,
    )
    assert resumed.best_cost == full.best_cost
    np.testing.assert_array_equal(resumed.history["cost"], full.history["cost"])
    for a, b in zip(
        jax.tree.leaves(resumed.best_params),
        jax.tree.leaves(full.best_params),
        strict=True,
    ):
        np.testing.assert_array_equal(a, b)
    assert resumed.robot_steps == full.robot_steps


def test_zero_iterations_is_rejected():
    with pytest.raises(ValueError, match="num_iterations"):
        trajopt.optimize(CFG, SC, num_iterations=0)
