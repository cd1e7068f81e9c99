"""kdiff.optim.distribution_es: evosax's strategies fitted to the task distribution."""

import jax
import numpy as np
import pytest
from helpers import crash_after_saves
from jax.flatten_util import ravel_pytree

import kdiff
from kdiff import optim
from kdiff.model.controllers import Conclusions
from kdiff.optim import distribution as dist
from kdiff.optim.distribution_es import DISTRIBUTION_ALGORITHMS, distribution_es

MAX_STEPS = 30


@pytest.fixture(scope="module")
def problem():
    cfg = kdiff.preset("paper", "short", max_steps=MAX_STEPS)
    pool = dist.random_tasks(jax.random.key(1), 16)
    validation = dist.random_tasks(jax.random.key(2), 3)
    return cfg, pool, validation


@pytest.mark.parametrize("algorithm", DISTRIBUTION_ALGORITHMS)
def test_each_strategy_validates_its_mean_and_counts_its_rollouts(problem, algorithm):
    cfg, pool, validation = problem
    opt = distribution_es(
        cfg, pool, validation, batch_size=2, algorithm=algorithm, population_size=4
    )
    x0 = Conclusions.of(cfg.controller)
    res = optim.run(opt, jax.random.key(0), x0, 3)
    # init validates x0 (3 tasks); each step 4 x 2 rollouts and a validation,
    # and guided_es a value-and-gradient rollout of the step's 2 tasks.
    graded = 2 * MAX_STEPS * (algorithm == "guided_es")
    per_step = (4 * 2 + 3) * MAX_STEPS + graded
    np.testing.assert_array_equal(
        res.history["robot_steps"], 3 * MAX_STEPS + per_step * np.arange(1, 4)
    )
    np.testing.assert_array_equal(
        res.history["gradient_robot_steps"], graded * np.arange(1, 4)
    )
    assert np.all(np.diff(res.history["best_cost"]) <= 0)
    seed_cost = float(
        np.mean(
            dist.population_outcomes(
                cfg, validation, jax.tree_util.tree_map(lambda a: a[None], x0)
            )[0]
        )
    )
    assert res.best_cost <= seed_cost + 1e-4
    assert opt.name == f"distribution_{algorithm}"


def test_a_resumed_fit_is_bit_identical(problem, tmp_path, monkeypatch):
    cfg, pool, validation = problem
    opt = distribution_es(cfg, pool, validation, batch_size=2, population_size=4)
    x0 = Conclusions.of(cfg.controller)
    whole = optim.run(opt, jax.random.key(5), x0, 4)
    path = tmp_path / "es.ckpt"
    with crash_after_saves(monkeypatch, saves=1):
        optim.run(
            opt, jax.random.key(5), x0, 4, checkpoint_path=path, checkpoint_every=2
        )
    again = optim.run(opt, jax.random.key(5), x0, 4, checkpoint_path=path)
    for field, column in whole.history.items():
        np.testing.assert_array_equal(again.history[field], column, err_msg=field)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"algorithm": "pso"}, "algorithm must be one of"),
        (
            {"algorithm": "guided_es", "alpha": 0.0},
            r"alpha must be in \(0, 1\], got 0.0",
        ),
        ({"algorithm": "guided_es", "gradient_gate": "soft"}, "gradient_gate must"),
        ({"algorithm": "guided_es", "subspace_dims": 0}, "subspace_dims must be"),
        ({"population_size": 1}, "population_size must be an int >= 2"),
        ({"algorithm": "open_es", "population_size": 5}, "even for open_es"),
        ({"algorithm": "guided_es", "population_size": 5}, "even for open_es"),
        ({"sigma_mm_s": 0.0}, "sigma_mm_s must be > 0, got 0.0"),
        ({"batch_size": 0}, "batch_size must be an int >= 1"),
    ],
)
def test_bad_settings_are_refused_by_name(problem, kwargs, message):
    cfg, pool, validation = problem
    kwargs = {"batch_size": 2, **kwargs}
    with pytest.raises(ValueError, match=message):
        distribution_es(cfg, pool, validation, **kwargs)


def test_guided_es_samples_along_the_gradient_and_alpha_one_is_open_es(problem):
    """guided_es draws antithetic samples from the full space (alpha = 1:
    sigma per conclusion, as OpenAI-ES) or, as alpha -> 0, along the line of
    the gradient taken at the mean on the step's batch."""
    cfg, pool, validation = problem
    x0 = Conclusions.of(cfg.controller)
    num_dims = ravel_pytree(x0)[0].size
    for alpha in (1.0, 1e-3):
        opt = distribution_es(
            cfg,
            pool,
            validation,
            batch_size=2,
            algorithm="guided_es",
            population_size=64,
            sigma_mm_s=4.0,
            alpha=alpha,
        )
        state = opt.init(jax.random.key(0), x0)
        assert float(state.inner.std) == pytest.approx(4.0 * num_dims**0.5)
        after, info = jax.jit(opt.step)(jax.random.key(1), state)
        z = np.asarray(after.inner.z)
        np.testing.assert_allclose(z[:32], -z[32:])
        assert np.isfinite(float(info.cost)) and not bool(info.nan_gradient)
        line = np.asarray(after.inner.grad_subspace[:, -1])
        along = (z @ line / np.linalg.norm(line)) ** 2
        share = float(np.sum(along) / np.sum(z * z))
        if alpha == 1.0:
            np.testing.assert_allclose(np.std(z), 4.0, rtol=0.05)
            assert share < 0.1
        else:
            assert share > 0.99
