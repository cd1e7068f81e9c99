"""kdiff.optim.distribution_es: evosax's strategies fitted to the task distribution."""

import jax
import numpy as np
import pytest
from helpers import crash_after_saves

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
    # init validates x0 (3 tasks); each step 4 x 2 rollouts and a validation.
    per_step = (4 * 2 + 3) * MAX_STEPS
    np.testing.assert_array_equal(
        res.history["robot_steps"], 3 * MAX_STEPS + per_step * np.arange(1, 4)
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
        ({"algorithm": "guided_es"}, "algorithm must be one of"),
        ({"population_size": 1}, "population_size must be an int >= 2"),
        ({"algorithm": "open_es", "population_size": 5}, "even for open_es"),
        ({"sigma_mm_s": 0.0}, "sigma_mm_s must be > 0, got 0.0"),
        ({"batch_size": 0}, "batch_size must be an int >= 1"),
    ],
)
def test_bad_settings_are_refused_by_name(problem, kwargs, message):
    cfg, pool, validation = problem
    kwargs = {"batch_size": 2, **kwargs}
    with pytest.raises(ValueError, match=message):
        distribution_es(cfg, pool, validation, **kwargs)
